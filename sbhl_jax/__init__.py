"""sbhl-jax: a fibril sliding on polymers with sacrificial bonds and hidden length.

JAX implementation of Wang & Elbanna's model of crack propagation in bone at
the scale of mineralized collagen fibrils. Units: nm, pN, s. Needs float64:
enable `jax_enable_x64` before use.
"""

from .fibril import FibrilParams as FibrilParams
from .fibril import SpringHistory as SpringHistory
from .kinetics import BondState as BondState
from .kinetics import BondTables as BondTables
from .kinetics import commit as commit
from .kinetics import init_bonds as init_bonds
from .kinetics import k_break as k_break
from .kinetics import k_end as k_end
from .kinetics import k_form as k_form
from .kinetics import make_tables as make_tables
from .kinetics import polymer_forces as polymer_forces
from .kinetics import trial_step as trial_step
from .outcome import ENDINGS as ENDINGS
from .outcome import RESULTS as RESULTS
from .params import DynamicParams as DynamicParams
from .params import PolymerParams as PolymerParams
from .params import PopulationParams as PopulationParams
from .params import SolverParams as SolverParams
from .population import Population as Population
from .population import sample_population as sample_population
from .protocol import Protocol as Protocol
from .protocol import constant_speed as constant_speed
from .protocol import load_unload as load_unload
from .pull import EventLog as EventLog
from .pull import PullResult as PullResult
from .pull import pull as pull
from .wlc import wlc_energy as wlc_energy
from .wlc import wlc_extension as wlc_extension
from .wlc import wlc_force as wlc_force
from .wlc import wlc_regularised as wlc_regularised
from .wlc import wlc_tangent as wlc_tangent

__version__ = "0.1.0"

# `sb.rundir`, `sb.runfile`, `sb.cohesive`, `sb.runcache` (and `sb.cli`, below): the command
# line's and the studies' modules are attributes
# after `import sbhl_jax as sb`, as the README's API table says
from . import afm as afm
from . import cohesive as cohesive
from . import metrics as metrics
from . import parallel as parallel
from . import runcache as runcache
from . import rundir as rundir
from . import runfile as runfile
from .afm import AFMCurve as AFMCurve
from .afm import load_afm as load_afm
from .afm.fit import AFMFitResult as AFMFitResult
from .afm.fit import fit_afm as fit_afm
from .chain import ChainConfig as ChainConfig
from .chain import LoadingParams as LoadingParams
from .chain import sample_chain_population as sample_chain_population
from .checkpoint import Checkpoint as Checkpoint
from .metrics import crack_metrics as crack_metrics
from .simulate import SimulationResult as SimulationResult
from .simulate import simulate as simulate
from .simulate import simulate_batch as simulate_batch
from .simulate import simulate_ensemble as simulate_ensemble
from .simulate import stack_configs as stack_configs


def __getattr__(name):
    # `sb.cli` on first use: the command line sits above the library, which never imports it
    if name == "cli":
        import importlib

        return importlib.import_module(".cli", __name__)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

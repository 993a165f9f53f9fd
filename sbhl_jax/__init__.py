"""sbhl-jax: a fibril sliding on polymers with sacrificial bonds and hidden length.

JAX implementation of Wang & Elbanna's model of crack propagation in bone at
the scale of mineralized collagen fibrils. Units: nm, pN, s. Needs float64:
enable `jax_enable_x64` before use.

The package's layers, each importing only those below it: `polymer` (the single
polymer: force law, kinetics, pulls) <- `chain` (the fibril chain and its solvers)
<- `runs` (drivers, ensembles, checkpoints, run files) <- `study` (metrics, cohesive
laws, run folders, figures) <- `cli`; `afm` (AFM data and fits) uses `polymer`.
"""

from . import _aliases
from . import afm as afm
from ._version import __version__ as __version__
from .afm import AFMCurve as AFMCurve
from .afm import load_afm as load_afm
from .afm.fit import AFMFitResult as AFMFitResult
from .afm.fit import fit_afm as fit_afm
from .chain.config import ChainConfig as ChainConfig
from .chain.config import LoadingParams as LoadingParams
from .chain.config import sample_chain_population as sample_chain_population
from .chain.fibril import FibrilParams as FibrilParams
from .chain.fibril import SpringHistory as SpringHistory
from .outcome import ENDINGS as ENDINGS
from .outcome import RESULTS as RESULTS
from .params import DynamicParams as DynamicParams
from .params import PolymerParams as PolymerParams
from .params import PopulationParams as PopulationParams
from .params import SolverParams as SolverParams
from .polymer.kinetics import BondState as BondState
from .polymer.kinetics import BondTables as BondTables
from .polymer.kinetics import commit as commit
from .polymer.kinetics import init_bonds as init_bonds
from .polymer.kinetics import k_break as k_break
from .polymer.kinetics import k_end as k_end
from .polymer.kinetics import k_form as k_form
from .polymer.kinetics import make_tables as make_tables
from .polymer.kinetics import polymer_forces as polymer_forces
from .polymer.kinetics import trial_step as trial_step
from .polymer.population import Population as Population
from .polymer.population import sample_population as sample_population
from .polymer.protocol import Protocol as Protocol
from .polymer.protocol import constant_speed as constant_speed
from .polymer.protocol import load_unload as load_unload
from .polymer.pull import EventLog as EventLog
from .polymer.pull import PullResult as PullResult
from .polymer.pull import pull as pull
from .polymer.wlc import wlc_energy as wlc_energy
from .polymer.wlc import wlc_extension as wlc_extension
from .polymer.wlc import wlc_force as wlc_force
from .polymer.wlc import wlc_regularised as wlc_regularised
from .polymer.wlc import wlc_tangent as wlc_tangent
from .runs.checkpoint import Checkpoint as Checkpoint
from .runs.ensemble import simulate_ensemble as simulate_ensemble
from .runs.simulate import SimulationResult as SimulationResult
from .runs.simulate import simulate as simulate
from .runs.simulate import simulate_batch as simulate_batch
from .runs.simulate import stack_configs as stack_configs
from .study.derivatives import Calibration as Calibration
from .study.derivatives import Sensitivity as Sensitivity
from .study.derivatives import calibrate as calibrate
from .study.derivatives import sensitivity as sensitivity
from .study.metrics import crack_metrics as crack_metrics


def __getattr__(name):
    # the 0.1 module attributes (`sb.rundir`, `sb.metrics`, `sb.cli`, ...): the modules at
    # their homes, with a DeprecationWarning naming the home; the command line sits above
    # the library, which never imports it, so `sb.cli` is imported on first use
    import importlib

    if name == "cli":
        _aliases.warn_moved("sbhl_jax.cli as an attribute", "`import sbhl_jax.cli`")
        return importlib.import_module(".cli", __name__)
    if name in _aliases.MOVED:
        home = _aliases.MOVED[name][0]
        _aliases.warn_moved(f"sbhl_jax.{name}", f"sbhl_jax.{home}")
        return importlib.import_module(f".{home}", __name__)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

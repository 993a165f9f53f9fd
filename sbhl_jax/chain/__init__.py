"""The fibril chain on its polymer layer: the fibril's spring law, the chain's
configuration, where its polymers sit in the bond tables, its equilibrium and energy,
and the quasistatic and Newmark solvers.

`ChainConfig`, `LoadingParams` and `sample_chain_population` are importable from here.
"""

from .config import ChainConfig as ChainConfig
from .config import LoadingParams as LoadingParams
from .config import sample_chain_population as sample_chain_population


def __getattr__(name):
    # the other names of the 0.1 `sbhl_jax.chain` module, at their homes (config, layout,
    # equilibrium), with a DeprecationWarning; removed in 0.3
    from .. import _aliases

    home, value = _aliases.find(name, _aliases.CHAIN_HOMES)
    _aliases.warn_moved(f"sbhl_jax.chain.{name}", f"sbhl_jax.{home}.{name}")
    return value

"""Shared fixtures. Tests run in float64, as every entry point of the package does."""

import os
import pathlib

import numpy as np
import pytest

from sbhl_jax.runs.host import add_xla_flags  # imports jax; XLA starts at its first computation

#: XLA's CPU settings for the suite, set before XLA starts (the workers and the
#: subprocesses of the tests inherit them); a flag already in XLA_FLAGS is left as it is.
#: The suite is bound by compilation (about half its time is XLA compiling hundreds of
#: small programs, each run for milliseconds), so it takes the CPU code generator that
#: compiles fastest: without the fusion emitters XLA compiles these programs in about 25 %
#: less time, and the compiled programs run up to 30 % slower at paper scale, which is why
#: the library keeps XLA's defaults. LLVM at -O1, as the library's programs run once per
#: run (`programs.ONCE`): a chain's setup compiles in a third of the CPU time, its step
#: program in about the same, to the same numbers (no fast-math at either level). Eigen's
#: kernels on one thread: the suite runs one worker per core (`-n 2`). Without the while
#: loops' hoisting and simplification passes: they are half of XLA's HLO passes on a
#: chain's step program (2-3 s of 5-6 s), and they move work, not numbers.
TEST_XLA_FLAGS = {
    "--xla_cpu_use_fusion_emitters": "false",
    "--xla_backend_optimization_level": "1",
    "--xla_cpu_multi_thread_eigen": "false",
    "--xla_disable_hlo_passes": "while-loop-invariant-code-motion,simplify-while-loops,"
    "while-loop-constant-sinking",
}
add_xla_flags(TEST_XLA_FLAGS)

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import sbhl_jax as sb  # noqa: E402

#: Real AFM curves live beside the repository, never inside it.
AFM_DIR = pathlib.Path(__file__).resolve().parents[1].parent / "shared" / "data" / "afm"


def tree_allclose(a, b, *, rtol: float = 0.0, atol: float = 0.0, scale: float = 0.0):
    """Assert that two pytrees (results, states, dicts of arrays) have the same structure
    and equal leaves: integer and boolean leaves exactly, float leaves within `rtol`,
    `atol` and `scale` times the leaf's largest finite magnitude (exact by default; NaN
    equals NaN). The message names the path of the leaf that differs."""
    paths_a, tree_a = jax.tree_util.tree_flatten_with_path(a)
    paths_b, tree_b = jax.tree_util.tree_flatten_with_path(b)
    assert tree_a == tree_b, f"pytree structures differ:\n{tree_a}\n{tree_b}"
    for (path, x), (_, y) in zip(paths_a, paths_b, strict=True):
        where = jax.tree_util.keystr(path)
        x, y = np.asarray(x), np.asarray(y)
        assert x.shape == y.shape, f"{where}: shapes {x.shape} and {y.shape}"
        if x.dtype.kind != "f" or (rtol == atol == scale == 0.0):
            np.testing.assert_array_equal(x, y, err_msg=where)
            continue
        finite = np.abs(x[np.isfinite(x)])
        tol = atol + scale * (finite.max() if finite.size else 0.0)
        np.testing.assert_allclose(x, y, rtol=rtol, atol=tol, err_msg=where)


# Chains that several test files run, built here once: a chain of the same static choices
# and shapes is the same compiled program, which the run's one cache (`compilation_cache`)
# then gives every file after the first.


def switching_chain():
    """A thin unmineralized fibril on a dense layer (D = 10/nm): the quasistatic run
    switches near yield, and a dynamic phase capped at 1 ns follows (8 output rows)."""
    return sb.ChainConfig(
        fibril=sb.FibrilParams(n_blocks=10, length=200.0, mineralization=0.0, side=20.0),
        population=sb.PopulationParams(density=10.0, n_bonds=2),
        dynamic=sb.DynamicParams(max_duration=1e-9, output_interval=1e-13, output_rows=8),
    )


def yielding_chain(mineralization=1.0, dynamic=None):
    """A thin fibril on a denser layer (D = 15/nm) that holds more than its yield force:
    mineralized, it yields and flows until the interface lets go; unmineralized, spring 0
    yields and fails. `dynamic`: its DynamicParams (None: the defaults)."""
    return sb.ChainConfig(
        fibril=sb.FibrilParams(n_blocks=10, length=200.0, side=20.0, mineralization=mineralization),
        population=sb.PopulationParams(density=15.0, n_bonds=2),
        **({} if dynamic is None else {"dynamic": dynamic}),
    )


def fast_dynamic_chain(max_duration, solver=None):
    """6 blocks pulled at 10⁵ nm/s, inertia from t = 0 through polymer ruptures, its
    dynamic phase `max_duration` (s) at most; `solver`: its SolverParams (None: defaults)."""
    return sb.ChainConfig(
        fibril=sb.FibrilParams(n_blocks=6, length=120.0),
        population=sb.PopulationParams(density=1.5, n_bonds=2),
        loading=sb.LoadingParams(speed=1e5, duration=5e-3),
        dynamic=sb.DynamicParams(
            mode="dynamic", max_duration=max_duration, output_interval=2e-5, output_rows=400
        ),
        **({} if solver is None else {"solver": solver}),
    )


@pytest.fixture(scope="package", autouse=True)  # the whole tests folder
def compilation_cache(tmp_path_factory):
    """One persistent compilation cache for all of a test run, in the run's temporary
    folder: both xdist workers (they share the parent of their base folders), the `sbhl`
    commands called in-process and their subprocesses find a program the other compiled,
    and nothing is written to the user's own cache (~/.cache/sbhl-jax)."""
    from sbhl_jax.runs import host

    base = tmp_path_factory.getbasetemp()
    folder = (base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base) / "xla-cache"
    mp = pytest.MonkeyPatch()
    mp.setenv("SBHL_CACHE_DIR", str(folder))
    host.enable_compilation_cache(folder)
    yield folder
    mp.undo()


@pytest.fixture
def params():
    return sb.PolymerParams()


@pytest.fixture
def single_bond_params():
    """One sacrificial bond, no formation term and an end bond that never breaks:
    the setting of the analytic Bell-Evans results."""
    return sb.PolymerParams(formation=False, alpha_end=1e-200)


@pytest.fixture
def afm_dir():
    if not AFM_DIR.is_dir():
        pytest.skip(
            f"real AFM data not found at {AFM_DIR} (it lives in ../shared, beside the repo)"
        )
    return AFM_DIR


@pytest.fixture(scope="package")  # the whole tests folder
def subprocess_env(compilation_cache):
    """Environment for tests that run the package in a subprocess: this checkout on the path,
    and the run's one compilation cache (`compilation_cache`), so that a program compiled
    by a test, a worker or a subprocess is compiled once (the XLA flags, inherited through
    XLA_FLAGS, are part of its key)."""
    cache = compilation_cache
    root = pathlib.Path(__file__).resolve().parents[1]
    env = dict(os.environ)
    env.update(
        PYTHONPATH=str(root) + os.pathsep + env.get("PYTHONPATH", ""),
        JAX_COMPILATION_CACHE_DIR=str(cache),
        JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0.1",
        JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0",
        MPLBACKEND="Agg",
    )
    return env


def pytest_collection_modifyitems(config, items):
    """`fit_scale` tests (minutes each on 2 cores) run only with SBHL_FIT_SCALE_TESTS=1.
    `slow` tests (seconds to a minute: compiling chain programs) run by default, in CI;
    `-m "not slow"` leaves them out for a quick check while developing."""
    if os.environ.get("SBHL_FIT_SCALE_TESTS") == "1":
        return
    skip = pytest.mark.skip(
        reason="fit scale (minutes on 2 cores): set SBHL_FIT_SCALE_TESTS=1 to run it"
    )
    for item in items:
        if "fit_scale" in item.keywords:
            item.add_marker(skip)

"""Shared fixtures. Tests run in float64, as every entry point of the package does."""

import os
import pathlib

import jax
import pytest

jax.config.update("jax_enable_x64", True)

import sbhl_jax as sb  # noqa: E402

#: Real AFM curves live beside the repository, never inside it.
AFM_DIR = pathlib.Path(__file__).resolve().parents[1].parent / "shared" / "data" / "afm"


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


@pytest.fixture(scope="session")
def subprocess_env(tmp_path_factory):
    """Environment for tests that run the package in a subprocess: this checkout on the path,
    and one JAX compilation cache shared by those subprocesses, so each program compiles once."""
    import os

    cache = tmp_path_factory.mktemp("jax_cache")
    root = pathlib.Path(__file__).resolve().parents[1]
    env = dict(os.environ)
    env.update(
        PYTHONPATH=str(root) + os.pathsep + env.get("PYTHONPATH", ""),
        JAX_COMPILATION_CACHE_DIR=str(cache),
        JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
        JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0",
        MPLBACKEND="Agg",
    )
    return env


def pytest_collection_modifyitems(config, items):
    """`slow` tests run only with SBHL_SLOW_TESTS=1: CI has 15 minutes on 2 cores."""
    if os.environ.get("SBHL_SLOW_TESTS") == "1":
        return
    skip = pytest.mark.skip(reason="slow (minutes on 2 cores): set SBHL_SLOW_TESTS=1 to run it")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)

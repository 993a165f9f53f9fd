"""Shared fixtures. Tests run in float64, as every entry point of the package does."""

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

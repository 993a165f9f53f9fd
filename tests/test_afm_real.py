"""The default fit on real curves: what it reports must hold up on data it has not seen.

Needs the CNGA1 curves beside the repository (../shared/data/afm); fit scale (two fits of
about 50 curves, a minute on 2 cores), so it runs with SBHL_FIT_SCALE_TESTS=1.
"""

import warnings

import numpy as np
import pytest

import sbhl_jax as sb
from sbhl_jax.afm.fit import DEFAULT_VARIANT
from sbhl_jax.afm.problem import GLOBAL_NAMES


def _default_fit(curves):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # curves without peaks, skipped and counted
        return sb.fit_afm(
            curves, speed=500.0, start=sb.PolymerParams(formation=False, persistence_length=0.4)
        )


@pytest.mark.fit_scale
def test_two_halves_of_cnga1_agree_within_their_reported_uncertainty(afm_dir):
    """The 104 CNGA1 curves prepared, then split in two disjoint halves (first and second),
    each fitted with the defaults: for every global parameter the two estimates differ by
    less than 3 combined reported standard deviations (of log θ; measured: at most 0.6)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        prepared = sb.afm.prepare_curves(sb.load_afm(afm_dir / "fodis" / "CNGA1_104_selected.txt"))
    curves = prepared.curves
    half = len(curves) // 2
    a, b = _default_fit(curves[:half]), _default_fit(curves[half:])
    for res in (a, b):
        assert res.report["converged"]
        assert res.variant == DEFAULT_VARIANT and res.uncertainty_method == "sandwich"
    for name in GLOBAL_NAMES:
        la, lb = (np.log(float(getattr(r.params, name))) for r in (a, b))
        sa, sb_ = (r.uncertainty[name]["std_log"] for r in (a, b))
        z = abs(la - lb) / np.hypot(sa, sb_)
        assert z < 3.0, (name, np.exp(la), sa, np.exp(lb), sb_, z)

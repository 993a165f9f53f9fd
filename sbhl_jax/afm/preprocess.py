"""Preprocessing of AFM retraction curves: baseline, contact point, rupture peaks, Lc.

The algorithm (docs/afm.md, parameters in `Preprocessing`):
1. Baseline: a polynomial (degree 0 or 1) fitted to the far part of the
   retraction, the last `far_fraction` of the extension range, where the tip is
   free; points more than `clip` noise units from the fit are dropped and the fit
   repeated. The noise sigma is 1.4826 x the median absolute residual there (raw
   force, pN). When the last rupture lies inside that part (a late detachment),
   everything is redone with the baseline fitted past it (+ `window_nm`); with
   fewer than `min_points` samples there the curve is flagged `baseline_ok=False`.
2. Contact point: the first sample c where the smoothed, baseline-subtracted
   force comes within one sigma of zero out of the repulsive (indentation) start
   of the retraction, refined to the zero of a line through the raw samples within
   `window_nm` before c whose smoothed force is below -k_height sigma (the steep repulsive
   wall). Extension is measured from that zero; earlier samples are dropped.
3. Peaks: the force is smoothed by a moving average over `smooth_nm`. A sample is
   a rupture candidate when it is the maximum of the smoothed force within
   +- `smooth_nm`, its smoothed force exceeds `k_height` sigma, and within the
   next `window_nm` the smoothed force drops by more than `k_drop` sigma; of
   candidates closer than `window_nm` only the highest is kept.
4. Contour length at each peak by inverting Eq. (1) (Marko-Siggia WLC):
   Lc = x / z(F), F = kT/p [1/(4 (1-z)^2) - 1/4 + z], p = `persistence_length`.
The rising branch of peak j runs from the lowest raw force after peak j-1 (the
contact for j = 0) to the raw maximum near peak j: the data a per-peak fit uses.
"""

from __future__ import annotations

import dataclasses
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from .._validation import require_x64
from ..params import PolymerParams
from ..polymer.wlc import wlc_extension
from .curves import AFMCurve, check_curve_list


@dataclasses.dataclass(frozen=True)
class Preprocessing:
    """Parameters of baseline, contact and peak detection (nm, pN)."""

    far_fraction: float = 0.2  # baseline fitted on the last 20 % of the extension range
    baseline_degree: int = 0  # 0: offset; 1: offset and drift slope
    clip: float = 3.0  # baseline outliers beyond clip·sigma are refitted without
    smooth_nm: float = 1.0  # moving-average width of the smoothed force, nm
    window_nm: float = 3.0  # the drop is looked for within it; peaks at least this far apart
    k_height: float = 3.0  # peak force above k_height·sigma
    k_drop: float = 3.0  # force drop after the peak above k_drop·sigma
    min_extension_nm: float = 0.0  # ignore peaks closer to the contact (surface adhesion)
    persistence_length: float = 0.4  # p for the WLC inversion, nm (unfolded protein)
    kT: float = 4.114  # pN·nm, 298 K
    min_points: int = 20  # shorter curves are refused

    def __post_init__(self):
        if not 0.0 < self.far_fraction < 1.0:
            raise ValueError(
                f"Preprocessing.far_fraction must lie in (0, 1), got {self.far_fraction}"
            )
        if self.baseline_degree not in (0, 1):
            raise ValueError(
                f"Preprocessing.baseline_degree must be 0 or 1, got {self.baseline_degree}"
            )
        for name in ("clip", "smooth_nm", "window_nm", "persistence_length", "kT"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"Preprocessing.{name} must be > 0, got {getattr(self, name)}")
        for name in ("k_height", "k_drop", "min_extension_nm"):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"Preprocessing.{name} must be >= 0, got {getattr(self, name)}")
        if self.min_points < 3:
            raise ValueError(f"Preprocessing.min_points must be >= 3, got {self.min_points}")


@dataclasses.dataclass(frozen=True)
class Peaks:
    """Rupture peaks of one prepared curve; indices into `PreparedCurve.curve`."""

    index: np.ndarray  # [K] sample of the smoothed maximum
    extension: np.ndarray  # [K] nm from the contact
    force: np.ndarray  # [K] smoothed, baseline-subtracted force, pN
    force_drop: np.ndarray  # [K] smoothed force lost within window_nm after the peak, pN
    contour_length: np.ndarray  # [K] Lc by WLC inversion at (extension, force), nm
    branch_start: np.ndarray  # [K] first sample of the rising branch
    branch_end: np.ndarray  # [K] last sample (inclusive): the raw maximum near the peak
    persistence_length: float  # p used for contour_length, nm

    def __len__(self) -> int:
        return int(self.index.shape[0])

    @property
    def delta_contour_length(self) -> np.ndarray:
        """[K-1] contour length released by each rupture but the last, nm."""
        return np.diff(self.contour_length)


@dataclasses.dataclass(frozen=True)
class PreparedCurve:
    """A curve from its contact point, baseline removed, with its rupture peaks.

    `curve.extension` is nm from the contact, `curve.force` pN minus the baseline;
    `raw` is the curve as loaded.
    """

    curve: AFMCurve
    raw: AFMCurve
    smoothed_force: np.ndarray  # [T] pN
    baseline: np.ndarray  # polynomial coefficients in the raw extension (np.polyval order)
    noise: float  # sigma of the raw force on the baseline, pN
    contact_index: int  # index of the contact in `raw`
    contact_extension: float  # raw extension of the contact, nm
    peaks: Peaks
    baseline_ok: bool = (
        True  # False when a rupture lies in the baseline part (tether held to the end)
    )

    @property
    def name(self) -> str:
        return self.curve.name

    def branch(self, j: int) -> tuple[np.ndarray, np.ndarray]:
        """(extension nm, force pN) of the rising branch that ends at peak j."""
        s, e = int(self.peaks.branch_start[j]), int(self.peaks.branch_end[j])
        return self.curve.extension[s : e + 1], self.curve.force[s : e + 1]

    def branches(self) -> list[tuple[np.ndarray, np.ndarray]]:
        return [self.branch(j) for j in range(len(self.peaks))]


def branch_points(prepared: PreparedCurve) -> np.ndarray:
    """bool [T]: the samples of the rising branches with x > 0 (what `fit_per_peak` fits)."""
    x = prepared.curve.extension
    mask = np.zeros(x.shape, bool)
    for s, e in zip(prepared.peaks.branch_start, prepared.peaks.branch_end, strict=True):
        mask[int(s) : int(e) + 1] = True
    return mask & (x > 0.0)


@dataclasses.dataclass(frozen=True)
class PreparedSet:
    """Curves with peaks, and the names of those skipped for having none."""

    curves: list[PreparedCurve]
    skipped: list[str]

    @property
    def n_skipped(self) -> int:
        return len(self.skipped)

    @property
    def n_curves(self) -> int:
        """Curves given, skipped ones included."""
        return len(self.curves) + len(self.skipped)


def _points(width_nm, spacing):
    return max(1, int(round(width_nm / spacing)))


def moving_average(y, n):
    """Centred moving average over n samples (n made odd); edges padded with end values."""
    half = n // 2
    if half == 0:
        return y.copy()
    padded = np.concatenate([np.full(half, y[0]), y, np.full(half, y[-1])])
    kernel = np.full(2 * half + 1, 1.0 / (2 * half + 1))
    return np.convolve(padded, kernel, mode="valid")


def fit_baseline(extension, force, settings: Preprocessing = Preprocessing(), start=None):
    """(coefficients, sigma pN) of the baseline on the samples with extension >= start.

    `start` (raw nm) defaults to the far part: the last `far_fraction` of the range.
    """
    x0, x1 = np.min(extension), np.max(extension)
    if start is None:
        start = x1 - settings.far_fraction * (x1 - x0)
    far = extension >= start
    if far.sum() < settings.baseline_degree + 3:
        raise ValueError(f"only {int(far.sum())} samples in the baseline part of the curve")
    keep = far.copy()
    for _ in range(5):  # clip outliers (a late rupture) and refit; converges in 2-3
        coef = np.polyfit(extension[keep], force[keep], settings.baseline_degree)
        resid = force[far] - np.polyval(coef, extension[far])
        sigma = 1.4826 * np.median(np.abs(resid - np.median(resid)))
        new = far.copy()
        new[far] = np.abs(resid) <= settings.clip * max(sigma, np.finfo(float).tiny)
        if (new == keep).all() or new.sum() < settings.baseline_degree + 3:
            break
        keep = new
    return coef, float(sigma)


def _check_curve(curve: AFMCurve, settings: Preprocessing):
    where = f"curve {curve.name!r}" + (f" ({curve.source})" if curve.source else "")
    if len(curve) < settings.min_points:
        raise ValueError(f"{where}: {len(curve)} samples, need at least {settings.min_points}")
    if not (np.isfinite(curve.extension).all() and np.isfinite(curve.force).all()):
        raise ValueError(f"{where}: non-finite extension or force")
    if not (curve.extension[-1] > curve.extension[0] and np.median(np.diff(curve.extension)) > 0):
        raise ValueError(f"{where}: extension does not increase; is it a retraction curve?")


def _contour_lengths(extension, force, settings):
    # z_reg near 1: the inversion stays on Eq. (1), not on its tangent continuation
    params = PolymerParams(
        kT=settings.kT, persistence_length=settings.persistence_length, z_reg=0.9999
    )
    # padded to a power of two: one compiled program for every curve of about that length,
    # not one per length (an eager call compiles each of its operations for each length)
    n = force.size
    padded = np.zeros(1 << max(n - 1, 1).bit_length())
    padded[:n] = force
    z = np.asarray(_wlc_extension(jnp.asarray(padded), 1.0, params), dtype=float)[:n]
    return extension / z


_wlc_extension = jax.jit(wlc_extension)


def smoothed(extension, force, settings: Preprocessing = Preprocessing()):
    """The force averaged over `smooth_nm` of extension (pN)."""
    spacing = float(np.median(np.diff(extension)))
    return moving_average(force, _points(settings.smooth_nm, spacing) | 1)


def detect_peaks(extension, force, noise, settings: Preprocessing = Preprocessing()) -> Peaks:
    """Rupture peaks of a curve already from its contact and baseline-subtracted (steps 3-4).

    `noise` is the sigma of the raw force (pN) the thresholds are counted in.
    """
    spacing = float(np.median(np.diff(extension)))
    smooth = smoothed(extension, force, settings)
    w = _points(settings.window_nm, spacing)
    m = _points(settings.smooth_nm, spacing)
    n = len(force)
    # local maximum within +- smooth_nm: a plateau that ends in a rupture still counts
    padded = np.concatenate([np.full(m, -np.inf), smooth, np.full(m, -np.inf)])
    local_max = np.lib.stride_tricks.sliding_window_view(padded, 2 * m + 1).max(axis=1)
    after = np.concatenate([smooth[1:], np.full(w, np.inf)])
    drop = smooth - np.lib.stride_tricks.sliding_window_view(after, w).min(axis=1)
    is_peak = (
        (smooth >= local_max)
        & (smooth > settings.k_height * noise)
        & (drop > settings.k_drop * noise)
        & (extension >= settings.min_extension_nm)
    )
    # of candidates closer than window_nm, the highest is the rupture
    index = []
    for i in np.flatnonzero(is_peak)[np.argsort(-smooth[is_peak], kind="stable")]:
        if all(abs(int(i) - j) > w for j in index):
            index.append(int(i))
    index = np.array(sorted(index), dtype=int)
    half = _points(settings.smooth_nm, spacing) // 2 + 1
    ends, starts = [], []
    for k, i in enumerate(index):
        lo, hi = max(0, i - half), min(n, i + half + 1)
        end = lo + int(np.argmax(force[lo:hi]))
        begin = 0 if k == 0 else ends[-1] + 1
        begin = min(begin, end)
        starts.append(begin + int(np.argmin(force[begin : end + 1])))
        ends.append(end)
    return Peaks(
        index=index,
        extension=extension[index],
        force=smooth[index],
        force_drop=drop[index],
        contour_length=_contour_lengths(extension[index], smooth[index], settings),
        branch_start=np.asarray(starts, dtype=int),
        branch_end=np.asarray(ends, dtype=int),
        persistence_length=settings.persistence_length,
    )


def _contact_extension(x, f0, c, noise, settings):
    """Zero of a line through the clearly repulsive samples just before index c (nm).

    The smoothed crossing alone is off by up to the smoothing width where the
    slope changes; the repulsive wall is steep, so its zero is sharp. Falls back
    to x[c] when the curve has no repulsive start.
    """
    near = (x >= x[c] - settings.window_nm) & (np.arange(len(x)) < c)
    rep = near & (smoothed(x, f0, settings) < -settings.k_height * noise)
    if rep.sum() < 2 or np.ptp(x[rep]) == 0.0:
        return float(x[c])
    slope, intercept = np.polyfit(x[rep], f0[rep], 1)
    if not slope > 0.0:
        return float(x[c])
    return float(np.clip(-intercept / slope, x[c] - settings.window_nm, x[c] + settings.window_nm))


def prepare_curve(curve: AFMCurve, settings: Preprocessing = Preprocessing()) -> PreparedCurve:
    """Baseline, contact point and rupture peaks of one retraction curve (steps 1-4)."""
    require_x64()  # the WLC inversion runs in JAX
    if not isinstance(curve, AFMCurve):
        raise TypeError(
            f"prepare_curve: {curve!r:.60} (a {type(curve).__name__}) is not an AFMCurve"
        )
    _check_curve(curve, settings)
    x = curve.extension
    x_far = x.max() - settings.far_fraction * (x.max() - x.min())
    prepared = _prepare(curve, settings, x_far)
    peaks = prepared.peaks
    x_last = peaks.extension[-1] + prepared.contact_extension if len(peaks) else -np.inf
    if x_last >= x_far:
        # the tether held into the far part: the baseline is what lies past its rupture
        start = x_last + settings.window_nm
        if (x >= start).sum() >= settings.min_points:
            return _prepare(curve, settings, start)
        warnings.warn(
            f"AFM curve {curve.name!r}: a rupture at {peaks.extension[-1]:.1f} nm leaves fewer "
            f"than {settings.min_points} samples of baseline; baseline and noise are unreliable",
            stacklevel=2,
        )
        return dataclasses.replace(prepared, baseline_ok=False)
    return prepared


def _prepare(curve, settings, baseline_start):
    x, f = curve.extension, curve.force
    coef, noise = fit_baseline(x, f, settings, start=baseline_start)
    f0 = f - np.polyval(coef, x)
    reached = np.flatnonzero(smoothed(x, f0, settings) >= -noise)
    if reached.size == 0:
        raise ValueError(f"curve {curve.name!r}: the force never reaches the baseline")
    c = int(reached[0])
    x_contact = _contact_extension(x, f0, c, noise, settings)
    c += int(np.argmax(x[c:] >= x_contact))  # the first sample at or past the contact
    x_c = x[c:] - x_contact
    peaks = detect_peaks(x_c, f0[c:], noise, settings)
    prepared = dataclasses.replace(
        curve,
        extension=x_c,
        force=f0[c:],
        metadata={
            **curve.metadata,
            "contact_extension_raw": x_contact,
            "noise_pN": noise,
            "baseline_from_raw_nm": float(baseline_start),
        },
    )
    return PreparedCurve(
        curve=prepared,
        raw=curve,
        smoothed_force=smoothed(x_c, f0[c:], settings),
        baseline=np.asarray(coef, dtype=float),
        noise=noise,
        contact_index=c,
        contact_extension=x_contact,
        peaks=peaks,
    )


def rupture_extensions(curve: AFMCurve, settings: Preprocessing = Preprocessing()) -> np.ndarray:
    """[K] extensions (nm, increasing; the last is the detachment) of the rupture peaks,
    on the given curve's own extension axis; empty when it has none."""
    prepared = prepare_curve(curve, settings)
    return prepared.peaks.extension + prepared.contact_extension


def prepare_curves(curves, settings: Preprocessing = Preprocessing()) -> PreparedSet:
    """Prepare each curve; a curve without peaks is skipped with a warning and counted."""
    kept, skipped = [], []
    for curve in check_curve_list("prepare_curves", curves):
        prepared = prepare_curve(curve, settings)
        if len(prepared.peaks) == 0:
            warnings.warn(
                f"AFM curve {curve.name!r}: no rupture peak found (noise {prepared.noise:.3g} pN); "
                "skipped",
                stacklevel=2,
            )
            skipped.append(curve.name)
        else:
            kept.append(prepared)
    return PreparedSet(curves=kept, skipped=skipped)

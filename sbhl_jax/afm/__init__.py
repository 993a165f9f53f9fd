"""AFM single-molecule force spectroscopy: loading, preprocessing and fitting curves."""

from .curves import AFMCurve as AFMCurve
from .io import load_afm as load_afm
from .io import load_csv as load_csv
from .io import load_fodis as load_fodis
from .io import load_jpk as load_jpk
from .io import save_csv as save_csv
from .preprocess import Peaks as Peaks
from .preprocess import PreparedCurve as PreparedCurve
from .preprocess import PreparedSet as PreparedSet
from .preprocess import Preprocessing as Preprocessing
from .preprocess import detect_peaks as detect_peaks
from .preprocess import fit_baseline as fit_baseline
from .preprocess import prepare_curve as prepare_curve
from .preprocess import prepare_curves as prepare_curves
from .preprocess import rupture_extensions as rupture_extensions
from .wlc_fit import BranchFit as BranchFit
from .wlc_fit import PerPeakWLCFit as PerPeakWLCFit
from .wlc_fit import fit_branch as fit_branch
from .wlc_fit import fit_per_peak as fit_per_peak
from .wlc_fit import marko_siggia as marko_siggia

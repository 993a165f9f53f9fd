"""AFM single-molecule force spectroscopy: loading, preprocessing and fitting curves."""

from .curves import AFMCurve as AFMCurve
from .io import load_afm as load_afm
from .io import load_csv as load_csv
from .io import load_fodis as load_fodis
from .io import load_jpk as load_jpk
from .io import save_csv as save_csv

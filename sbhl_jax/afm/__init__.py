"""AFM single-molecule force spectroscopy: loading, preprocessing and fitting curves."""

from .curves import AFMCurve as AFMCurve

"""cbctcal: geometric calibration of cone-beam CT systems from a two-ring BB phantom."""

__version__ = "0.1.0"

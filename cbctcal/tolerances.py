"""The QA tolerances as a plain table, importable without numpy/scipy (the CLI builds its
``--fwhm-max`` ... options from it at start-up); :mod:`cbctcal.qa` checks measurements against it."""

#: Tolerance name -> (measurement it applies to, "max" or "min", units, the quantity checked).
TOLERANCES = {
    "fwhm_max": ("wire_fwhm_mm", "max", "mm", "mean wire FWHM"),
    "contrast_min": ("wire_contrast", "min", "1", "mean wire contrast"),
    "cnr_min": ("wire_cnr", "min", "1", "mean wire CNR"),
    "mtf50_min": ("wire_mtf50_lp_mm", "min", "lp/mm", "wire MTF50"),
    "mtf10_min": ("wire_mtf10_lp_mm", "min", "lp/mm", "wire MTF10"),
    "bb_error_max": ("bb_error_max_mm", "max", "mm", "largest BB position error after the rigid fit"),
    "bb_rms_max": ("bb_error_rms_mm", "max", "mm", "RMS BB position error after the rigid fit"),
    "bb_size_tol": ("bb_size_error_mm", "max", "mm", "largest |apparent - nominal| BB diameter"),
}

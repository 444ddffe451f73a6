"""The pinhole camera of one view, shared by detection and calibration (below :mod:`cbctcal.detect`
and :mod:`cbctcal.calib`, above :mod:`cbctcal.geometry`'s conventions, whose
:func:`~cbctcal.geometry.project_points` is the one projection through 3x4 matrices).

* :mod:`.dlt` - the normalised DLT and its robust (outlier-removing) form.
* :mod:`.decompose` - RQ decomposition; the nearest 9-parameter geometry to a general 3x4 matrix.
* :mod:`.jacobian` - projection with the analytic Jacobian over the 9 RTK parameters.
* :mod:`.fastproj` - its compiled single-view twin for the least squares.
* :mod:`.refine` - single-view Levenberg-Marquardt refinement and its covariance.
* :mod:`.rings` - a phantom layout's ring structure (two rings: Cho's closed form applies).
* :mod:`.rule` - how many BBs, and where, a view needs (the off-one-plane test, :class:`~.rule.ViewRule`).
"""

"""What the pipeline measures, as its files hold it: the records that one step computes, io stores
and a later step reads (docs/FORMAT.md).

- :data:`BB_STATUS` (and ``BB_FOUND`` ... ``BB_REJECTED``): the status codes of one BB in one view;
- :class:`BBDetections`: the labelled BB centres of every view (``cbctcal detect`` ->
  a ``cbctcal-bbs`` file -> ``cbctcal calibrate``);
- :class:`MeasuredPhantom`: the BBs measured by ``calibrate --refine-phantom`` (a flexmap's
  ``/phantom_measured``, read by ``cbctcal phantom measure``).

These are plain records (numpy arrays and JSON-serialisable details), below :mod:`cbctcal.io` and
the steps: io writes and reads them, :mod:`cbctcal.detect` and :mod:`cbctcal.calibrate` make them,
and none of them needs to import the other to do so. (Not named ``model``: :mod:`cbctcal.detect.model`
is the phantom as the detector models it, a different idea.)
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np

#: Status codes of one BB in one view (``/bbs/status`` of a ``cbctcal-bbs`` file, docs/FORMAT.md).
BB_STATUS = {
    0: "found",
    1: "not found",
    2: "merged with another shadow (dropped)",
    3: "outside the detector",
    4: "rejected (shape or outlier)",
}
BB_FOUND, BB_MISSING, BB_MERGED, BB_OUTSIDE, BB_REJECTED = range(5)


@dataclass
class BBDetections:
    """Labelled BB centres of every view (stored by :func:`cbctcal.io.write_bbs`, docs/FORMAT.md).

    uv : (N, M, 2) pixel indices (u = column, v = row), NaN where not found.
    sigma : (N, M) one-sigma uncertainty of each coordinate, px (NaN where not found).
    status : (N, M) int codes of :data:`BB_STATUS`.
    labels : (M, 2) (ring, index) of each phantom BB, as in the phantom file.
    view_ok : (N,) the view has enough BBs for calibration.
    labelling : how the symmetry of the rings was resolved per view ("marker", "tracked",
        "nominal-gantry", joined by "+" when views differ).
    notes : free-form JSON-serialisable details (method, thresholds, per-view reasons).
    view_matrix : (N, 3, 4) the projection matrix fitted to each view's BBs (world mm of the
        phantom file's frame -> pixel indices, third row of unit norm), NaN where the view did not
        align; None when not known (files from before detect stored it).
    pose : the phantom's pose as measured from the scan (offset mm, tilts and turn in degrees,
        with standard deviations; see :func:`cbctcal.detect.summarise`), None when not measured.
    """

    uv: np.ndarray
    sigma: np.ndarray
    status: np.ndarray
    labels: np.ndarray
    view_ok: np.ndarray
    labelling: str = ""
    notes: dict = field(default_factory=dict)
    view_matrix: np.ndarray | None = None
    pose: dict | None = None


@dataclass
class MeasuredPhantom:
    """The BBs measured by ``calibrate --refine-phantom`` (:func:`cbctcal.calib.bundle.bundle_adjust`):
    ``CalibrationResult.phantom_measured``, stored in a flexmap's ``/phantom_measured``
    (docs/FORMAT.md) and read by ``cbctcal phantom measure`` (:func:`cbctcal.phantom_measure.measurement`).

    points : (M, 3) measured BB centres, calibration frame (the input phantom as placed), mm.
    cov : (M, 3, 3) covariance of each BB, mm^2.
    cov_full : (3M, 3M) joint covariance of all BB coordinates (x, y, z of BB 0, then BB 1, ...),
        mm^2; None in flexmaps written before it was kept.
    std : (M, 3) one-sigma per coordinate, mm.
    nominal_points : (M, 3) the input phantom's BB centres, same frame, mm.
    gauge : how the gauge was fixed (text).
    report : excluded observations per BB as view runs, ``bbs_not_fitting``, ``bbs_moved``,
        ``views_not_fitting`` (JSON-serialisable).
    labels : (M, 2) (ring, index) of each BB.
    residual_px : (N, M) 2-D reprojection residual of every observation, px (NaN where not observed).
    excluded : (N, M) bool, observations that did not fit and were excluded.
    """

    points: np.ndarray
    cov: np.ndarray
    cov_full: np.ndarray | None
    std: np.ndarray
    nominal_points: np.ndarray
    gauge: str
    report: dict
    labels: np.ndarray
    residual_px: np.ndarray
    excluded: np.ndarray

    def to_dict(self) -> dict:
        """The fields by name (arrays as they are, not copied).

        Returns
        -------
        dict
            Field name -> value.
        """
        return {f.name: getattr(self, f.name) for f in fields(self)}

"""Fahrig & Holdsworth (Med Phys 27:30, 2000) comparator: per-view detector shifts from one BB.

Everything but RTK's ProjectionOffsetX/Y stays nominal; the BB's position is the phantom's (as
placed). A positive offset moves the panel, so the image moves by ``-offset``: the shift that
puts the BB's nominal projection onto its measured centre is ``offset -= (measured - predicted) * pitch``.
"""

from __future__ import annotations

import numpy as np

from ..geometry import Orbit
from ..camera.rule import CalibrationError


def pick_bb(points: np.ndarray, labels: np.ndarray, mask: np.ndarray, bb: int | None) -> int:
    """The BB the comparator follows: ``bb`` if given, else the one nearest the isocentre among
    those found in more than half of the views.

    Parameters
    ----------
    points : ndarray, (M, 3)
        BB positions in the calibration frame, mm.
    labels : ndarray, (M, 2)
        (ring, index) of each BB (not used in the choice; kept for the callers' symmetry).
    mask : ndarray, (N, M) bool
        The usable observations.
    bb : int or None
        The user's choice (``--bb``), or None to choose.

    Returns
    -------
    int
        The BB's index into ``points``.

    Raises
    ------
    CalibrationError
        ``bb`` out of range, or no BB found in at least half of the views.
    """
    if bb is not None:
        if not 0 <= bb < len(points):
            raise CalibrationError(f"--bb {bb} is out of range (the phantom has {len(points)} BBs)")
        return int(bb)
    seen = mask.mean(0) > 0.5
    if not np.any(seen):
        raise CalibrationError("no BB is found in at least half of the views")
    dist = np.where(seen, np.linalg.norm(points, axis=1), np.inf)
    return int(np.argmin(dist))


def single_bb(uv: np.ndarray, mask: np.ndarray, points: np.ndarray, nominal: Orbit, bb: int):
    """(params (N, 9), ok (N,)): nominal geometry with detector shifts from BB ``bb``.

    Parameters
    ----------
    uv : ndarray, (N, M, 2)
        Measured BB centres, px (pixel indices), NaN where missing.
    mask : ndarray, (N, M) bool
        The usable observations.
    points : ndarray, (M, 3)
        BB positions in the calibration frame, mm.
    nominal : Orbit
        The nominal geometry; everything but the detector offsets is kept from it.
    bb : int
        The BB followed (:func:`pick_bb`).

    Returns
    -------
    params : ndarray, (N, 9)
        RTK parameters (mm, rad): the nominal ones with ProjectionOffsetX/Y moved so that BB
        ``bb`` projects onto its measured centre; nominal where it was not seen.
    ok : ndarray, (N,) bool
        The views where BB ``bb`` was seen.
    """
    det = nominal.detector
    pred = nominal.project(points[bb:bb + 1])[:, 0]
    ok = mask[:, bb]
    p = nominal.params.copy()
    du = np.where(ok, uv[:, bb, 0] - pred[:, 0], 0.0)
    dv = np.where(ok, uv[:, bb, 1] - pred[:, 1], 0.0)
    p[:, 3] -= du * det.pitch_u
    p[:, 4] -= dv * det.pitch_v
    return p, ok

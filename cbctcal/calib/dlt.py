"""Calibrate's DLT start: each view's normalised DLT (:func:`cbctcal.camera.dlt.dlt_matrix`) in detector
mm, projected onto the 9-parameter model.
"""

from __future__ import annotations

import numpy as np

from ..camera.decompose import params_from_general_matrix_mm
from ..camera.dlt import DLTFailure, dlt_matrix
from ..geometry import Detector, GeometryError
from .common import fit_usable_views


def dlt_view(uv_px: np.ndarray, mask: np.ndarray, points: np.ndarray, detector: Detector) -> np.ndarray:
    """One view's 9 parameters: the DLT of its BBs in detector mm, projected onto the 9-parameter
    model (:func:`cbctcal.camera.decompose.params_from_general_matrix_mm`).

    Parameters
    ----------
    uv_px : (M, 2) ndarray
        Measured BB positions, pixel indices (u, v).
    mask : (M,) ndarray of bool
        The observations to use.
    points : (M, 3) ndarray
        BB centres, mm (the calibration frame).
    detector : Detector
        The panel (pitch and origin turn pixel indices into detector mm).

    Returns
    -------
    (9,) ndarray
        RTK parameters (:data:`cbctcal.geometry.PARAM_NAMES`), mm and rad.

    Raises
    ------
    DLTFailure
        Fewer than 6 points, a degenerate configuration, or a matrix that is no camera of the
        model (a :class:`cbctcal.geometry.GeometryError`, reworded).
    """
    xmm = np.stack([detector.origin_u + uv_px[mask, 0] * detector.pitch_u,
                    detector.origin_v + uv_px[mask, 1] * detector.pitch_v], 1)
    m = dlt_matrix(xmm, points[mask])
    try:
        return params_from_general_matrix_mm(m)[0]
    except GeometryError as e:
        raise DLTFailure(str(e)) from None


def dlt_fit(obs, progress=None):
    """The DLT for every usable view: (params (N, 9) with NaN rows where it failed, reasons).

    Parameters
    ----------
    obs : Observations
        The checked observations (:class:`cbctcal.calib.common.Observations`).
    progress : callable, optional
        ``progress(1)`` after each view.

    Returns
    -------
    params : (N, 9) ndarray
        RTK parameters per view, mm and rad; NaN rows where the view is not usable or its DLT
        failed.
    why : dict
        ``{view: reason}`` of the failed fits.
    """
    return fit_usable_views(obs, lambda i: dlt_view(obs.uv[i], obs.mask[i], obs.points, obs.detector),
                            (DLTFailure, np.linalg.LinAlgError), progress)

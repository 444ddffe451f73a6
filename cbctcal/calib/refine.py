"""The Fisher information of every view at given parameters, with the BB sigmas (the per-view
refinement itself, :func:`cbctcal.camera.refine.refine_view`, is a camera idea and lives there).
"""

from __future__ import annotations

import numpy as np

from ..camera.jacobian import project_with_jacobian
from .common import Observations


def information(params: np.ndarray, obs: Observations) -> np.ndarray:
    """Fisher information J^T W J of every view at ``params`` (N, 9, 9), with the BB sigmas.

    Parameters
    ----------
    params : ndarray, (N, 9)
        RTK parameters of every view, mm and rad.
    obs : Observations
        The observations (``mask`` and ``sigma``, px, weight each BB).

    Returns
    -------
    ndarray, (N, 9, 9)
        Per-view information matrices, in 1 / (parameter units)^2.
    """
    _, j = project_with_jacobian(params, obs.detector, obs.points)
    w = np.where(obs.mask, 1.0 / np.where(obs.mask, obs.sigma, 1.0) ** 2, 0.0)
    return np.einsum("nmai,nm,nmaj->nij", j, w, j)

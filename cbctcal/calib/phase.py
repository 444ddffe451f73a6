"""Sub-pixel (phase) bias of the detected BB centres, measured from the calibration's own residuals.

A centroid of a sampled shadow a few pixels wide is biased by a periodic function of where the
true centre falls within its pixel: the classic "S-curve" of centroiding. For cbctcal's default
scene (2 mm BBs, 3.8 px shadows, no blur) it is ``~0.005 sin(2 pi phi)`` px per coordinate, 0.004 px
RMS, as large as the Poisson noise at I0 1e5 (docs/DETECT.md, "Sampling error"). Its shape depends
on the panel's pixel response and blur, which are not known for a real imager, so it is not
modelled from first principles: it is *measured* from the data.

Given the fitted geometry, the residuals ``detected - reprojected`` of all observations are regressed
per coordinate on ``sin(2 pi k phi)``, k = 1, 2, with ``phi = uv - round(uv)`` the sub-pixel phase
of the detected centre, separately for ring BBs and markers (their shadows differ in size). The
per-view fits absorb little of it (the phases of one view's BBs are unrelated to its 9
parameters), and a few rounds of fit -> correct -> refit remove the rest. A coefficient is used
only when it exceeds :data:`MIN_Z` standard errors; on data without the bias (blurred panels, or
Gaussian noise) nothing is changed.

The corrected centres' sigmas shrink by the variance the correction removed (detect's sigma holds
a floor for this very error): ``sigma^2 - mean(c^2)`` per class, ``c`` the correction, never below
half of the original sigma.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Protocol

import numpy as np

from ..camera.jacobian import project_with_jacobian
from .common import Observations, ViewFits, physical_solution

#: Harmonics of the sub-pixel phase in the model.
HARMONICS = (1, 2)
#: A coefficient is used only above this many standard errors.
MIN_Z = 4.0
#: Observations of a class needed to estimate its coefficients.
MIN_OBS = 200


def _design(phase: np.ndarray) -> np.ndarray:
    return np.stack([np.sin(2 * np.pi * k * phase) for k in HARMONICS], -1)


@dataclass
class PhaseBias:
    """Bias model ``coef[class, coordinate, harmonic]`` (px); class 0: ring BBs, 1: markers."""

    coef: np.ndarray = field(default_factory=lambda: np.zeros((2, 2, len(HARMONICS))))
    rounds: list = field(default_factory=list)

    def bias(self, uv: np.ndarray, labels: np.ndarray) -> np.ndarray:
        """(N, M, 2) bias at detected centres ``uv`` (NaN where missing).

        Parameters
        ----------
        uv : ndarray, (N, M, 2)
            Detected centres, px (pixel indices), NaN where missing.
        labels : ndarray, (M, 2)
            (ring, index) of each BB; ring -1 = marker (its own class of coefficients).

        Returns
        -------
        ndarray, (N, M, 2)
            The modelled bias, px: what to subtract from ``uv``.
        """
        cls = (np.asarray(labels)[:, 0] < 0).astype(int)  # (M,)
        phase = uv - np.round(uv)
        out = np.zeros_like(uv)
        for c in (0, 1):
            out[..., c] = np.einsum("nmk,mk->nm", _design(phase[..., c]), self.coef[cls, c])
        return out

    @classmethod
    def from_report(cls, d) -> "PhaseBias":
        """The model from a calibration's ``details.subpixel_bias`` (as :meth:`to_dict` wrote it).

        Parameters
        ----------
        d : cbctcal.io.flexmap.SubpixelBias
            The report; its ``coef_px`` (``ring_bbs``, ``markers``: (2, H) px each) is read.

        Returns
        -------
        PhaseBias
            The coefficients (``rounds`` empty).
        """
        c = d.coef_px
        return cls(np.array([c["ring_bbs"], c["markers"]], float))

    def to_dict(self) -> dict:
        """The model as JSON-ready data (what :meth:`from_report` reads).

        Returns
        -------
        dict
            ``model`` (in words), ``harmonics``, ``coef_px`` (``ring_bbs``, ``markers``), ``units``
            and the ``rounds`` of the fit.
        """
        return {"model": "sum_k a_k sin(2 pi k phase), phase = uv - round(uv), per class and coordinate",
                "harmonics": list(HARMONICS), "coef_px": {"ring_bbs": self.coef[0].tolist(),
                                                          "markers": self.coef[1].tolist()},
                "units": "px", "rounds": self.rounds}


def fit_round(uv0: np.ndarray, uv: np.ndarray, sigma: np.ndarray, use: np.ndarray, labels: np.ndarray,
              params: np.ndarray, points: np.ndarray, detector) -> tuple[np.ndarray, np.ndarray, int]:
    """One regression of the residuals of ``uv`` (the centres as corrected so far) on the phase of the
    detected centres ``uv0``, for the views ``params`` (rows of ``use`` / ``uv``). Returns the
    coefficient increments (2, 2, H) px (0 where not significant), their standard errors and the
    number of significant coefficients.

    Parameters
    ----------
    uv0 : ndarray, (n, M, 2)
        The detected centres of the fitted views, px: their phase is the regressor.
    uv : ndarray, (n, M, 2)
        The same centres as corrected so far, px: their residuals are regressed.
    sigma : ndarray, (n, M)
        One-sigma per coordinate, px.
    use : ndarray, (n, M) bool
        The observations the fit used.
    labels : ndarray, (M, 2)
        (ring, index); ring -1 = marker.
    params : ndarray, (n, 9)
        The fitted views' RTK parameters, mm and rad.
    points : ndarray, (M, 3)
        The BB positions of the fit, mm.
    detector : Detector
        The panel.

    Returns
    -------
    inc : ndarray, (2, 2, H)
        Coefficient increments [class, coordinate, harmonic], px; 0 where below :data:`MIN_Z`
        standard errors or where a class has fewer than :data:`MIN_OBS` observations.
    se : ndarray, (2, 2, H)
        Their standard errors, px (NaN where not estimated).
    n_sig : int
        The number of significant coefficients.
    """
    pred = project_with_jacobian(params, detector, points, jacobian=False)
    res = uv - pred
    phase = uv0 - np.round(uv0)
    cls = np.broadcast_to((np.asarray(labels)[:, 0] < 0)[None, :], use.shape)
    inc = np.zeros((2, 2, len(HARMONICS)))
    se = np.full_like(inc, np.nan)
    n_sig = 0
    with np.errstate(invalid="ignore"):
        inlier = np.sqrt(np.sum(res ** 2, -1)) < 5.0 * sigma  # not the outliers the robust fits set aside
    for k in (0, 1):
        sel = use & (cls == bool(k)) & np.all(np.isfinite(res), -1) & inlier
        if sel.sum() < MIN_OBS:
            continue
        w = 1.0 / sigma[sel]
        for c in (0, 1):
            b = _design(phase[..., c][sel]) * w[:, None]
            y = res[..., c][sel] * w
            coef, *_ = np.linalg.lstsq(b, y, rcond=None)
            dof = max(len(y) - b.shape[1], 1)
            s2 = float(np.sum((y - b @ coef) ** 2) / dof)  # residual scale (the sigmas may be off)
            cov = np.linalg.pinv(b.T @ b) * s2
            se[k, c] = np.sqrt(np.maximum(np.diag(cov), 0))
            sig = np.abs(coef) > MIN_Z * se[k, c]
            inc[k, c] = np.where(sig, coef, 0.0)
            n_sig += int(sig.sum())
    return inc, se, n_sig


def corrected(uv0: np.ndarray, sigma0: np.ndarray, mask: np.ndarray, labels: np.ndarray,
              model: PhaseBias) -> tuple[np.ndarray, np.ndarray]:
    """Centres ``uv0 - bias`` and their sigmas less the variance removed (see the module docstring).

    Parameters
    ----------
    uv0 : ndarray, (N, M, 2)
        Detected centres, px.
    sigma0 : ndarray, (N, M)
        Their one-sigma per coordinate, px.
    mask : ndarray, (N, M) bool
        The usable observations.
    labels : ndarray, (M, 2)
        (ring, index); ring -1 = marker.
    model : PhaseBias
        The bias model.

    Returns
    -------
    uv : ndarray, (N, M, 2)
        Corrected centres, px.
    sigma : ndarray, (N, M)
        Their sigmas, px: ``sqrt(sigma0^2 - mean(c^2))`` per class, never below ``sigma0 / 2``.
    """
    c = model.bias(uv0, labels)
    uv = uv0 - c
    sigma = np.array(sigma0, float)
    cls = (np.asarray(labels)[:, 0] < 0)
    for k in (False, True):
        sel = mask & (cls == k)[None, :]
        if not sel.any():
            continue
        removed = float(np.mean(c[sel] ** 2))  # per coordinate
        sigma[sel] = np.sqrt(np.maximum(sigma0[sel] ** 2 - removed, 0.25 * sigma0[sel] ** 2))
    return uv, sigma


class Refit(Protocol):
    """The fit :func:`self_calibrate` corrects: its state, and a new fit after each correction.

    ``current(obs)`` and ``refit(obs)`` return the fit as ``(params (n, 9), views (n,) indices,
    points (M, 3), use (n, M))``: the fitted views' parameters, their indices, the BB positions of
    the fit and the observations it used.
    """

    def current(self, obs: Observations) -> tuple:
        """The fit as it stands.

        Parameters
        ----------
        obs : Observations
            The observations.

        Returns
        -------
        tuple
            ``(params, views, points, use)``.
        """

    def refit(self, obs: Observations) -> tuple:
        """A new fit to the corrected observations.

        Parameters
        ----------
        obs : Observations
            The corrected observations.

        Returns
        -------
        tuple
            ``(params, views, points, use)``.
        """


class PerViewRefit:
    """The per-view fits refitted, each view from its current solution (:func:`cbctcal.camera.refine.refine_view`),
    after each correction; a refit the solver cannot use or that is not physical
    (:func:`cbctcal.calib.common.physical_solution`) keeps the view's solution. Updates ``fits`` in place.

    Parameters
    ----------
    fits : ViewFits
        The per-view fits (their parameters and covariances are updated).
    robust : bool
        Down-weight outlying BBs (robust loss).
    """

    def __init__(self, fits: ViewFits, robust: bool):
        self.fits, self.robust = fits, robust

    def current(self, obs: Observations) -> tuple:
        """The views with a finite solution, their parameters, the BBs and the observations used.

        Parameters
        ----------
        obs : Observations
            The observations.

        Returns
        -------
        tuple
            ``(params, views, points, use)`` (see :class:`Refit`).
        """
        views = np.flatnonzero(obs.usable & np.all(np.isfinite(self.fits.params), 1))
        return self.fits.params[views], views, obs.points, obs.mask[views]

    def refit(self, obs: Observations) -> tuple:
        """Each fitted view refitted to the corrected observations.

        Parameters
        ----------
        obs : Observations
            The corrected observations.

        Returns
        -------
        tuple
            The new fit, as :meth:`current`.
        """
        from ..camera.refine import refine_view

        fits = self.fits
        covs = np.full((obs.n_views, 9, 9), np.nan)
        for i in self.current(obs)[1]:
            m = obs.mask[i]
            try:
                p, cov, _, fl, ok = refine_view(fits.params[i], obs.uv[i, m], obs.sigma[i, m], obs.points[m],
                                                obs.detector, robust=self.robust)
            except (ValueError, ArithmeticError, np.linalg.LinAlgError):
                continue
            if ok and physical_solution(p, cov, obs.points[m]):
                fits.params[i], covs[i] = p, cov
        fits.set_covariance(covs, np.all(np.isfinite(covs.reshape(obs.n_views, -1)), 1))
        return self.current(obs)


def per_view_phase_bias(obs: Observations, fits: ViewFits, robust: bool) -> tuple[Observations, dict]:
    """Phase-bias self-calibration on the per-view fits (:func:`self_calibrate` with :class:`PerViewRefit`):
    each view is refitted from its current solution after each correction.

    Parameters
    ----------
    obs : Observations
        The observations; not changed.
    fits : ViewFits
        The per-view fits; updated in place.
    robust : bool
        Down-weight outlying BBs (robust loss).

    Returns
    -------
    (Observations, dict)
        The corrected observations (a new :class:`Observations`, or ``obs`` when nothing was
        corrected) and the report (``details.subpixel_bias``).
    """
    return self_calibrate(obs, PerViewRefit(fits, robust))


def self_calibrate(obs: Observations, fit: Refit, *, max_rounds: int = 3) -> tuple[Observations, dict]:
    """Measure and remove the phase bias of ``obs``.

    Parameters
    ----------
    obs : Observations
        The observations; not changed (the corrected ones are a new :class:`Observations`).
    fit : Refit
        The fit to start from (``fit.current(obs)``), refitted to the corrected observations after
        each correction (``fit.refit(obs)``).
    max_rounds : int
        Rounds of fit -> correct -> refit at most.

    Returns
    -------
    (Observations, dict)
        The observations with corrected ``uv`` and ``sigma`` (``obs`` itself when nothing was
        corrected) and the report (``details.subpixel_bias``).
    """
    uv0, sigma0 = obs.uv, obs.sigma
    model = PhaseBias()
    params, views, points, use = fit.current(obs)
    for _ in range(max_rounds):
        inc, se, n_sig = fit_round(uv0[views], obs.uv[views], obs.sigma[views], use, obs.labels, params, points,
                                   obs.detector)
        model.rounds.append({"increment_px": inc.tolist(), "se_px": se.tolist(), "significant": n_sig})
        if n_sig == 0:
            break
        model.coef += inc
        uv, sigma = corrected(uv0, sigma0, obs.mask, obs.labels, model)
        obs = replace(obs, uv=uv, sigma=sigma)
        params, views, points, use = fit.refit(obs)
    applied = bool(np.any(model.coef != 0))
    out = {"applied": applied, **model.to_dict()}
    if applied:
        f = obs.mask
        out["correction_rms_px"] = float(np.sqrt(np.mean((obs.uv - uv0)[f] ** 2)))
        out["sigma_median_before_px"] = float(np.median(sigma0[f]))
        out["sigma_median_after_px"] = float(np.median(obs.sigma[f]))
    return obs, out

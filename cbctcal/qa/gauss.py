"""The elliptical 2-D Gaussian with a constant background fitted to the wire's axial slices
(docs/QA.md, "Wire")."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import special
from scipy.optimize import least_squares

from ..errors import one_line

#: 2 sqrt(2 ln 2): FWHM of a Gaussian of unit standard deviation.
FWHM_PER_SIGMA = 2.0 * math.sqrt(2.0 * math.log(2.0))


@dataclass
class GaussFit:
    """``B + A exp(-q/2)``, ``q`` the squared Mahalanobis distance from (x0, z0) with standard
    deviations ``sigma_major >= sigma_minor`` (mm) along axes turned by ``angle`` (rad) from x."""

    x0: float
    z0: float
    amplitude: float
    background: float
    sigma_major: float
    sigma_minor: float
    angle: float
    ok: bool
    reason: str = ""
    rms_residual: float = float("nan")

    @property
    def fwhm(self) -> float:
        """FWHM of the circle with the area of the half-maximum ellipse: 2 sqrt(2 ln 2) sqrt(s1 s2)."""
        return FWHM_PER_SIGMA * math.sqrt(self.sigma_major * self.sigma_minor)

    @property
    def peak(self) -> float:
        return self.background + self.amplitude


def _precision(ua, uc, t, a_max):
    a, c = a_max * special.expit(ua), a_max * special.expit(uc)
    return a, math.tanh(t) * math.sqrt(a * c), c


def gaussian_2d(p, x, z, a_max: float = 1e12):
    """Model values at (x, z) for ``p = (x0, z0, A, B, ua, uc, t)``: ``B + A exp(-q/2)`` with
    ``q = a dx^2 + 2 b dx dz + c dz^2``, ``a = a_max expit(ua)``, ``c = a_max expit(uc)``,
    ``b = tanh(t) sqrt(a c)``: positive definite for every ``p``, smooth through the isotropic
    case, and no narrower than ``sigma = 1 / sqrt(a_max)`` along x and z.

    Parameters
    ----------
    p : sequence of 7 floats
        ``(x0, z0, A, B, ua, uc, t)``: centre (mm), amplitude and background (the values' units),
        and the unconstrained shape parameters above.
    x, z : numpy.ndarray
        Where to evaluate the model, mm.
    a_max : float
        The bound on the precisions ``a`` and ``c`` (1/mm^2).

    Returns
    -------
    numpy.ndarray
        The model at each ``(x, z)``.
    """
    x0, z0, amp, bg, ua, uc, t = p
    a, b, c = _precision(ua, uc, t, a_max)
    dx, dz = x - x0, z - z0
    return bg + amp * np.exp(-0.5 * (a * dx * dx + 2 * b * dx * dz + c * dz * dz))


def _gauss_jac(p, x, z, a_max):
    x0, z0, amp, bg, ua, uc, t = p
    a, b, c = _precision(ua, uc, t, a_max)
    dx, dz = x - x0, z - z0
    g = np.exp(-0.5 * (a * dx * dx + 2 * b * dx * dz + c * dz * dz))
    ag = amp * g
    j = np.empty((x.size, 7))
    j[:, 0] = ag * (a * dx + b * dz)
    j[:, 1] = ag * (b * dx + c * dz)
    j[:, 2] = g
    j[:, 3] = 1.0
    j[:, 4] = -0.5 * ag * (a * dx * dx + b * dx * dz) * (1 - a / a_max)
    j[:, 5] = -0.5 * ag * (c * dz * dz + b * dx * dz) * (1 - c / a_max)
    j[:, 6] = -ag * (1 - math.tanh(t) ** 2) * math.sqrt(a * c) * dx * dz
    return j


def fit_gaussian_2d(values, x, z, *, x_start: float, z_start: float, background: float | None = None,
                    sigma_start: float | None = None, max_shift: float | None = None,
                    max_sigma: float | None = None) -> GaussFit:
    """Least-squares fit of an elliptical 2-D Gaussian plus a constant background.

    ``values``, ``x``, ``z``: 1-D arrays of samples and their positions (mm). Starts at the given
    centre; the background starts at the median of the outer third of the samples (by distance),
    the width at the second moment of what stands above it. The fit fails (``ok`` False, with a
    reason) if it does not converge, the amplitude is not positive, the centre moved more than
    ``max_shift`` or the larger sigma exceeds ``max_sigma``.

    Parameters
    ----------
    values : array_like
        The samples (any units; 1/mm for a reconstruction).
    x, z : array_like
        Their positions, mm, same length as ``values``.
    x_start, z_start : float
        The starting centre, mm.
    background : float or None
        The starting background (default: the median of the outer third of the samples).
    sigma_start : float or None
        The starting width, mm (default: the second moment of what stands above the background).
    max_shift : float or None
        The fit fails if its centre is further than this from the start, mm (None: no limit).
    max_sigma : float or None
        The fit fails if its larger sigma exceeds this, mm (None: no limit).

    Returns
    -------
    GaussFit
        The centre, amplitude, background, sigmas (mm) and orientation (rad) of the fit; ``ok``
        False with a ``reason`` when it failed (the numbers are then NaN or not to be used).
    """
    v = np.asarray(values, float).ravel()
    x = np.asarray(x, float).ravel()
    z = np.asarray(z, float).ravel()
    nan = float("nan")
    if v.size < 10 or not np.all(np.isfinite(v)):
        return GaussFit(nan, nan, nan, nan, nan, nan, nan, False, "too few or non-finite samples")
    r = np.hypot(x - x_start, z - z_start)
    outer = r >= np.quantile(r, 2.0 / 3.0)
    b0 = float(np.median(v[outer])) if background is None else float(background)
    a0 = float(v[np.argmin(r)] - b0)
    if a0 <= 0:
        a0 = float(np.max(v) - b0)
    if sigma_start is None:
        w = np.clip(v - b0, 0, None) * (r < np.quantile(r, 1.0 / 3.0))
        sigma_start = math.sqrt(max(float((w * r * r).sum() / max(w.sum(), 1e-30)) / 2.0, 1e-6))
    spacing = min(_grid_step(x), _grid_step(z))
    # point samples cannot tell a Gaussian narrower than about half a voxel from a spike between
    # voxels: sigma is bounded below there, and a fit that ends on the bound fails
    s_min = 0.5 * spacing
    s0 = max(float(sigma_start), 1.2 * s_min)
    a_max = 1.0 / s_min ** 2
    u0 = float(special.logit((1.0 / s0 ** 2) / a_max))
    p0 = np.array([x_start, z_start, a0 if a0 > 0 else 1e-6, b0, u0, u0, 0.0])

    def fun(p):
        return gaussian_2d(p, x, z, a_max) - v

    try:
        res = least_squares(fun, p0, jac=lambda p: _gauss_jac(p, x, z, a_max), method="lm", max_nfev=400,
                            x_scale=np.array([s0, s0, abs(a0) + 1e-12, abs(a0) + 1e-12, 1.0, 1.0, 0.5]))
    except (ValueError, ArithmeticError, np.linalg.LinAlgError) as e:
        return GaussFit(nan, nan, nan, nan, nan, nan, nan, False, f"fit failed: {one_line(e)}")
    x0, z0, a, b = res.x[:4]
    pa, pb, pc = _precision(*res.x[4:], a_max)
    lam, vec = np.linalg.eigh(np.array([[pa, pb], [pb, pc]]))  # ascending: the major axis first
    if not (np.all(np.isfinite(res.x)) and lam[0] > 0):  # a line of infinite length along one axis
        return GaussFit(nan, nan, nan, nan, nan, nan, nan, False, "no peak (a ridge, not a spot)")
    s1, s2 = 1 / math.sqrt(lam[0]), 1 / math.sqrt(lam[1])
    th = math.atan2(vec[1, 0], vec[0, 0])
    th = (th + math.pi / 2) % math.pi - math.pi / 2
    fit = GaussFit(float(x0), float(z0), float(a), float(b), s1, s2, th, True,
                   rms_residual=float(np.sqrt(np.mean(res.fun ** 2))))
    if max(pa, pc) > 0.95 * a_max:  # on the bound (LM may stop there without converging)
        fit.ok, fit.reason = False, "narrower than the voxels resolve (reconstruct the wire on a finer grid)"
    elif not res.success:
        fit.ok, fit.reason = False, f"fit did not converge ({res.message})"
    elif not a > 0:
        fit.ok, fit.reason = False, "no peak (amplitude <= 0)"
    elif max_shift is not None and math.hypot(x0 - x_start, z0 - z_start) > max_shift:
        fit.ok, fit.reason = False, "the fitted centre left the patch"
    elif max_sigma is not None and s1 > max_sigma:
        fit.ok, fit.reason = False, "wider than the patch allows"
    return fit


def _grid_step(x) -> float:
    u = np.unique(np.round(np.asarray(x, float), 9))
    return float(np.min(np.diff(u))) if u.size > 1 else 1.0

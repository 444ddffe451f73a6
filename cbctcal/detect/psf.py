"""Centres that model the panel: the BB shadow's forward model blurred by the panel's PSF
(:func:`shadow_profile`), the PSF estimated from the scan's own shadows (:func:`estimate_psf`) and
the weighted least-squares fit of one shadow or a group of overlapping ones (:func:`fit_shadow`);
docs/DETECT.md, "Centres that model the panel".

The model of the line integrals ``L`` around a group of shadows ``k``::

    L(x) = a + b . (x - x0) - ln(1 - sum_k D(|x - c_k - kappa b|; A_k, R_k, s))

``D`` is the BB's *attenuated fraction* ``1 - exp(-A chord(r) / (2 R))`` (``chord(r) = 2 sqrt(R^2 -
r^2)``, ``A`` the central line integral ``mu d``) convolved with a round Gaussian: the panel blurs the
light (intensities), not the line integrals. The pixel's box aperture: a pixel's transmission is the
mean of ``1 - sum_k D_k`` over a 3x3 grid of sub-samples (:data:`SUB_OFFSETS`), each blurred by a
Gaussian of variance ``sigma^2 + 1/108`` (the panel's PSF ``sigma`` and the sub-box's aperture), and
its ``L`` is ``-ln`` of that mean. A sloped background ``exp(-b . x)`` blurred with the shadow moves
the blurred shadow by ``kappa b`` with ``kappa = s^2 = sigma^2 + 1/12``, the total blur's variance
(exact for a Gaussian, to first order in ``b`` for any kernel); the
fitted centre ``c_k`` is the sphere's. The radial convolution is a Hankel-type integral, computed
with Gauss-Legendre nodes in ``theta`` (``r = R sin theta``, smooth at the shadow's edge) and the
scaled Bessel functions, with analytic derivatives for the Gauss-Newton steps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
from scipy.ndimage import correlate1d
from scipy.special import i0e, i1e, ive

from ..results import Result

#: The most Gauss-Legendre nodes of the radial convolution (theta in [0, pi/2]).
_N_NODES = 192
_NODES: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}


def _nodes(R: float, sigma: float):
    """(sin, cos, weight) of the Gauss-Legendre nodes in ``theta`` for a shadow of radius ``R`` blurred
    by ``sigma``: ``8 ceil(3 R / (8 sigma))`` of them, 16 to 192 (the integrand's width in ``theta`` is
    about ``sigma / R``; the profile then agrees with 400 nodes' to 1e-9 for ``R / sigma`` up to 62,
    e.g. a 6 px shadow under the box aperture's sub-sample blur alone, ``sqrt(1/108)`` px)."""
    n = int(min(_N_NODES, max(16, 8 * math.ceil(3.0 * R / (8.0 * sigma))))) if sigma > 0 else _N_NODES
    if n not in _NODES:
        x, w = np.polynomial.legendre.leggauss(n)
        th = 0.25 * np.pi * (x + 1.0)
        _NODES[n] = (np.sin(th), np.cos(th), 0.25 * np.pi * w)
    return _NODES[n]

#: The Levenberg-Marquardt damping's ceiling (a step that small relative to the gradient is no step;
#: without it a fit whose trial steps kept failing overflowed).
_LAM_MAX = 1e16

#: The variance (px^2) of a pixel's box aperture (per axis): the total blur's ``s^2 = sigma^2 + PIXEL_VAR``
#: (the blurred background's displacement ``kappa``, the fit's window).
PIXEL_VAR = 1.0 / 12.0

#: The pixel's box aperture in the model: the mean transmission over a 3x3 grid of sub-samples (offsets
#: -1/3, 0, +1/3 px in u and v), each sub-sample itself blurred by a Gaussian of variance
#: ``sigma^2 + SUB_VAR`` (the PSF and the sub-box's own aperture, ``(1/3)^2 / 12``; never 0).
SUB_OFFSETS = np.array([(a, b) for b in (-1.0 / 3.0, 0.0, 1.0 / 3.0) for a in (-1.0 / 3.0, 0.0, 1.0 / 3.0)])
SUB_VAR = 1.0 / 108.0

#: The PSF's two forms (:class:`PSFEstimate`): ``"optical"`` a continuous Gaussian before the pixel's
#: aperture (light spread in a scintillator), ``"crosstalk"`` a discrete Gaussian on the pixel grid
#: after it (charge and light shared between neighbouring pixels; also what a renderer's blur of its
#: pixel image is).
PSF_FORMS = ("optical", "crosstalk")


def crosstalk_kernel(sigma: float) -> np.ndarray:
    """The discrete Gaussian on the pixel grid, ``exp(-t) I_k(t)`` with ``t = sigma^2`` (Lindeberg,
    "Scale-space for discrete signals", IEEE PAMI 12:234, 1990): the pixel-grid kernel whose variance
    is exactly ``sigma^2``, also below 1 px where a sampled Gaussian's is not. Taps to ``6 sigma + 3``
    (the rest dropped: below 1e-7 of the variance), normalised.

    Parameters
    ----------
    sigma : float
        Standard deviation, px (> 0).

    Returns
    -------
    ndarray
        The ``2 r + 1`` taps, ``r = ceil(6 sigma) + 3``.
    """
    r = int(math.ceil(6.0 * sigma)) + 3
    k = ive(np.abs(np.arange(-r, r + 1)), sigma * sigma)
    return k / k.sum()

#: The blurred profile is computed within ``R + _REACH s`` of a shadow's centre only (beyond, ``D`` and its
#: derivatives are below ``A exp(-_REACH^2 / 2)``, 1e-10 for 7 sigmas) and taken as 0 there.
_REACH = 7.0


def shadow_profile(rho: np.ndarray, A: float, R: float, sigma: float, derivatives: bool = False):
    """The blurred attenuated fraction ``D(rho)`` of a round BB shadow, with its derivatives.

    Parameters
    ----------
    rho : ndarray
        Distances from the shadow's centre, px.
    A : float
        The shadow's central line integral (``mu d``).
    R : float
        The shadow's radius, px.
    sigma : float
        The Gaussian's standard deviation, px, aperture included (``sqrt(psf^2 + 1/12)``).
    derivatives : bool, optional
        Also return ``dD/drho``, ``dD/dA``, ``dD/dR`` (default False).

    Returns
    -------
    D : ndarray
        ``(G_sigma * (1 - exp(-A sqrt(1 - r^2 / R^2))))(rho)``, ``rho``'s shape.
    dD_drho, dD_dA, dD_dR : ndarray
        Only with ``derivatives``.
    """
    rho = np.asarray(rho, float)
    s2 = sigma * sigma
    sn, cs, wt = _nodes(R, sigma)
    r = R * sn  # nodes
    e = np.exp(-A * cs)
    f = 1.0 - e
    z = rho[..., None] * r / s2
    E = np.exp(-0.5 * (rho[..., None] - r) ** 2 / s2)
    I0 = i0e(z)
    g = (r / s2) * E * I0
    wj = wt * R * cs  # dr = R cos(theta) dtheta
    D = (g * (wj * f)).sum(-1)
    if not derivatives:
        return D
    I1 = i1e(z)
    dg_drho = (r / s2) * E * (-(rho[..., None] / s2) * I0 + (r / s2) * I1)
    dg_dr = (E / s2) * (I0 - (r * r / s2) * I0 + (rho[..., None] * r / s2) * I1)
    dD_drho = (dg_drho * (wj * f)).sum(-1)
    dD_dA = (g * (wj * cs * e)).sum(-1)
    # D = sum w R cos f g(R sin): d/dR = sum w cos f (g + R sin g')
    dD_dR = ((g + r * dg_dr) * (wt * cs * f)).sum(-1)
    return D, dD_drho, dD_dA, dD_dR


@dataclass
class ShadowFit:
    """:func:`fit_shadow`'s result for a group of K shadows.

    uv : (K, 2) fitted centres, px. sigma : (K,) one-sigma uncertainty of each coordinate, px
    (the mean of the two variances, scaled by the reduced chi-square when it exceeds 1, or always
    without a Poisson noise level). cov : (K, 2, 2) the centres' covariances (scaled).
    amplitude, radius : (K,) ``A`` and ``R``. background : (a, b_u, b_v) at the first centre.
    chi2_red : chi-square per degree of freedom (unit weights' scale without ``i0_var``).
    n_pix : pixels with weight. iterations : Gauss-Newton steps. ok : converged and plausible.
    reason : why not (empty when ``ok``).
    """

    uv: np.ndarray
    sigma: np.ndarray
    cov: np.ndarray
    amplitude: np.ndarray
    radius: np.ndarray
    background: np.ndarray
    chi2_red: float
    n_pix: int
    iterations: int
    ok: bool
    reason: str = ""
    chi2: float = np.nan


@lru_cache(maxsize=64)
def _model_kernel(sigma: float) -> np.ndarray:
    """:func:`crosstalk_kernel` as the model applies it: the taps of at least :data:`_TAP_MIN` (the
    rest, far below the noise of a transmission, widen the window for nothing), renormalised. Cached:
    one PSF serves every fit of a scan (the array is shared, never written)."""
    k = crosstalk_kernel(sigma)
    h = len(k) // 2
    r = int(np.max(np.abs(np.flatnonzero(k >= _TAP_MIN) - h)))
    k = k[h - r:h + r + 1]
    return k / k.sum()


#: The smallest crosstalk tap the model applies (a transmission's noise is ~1e-2 at 1e4 photons).
_TAP_MIN = 1e-6


def blur_variance(psf_sigma: float, crosstalk: float = 0.0) -> float:
    """The total blur's variance, px^2: the PSF (either form) and the pixel's box aperture, ``s^2`` of
    the blurred background's displacement and of the fit's window.

    Parameters
    ----------
    psf_sigma : float
        The optical PSF, px.
    crosstalk : float, optional
        The pixel-grid PSF, px (default 0).

    Returns
    -------
    float
        ``psf_sigma^2 + PIXEL_VAR + crosstalk^2``.
    """
    return float(psf_sigma) ** 2 + PIXEL_VAR + float(crosstalk) ** 2


def _group_patch(shape, centres, radii, margin):
    """The pixels (u, v) of the union of the discs ``|x - c_k| < R_k + margin`` on the panel."""
    n_v, n_u = shape
    lo = np.floor(np.min(centres - (radii + margin)[:, None], 0)).astype(int)
    hi = np.ceil(np.max(centres + (radii + margin)[:, None], 0)).astype(int)
    u0, v0 = max(0, lo[0]), max(0, lo[1])
    u1, v1 = min(n_u - 1, hi[0]), min(n_v - 1, hi[1])
    if u1 < u0 or v1 < v0:
        return None
    vv, uu = np.mgrid[v0:v1 + 1, u0:u1 + 1]
    uu, vv = uu.ravel().astype(float), vv.ravel().astype(float)
    d = np.hypot(uu[:, None] - centres[:, 0], vv[:, None] - centres[:, 1]) - radii
    keep = np.any(d < margin, axis=1)
    return uu[keep], vv[keep], (vv[keep].astype(int), uu[keep].astype(int))


def fit_shadow(L: np.ndarray, centres: np.ndarray, radii: np.ndarray, psf_sigma: float, *,
               i0_var: float | None = None, defects: np.ndarray | None = None, margin: float = 3.0,
               free_radius: np.ndarray | bool = True, blurred_background: bool = True,
               max_iter: int = 40, max_move: float = 1.0, amplitudes: np.ndarray | None = None,
               base: np.ndarray | None = None, quadratic: bool = True, crosstalk: float = 0.0) -> ShadowFit:
    """Fit one BB shadow, or a group of overlapping ones jointly, with the panel's forward model.

    The model (module docstring): a sloped background ``a + b . (x - x0)`` plus, per shadow, the
    sphere's chord projection (centre ``c_k``, central line integral ``A_k``, radius ``R_k``) whose
    transmission is blurred by a Gaussian PSF of ``psf_sigma`` px, the pixel's aperture and the
    pixel-grid ``crosstalk`` (:func:`crosstalk_kernel`). Weighted
    least squares (Levenberg-Marquardt steps on analytic derivatives) over the pixels within
    ``R_k + margin`` of a shadow, each weighted by its Poisson variance ``exp(L) i0_var`` (the
    model's ``L``; without ``i0_var`` the same shape with its scale measured from the residuals),
    defective pixels with zero weight.

    Parameters
    ----------
    L : (rows, cols) ndarray
        Line integrals of the view.
    centres : (K, 2) ndarray
        Starting centres (u, v), px (e.g. the centroids).
    radii : (K,) ndarray
        Predicted shadow radii, px (the start, and the value of a radius not fitted).
    psf_sigma : float
        The panel's Gaussian PSF, px (without the pixel's aperture; :func:`estimate_psf`).
    i0_var : float, optional
        ``1 / I0``: the variance of a line integral at full transmission. None: the noise's scale
        is measured from the residuals.
    defects : (rows, cols) bool ndarray, optional
        Defective pixels (zero weight).
    margin : float, optional
        The fit's window extends this far beyond each shadow's radius, px (default 3).
    free_radius : bool or (K,) bool ndarray, optional
        Fit the radius (default True); else it stays at ``radii``.
    blurred_background : bool, optional
        The background's slope was blurred with the shadow (a phantom's body; default True): the
        blurred shadow is displaced by ``s^2 b`` from the sphere's centre and the fit says where the
        sphere is. False: a slope added after the panel (no displacement).
    max_iter : int, optional
        Largest number of Gauss-Newton steps (default 40).
    max_move : float, optional
        A centre that moves farther than this from its start fails the fit, px (default 1).
    amplitudes : (K,) ndarray, optional
        Starting central line integrals (default: from the data's peak).
    base : (rows, cols) ndarray, optional
        A known part of the background (e.g. detect's opening of ``L`` along the phantom's axis:
        the tube's walls, the wire), added to the model's plane; its local slope (a plane fitted
        over the window) counts in the blurred shadow's displacement. None: none.
    quadratic : bool, optional
        Curvature terms ``du^2, du dv, dv^2`` in the background (default True).
    crosstalk : float, optional
        The pixel-grid blur after the aperture, px (:func:`crosstalk_kernel`; default 0: none).

    Returns
    -------
    ShadowFit
        Centres, uncertainties, amplitudes, radii, background, chi-square; ``ok`` False with the
        ``reason`` when the fit failed (the caller keeps its own centre then).
    """
    c0 = np.array(centres, float).reshape(-1, 2)
    r0 = np.array(radii, float).reshape(-1)
    K = len(c0)
    free_r = np.broadcast_to(np.asarray(free_radius, bool), (K,)).copy()
    xt = max(0.0, float(crosstalk))
    s2 = blur_variance(psf_sigma, xt)  # the total blur (PSF, box aperture, crosstalk)
    s = math.sqrt(s2)
    s_sub = math.sqrt(float(psf_sigma) ** 2 + SUB_VAR)  # each sub-sample's Gaussian
    nbg = 6 if quadratic else 3

    def fail(reason, n_pix=0, it=0):
        return ShadowFit(c0.copy(), np.full(K, np.nan), np.full((K, 2, 2), np.nan), np.full(K, np.nan), r0.copy(),
                         np.full(nbg, np.nan), np.nan, n_pix, it, False, reason)

    if K == 0 or not (np.all(np.isfinite(c0)) and np.all(np.isfinite(r0)) and np.all(r0 > 0)):
        return fail("no start")
    patch = _group_patch(L.shape, c0, r0, margin + 1.5 * s)
    if patch is None:
        return fail("off the panel")
    m = _ShadowModel(L, patch, c0, r0, free_r, s, s_sub, s2 if blurred_background else 0.0, i0_var, defects, base,
                     quadratic, xt)
    bg0 = m.start_background()
    if bg0 is None:
        return fail("too few background pixels", m.n_pix)
    amp = m.start_amplitudes(bg0) if amplitudes is None else np.maximum(np.asarray(amplitudes, float).reshape(-1), 1e-3)
    p = m.pack(bg0, c0, amp, r0)
    f, J = m.model(p)
    if f is None:
        return fail("no transmission left in the model", m.n_pix)
    p, f, J, w, chi2, it, converged = m.fit(p, f, J, max_iter)
    return m.result(p, J, w, chi2, it, converged, max_move)


class _ShadowModel:
    """:func:`fit_shadow`'s window and forward model: the pixels near the shadows, their data and
    weights, the background's basis, and the parameters' packing (the background, then per shadow
    u, v, A and R if it is free). With crosstalk the transmission is evaluated over the window's bounding
    rectangle, widened by the kernel's reach, and the kernel applied there before the window's pixels
    are taken."""

    def __init__(self, L, patch, c0, r0, free_r, s, s_sub, kappa, i0_var, defects, base, quadratic, xt=0.0):
        uu, vv, idx = patch
        self.uu, self.vv, self.c0, self.r0, self.free_r = uu, vv, c0, r0, free_r
        self.K, self.s, self.s_sub, self.kappa, self.i0_var = len(c0), s, s_sub, kappa, i0_var
        self.kernel = _model_kernel(xt) if xt > 0 else None
        eu_, ev_ = uu, vv  # the pixels the transmission is evaluated at
        if self.kernel is not None:
            h = len(self.kernel) // 2
            u_lo, v_lo = int(uu.min()) - h, int(vv.min()) - h
            self.rect = (int(vv.max()) + h - v_lo + 1, int(uu.max()) + h - u_lo + 1)
            rv, ru = np.mgrid[v_lo:v_lo + self.rect[0], u_lo:u_lo + self.rect[1]]
            eu_, ev_ = ru.ravel().astype(float), rv.ravel().astype(float)
            self.at = (vv.astype(int) - v_lo) * self.rect[1] + (uu.astype(int) - u_lo)
        self.n_eval = len(eu_)
        # the box aperture's sub-samples, (n_sub * n_eval,): sub-sample-major
        self.su = (eu_[None, :] + SUB_OFFSETS[:, 0, None]).ravel()
        self.sv = (ev_[None, :] + SUB_OFFSETS[:, 1, None]).ravel()
        self.n_sub = len(SUB_OFFSETS)
        y = np.asarray(L, float)[idx]
        yb = np.zeros(len(y)) if base is None else np.asarray(base, float)[idx]
        self.yb = np.where(np.isfinite(yb), yb, 0.0)
        w_mask = np.ones(len(y)) if defects is None else (~np.asarray(defects, bool)[idx]).astype(float)
        w_mask[~np.isfinite(y)] = 0.0
        self.w_mask = w_mask
        y = np.where(np.isfinite(y), y, 0.0)
        self.n_pix = int(np.sum(w_mask > 0))
        x0u, x0v = c0[0]
        self.du, self.dv = du_all, dv_all = uu - x0u, vv - x0v
        self.gb = np.zeros(2)
        if base is not None:
            self.gb = np.linalg.lstsq(np.stack([np.ones(len(uu)), du_all, dv_all], 1), self.yb, rcond=None)[0][1:]
        self.y = y - self.yb
        cols = [np.ones(len(uu)), du_all, dv_all] + ([du_all ** 2, du_all * dv_all, dv_all ** 2] if quadratic else [])
        self.Bm = np.stack(cols, 1)
        self.nb = self.Bm.shape[1]

    def start_background(self):
        """A plane through the pixels outside every shadow (+1 px); None with fewer than 8 of them."""
        uu, vv, c0, r0 = self.uu, self.vv, self.c0, self.r0
        dist = np.min(np.hypot(uu[:, None] - c0[:, 0], vv[:, None] - c0[:, 1]) - r0 - 1.0 - self.s, axis=1)
        out = (dist > 0) & (self.w_mask > 0)
        if np.sum(out) < 8:
            return None
        bg0 = np.zeros(self.nb)
        bg0[:3] = np.linalg.lstsq(self.Bm[out, :3], self.y[out], rcond=None)[0]
        return bg0

    def start_amplitudes(self, bg0):
        """Each shadow's central line integral from the data's peak over the starting background."""
        uu, vv, c0, r0, y = self.uu, self.vv, self.c0, self.r0, self.y
        amp = np.empty(self.K)
        for k in range(self.K):
            near = np.hypot(uu - c0[k, 0], vv - c0[k, 1]) < max(0.75, 0.4 * r0[k])
            near &= self.w_mask > 0
            pk = (float(np.max(y[near] - (bg0[0] + bg0[1] * self.du[near] + bg0[2] * self.dv[near])))
                  if near.any() else 0.1)
            amp[k] = max(1e-3, 1.3 * pk)
        return amp

    def pack(self, bg, c, A, R):
        """The parameter vector."""
        p = list(bg)
        for k in range(self.K):
            p += [c[k, 0], c[k, 1], A[k]] + ([R[k]] if self.free_r[k] else [])
        return np.array(p, float)

    def unpack(self, p):
        """Background, centres, amplitudes and radii from the parameter vector."""
        bg = p[:self.nb]
        c, A, R = np.empty((self.K, 2)), np.empty(self.K), self.r0.copy()
        i = self.nb
        for k in range(self.K):
            c[k] = p[i:i + 2]
            A[k] = p[i + 2]
            i += 3
            if self.free_r[k]:
                R[k] = p[i]
                i += 1
        return bg, c, A, R

    def model(self, p, jac=True):
        """The model's line integrals over the window and their Jacobian (None, None: no transmission left).

        Each pixel's transmission is the mean over its sub-samples (:data:`SUB_OFFSETS`) of
        ``1 - sum_k D_k`` (then the crosstalk kernel over the pixel grid, when there is one), its line
        integral ``-ln`` of that; the Jacobian's shadow columns are the transmission's derivatives
        divided by it."""
        K, kappa, gb, nb, ns, ne = self.K, self.kappa, self.gb, self.nb, self.n_sub, self.n_eval
        n = len(self.uu)
        bg, c, A, R = self.unpack(p)
        bu, bv = bg[1], bg[2]
        eu = self.su - (c[:, 0, None] + kappa * (bu + gb[0]))  # (K, n_sub * n_eval)
        ev = self.sv - (c[:, 1, None] + kappa * (bv + gb[1]))
        rho = np.hypot(eu, ev)
        safe = np.maximum(rho, 1e-12)
        rows = [np.zeros(ns * ne)]  # the attenuated fraction, then per shadow its u, v, A (and R) derivatives
        for k in range(K):
            # the profile only where it is not 0: within _REACH sub-sample sigmas of the shadow's edge
            near = rho[k] < R[k] + _REACH * self.s_sub
            if jac:
                D, Dr, DA, DR = np.zeros(ns * ne), np.zeros(ns * ne), np.zeros(ns * ne), np.zeros(ns * ne)
                D[near], Dr[near], DA[near], DR[near] = shadow_profile(rho[k][near], A[k], R[k], self.s_sub, True)
                w = Dr / safe[k]
                # d(1 - D)/d(centre) = dD/drho (rho - ...)/rho: the transmission's derivative, sign as L's
                rows += [-(w * eu[k]), -(w * ev[k]), DA] + ([DR] if self.free_r[k] else [])
            else:
                D = np.zeros(ns * ne)
                D[near] = shadow_profile(rho[k][near], A[k], R[k], self.s_sub)
            rows[0] += D
        pix = np.stack(rows).reshape(len(rows), ns, ne).mean(1)  # the pixel's aperture
        if self.kernel is not None:
            img = pix.reshape(len(rows), *self.rect)
            img = correlate1d(correlate1d(img, self.kernel, axis=1, mode="constant"), self.kernel, axis=2,
                              mode="constant")
            pix = img.reshape(len(rows), -1)[:, self.at]
        T = 1.0 - pix[0]  # the pixel's transmission
        if np.any(T <= 1e-9):
            return None, None
        f = self.Bm @ bg - np.log(T)
        if not jac:
            return f, None
        J = np.zeros((n, len(p)))
        J[:, :nb] = self.Bm
        inv = 1.0 / T  # d(-ln T) = -dT / T, dT = -d(mean D)
        i, j = nb, 1
        for k in range(K):
            gu, gv = inv * pix[j], inv * pix[j + 1]
            J[:, i] = gu
            J[:, i + 1] = gv
            J[:, 1] += kappa * gu
            J[:, 2] += kappa * gv
            J[:, i + 2] = inv * pix[j + 2]
            i += 3
            j += 3
            if self.free_r[k]:
                J[:, i] = inv * pix[j]
                i += 1
                j += 1
        return f, J

    def weights(self, f):
        """Each pixel's weight: the inverse of its Poisson variance at the model's line integral."""
        if f is None:
            return None
        var = np.exp(np.clip(f + self.yb, -50, 50)) * (self.i0_var if self.i0_var is not None else 1.0)
        return self.w_mask / var

    def fit(self, p, f, J, max_iter):
        """Levenberg-Marquardt from ``p``: the parameters, model, Jacobian, weights and chi-square at the
        end, the steps taken and whether it converged."""
        y, r0 = self.y, self.r0
        w = self.weights(f)
        chi2 = float(np.sum(w * (y - f) ** 2))
        lam = 1e-3
        it = 0
        converged = False
        for it in range(1, max_iter + 1):
            r = y - f
            JW = J * w[:, None]
            H = JW.T @ J
            g = JW.T @ r
            dH = np.diag(H).copy()
            dH[dH <= 0] = 1.0
            accepted = False
            for _ in range(12):
                try:
                    step = np.linalg.solve(H + lam * np.diag(dH), g)
                except np.linalg.LinAlgError:
                    lam = min(lam * 10, _LAM_MAX)
                    continue
                pn = p + step
                _, cn, An, Rn = self.unpack(pn)
                if np.any(An <= 0) or np.any(Rn <= 0.2 * r0) or np.any(Rn > 3 * r0 + 2):
                    lam = min(lam * 10, _LAM_MAX)
                    continue
                fn, _ = self.model(pn, jac=False)  # the Jacobian only for a step taken
                if fn is None:
                    lam = min(lam * 10, _LAM_MAX)
                    continue
                wn = self.weights(fn)
                chi2n = float(np.sum(wn * (y - fn) ** 2))
                if chi2n <= chi2 * (1 + 1e-12):
                    accepted = True
                    break
                lam = min(lam * 10, _LAM_MAX)
            if not accepted:
                converged = True  # no step improves: at the minimum (to the arithmetic's precision)
                break
            _, Jn = self.model(pn)
            dc = np.max(np.abs(self.unpack(pn)[1] - self.unpack(p)[1]))
            rel = (chi2 - chi2n) / max(chi2, 1e-300)
            p, f, J, w, chi2 = pn, fn, Jn, wn, chi2n
            lam = max(lam / 10, 1e-9)
            if dc < 1e-6 and rel < 1e-9:
                converged = True
                break
        return p, f, J, w, chi2, it, converged

    def result(self, p, J, w, chi2, it, converged, max_move) -> ShadowFit:
        """The fit's :class:`ShadowFit`: centres, their covariances (scaled by the reduced chi-square
        when the noise's scale is measured, or when it exceeds 1), and whether it is usable."""
        K, n_pix, c0 = self.K, self.n_pix, self.c0
        bg, c, A, R = self.unpack(p)
        dof = max(1, n_pix - len(p))
        chi2_red = chi2 / dof
        if not converged:
            return ShadowFit(c, np.full(K, np.nan), np.full((K, 2, 2), np.nan), A, R, bg, chi2_red, n_pix, it, False,
                             "did not converge", chi2)
        try:
            cov = np.linalg.inv((J * w[:, None]).T @ J)
        except np.linalg.LinAlgError:
            return ShadowFit(c, np.full(K, np.nan), np.full((K, 2, 2), np.nan), A, R, bg, chi2_red, n_pix, it, False,
                             "singular normal equations", chi2)
        scale = chi2_red if self.i0_var is None else max(1.0, chi2_red)
        with np.errstate(over="ignore", invalid="ignore"):  # a degenerate fit's (dD/dA = 0) inverse: not usable
            cov = cov * scale
        cc = np.empty((K, 2, 2))
        i = self.nb
        for k in range(K):
            cc[k] = cov[i:i + 2, i:i + 2]
            i += 3 + int(self.free_r[k])
        sig = np.sqrt(np.maximum(0.5 * (cc[:, 0, 0] + cc[:, 1, 1]), 0.0))
        moved = np.hypot(*(c - c0).T)
        ok, reason = True, ""
        if not np.all(np.isfinite(c)) or not np.all(np.isfinite(sig)):
            ok, reason = False, "non-finite result"
        elif np.any(moved > max_move):
            ok, reason = False, f"moved {float(moved.max()):.2f} px from its start"
        return ShadowFit(c, sig, cc, A, R, bg, chi2_red, n_pix, it, ok, reason, chi2)


@dataclass
class PSFEstimate:
    """:func:`estimate_psf`'s result: ``sigma`` (px, the panel's Gaussian PSF without the pixel's
    aperture) and its standard error ``sigma_std``; ``n_shadows`` fitted; ``chi2_red`` per degree of
    freedom at the minimum; ``ok`` False (with ``reason``) when too few shadows or no minimum;
    ``form`` which of :data:`PSF_FORMS` the data chose (``"optical"``: ``sigma`` before the pixel's
    aperture; ``"crosstalk"``: on the pixel grid after it) and ``form_ratio`` the other form's
    chi-square at its own minimum over the chosen one's, on the shadows the choice was made on (at
    least 1, but where a PSF too sharp to resolve is taken as optical; NaN when only one form was
    tried)."""

    sigma: float
    sigma_std: float
    n_shadows: int
    chi2_red: float
    ok: bool = True
    reason: str = ""
    form: str = "optical"
    form_ratio: float = np.nan

    @property
    def fit_args(self) -> dict:
        """:func:`fit_shadow`'s ``psf_sigma`` and ``crosstalk`` for this PSF (:func:`_fit_args`).

        Returns
        -------
        dict
            ``{"psf_sigma": ..., "crosstalk": ...}`` (one of them 0).
        """
        return _fit_args(self.form, self.sigma)

    def as_dict(self) -> dict:
        """JSON-ready (the notes of a ``cbctcal-bbs`` file).

        Returns
        -------
        dict
            ``sigma_px``, ``sigma_std_px`` (None when not resolved), ``n_shadows``, ``chi2_red``, ``ok``,
            ``reason``, ``form``, ``form_ratio`` (None when one form only).
        """
        std = float(self.sigma_std) if np.isfinite(self.sigma_std) else None  # None: not resolved
        other = float(self.form_ratio) if np.isfinite(self.form_ratio) else None
        return {"sigma_px": float(self.sigma), "sigma_std_px": std, "n_shadows": int(self.n_shadows),
                "chi2_red": float(self.chi2_red), "ok": bool(self.ok), "reason": self.reason, "form": self.form,
                "form_ratio": other}


def _fit_args(form: str, sigma: float) -> dict:
    """:func:`fit_shadow`'s ``psf_sigma`` and ``crosstalk`` for a PSF of ``sigma`` px in ``form``."""
    if form == "crosstalk":
        return {"psf_sigma": 0.0, "crosstalk": float(sigma)}
    return {"psf_sigma": float(sigma), "crosstalk": 0.0}


@dataclass
class ModelCentres(Result):
    """``detect --centres model`` over a scan (the BB file's ``centres`` note, typed): the PSF read and
    what the fits did.

    Attributes
    ----------
    mode : str
        ``"model"``.
    psf : dict or None
        :meth:`PSFEstimate.as_dict` (None when no view was usable).
    fitted : int
        BBs whose centre is the model's.
    kept_centroid : int
        Found BBs that kept their centroid (a fit that failed, or no PSF).
    chi2_red_median : float or None
        The fits' median chi-square per degree of freedom.
    reason : str
        Why no BB was fitted (empty when they were).
    """

    mode: str = "model"
    psf: dict | None = None
    fitted: int = 0
    kept_centroid: int = 0
    chi2_red_median: float | None = None
    reason: str = field(default="")

    def line(self) -> str:
        """One line for ``cbctcal detect``'s output.

        Returns
        -------
        str
            The PSF (form, width, error, how clearly the form was chosen) and the fits' counts.
        """
        p = self.psf or {}
        if not p.get("ok"):
            return f"centres: model, no PSF ({self.reason or p.get('reason', 'not estimated')})"
        std = p.get("sigma_std_px")
        err = f" +/- {std:.3f}" if std is not None else ""
        ratio = p.get("form_ratio")
        clear = f"; the other form's chi-square x {ratio:.2f}" if ratio is not None else ""
        note = f", {p['reason']}" if p.get("reason") else ""
        return (f"centres: model, PSF {p.get('form', 'optical')} {p['sigma_px']:.3f}{err} px from "
                f"{p.get('n_shadows', 0)} shadows (chi2_red {p.get('chi2_red', float('nan')):.2f}{clear}{note}); "
                f"{self.fitted} fitted, {self.kept_centroid} kept their centroid")


def isolated(centres: np.ndarray, radii: np.ndarray, shape, margin: float = 3.0, gap: float = 4.0) -> np.ndarray:
    """The shadows (finite centres) with no other within ``R_j + R_k + 2 margin + gap`` px and whose
    window (``R + margin + gap`` px) is well inside the panel: the ones :func:`estimate_psf` takes.

    Parameters
    ----------
    centres : (M, 2) ndarray
        Centres (u, v), px; NaN for a BB not there (it is then ignored, and no one's neighbour).
    radii : (M,) ndarray
        Shadow radii, px.
    shape : tuple of int
        The panel's (rows, cols).
    margin, gap : float, optional
        The fit's window margin and the extra clearance, px.

    Returns
    -------
    (M,) bool ndarray
        Isolated shadows.
    """
    c = np.asarray(centres, float)
    r = np.asarray(radii, float)
    fin = np.all(np.isfinite(c), 1) & np.isfinite(r)
    p = np.where(fin[:, None], c, 1e9)
    d = np.linalg.norm(p[:, None] - p[None], axis=-1) + np.eye(len(c)) * 1e12
    clear = np.all(d > r[:, None] + r[None] + 2 * margin + gap, axis=1)
    n_v, n_u = shape
    e = r + margin + gap
    inside = (p[:, 0] - e >= 0) & (p[:, 1] - e >= 0) & (p[:, 0] + e <= n_u - 1) & (p[:, 1] + e <= n_v - 1)
    return fin & clear & inside


def estimate_psf(images, centres, radii, *, i0_var: float | None = None, defects: np.ndarray | None = None,
                 max_shadows: int = 200, bounds: tuple[float, float] = (0.0, 3.0), margin: float = 3.0,
                 free_radius: bool = True, blurred_background: bool = True, seed: int = 0,
                 bases=None, forms: tuple[str, ...] = PSF_FORMS) -> PSFEstimate:
    """The panel's Gaussian PSF, and its form, from the scan's own BB shadows.

    Isolated shadows (:func:`isolated`) of all ``images`` (a random sample of ``max_shadows`` of
    them) are fitted with :func:`fit_shadow` for a trial ``sigma``; the total chi-square, each
    shadow's own parameters fitted again at every trial (the profile likelihood), is minimised over
    ``sigma`` (golden-section search on the edges' width, then a parabola). The standard error is
    ``sqrt(2 / chi2'')``, scaled by the reduced chi-square when above 1 (always without ``i0_var``).
    With two ``forms`` (:data:`PSF_FORMS`) each is searched on a subset of :data:`FORM_SHADOWS`
    shadows; the one with the lower chi-square at its minimum is the estimate, searched again on all
    the shadows within :data:`FORM_BRACKET` of the subset's minimum. A PSF the optical form reads
    below :data:`RESOLVED_PX` (where the forms are the same model) is optical.

    Parameters
    ----------
    images : sequence of (rows, cols) ndarray
        Line-integral images (views).
    centres : sequence of (M_i, 2) ndarray
        Each image's shadow centres (starting values, e.g. the centroids), NaN where none.
    radii : sequence of (M_i,) ndarray
        Each image's predicted shadow radii, px.
    i0_var : float, optional
        ``1 / I0`` (Poisson weights); None: the noise's scale is measured.
    defects : (rows, cols) bool ndarray, optional
        Defective pixels (zero weight).
    max_shadows : int, optional
        At most this many shadows (default 200), drawn at random (``seed``).
    bounds : (float, float), optional
        The search interval of ``sigma``, px (default 0-3).
    margin : float, optional
        :func:`fit_shadow`'s window margin, px.
    free_radius : bool, optional
        Fit each shadow's radius (default True); else the predicted one is used.
    blurred_background : bool, optional
        As :func:`fit_shadow`.
    seed : int, optional
        The sample's seed.
    bases : sequence of (rows, cols) ndarray, optional
        Each image's known background (:func:`fit_shadow`'s ``base``); None: none.
    forms : tuple of str, optional
        The PSF forms to try (default both of :data:`PSF_FORMS`).

    Returns
    -------
    PSFEstimate
        ``sigma`` px with its standard error and its form; ``ok`` False (``sigma`` NaN) with fewer
        than 3 shadows.
    """
    forms = tuple(dict.fromkeys(forms))  # each once, in the order given
    bad = [f for f in forms if f not in PSF_FORMS]
    if bad or not forms:
        raise ValueError(f"unknown PSF form(s) {bad}: the forms are {', '.join(PSF_FORMS)}")
    samples = []
    images = list(images)
    bases = [None] * len(images) if bases is None else list(bases)
    for img, c, r, bs in zip(images, centres, radii, bases):
        c = np.asarray(c, float).reshape(-1, 2)
        r = np.asarray(r, float).reshape(-1)
        for j in np.flatnonzero(isolated(c, r, img.shape, margin, gap=1.0)):
            samples.append((img, c[j], r[j], bs))
    rng = np.random.default_rng(seed)
    if len(samples) > max_shadows:
        samples = [samples[k] for k in np.sort(rng.choice(len(samples), max_shadows, replace=False))]
    if len(samples) < 3:
        return PSFEstimate(np.nan, np.nan, len(samples), np.nan, False, f"only {len(samples)} isolated shadows")

    # every trial starts afresh from the centroids (and the data's peak): the profile chi-square must be
    # a function of sigma alone for the search. Warm starts from the previous trial carried a fit at a
    # too-wide sigma (an opaque disc, A ~ 1e6, dD/dA = 0) into the next trial, where it could not move:
    # on a 0.5 px bench scan the curve had a false minimum at 0.85-0.9 px (chi2_red 10 instead of 1.5).
    def total(sig, form, shadows):
        chi, npx, npar, n = 0.0, 0, 0, 0
        kw = _fit_args(form, sig)
        for img, c, r, bs in shadows:
            ft = fit_shadow(img, c[None], np.array([r]), i0_var=i0_var, defects=defects, margin=margin,
                            free_radius=free_radius, blurred_background=blurred_background, max_iter=25,
                            base=bs, **kw)
            if not np.isfinite(ft.chi2):
                continue
            chi += ft.chi2
            npx += ft.n_pix
            npar += 9 + int(free_radius)
            n += 1
        return chi, max(1, npx - npar - 1), n

    lo, hi = bounds
    if len(forms) == 1:
        return _search(lambda x: total(x, forms[0], samples), lo, hi, lo, i0_var is None, forms[0])
    # which form: each searched over the whole interval on a subset of the shadows; then the chosen one
    # again on all of them, within FORM_BRACKET of the subset's minimum
    sub = samples if len(samples) <= FORM_SHADOWS else [samples[k] for k in np.sort(
        rng.choice(len(samples), FORM_SHADOWS, replace=False))]
    # (a subset that is all the shadows is searched in full: its result is the estimate, error included)
    coarse = [_search(lambda x, f=form: total(x, f, sub), lo, hi, lo, i0_var is None, form, coarse=sub is not samples)
              for form in forms]
    by = {e.form: e for e in coarse}  # both forms (more than one asked, each once)
    first = min(coarse, key=lambda e: e.chi2_red if np.isfinite(e.chi2_red) else np.inf)
    if by["optical"].sigma < lo + RESOLVED_PX:  # too sharp to tell the forms apart: the same model
        first = by["optical"]
    other = by["crosstalk" if first.form == "optical" else "optical"]
    form = first.form
    if sub is samples:
        best = first
    else:
        best = _search(lambda x: total(x, form, samples), max(lo, first.sigma - FORM_BRACKET),
                       min(hi, first.sigma + FORM_BRACKET), lo, i0_var is None, form)
    best.form_ratio = float(other.chi2_red / first.chi2_red) if first.chi2_red > 0 else np.nan
    return best


#: :func:`estimate_psf` with two forms: the shadows each form is searched on for the choice, and the
#: half-width (px) of the chosen form's search on all the shadows around the subset's minimum.
FORM_SHADOWS, FORM_BRACKET = 50, 0.15

#: The parabola's half-step (px) about the search's minimum, for the standard error.
_STEP = 0.03

#: The width of the interval a coarse search (the choice of form) stops at, px.
_COARSE_TOL = 0.02

#: A PSF below this (px, over the search's lower end: three parabola steps) is not resolved: no curvature
#: to read an error from, and the two forms are then the same model (the chi-squares' ratio 1.00).
RESOLVED_PX = 3 * _STEP


def _search(total, a: float, b: float, lo: float, scale_always: bool, form: str, coarse: bool = False) -> PSFEstimate:
    """:func:`estimate_psf`'s search of one form: ``total(sigma)`` gives (chi-square, degrees of
    freedom, shadows fitted); the golden-section minimum over ``[a, b]`` and a parabola's error
    (``lo``: the whole search's lower end, where a PSF is not resolved). ``coarse``: the minimum to
    :data:`_COARSE_TOL` and its chi-square only (no error: the choice of form)."""
    hi = b
    gr = (math.sqrt(5) - 1) / 2
    cache: dict[float, float] = {}

    def F(x):
        if x not in cache:
            cache[x] = total(x)[0]
        return cache[x]

    x1, x2 = b - gr * (b - a), a + gr * (b - a)
    while b - a > (_COARSE_TOL if coarse else 0.01):
        if F(x1) < F(x2):
            b, x2 = x2, x1
            x1 = b - gr * (b - a)
        else:
            a, x1 = x1, x2
            x2 = a + gr * (b - a)
    xm = 0.5 * (a + b)
    chi_m, dof, n_ok = total(xm)
    if coarse:
        return PSFEstimate(xm, np.nan, n_ok, chi_m / dof, True, "", form)
    h = _STEP
    if xm - h < lo:
        xs = [xm, xm + h, xm + 2 * h]
    else:
        xs = [xm - h, xm, xm + h]
    ys = [total(x)[0] for x in xs]
    c2, c1, _ = np.polyfit(xs, ys, 2)
    red = chi_m / dof
    if c2 > 0:
        x_min = float(np.clip(-c1 / (2 * c2), lo, hi))
        if abs(x_min - xm) > 2 * h:
            x_min = xm
        se = math.sqrt(2.0 / (2.0 * c2)) * math.sqrt(red if scale_always else max(1.0, red))
    else:
        x_min, se = xm, np.nan
    if not np.isfinite(se) and xm < lo + RESOLVED_PX:
        # at the search's lower end the chi-square depends on sigma^2 + 1/12 only, flat in sigma: no curvature
        # to read an error from, but the minimum is there (a panel sharper than the search resolves)
        return PSFEstimate(xm, np.nan, n_ok, red, True, f"not resolved: below {xm + 3 * h:.2f} px (no curvature)",
                           form)
    return PSFEstimate(x_min, se, n_ok, red, bool(np.isfinite(se)), "" if np.isfinite(se) else "no curvature", form)

"""Joint orbit estimate: each parameter's deviation from nominal as a low-order Fourier series in
gantry angle, fitted to the per-view estimates weighted by their full Fisher information.

Minimising ``sum_v (d_v - Phi_v c)^T A_v (d_v - Phi_v c)`` (d_v: per-view LM estimate minus nominal,
A_v: its 9x9 information ``J^T W J``) is the Gauss-Newton step of the joint reprojection problem
linearised at the per-view optima, so the near-null directions of single views (along-beam
positions, tilts) are averaged over all views with their proper weight. The order is chosen by
K-fold cross-validation over views (interleaved folds, score = held-out Mahalanobis error). Real
departures from smoothness are then looked for in the residuals: a step (an indicator column
added where it lowers chi2 most, accepted above ``step_threshold``), and single deviating views
(chi2 with 9 degrees of freedom above ``view_threshold``), which keep their own estimate.
"""

from __future__ import annotations

import numpy as np


def fourier_basis(g: np.ndarray, order: int) -> np.ndarray:
    """The design matrix of a Fourier series in gantry angle: 1, cos g, sin g, ..., cos kg, sin kg.

    Parameters
    ----------
    g : ndarray, (N,)
        Gantry angles, rad.
    order : int
        The highest harmonic (0: the constant only).

    Returns
    -------
    ndarray, (N, 2 * order + 1)
        The basis columns.
    """
    cols = [np.ones_like(g)]
    for k in range(1, order + 1):
        cols += [np.cos(k * g), np.sin(k * g)]
    return np.stack(cols, 1)


def _normal(phi, a, d):
    """Normal equations of the GLS fit: G[(i,a),(j,b)] = sum_v phi_vi phi_vj A_v[a,b], b = sum_v phi_vi A_v d_v.

    Written as one BLAS product over views (an einsum over four indices is ~30x slower here).
    """
    nv, nb = phi.shape
    pp = (phi[:, :, None] * phi[:, None, :]).reshape(nv, nb * nb)
    g = (pp.T @ a.reshape(nv, 81)).reshape(nb, nb, 9, 9).transpose(0, 2, 1, 3).reshape(nb * 9, nb * 9)
    ad = np.einsum("vab,vb->va", a, d)
    b = (phi.T @ ad).reshape(-1)
    return g, b


def _solve(g, b):
    s = np.sqrt(np.maximum(np.diag(g), 1e-300))
    gs = g / s[:, None] / s[None, :]
    try:
        x = np.linalg.solve(gs, b / s)
    except np.linalg.LinAlgError:
        x = np.linalg.lstsq(gs, b / s, rcond=1e-12)[0]
    return x / s


def _chi2_per_view(phi, c, a, d):
    r = d - phi @ c
    return np.einsum("va,vab,vb->v", r, a, r)


def gls_fit(phi, a, d, w):
    """Coefficients ``c`` minimising ``sum_v (d_v - phi_v c)^T A_v (d_v - phi_v c)`` over the views ``w``.

    Parameters
    ----------
    phi : ndarray, (N, B)
        Basis columns per view (:func:`fourier_basis`, plus any step indicators).
    a : ndarray, (N, 9, 9)
        Per-view information matrices, 1 / (mm, rad)^2.
    d : ndarray, (N, 9)
        Per-view deviations from nominal, mm and rad.
    w : ndarray, (N,) bool
        The views fitted.

    Returns
    -------
    c : ndarray, (B, 9)
        The coefficients of each parameter, mm and rad.
    g : ndarray, (9B, 9B)
        The normal matrix (its inverse is the coefficients' covariance).
    """
    g, b = _normal(phi[w], a[w], d[w])
    c = _solve(g, b).reshape(phi.shape[1], 9)
    return c, g


def choose_order(g, a, d, w, extra, max_order, folds):
    """The Fourier order with the least held-out Mahalanobis error (K-fold over views, interleaved).

    Parameters
    ----------
    g : ndarray, (N,)
        Gantry angles, rad.
    a : ndarray, (N, 9, 9)
        Per-view information matrices.
    d : ndarray, (N, 9)
        Per-view deviations from nominal, mm and rad.
    w : ndarray, (N,) bool
        The views fitted.
    extra : ndarray, (N, E)
        Further columns (step indicators) in every model.
    max_order : int
        The highest order tried (lowered so that each training fold stays determined).
    folds : int
        The number of cross-validation folds.

    Returns
    -------
    order : int
        The chosen order.
    scores : dict
        Held-out chi2 per view, by order.
    """
    idx = np.flatnonzero(w)
    n_ok = len(idx)
    max_order = int(min(max_order, (n_ok // folds * (folds - 1) - 1) // 2 - 1)) if folds > 1 else max_order
    scores = {}
    for k in range(0, max(max_order, 0) + 1):
        phi = np.concatenate([fourier_basis(g, k), extra], 1)
        tot = 0.0
        for f in range(folds):
            test = np.zeros_like(w)
            test[idx[f::folds]] = True
            train = w & ~test
            c, _ = gls_fit(phi, a, d, train)
            tot += float(np.sum(_chi2_per_view(phi[test], c, a[test], d[test])))
        scores[k] = tot / n_ok
    best = min(scores, key=scores.get)
    return best, scores


def find_step(phi, a, d, w, order_idx, min_seg=3):
    """Best single step column (indicator of views at or after each candidate in angle order).

    For every candidate the step adds 9 unknowns (a constant offset of each parameter from there
    on); the drop in chi2 is the Schur-complement form ``s^T S^-1 s`` with ``S = D - C^T G0^-1 C``,
    ``s = e - C^T G0^-1 b0`` (``G0``, ``b0``: the normal equations without the step; ``C``, ``D``,
    ``e``: its cross terms), so one factorisation of ``G0`` serves all candidates at once.

    Parameters
    ----------
    phi : ndarray, (N, B)
        The current model's basis columns.
    a : ndarray, (N, 9, 9)
        Per-view information matrices.
    d : ndarray, (N, 9)
        Per-view deviations from nominal, mm and rad.
    w : ndarray, (N,) bool
        The views fitted.
    order_idx : ndarray, (N,) int
        The views in gantry-angle order.
    min_seg : int
        Views on either side of a step, at least.

    Returns
    -------
    (dchi, at) : (float, int or None)
        The largest drop in chi2 and the view where that step starts; ``(0.0, None)`` without one.
    chi0 : float
        The chi2 without a step (0.0 when too few views for one).
    """
    g0, b0 = _normal(phi[w], a[w], d[w])
    nb = phi.shape[1]
    ow = np.array([v for v in order_idx if w[v]], int)
    n = len(ow)
    best = (0.0, None)
    if n < 2 * min_seg:
        return best, 0.0
    x0 = _solve(g0, b0)
    c0 = x0.reshape(nb, 9)
    chi0 = float(np.sum(_chi2_per_view(phi[w], c0, a[w], d[w])))
    aw, pw, dw = a[ow], phi[ow], d[ow]
    # suffix sums in angle order: views at or after position k
    cs_a = np.cumsum(aw[::-1], 0)[::-1]
    cs_pa = np.cumsum(np.einsum("vi,vab->viab", pw, aw)[::-1], 0)[::-1]
    cs_ad = np.cumsum(np.einsum("vab,vb->va", aw, dw)[::-1], 0)[::-1]
    ks = np.arange(min_seg, n - min_seg + 1)
    cross = cs_pa[ks].reshape(len(ks), nb * 9, 9)
    s = np.sqrt(np.maximum(np.diag(g0), 1e-300))
    gs = g0 / s[:, None] / s[None, :]
    try:
        h = np.linalg.solve(gs, (cross / s[None, :, None]).transpose(1, 0, 2).reshape(nb * 9, -1))
    except np.linalg.LinAlgError:
        h = np.linalg.lstsq(gs, (cross / s[None, :, None]).transpose(1, 0, 2).reshape(nb * 9, -1), rcond=1e-12)[0]
    h = (h / s[:, None]).reshape(nb * 9, len(ks), 9).transpose(1, 0, 2)  # G0^-1 C per candidate
    schur = cs_a[ks] - np.einsum("kia,kib->kab", cross, h)
    rhs = cs_ad[ks] - np.einsum("kia,i->ka", h, b0)
    try:
        y = np.linalg.solve(schur, rhs[..., None])[..., 0]
    except np.linalg.LinAlgError:
        y = np.stack([np.linalg.lstsq(m_, r_, rcond=1e-12)[0] for m_, r_ in zip(schur, rhs)])
    dchi = np.einsum("ka,ka->k", rhs, y)
    j = int(np.argmax(dchi))
    if dchi[j] > 0:
        best = (float(dchi[j]), int(ow[ks[j]]))
    return best, chi0


#: Fewest calibrated views a smooth fit takes (a constant and first harmonics per parameter, with
#: views left over for the cross-validation that chooses the order).
MIN_SMOOTH_VIEWS = 6


def smooth_orbit(params, info, good, nominal_params, *, max_order: int = 8, folds: int = 10,
                 step_threshold: float = 80.0, view_threshold: float = 45.0, max_steps: int = 3):
    """Smooth orbit. Returns (params (N, 9), cov (N, 9, 9), details dict, deviating (N,), steps list,
    shared (N, 9, R)).

    Parameters
    ----------
    params : ndarray, (N, 9)
        Per-view estimates, RTK parameters (mm, rad); rows not ``good`` are ignored.
    info : ndarray, (N, 9, 9)
        Their Fisher information (:func:`cbctcal.calib.refine.information`).
    good : ndarray, (N,) bool
        The views with a trusted per-view estimate.
    nominal_params : ndarray, (N, 9)
        The nominal geometry; the series models the deviation from it.
    max_order : int
        The highest Fourier order the cross-validation tries.
    folds : int
        Cross-validation folds over views.
    step_threshold : float
        The chi2 drop a step must exceed (scaled by the over-dispersion) to be accepted.
    view_threshold : float
        A view's chi2 (9 degrees of freedom) above which it deviates and keeps its own estimate.
    max_steps : int
        Steps looked for, at most.

    Returns
    -------
    params : ndarray, (N, 9)
        The smooth orbit plus the jitter each view's own data resolve, mm and rad.
    cov : ndarray, (N, 9, 9)
        Their covariance (NaN if the normal matrix cannot be inverted).
    details : dict
        ``order``, ``cv_scores``, ``steps_at_views``, ``deviating_views``,
        ``chi2_per_view_median``, ``n_coefficients``, ``overdispersion``, ``jitter_rms``.
    deviating : ndarray, (N,) bool
        Views that deviate from the smooth orbit.
    steps : list of int
        The views where a step starts.
    shared : ndarray, (N, 9, R)
        The part of the errors the views share, as a factor: the covariance of views v and w is
        ``shared[v] @ shared[w].T`` (the series' coefficients' covariance through its basis) plus,
        for v = w, the rest of ``cov[v]`` (the jitter each view resolves alone: independent); mm
        and rad (NaN where ``cov`` is).

    Raises
    ------
    CalibrationError
        Fewer than :data:`MIN_SMOOTH_VIEWS` good views.
    """
    from .common import unwrap_gantry
    from ..camera.rule import CalibrationError

    if int(np.sum(good)) < MIN_SMOOTH_VIEWS:
        raise CalibrationError(f"--method smooth fits a Fourier series over the orbit: it needs at least "
                               f"{MIN_SMOOTH_VIEWS} calibrated views, this scan has {int(np.sum(good))}; "
                               "use --method refine")
    nom = nominal_params
    g = nom[:, 2]
    d = np.where(good[:, None], unwrap_gantry(np.where(good[:, None], params, nom), nom) - nom, 0.0)
    a = np.where(good[:, None, None], info, 0.0)
    w = good.copy()
    order_idx = np.argsort(g, kind="stable")
    steps: list[int] = []
    extra = np.zeros((len(g), 0))
    k, scores = choose_order(g, a, d, w, extra, max_order, folds)
    # isolated deviating views (runs of <= 2 in angle order) must not pass for steps
    c0, _ = gls_fit(fourier_basis(g, k), a, d, w)
    hi = good & (_chi2_per_view(fourier_basis(g, k), c0, a, d) > view_threshold)
    run = hi[order_idx]
    iso = np.zeros_like(run)
    for i in np.flatnonzero(run):
        lo_, hi_ = i, i
        while lo_ > 0 and run[lo_ - 1]:
            lo_ -= 1
        while hi_ < len(run) - 1 and run[hi_ + 1]:
            hi_ += 1
        iso[i] = hi_ - lo_ + 1 <= 2
    isolated = np.zeros_like(good)
    isolated[order_idx[iso]] = True
    w = good & ~isolated
    # over-dispersion (per-view jitter beyond the measurement noise) scales the step threshold
    overdisp = max(1.0, float(np.median(_chi2_per_view(fourier_basis(g, k), c0, a, d)[w])) / 8.34)
    for _ in range(max_steps):
        phi = np.concatenate([fourier_basis(g, k), extra], 1)
        (dchi, at), _ = find_step(phi, a, d, w, order_idx)
        if at is None or dchi < step_threshold * overdisp:
            break
        steps.append(int(at))
        col = (g >= g[at]).astype(float)[:, None]
        extra = np.concatenate([extra, col], 1)
        k, scores = choose_order(g, a, d, w, extra, max_order, folds)
    phi = np.concatenate([fourier_basis(g, k), extra], 1)
    # per-view jitter covariance Q (random effect): E[r r^T] = C_v + Q, r = own estimate - smooth
    cv_ = np.linalg.inv(np.where(good[:, None, None], a, np.eye(9)))
    c1, _ = gls_fit(phi, a, d, w)
    r = d - phi @ c1
    rr = np.einsum("va,vb->vab", r[w], r[w])
    qm = np.mean(rr - cv_[w], 0)
    ev, evec = np.linalg.eigh(0.5 * (qm + qm.T))
    q = (evec * np.maximum(ev, 0)) @ evec.T
    a = np.where(good[:, None, None], np.linalg.inv(cv_ + q), 0.0)  # weights including the jitter
    deviating = np.zeros_like(good)
    w = good.copy()
    for _ in range(3):
        c, gm = gls_fit(phi, a, d, w & ~deviating)
        chi = _chi2_per_view(phi, c, a, d)
        new = good & (chi > view_threshold)
        if np.array_equal(new, deviating):
            break
        deviating = new
    c, gm = gls_fit(phi, a, d, w & ~deviating)
    # per-view estimate: smooth prediction plus the jitter the view's own data resolve
    gain = q @ np.linalg.inv(q + cv_)
    jit = np.einsum("vab,vb->va", gain, d - phi @ c)
    pred = nom + phi @ c + np.where(good[:, None], jit, 0.0)
    nb = phi.shape[1]
    try:
        ccf = np.linalg.pinv(gm, rcond=1e-14, hermitian=True)
        cc = ccf.reshape(nb, 9, nb, 9)
        cov = np.einsum("vi,vj,iajb->vab", phi, phi, cc)
        cov = cov + np.where(good[:, None, None], q - gain @ q, q)
        ev, evec = np.linalg.eigh(0.5 * (ccf + ccf.T))
        keep = ev > ev.max() * 1e-12
        factor = (evec[:, keep] * np.sqrt(ev[keep])).reshape(nb, 9, -1)  # cc = F F^T
        shared = np.einsum("vi,iar->var", phi, factor)
    except np.linalg.LinAlgError:
        cov = np.full((len(g), 9, 9), np.nan)
        shared = np.full((len(g), 9, 1), np.nan)
    chi = _chi2_per_view(phi, c, a, d)
    details = {"order": int(k), "cv_scores": {int(kk): float(v) for kk, v in scores.items()},
               "steps_at_views": steps, "deviating_views": [int(i) for i in np.flatnonzero(deviating)],
               "chi2_per_view_median": float(np.median(chi[good])) if np.any(good) else float("nan"),
               "n_coefficients": int(phi.shape[1] * 9), "overdispersion": overdisp,
               "jitter_rms": [float(x) for x in np.sqrt(np.maximum(np.diag(q), 0))]}
    return pred, cov, details, deviating, steps, shared

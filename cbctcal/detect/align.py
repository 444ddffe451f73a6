"""Stages 3 and 4: :func:`refine_alignment` (Hungarian matching and a robust DLT iterated to
convergence) and :func:`resolve_symmetry` (the marker BB, else the neighbouring views, else the
nominal geometry picks one of the ring set's symmetries; docs/DETECT.md)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from ..camera.rule import off_one_plane
from .candidates import Candidates
from .centres import measure_shadow
from ..geometry import project_points
from ..camera.dlt import robust_dlt
from .model import PhantomModel, Symmetry
from .settings import DetectSettings


@dataclass
class Alignment:
    P: np.ndarray
    idx: np.ndarray  # model BB indices matched
    cidx: np.ndarray  # candidate indices
    rms: float

    @property
    def n(self) -> int:
        return len(self.idx)


def refine_alignment(model: PhantomModel, C: np.ndarray, *, pred_uv: np.ndarray | None = None,
                     P: np.ndarray | None = None, gate0: float, settings: DetectSettings,
                     min_points: int = 7, shift_search: float = 0.0,
                     radii: np.ndarray | None = None) -> Alignment | None:
    """Stage 3: labels and a 3x4 matrix from a starting prediction of the alignment BBs' positions
    (``pred_uv``, (Ma, 2), from the pose-free start) or a starting matrix ``P`` (a prediction from a
    neighbouring view). Hungarian matching within a gate, a robust DLT, re-projection, again with
    tighter gates. With ``shift_search`` (px) a shift of the prediction up to that far is voted for
    first (a neighbour's matrix misses a flexing panel's shift more than anything else).

    Parameters
    ----------
    model : PhantomModel
        The phantom (its alignment BBs and view rule).
    C : (K, 2) ndarray
        The candidates' centroids, px.
    pred_uv : (Ma, 2) ndarray, optional
        A starting prediction of the alignment BBs' positions, px.
    P : (3, 4) ndarray, optional
        A starting matrix; when given it replaces ``pred_uv``.
    gate0 : float
        The first round's matching gate, px.
    settings : DetectSettings
        Its ``gate`` (the later rounds') and ``merge_gap``.
    min_points : int, optional
        The fewest matches a fit is made from (default 7).
    shift_search : float, optional
        How far (px) a shift of the prediction is searched for first (default 0: none).
    radii : (M,) ndarray, optional
        Predicted shadow radii, px: BBs predicted to touch another are left out of the fit.

    Returns
    -------
    Alignment or None
        The last round's fit (matrix, matched BBs and candidates, RMS px); None when there is no
        starting prediction or the first round fails (too few matches, fewer than 3 in a ring of
        the view rule, a failed DLT).
    """
    s = settings
    A = model.align
    if P is not None:
        pred_uv = project_points(P, model.world[A])
        if shift_search > 0:
            pred_uv = pred_uv + _vote_shift(pred_uv, C, shift_search, gate0)
    if pred_uv is None:
        return None
    gates = (gate0, max(s.gate, 0.5 * gate0), s.gate, 0.75 * s.gate, 0.75 * s.gate)
    best, last = None, None
    for g in gates:
        r_, c_ = _match(pred_uv, C, g)
        if len(r_) < min_points:
            return best
        key = (tuple(r_), tuple(c_))
        if best is not None and key == last:
            continue  # the same matches as the last round: the same fit
        last = key
        idx = A[r_]
        if model.rule is not None and model.rule.rings:
            hit = model.labels[idx, 0]
            if any(np.sum(hit == rg) < 3 for rg in model.rule.rings):
                return best
        # a blob of two merged shadows sits between them: fit without the pairs predicted to touch
        clean = np.ones(len(idx), bool)
        if radii is not None:
            pr = pred_uv[r_]
            d = np.linalg.norm(pred_uv[None] - pr[:, None], axis=-1)
            d[np.arange(len(r_)), r_] = np.inf
            clean = (d - radii[A][None] - radii[idx][:, None]).min(1) > s.merge_gap
        fit_on = clean if clean.sum() >= min_points and off_one_plane(model.world[idx[clean]]) else np.ones(len(idx), bool)
        Pn, keep = robust_dlt(model.world[idx[fit_on]], C[c_[fit_on]], min_points=min_points)
        if Pn is None:
            return best
        res_all = np.linalg.norm(project_points(Pn, model.world[idx]) - C[c_], axis=1)
        keep_all = np.ones(len(idx), bool)
        keep_all[np.flatnonzero(fit_on)[~keep]] = False
        idx, c_ = idx[keep_all], c_[keep_all]
        res = res_all[keep_all][fit_on[keep_all]] if fit_on[keep_all].any() else res_all[keep_all]
        best = Alignment(Pn, idx, c_, float(np.sqrt(np.mean(res ** 2))))
        pred_uv = project_points(Pn, model.world[A])
    return best


def _match(pred: np.ndarray, cand: np.ndarray, gate: float):
    """Hungarian assignment of predictions to candidates; pairs farther than ``gate`` dropped."""
    ok_p = np.all(np.isfinite(pred), 1)
    if not ok_p.any() or len(cand) == 0:
        return np.zeros(0, int), np.zeros(0, int)
    pi = np.flatnonzero(ok_p)
    d = np.linalg.norm(pred[pi][:, None] - cand[None], axis=-1)
    big = 1e6
    cost = np.where(d <= gate, d, big)
    r, c = linear_sum_assignment(cost)
    ok = cost[r, c] < big
    return pi[r[ok]], c[ok]


def _vote_shift(pred: np.ndarray, C: np.ndarray, radius: float, gate: float) -> np.ndarray:
    """The 2-D shift (px) that brings the most predictions within ``gate`` of a candidate, among
    the candidate-prediction differences shorter than ``radius``."""
    ok = np.all(np.isfinite(pred), 1)
    p = pred[ok]
    if len(p) == 0 or len(C) == 0:
        return np.zeros(2)
    D = (C[None] - p[:, None]).reshape(-1, 2)
    D = D[np.hypot(D[:, 0], D[:, 1]) <= radius]
    if len(D) == 0:
        return np.zeros(2)
    D = np.vstack([np.zeros((1, 2)), D])
    from scipy.spatial import cKDTree

    tree = cKDTree(C)
    dist, _ = tree.query(p[None] + D[:, None], distance_upper_bound=0.5 * gate)
    hit = np.isfinite(dist)
    score = hit.sum(1) - 0.01 * np.where(hit, dist, 0).sum(1) / max(gate, 1e-9)
    score[0] += 0.5  # ties go to no shift
    return D[int(np.argmax(score))]


def relabel_P(model: PhantomModel, P: np.ndarray, sym: Symmetry) -> np.ndarray:
    """The camera that sees BB ``perm[j]`` where ``P`` sees BB ``j``: ``P @ S^-1``.

    Parameters
    ----------
    model : PhantomModel
        The phantom (its :meth:`~PhantomModel.world_transform` of a symmetry).
    P : numpy.ndarray
        The 3x4 projection matrix.
    sym : Symmetry
        The symmetry relabelling the BBs.

    Returns
    -------
    numpy.ndarray
        The relabelled 3x4 matrix.
    """
    return P @ np.linalg.inv(model.world_transform(sym))


def _marker_votes(model: PhantomModel, P: np.ndarray, cands: Candidates, L: np.ndarray, radii: np.ndarray,
                  settings: DetectSettings, shape) -> tuple[list[int], int]:
    """Which symmetry hypotheses hold the marker where they predict it: (hits, undecidable). The
    hypotheses of one class of ``model.sym_class`` predict the same marker and hit or miss together."""
    s = settings
    n_v, n_u = shape
    T, C = cands.T, cands.uv
    mk = np.flatnonzero(model.is_marker)
    ring = model.align
    pr = project_points(P, model.world[ring])
    rr = radii[ring]

    def inside(p, r):
        return (p[:, 0] - r >= 0) & (p[:, 0] + r <= n_u - 1) & (p[:, 1] - r >= 0) & (p[:, 1] + r <= n_v - 1)

    dr = np.linalg.norm(pr[:, None] - pr[None], axis=-1) + np.eye(len(pr)) * 1e9
    iso = np.flatnonzero(((dr - rr[:, None] - rr[None]).min(1) > s.merge_gap) & inside(pr, rr + 3.0))
    norms = []
    rmax = float(radii.max())
    for j in iso[:: max(1, len(iso) // 5)][:5]:
        near_j = dr[j] < 12 * rmax
        mj = measure_shadow(T, L, pr[j], rr[j], s.window_margin, pr[near_j], rr[near_j], None, 0.0, s.window_taper)
        if mj.ok:
            norms.append(mj.integral / rr[j] ** 3)
    med_norm = float(np.median(norms)) if norms else 0.0
    # candidate marker positions, one per symmetry: under hypothesis k the marker is where P sees
    # S_k^-1 (marker)
    qs = np.array([[project_points(P, (np.linalg.inv(model.world_transform(sy)) @ np.r_[model.world[m_i], 1.0])[None, :3])[0]
                    for m_i in mk] for sy in model.sym_align])  # (S, n_markers, 2)
    hits, unknown = [], 0
    cls = model.sym_class
    for k in range(len(model.sym_align)):
        ok_all = True
        for t, m_i in enumerate(mk):
            q = qs[k, t]
            # hypotheses of another class (one that differs by a symmetry of all BBs puts the marker
            # exactly here too: the marker tells classes apart, nothing tells class-mates apart)
            dqq = np.where(cls != cls[k], np.hypot(*(qs[:, t] - q).T), np.inf)
            dq = np.hypot(*(pr - q).T) - rr - radii[m_i]
            if (not np.all(np.isfinite(q)) or not inside(q[None], np.array([radii[m_i] + 3.0]))[0] or med_norm <= 0
                    or dq.min() < s.merge_gap + 1.0):
                ok_all = False
                unknown += 1
                break
            if len(C) == 0 or np.min(np.hypot(*(C - q).T)) > 2.5:  # no shadow there at all
                ok_all = False
                break
            mq = measure_shadow(T, L, q, radii[m_i], s.window_margin, pr, rr, None, 0.0, s.window_taper)
            ratio = mq.integral / radii[m_i] ** 3 / med_norm if mq.ok else 0.0
            if not (mq.ok and mq.moved < 1.0 and s.integral_range[0] <= ratio <= s.integral_range[1]):
                ok_all = False
                break
            if dqq.min() < 2.0:  # another class puts it (almost) here too: cannot tell them apart
                ok_all = False
                unknown += 1
                break
        if ok_all:
            hits.append(k)
    return hits, unknown


def resolve_symmetry(model: PhantomModel, P: np.ndarray, cands: Candidates, L: np.ndarray, radii: np.ndarray,
                     settings: DetectSettings, shape, *, predicted: np.ndarray | None, nominal_uv: np.ndarray,
                     rejects: dict) -> tuple[np.ndarray, str]:
    """Stage 4: the labelling among the symmetric ones. Returns (P relabelled, how).

    ``how`` is ``marker`` (the marker decided), ``tracked`` (nearest to ``predicted``, the
    neighbouring views' prediction of this view's matrix) or ``nominal-gantry`` (nearest to the
    nominal geometry's projection of the phantom file, ``nominal_uv``).

    Parameters
    ----------
    model : PhantomModel
        The phantom (its symmetries and marker).
    P : (3, 4) ndarray
        The aligned matrix (:func:`refine_alignment`).
    cands : Candidates
        The view's blobs.
    L : (rows, cols) ndarray
        Line integrals of the view (where the marker is looked for).
    radii : (M,) ndarray
        Shadow radii, px.
    settings : DetectSettings
        The thresholds.
    shape : tuple of int
        The panel's (rows, cols).
    predicted : (3, 4) ndarray or None
        The neighbouring views' prediction of this view's matrix.
    nominal_uv : (M, 2) ndarray
        The nominal geometry's projection of the phantom file's BBs, px.
    rejects : dict
        Counts of reasons, updated in place (a marker not found, ambiguous or hidden).

    Returns
    -------
    P : (3, 4) ndarray
        The matrix relabelled by the chosen symmetry.
    how : str
        ``"marker"``, ``"tracked"`` or ``"nominal-gantry"``.
    """
    syms = model.sym_align
    if len(syms) == 1:
        return P, ("tracked" if predicted is not None else "nominal-gantry")
    A = model.align
    ref = project_points(predicted, model.world[A]) if predicted is not None else nominal_uv[A]

    def nearest(ks):
        best, best_d = ks[0], np.inf
        for k in ks:
            q = project_points(relabel_P(model, P, syms[k]), model.world[A])
            d = float(np.nanmedian(np.linalg.norm(q - ref, axis=1)))
            if d < best_d:
                best, best_d = k, d
        return best

    if model.has_marker:
        hits, unknown = _marker_votes(model, P, cands, L, radii, settings, shape)
        classes = sorted({int(model.sym_class[k]) for k in hits})
        if len(classes) == 1:
            # the marker decides the class; within it (a symmetry of all BBs) the neighbours or the
            # nominal geometry pick one, and the scan's sense of rotation settles it (detect.scan)
            return relabel_P(model, P, syms[nearest(hits)]), "marker"
        key = ("marker ambiguous" if len(classes) > 1 else
               "marker hidden or off the panel" if unknown else "marker not found")
        key += " (labels from the neighbouring views)" if predicted is not None else " (nominal gantry used)"
        rejects[key] = rejects.get(key, 0) + 1
    return (relabel_P(model, P, syms[nearest(list(range(len(syms))))]),
            "tracked" if predicted is not None else "nominal-gantry")

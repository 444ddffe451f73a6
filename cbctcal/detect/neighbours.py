"""Labels against the neighbouring views: relabelling a view by the symmetry its neighbours agree on,
flagging the views that disagree, withdrawing the ones nothing verifies (docs/DETECT.md)."""

from __future__ import annotations

import numpy as np

from ..geometry import project_points, wrap_angle
from ..measured import BB_FOUND, BB_REJECTED
from .align import relabel_P
from .matrices import motion
from .model import PhantomModel, Symmetry
from .view import ViewResult


def _permute(r: ViewResult, perm: np.ndarray) -> None:
    """Relabel a view's results: what was BB j is BB perm[j]."""
    for name in ("uv", "sigma", "status"):
        a = getattr(r, name)
        b = a.copy()
        b[perm] = a
        setattr(r, name, b)


def relabel(r: ViewResult, model: PhantomModel, sym: Symmetry) -> None:
    """Relabel a view by a symmetry (in place): its results permuted, its matrix ``P @ S^-1``.

    Parameters
    ----------
    r : ViewResult
        The view's results.
    model : PhantomModel
        The phantom.
    sym : Symmetry
        The symmetry to apply.
    """
    _permute(r, sym.perm)
    if r.P is not None:
        r.P = relabel_P(model, r.P, sym)


def _side_refs(g: np.ndarray, i: int, pool) -> list[int]:
    """The nearest view of ``pool`` before and after view ``i`` in gantry angle ``g`` (either may be missing)."""
    d = {j: float(wrap_angle(g[j] - g[i])) for j in pool if j != i}
    before = [j for j in d if d[j] < 0]
    after = [j for j in d if d[j] > 0]
    return ([max(before, key=lambda j: d[j])] if before else []) + ([min(after, key=lambda j: d[j])] if after else [])


def sym_distances(results: list, model: PhantomModel, g: np.ndarray, i: int, j: int, ax) -> list[float]:
    """Median image distance of view ``i``'s found BBs from view ``j``'s prediction of them (moved about
    the axis ``ax``) under every symmetric relabelling (identity first).

    Parameters
    ----------
    results : list
        The views' :class:`ViewResult`.
    model : PhantomModel
        The phantom (its ``sym_align`` relabellings).
    g : numpy.ndarray
        The views' nominal gantry angles, rad.
    i : int
        The view whose labels are tested.
    j : int
        The neighbouring view that predicts them.
    ax : tuple of numpy.ndarray
        The rotation axis (point, unit direction).

    Returns
    -------
    list of float
        One distance (px) per relabelling.
    """
    r = results[i]
    f = np.flatnonzero(r.status == BB_FOUND)
    Pp = results[j].P @ motion(ax, g[i] - g[j])
    return [float(np.median(np.linalg.norm(project_points(Pp, model.world[sy.perm[f]]) - r.uv[f], axis=1)))
            for sy in model.sym_align]


def preferred(d, allowed=None) -> int:
    """The symmetric relabelling a view takes from its distances ``d`` to a neighbour's prediction
    (:func:`sym_distances`, identity first): the nearest of ``allowed`` (default: all) when it fits
    twice as well as the view's own labels, else 0 (keep them).

    Parameters
    ----------
    d : array_like
        The distances, px, one per relabelling.
    allowed : array_like, optional
        The relabellings it may take (indices into ``d``); None: all.

    Returns
    -------
    int
        The index of the relabelling, 0 for none.
    """
    idx = np.arange(len(d)) if allowed is None else np.asarray(allowed)
    k = int(idx[int(np.argmin(np.asarray(d)[idx]))])
    return k if k and d[k] < 0.5 * d[0] else 0


def relabel_by_neighbours(results: list, model: PhantomModel, g: np.ndarray, good: list, ref: list, ax,
                          notes_extra: dict) -> None:
    """Views labelled by a fallback follow the reference views ``ref`` on either side, moved about the
    axis ``ax``: the symmetric relabelling the nearer-fitting side prefers by half is taken (in place).
    A reference view (its marker seen) may only move within its class (``model.sym_class``: the
    labellings its marker cannot tell apart), so that every view takes the same one of them.

    Parameters
    ----------
    results : list
        The views' :class:`ViewResult` (relabelled in place).
    model : PhantomModel
        The phantom.
    g : numpy.ndarray
        The views' nominal gantry angles, rad.
    good : list
        The views to check.
    ref : list
        The reference views (``good`` itself: none is a marker view).
    ax : tuple of numpy.ndarray
        The rotation axis (point, unit direction).
    notes_extra : dict
        Notes, whose ``relabelled_by_neighbours`` count grows by one per view relabelled.
    """
    mates = np.flatnonzero(model.sym_class == model.sym_class[0])
    is_ref = set(ref) if ref is not good else set()
    for i in good:
        if np.sum(results[i].status == BB_FOUND) < 3 or (i in is_ref and len(mates) < 2):
            continue
        ds = [sym_distances(results, model, g, i, j, ax) for j in _side_refs(g, i, ref)]
        if not ds:
            continue
        d = np.min(np.array(ds), 0)  # the nearer-fitting side decides each hypothesis
        k = preferred(d, mates if i in is_ref else None)
        if k:
            r = results[i]
            relabel(r, model, model.sym_align[k])
            if r.labelling == "marker" and i not in is_ref:
                r.labelling = "tracked"
            notes_extra["relabelled_by_neighbours"] = notes_extra.get("relabelled_by_neighbours", 0) + 1


def disagreeing(results: list, model: PhantomModel, g: np.ndarray, good: list, pool: list, ax) -> list[int]:
    """The views of ``good`` whose BBs fit a symmetric relabelling of the predictions of ``pool``'s
    views on both sides (moved about the axis ``ax``) much better than their own labels.

    Parameters
    ----------
    results : list
        The views' :class:`ViewResult`.
    model : PhantomModel
        The phantom.
    g : numpy.ndarray
        The views' nominal gantry angles, rad.
    good : list
        The views to check.
    pool : list
        The views that predict them.
    ax : tuple of numpy.ndarray
        The rotation axis (point, unit direction).

    Returns
    -------
    list of int
        The disagreeing views.
    """
    out = []
    for i in good:
        if np.sum(results[i].status == BB_FOUND) < 3:
            continue
        nb = _side_refs(g, i, pool)
        if not nb:
            continue
        votes = []
        for j in nb:
            votes.append(preferred(sym_distances(results, model, g, i, j, ax)) != 0)
        if all(votes):
            out.append(i)
    return out

def withdraw_unverified(results: list) -> None:
    """A view too poor to calibrate cannot check its own labels (few BBs, a loose fit, perhaps a
    marker hidden): its BBs are not reported as found (in place).

    Parameters
    ----------
    results : list
        The views' :class:`ViewResult` (None for a view not measured).
    """
    key = "in a view too poor to calibrate (labels not verified)"
    for r in results:
        if r is not None and r.reason:
            f = r.status == BB_FOUND
            if f.any():
                r.rejects[key] = r.rejects.get(key, 0) + int(f.sum())
                r.status[f] = BB_REJECTED
                r.uv[f], r.sigma[f] = np.nan, np.nan

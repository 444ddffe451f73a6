"""Many views (:func:`detect_projections`): scouts started pose-free, tracking both ways from the most
confident one, the repair pass, the sense of rotation (a mirrored readout is refused with the flip
hint) and the assembled :class:`~cbctcal.measured.BBDetections` (docs/DETECT.md)."""

from __future__ import annotations

from dataclasses import asdict
from typing import Callable, Iterable

import numpy as np

from ..views import view_ranges
from ..geometry import Orbit, camera_centre, project_points, wrap_angle
from ..measured import BB_FOUND, BB_MERGED, BB_MISSING, BB_OUTSIDE, BBDetections
from ..phantom import Phantom
from .axis import fit_axis, pose_from_axis, pose_report
from .candidates import to_line_integral
from .centres import predict_status
from .matrices import axis_angle, handedness, motion, normalise, radii_from_P
from .model import PhantomModel
from .neighbours import disagreeing, preferred, relabel, relabel_by_neighbours, sym_distances, withdraw_unverified
from .settings import DetectError, DetectSettings, FLIP_HINT, MirroredPanelError
from .start import pose_grid
from .view import ViewResult, detect_view


class _Frames:
    """Random access to a scan's projections, a chunk at a time (a scan is never held whole)."""

    def __init__(self, get_block: Callable[[int, int], np.ndarray], n: int, chunk: int, keep: int = 4):
        self.get_block, self.n, self.chunk, self.keep = get_block, n, max(1, chunk), keep
        self._blocks: dict[int, np.ndarray] = {}  # the last chunks read, oldest first

    def __getitem__(self, i: int) -> np.ndarray:
        s = (i // self.chunk) * self.chunk
        block = self._blocks.pop(s, None)
        if block is None:  # the sweeps go chunk by chunk; the repair pass hops between a few
            block = self.get_block(s, min(self.n, s + self.chunk))
            while len(self._blocks) >= self.keep:
                self._blocks.pop(next(iter(self._blocks)))
        self._blocks[s] = block
        return block[i - s]

    @classmethod
    def from_blocks(cls, blocks: Iterable[tuple[int, np.ndarray]], n: int) -> "_Frames":
        frames: dict[int, np.ndarray] = {}
        for start, block in blocks:
            for k in range(block.shape[0]):
                frames[start + k] = block[k]
        if len(frames) != n or set(frames) != set(range(n)):
            raise DetectError(f"only {len(frames)} of {n} projections were read")
        return cls(lambda a, b: np.stack([frames[i] for i in range(a, b)]), n, 1)


def detect_projections(blocks: Iterable[tuple[int, np.ndarray]] | Callable[[int, int], np.ndarray], nominal: Orbit,
                       phantom: Phantom, kind: str, i0: float | None, settings: DetectSettings | None = None, *,
                       progress: Callable[[int], None] | None = None, chunk: int = 16,
                       defects: np.ndarray | None = None, lag_imported: tuple | None = None) -> BBDetections:
    """Detect BBs in a scan's projections: ``(first_view, block)`` chunks (all of them) or a reader
    ``get(start, stop) -> (stop - start, rows, cols)`` for random access (e.g. from a scan file).

    ``kind`` is ``"intensity"`` (needs ``i0``) or ``"line_integral"``; ``i0`` on line integrals
    means they carry Poisson noise at that dose (used for the uncertainties). Raises
    :class:`MirroredPanelError` when the views are a mirror image of the phantom.

    Parameters
    ----------
    blocks : iterable of (int, ndarray) or callable
        The projections: ``(first_view, (n, rows, cols) block)`` pairs covering every view, or a
        reader ``get(start, stop)``.
    nominal : Orbit
        The scan's nominal geometry (N views).
    phantom : Phantom
        The phantom file (its BB layout; the fitted matrices are in its frame).
    kind : str
        ``"intensity"`` or ``"line_integral"``.
    i0 : float or None
        Unattenuated intensity (photons for Poisson uncertainties).
    settings : DetectSettings, optional
        The thresholds (default :class:`DetectSettings`).
    progress : callable, optional
        Called with the number of views done since the last call.
    chunk : int, optional
        Views a reader is asked for at a time (default 16).
    defects : (rows, cols) bool ndarray, optional
        The panel's defective pixels (a scan's ``/defects``, :attr:`cbctcal.io.ScanInfo.defects`):
        zero weight in the BB centres (:func:`~cbctcal.detect.detect_view`). None: no defects.
    lag_imported : tuple of float, optional
        The lag coefficients the import corrected (``cbctcal import --lag``): with ``settings.lag``
        ``"auto"`` the lag left is measured and reported, not corrected again
        (:func:`~cbctcal.detect.lag.lag_step`).

    Returns
    -------
    BBDetections
        The labelled centres of every view, with the fitted matrices and the measured pose.

    Raises
    ------
    DetectError
        A scan without views, a projection of another shape than the geometry's detector, or a
        phantom that detection cannot align on.
    MirroredPanelError
        Views that fit only a mirror image of the phantom.
    """
    s = settings or DetectSettings()
    model = PhantomModel.from_phantom(phantom, s)
    N, M = len(nominal), len(model.world)
    if N == 0:
        raise DetectError("the scan has no views")
    frames = _Frames(blocks, N, chunk) if callable(blocks) else _Frames.from_blocks(blocks, N)
    grid = pose_grid(nominal[0], model, s)
    g = np.unwrap(nominal.source_gantry_angles())
    results: list[ViewResult | None] = [None] * N

    # the scouts read their view alone (the sweep reads each chunk once anyway)
    single = _Frames(blocks, N, 1, keep=1) if callable(blocks) else frames

    def run(i, predicted=None, pose_free=True, alone=False) -> ViewResult:
        img = (single if alone else frames)[i]
        if img.shape != nominal.detector.shape:
            raise DetectError(f"projection {i} has shape {img.shape}, the geometry says {nominal.detector.shape}")
        if not np.all(np.isfinite(img)):
            return ViewResult(np.full((M, 2), np.nan), np.full(M, np.nan), np.full(M, BB_MISSING, int), "",
                              "non-finite pixels (NaN or infinity)", {}, 0, None)
        L = to_line_integral(img, kind, i0)
        return detect_view(L, nominal[i], model, s, i0=i0, predicted=predicted, grid=grid, pose_free=pose_free,
                           defects=defects)

    # ---- scouts: where does tracking start ---------------------------------------------------
    mirrored: dict[int, bool] = {}  # views tried mirrored -> usable so

    def scouts_mirrored(views):
        # no scout usable: a chiral phantom seen mirrored is usable in no view, and the sweep would start
        # every view pose-free for nothing (the costliest start: it tries every hypothesis); the scouts
        # are tried mirrored first (raises MirroredPanelError)
        _mirrored_failures(results, single, nominal, model, s, kind, i0, grid, views=views, tried=mirrored,
                           defects=defects)

    best = _scout(run, results, N, s.scout_views, scouts_mirrored)

    # ---- tracking both ways from the best view -------------------------------------------------
    default_axis = (model.phantom.pose.apply(np.zeros((1, 3)))[0], np.array([0.0, 1.0, 0.0]))
    axis = default_axis
    done: list[int] = []

    centres: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # view -> (its matrix, its camera centre)

    def centre(i):
        P = results[i].P
        if i not in centres or centres[i][0] is not P:
            centres[i] = (P, camera_centre(P))
        return centres[i][1]

    def refit_axis():
        nonlocal axis
        ok = [i for i in done if results[i].usable]
        if len(ok) >= 3:
            c = np.array([centre(i) for i in ok])
            f = fit_axis(c, g[ok])
            if f is not None:
                axis = (f[0], f[1])
        return axis

    def sweep(order, first_prior):
        last = first_prior
        for n_done, i in enumerate(order):
            pred = None
            if last is not None:
                pred = results[last].P @ motion(axis, g[i] - g[last])
            r = run(i, pred)
            results[i] = r
            done.append(i)
            if r.usable:
                last = i
            if n_done % 10 == 9:
                refit_axis()
            if progress is not None:
                progress(1)

    if best is None:
        sweep(list(range(N)), None)
    else:
        done.append(best)
        if progress is not None:
            progress(1)
        step = abs(float(np.median(np.diff(g)))) if N > 1 else 0.0
        closed = N > 2 and abs(abs(g[-1] - g[0]) + step - 2 * np.pi) < 0.5 * step + 1e-9
        if closed:  # a full circle: the last view neighbours the first; each way covers half of it
            half = (N - 1) // 2
            sweep([(best + k) % N for k in range(1, N - half)], best)
            refit_axis()
            sweep([(best - k) % N for k in range(1, half + 1)], best)
        else:
            sweep(list(range(best + 1, N)), best)
            refit_axis()
            sweep(list(range(best - 1, -1, -1)), best)
    refit_axis()

    # ---- repair: a view that failed is tried again from the nearest usable view -----------------
    n_repaired = _repair(results, run, g, axis, refit_axis)

    # ---- over the scan: axis, sense, symmetry, consistency, pose ------------------------------
    notes_extra: dict = {"views_repaired_from_neighbours": n_repaired}
    fit, disagree, pose = _labels_over_scan(results, model, nominal, g, notes_extra, axis)
    # a ring edge-on is told from the BBs the view found, before a view too poor is withdrawn
    edge = {i: _edge_on_note(r.status, model, nominal, i) for i, r in enumerate(results) if r.reason}
    withdraw_unverified(results)
    _mirrored_failures(results, frames, nominal, model, s, kind, i0, grid, tried=mirrored, defects=defects)
    if s.lag == "auto":  # the lag left in the projections, measured from the ghosts (views in scan order)
        from .lag import lag_step

        est, frames = lag_step(results, frames, N, nominal, model, s, kind, i0, grid, defects, lag_imported)
        notes_extra["lag_estimated"] = est.to_dict()
    if s.scatter == "auto":  # scatter's slope along the phantom's axis, measured from the tube's background
        from .scatter import scatter_step

        sc, frames = scatter_step(results, frames, nominal, model, s, kind, i0, grid, defects)
        notes_extra["scatter_estimated"] = sc.to_dict()
    if s.centres == "model":
        notes_extra["centres"] = _model_centres(results, frames, model, s, kind, i0, defects)
    return _assemble(results, model, nominal, s, g, fit, axis, best, disagree, pose, notes_extra, edge)


#: Views (spread over the scan) and isolated shadows from which ``centres="model"`` estimates the PSF.
PSF_VIEWS, PSF_SHADOWS = 24, 200


def _model_centres(results: list, frames, model: PhantomModel, s: DetectSettings, kind: str, i0: float | None,
                   defects: np.ndarray | None) -> dict:
    """``centres="model"``: the panel's PSF estimated from the found, isolated shadows of up to
    :data:`PSF_VIEWS` usable views (:func:`~cbctcal.detect.psf.estimate_psf`), then every found BB of
    every usable view refitted (:func:`~cbctcal.detect.centres.refit_centres`, on ``L`` with the
    opening along the phantom's axis as the known background); ``results`` updated in place. Returns
    the notes (the PSF, its standard error, the fits and the fall-backs to the centroid)."""
    from .candidates import find_candidates
    from .centres import refit_centres
    from .psf import estimate_psf

    usable = [i for i, r in enumerate(results) if r is not None and r.usable]
    out: dict = {"mode": "model", "psf": None, "fitted": 0, "kept_centroid": 0}
    if not usable:
        out["reason"] = "no usable view"
        return out
    i0_var = (1.0 / i0) if i0 is not None else None
    axis_dir = model.phantom.pose.apply_dir(np.array([0.0, 1.0, 0.0]))
    c_ax = model.phantom.pose.apply(model.centre[None])[0]

    def prepare(i):
        r = results[i]
        L = to_line_integral(frames[i], kind, i0)
        radii = radii_from_P(r.P, model.world, model.diameters)
        base = L - find_candidates(L, model, radii, s, axis_angle(r.P, c_ax, axis_dir)).T
        return L, radii, base

    pick = sorted({usable[int(k)] for k in np.round(np.linspace(0, len(usable) - 1, min(PSF_VIEWS, len(usable))))})
    imgs, cs, rs, bs = [], [], [], []
    for i in pick:
        L, radii, base = prepare(i)
        r = results[i]
        imgs.append(L)
        cs.append(np.where((r.status == BB_FOUND)[:, None], r.uv, np.nan))
        rs.append(radii)
        bs.append(base)
    est = estimate_psf(imgs, cs, rs, i0_var=i0_var, defects=defects, max_shadows=PSF_SHADOWS, bases=bs)
    del imgs, bs
    out["psf"] = est.as_dict()
    if not est.ok:
        out["reason"] = f"no PSF estimate ({est.reason}): the centroids are kept"
        out["kept_centroid"] = int(sum(np.sum(results[i].status == BB_FOUND) for i in usable))
        return out
    chis = []
    kw = est.fit_args
    for i in usable:
        r = results[i]
        L, radii, base = prepare(i)
        found = r.status == BB_FOUND
        pred = project_points(r.P, model.world)
        uv, sig, fitted, chi = refit_centres(L, r.uv, found, pred, radii, kw["psf_sigma"], i0_var, defects, base=base,
                                             crosstalk=kw["crosstalk"])
        r.uv = np.where(fitted[:, None], uv, r.uv)
        # the model's own error (sampling, the round-shadow model) in quadrature, as the centroid's floor
        floor = s.sigma_floor * (2.0 / np.maximum(radii, 0.5)) ** 2
        r.sigma = np.where(fitted, np.sqrt(sig ** 2 + floor ** 2), r.sigma)
        out["fitted"] += int(fitted.sum())
        out["kept_centroid"] += int(np.sum(found & ~fitted))
        chis.append(chi[fitted])
    c = np.concatenate(chis) if chis else np.zeros(0)
    out["chi2_red_median"] = float(np.median(c)) if c.size else None
    return out


def _scout(run: Callable[..., ViewResult], results: list, n: int, scout_views: int,
           mirrored: Callable[[list[int]], None] | None = None) -> int | None:
    """The view tracking starts from: the most confident of a few scouts spread over the scan,
    started pose-free (their results go into ``results``); None when no scout aligned at all.
    ``mirrored(views)`` is called with the scouts so far when none of them is usable, after the first
    three and after all (:func:`_mirrored_failures`: it raises when they are usable mirrored)."""
    scouts = np.unique(np.round(np.linspace(0, n - 1, min(n, scout_views))).astype(int))
    best = None
    for k, i in enumerate(scouts):
        r = run(int(i), alone=True)
        results[int(i)] = r
        if r.usable and (best is None or r.score > results[best].score):
            best = int(i)
        if mirrored is not None and best is None and k + 1 in (min(3, len(scouts)), len(scouts)):
            mirrored([int(j) for j in scouts[:k + 1]])
    if best is None:  # no scout usable: take any scout that aligned at all
        al = [int(i) for i in scouts if results[int(i)].P is not None]
        best = max(al, key=lambda i: results[i].score) if al else None
    return best


def _repair(results: list, run: Callable[..., ViewResult], g: np.ndarray, axis: tuple,
            refit_axis: Callable[[], tuple]) -> int:
    """A view that failed is tried again from the nearest usable view on either side (moved about
    the measured ``axis``), nearest first, so that repaired views help their neighbours; the axis is
    refitted (``refit_axis()``) after each round that repaired one. Returns the views repaired."""
    N = len(results)

    def usable(i):
        return results[i] is not None and results[i].usable

    blank = ("blank", "non-finite")
    todo = [i for i in range(N) if not usable(i) and not results[i].reason.startswith(blank)]
    n_repaired = 0
    for _ in range(3):
        ok = [i for i in range(N) if usable(i)]
        if not ok or not todo:
            break
        dist = {i: min(abs(float(wrap_angle(g[i] - g[j]))) for j in ok) for i in todo}
        changed = False
        for i in sorted(todo, key=lambda i: dist[i]):
            if dist[i] > np.radians(30):
                break  # too far for a prediction to hold
            ok = [j for j in range(N) if usable(j)]
            j = min(ok, key=lambda k: (abs(float(wrap_angle(g[k] - g[i]))), results[k].labelling != "marker"))
            r = run(i, results[j].P @ motion(axis, g[i] - g[j]), pose_free=False)
            if r.usable:
                results[i] = r
                n_repaired += 1
                changed = True
        todo = [i for i in todo if not usable(i)]
        if not changed:
            break
        axis = refit_axis()
    return n_repaired


def _labels_over_scan(results: list, model: PhantomModel, nominal: Orbit, g: np.ndarray, notes_extra: dict,
                      axis_guess: tuple | None = None):
    """:func:`detect_projections` over the whole scan, once every view is tracked: the panel's sense,
    the rotation axis, the labels of the views a fallback labelled (by their reference neighbours),
    turns about the axis a phantom without a marker cannot show (nearest its file's pose), views whose
    labels disagree with both neighbours (flagged), and the phantom's pose. Relabels ``results`` in
    place and notes what it did in ``notes_extra``; returns (axis fit or None, the flagged views, the
    pose report or None). Raises :class:`MirroredPanelError`."""
    N = len(results)
    disagree: list[int] = []
    good = [i for i in range(N) if results[i].usable]
    if good:
        hand_nom = handedness(nominal.matrices()[good[0]], model.world)
        hands = np.array([handedness(results[i].P, model.world) for i in good])
        if np.mean(hands != hand_nom) > 0.5:
            raise MirroredPanelError(f"{FLIP_HINT} ({int(np.sum(hands != hand_nom))} of {len(good)} views fit only "
                                     "a mirrored camera)")
    # the views whose labels were seen (the marker) are the reference, when there are enough
    marker_views = [i for i in good if results[i].labelling == "marker"] if model.has_marker else []
    ref = marker_views if len(marker_views) >= 3 and np.ptp(g[marker_views]) >= np.radians(15) else good

    def centres_of(idx):
        return np.array([camera_centre(results[i].P) for i in idx]).reshape(-1, 3)

    def relabel_all(sy):
        for r in results:
            if r is not None:
                relabel(r, model, sy)

    fit = fit_axis(centres_of(ref), g[ref]) if ref else None
    if marker_views and (fit is None or len(marker_views) < 3) and axis_guess is not None:
        # too few marker views to be the reference of the axis fit, or views whose labels do not
        # make one circle (tracking carried a scout's symmetric labelling that the nominal geometry
        # chose): the other views follow the marker views, nearest first, view by view
        if _follow_marker_views(results, model, g, good, marker_views, axis_guess, notes_extra):
            fit = fit_axis(centres_of(ref), g[ref])
    if fit is not None and fit[1] @ model.phantom.pose.apply_dir(np.array([0.0, 1.0, 0.0])) < 0:
        flip = [sy for sy in model.sym_full if sy.flips_axis]
        if not flip:
            raise MirroredPanelError(
                f"{FLIP_HINT} (the sources turn the wrong way about the phantom's axis: with this phantom that is "
                "a mirror image, or the phantom lies upside down)")
        relabel_all(flip[0])
        fit = fit_axis(centres_of(ref), g[ref])
        notes_extra["relabelled"] = "half-turn symmetry (the phantom's axis points against the rotation axis)"
    if fit is not None and len(model.sym_align) > 1:
        relabel_by_neighbours(results, model, g, good, ref, (fit[0], fit[1]), notes_extra)
    if not model.has_marker and fit is not None:
        # turns about the axis cannot be seen: take the one nearest the phantom file's pose
        rots = [sy for sy in model.sym_full if not sy.flips_axis]
        if len(rots) > 1:
            target = float(np.radians(model.phantom.pose.tilt_deg[1]))
            c0 = centres_of(ref)
            best_k, best_d = 0, np.inf
            for k, sy in enumerate(rots):
                S = model.world_transform(sy)
                f2 = fit_axis(c0 @ S[:3, :3].T + S[:3, 3], g[ref])
                if f2 is None:
                    continue
                d = abs(float(wrap_angle(pose_from_axis(model, f2)[1][1] - target)))
                if d < best_d - 1e-9:
                    best_k, best_d = k, d
            if best_k:
                relabel_all(rots[best_k])
    centres = centres_of(good)
    fit = fit_axis(centres, g[good]) if good else None
    # consistency with the neighbours: a view whose BBs fit a symmetric relabelling of the reference
    # views' predictions on both sides much better than its own labels is flagged
    if fit is not None and len(good) >= 3 and len(model.sym_align) > 1:
        disagree = disagreeing(results, model, g, good, ref if len(ref) >= 3 else good, (fit[0], fit[1]))
        for i in disagree:
            results[i].reason = ("labels disagree with the neighbouring views (a symmetric labelling; marker "
                                 "misread or the nominal angles are wrong)")
    pose = pose_report(model, centres, g[good]) if fit is not None else None
    return fit, disagree, pose


def _follow_marker_views(results: list, model: PhantomModel, g: np.ndarray, good: list, marker_views: list, ax,
                         notes_extra: dict) -> int:
    """The usable views follow the marker-labelled ones in a chain: the view nearest in gantry to
    one already settled takes the symmetric labelling that fits that view's prediction (moved about
    the axis ``ax``) best, when it fits twice as well as its own. Relabels in place; returns how many
    views it relabelled."""
    settled = list(marker_views)
    todo = [i for i in good if i not in set(marker_views) and np.sum(results[i].status == BB_FOUND) >= 3]
    n = 0
    while todo:
        dist = {i: min((abs(float(wrap_angle(g[i] - g[j]))), j) for j in settled) for i in todo}
        i = min(todo, key=lambda v: dist[v][0])
        j = dist[i][1]
        k = preferred(sym_distances(results, model, g, i, j, ax))
        if k:
            relabel(results[i], model, model.sym_align[k])
            n += 1
        todo.remove(i)
        settled.append(i)
    if n:
        notes_extra["relabelled_to_follow_the_marker"] = n
    return n


def _mirrored_failures(results: list, frames, nominal: Orbit, model: PhantomModel, s: DetectSettings, kind: str,
                       i0: float | None, grid, views: list[int] | None = None, tried: dict | None = None,
                       defects: np.ndarray | None = None) -> None:
    """A mirrored panel of a chiral phantom: nothing aligns, its mirror image does. When fewer than
    half of ``views`` (default: all) are usable, the three that failed with the most blobs are tried
    mirrored; raises :class:`MirroredPanelError` when most of them then are usable. Over the whole
    scan (``views`` None) a view failed when it did not align; among the scouts (``views`` given,
    started pose-free) when it is not usable: a chiral layout seen mirrored may fit a DLT to a few blobs
    and then measure none. ``tried`` (view -> usable mirrored) keeps the views already tried."""
    idx = list(range(len(results)) if views is None else views)
    n_ok = sum(1 for i in idx if results[i] is not None and results[i].usable)
    if n_ok < 0.5 * len(idx):
        tried = {} if tried is None else tried
        failed = sorted((i for i in idx if results[i] is not None and not results[i].usable
                         and (views is not None or results[i].P is None)),
                        key=lambda i: -max(results[i].n_candidates, results[i].extra_blobs))[:3]
        hits = 0
        for i in failed:
            if i not in tried:
                img = frames[i]
                if not np.all(np.isfinite(img)):
                    continue
                L = to_line_integral(img, kind, i0)[:, ::-1].copy()
                tried[i] = detect_view(L, nominal[i], model, s, i0=i0, grid=grid,
                                       defects=None if defects is None else defects[:, ::-1].copy()).usable
            hits += tried[i]
        if failed and hits >= max(1, (len(failed) + 1) // 2):
            raise MirroredPanelError(f"{FLIP_HINT} ({hits} of {len(failed)} failed views align when mirrored)")


def _assemble(results: list, model: PhantomModel, nominal: Orbit, s: DetectSettings, g: np.ndarray, fit, axis,
              best, disagree: list, pose, notes_extra: dict, edge_notes: dict | None = None) -> BBDetections:
    """The scan's :class:`BBDetections` from the views' results: a view that did not align has its
    BBs the nearest aligned view (moved about the axis), else the nominal geometry, puts off the
    panel marked outside; the notes say how each view was labelled and started, and why views failed."""
    N, M = len(results), len(model.world)
    reasons: dict[str, str] = {}
    uv = np.full((N, M, 2), np.nan)
    sig = np.full((N, M), np.nan)
    status = np.full((N, M), BB_MISSING, int)
    view_ok = np.zeros(N, bool)
    methods = np.full(N, "", object)
    starts = np.full(N, "", object)
    rejects: dict[str, int] = {}
    extra = np.zeros(N, int)
    mats = np.full((N, 3, 4), np.nan)
    aligned = [i for i in range(N) if results[i].P is not None]
    ax = (fit[0], fit[1]) if fit is not None else axis
    for i, r in enumerate(results):
        if r.P is None:
            # no alignment: what the nearest aligned view (moved by the gantry step), else the nominal
            # geometry, puts off the panel is 'outside'; the rest stays 'not found'
            if aligned:
                j = min(aligned, key=lambda k: abs(float(wrap_angle(g[k] - g[i]))))
                Pg = results[j].P @ motion(ax, g[i] - g[j])
            else:
                Pg = nominal.matrices()[i]
            pr = project_points(Pg, model.world)
            rad = radii_from_P(Pg, model.world, model.diameters)
            on = predict_status(pr, rad, nominal.detector.shape, s)[0]
            r.status = np.where(on, r.status, BB_OUTSIDE)
        uv[i], sig[i], status[i] = r.uv, r.sigma, r.status
        methods[i] = (r.labelling if model.has_marker else "nominal-gantry") if r.P is not None else ""
        starts[i] = r.start
        extra[i] = r.extra_blobs
        if r.P is not None:
            mats[i] = normalise(r.P, model.world)
        for kk, v in r.rejects.items():
            rejects[kk] = rejects.get(kk, 0) + v
        if r.reason:
            reasons[str(i)] = r.reason + (edge_notes or {}).get(i, "")
        else:
            view_ok[i] = True
    undecided, warnings = _undecided_labels(results, model, g, methods)
    ambiguity = model.ambiguity
    if pose is not None and ambiguity:
        pose = {**pose, "ambiguity": ambiguity, "reported_as": _reported_as(model)}
    if pose is not None and model.has_marker and warnings:
        # the marker decided too few views: the turn is known only up to the rings' symmetry
        pose = {**pose, "turn_undecided_modulo_deg": float(np.degrees(model.period))}
    counts = {k: int(np.sum(methods == k)) for k in ("marker", "tracked", "nominal-gantry")}
    used = [k for k in ("marker", "tracked", "nominal-gantry") if counts[k]]
    labelling = "+".join(used) if used else "none"
    notes = {
        "method": "line-integral; background = opening by a line along the projected phantom axis; connected components; "
                  "pose-free start (oriented model x 2-D similarity votes) or prediction from the neighbouring views; "
                  "Hungarian + robust DLT alignment; symmetry by the marker / neighbours / nominal; windowed centroid "
                  "with annulus-median background",
        # (the default centroid mode is not written: its files are as they were)
        "settings": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(s).items()
                     if not (k == "centres" and v == "centroid") and not (k in ("lag", "scatter") and v == "off")},
        "view_rule": model.rule.describe() if model.rule is not None else "",
        "labelling_per_view": {**counts, "failed": int(N - sum(counts.values()))},
        "start_per_view": {"pose-free": int(np.sum(starts == "pose-free")), "predicted": int(np.sum(starts == "predicted"))},
        "tracking_started_at_view": best,
        "views_marker_fallback": [int(i) for i in np.flatnonzero(methods != "marker") if methods[i]] if model.has_marker else [],
        "views_labels_disagree": [int(i) for i in disagree],
        "views_not_ok": reasons,
        "rejections": rejects,
        "unlabelled_blobs_per_view_max": int(extra.max()) if N else 0,
        "phantom_has_marker": model.has_marker,
        "phantom_symmetries": {"alignment_set": len(model.sym_align), "all_bbs": len(model.sym_full)},
        "phantom_pose": pose,
        "labelling_ambiguity": ambiguity,
        "views_labels_undecided": undecided,
        "warnings": warnings,
        **notes_extra,
    }
    return BBDetections(uv, sig, status, model.labels.copy(), view_ok, labelling, notes, view_matrix=mats, pose=pose)


#: A view's labels are decided by the marker when a marker-labelled view lies this close (deg of
#: nominal gantry, or the next view of a sparser scan): tracking carries labels that far without a
#: slip (a 30 deg step is the rings' symmetry, and the prediction moves the matrix by the measured
#: rotation).
DECIDED_WITHIN_DEG = 30.0
#: More than this share of the usable views with labels the marker did not decide gives a warning.
UNDECIDED_WARN_FRACTION = 0.05


def _undecided_labels(results: list, model: PhantomModel, g: np.ndarray, methods: np.ndarray) -> tuple[list, list]:
    """The usable views whose labels no marker decided (a phantom with a marker: no marker-labelled
    view within :data:`DECIDED_WITHIN_DEG`), and the warning when they are more than
    :data:`UNDECIDED_WARN_FRACTION` of the usable views: (views, [warning line] or [])."""
    usable = [i for i, r in enumerate(results) if r is not None and r.usable]
    if not model.has_marker or not usable:
        return [], []
    marker = np.array([i for i in usable if methods[i] == "marker"], int)
    step = float(np.median(np.abs(np.diff(g)))) if len(g) > 1 else 0.0
    reach = max(np.radians(DECIDED_WITHIN_DEG), 1.01 * step)  # a sparse scan: the next view
    out = []
    for i in usable:
        if methods[i] == "marker":
            continue
        if marker.size == 0 or np.min(np.abs(wrap_angle(g[marker] - g[i]))) > reach:
            out.append(int(i))
    if len(out) <= UNDECIDED_WARN_FRACTION * len(usable):
        return out, []
    why: dict[str, int] = {}
    for i in out:
        for k, v in results[i].rejects.items():
            if k.startswith("marker"):
                k = k.split(" (")[0]
                why[k] = why.get(k, 0) + v
    reason = max(why, key=why.get) if why else "marker not used"
    line = (f"labels of {len(out)} of {len(usable)} usable views were not decided by the marker "
            f"({reason}; no marker-labelled view within {DECIDED_WITHIN_DEG:g} deg): they follow "
            f"{'the neighbouring views' if marker.size else 'the nominal gantry angle'} and may be a symmetry "
            f"step off; views {view_ranges(out)}")
    return out, [line]


def _reported_as(model: PhantomModel) -> str:
    """How labels and the pose are given when the layout leaves a symmetry (``model.ambiguity``)."""
    parts = []
    if any(sy.flips_axis for sy in model.sym_full if not sy.is_identity):
        parts.append("the phantom's +y end along the rotation axis (the sense of the nominal gantry angles)")
    if any(not sy.flips_axis for sy in model.sym_full if not sy.is_identity):
        parts.append("the turn nearest the phantom file's pose")
    return "labels and pose with " + " and ".join(parts)


def _edge_on_note(status: np.ndarray, model: PhantomModel, nominal: Orbit, i: int) -> str:
    """"; ring R edge-on at gantry G deg (...)" when most of a ring's BBs are merged in view ``i``
    and the other ring's were found (the phantom's tilt cancels the cone angle there), else ""."""
    rings = model.rule.rings if model.rule is not None else ()
    out = []
    for rg in rings:
        sel = model.labels[:, 0] == rg
        # the other ring was seen (its BBs found): not an alignment to noise whose prediction merges
        seen = int(np.sum(status[~sel & (model.labels[:, 0] >= 0)] == BB_FOUND))
        if np.sum(status[sel] == BB_MERGED) >= 0.5 * np.sum(sel) and seen >= 6:
            out.append(int(rg))
    if not out:
        return ""
    gdeg = float(np.degrees(nominal.param("gantry")[i])) % 360.0
    return (f"; ring {', '.join(map(str, out))} edge-on at gantry {gdeg:.1f} deg (its near and far BBs merge: "
            "the phantom's tilt cancels the cone angle there)")

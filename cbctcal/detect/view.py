"""One view through all the stages: :func:`detect_view` and its :class:`ViewResult` (docs/DETECT.md)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..camera.rule import off_one_plane
from ..camera.dlt import dlt_matrix
from ..geometry import Orbit, project_points
from ..measured import BB_FOUND, BB_MERGED, BB_MISSING, BB_OUTSIDE, BB_REJECTED
from .align import refine_alignment, resolve_symmetry
from .candidates import find_candidates
from .centres import measure_centres, predict_status
from .consistency import check_consistency
from .matrices import axis_angle, handedness, radii_from_P, shadow_integral, shadow_radii
from .model import PhantomModel
from .settings import DetectError, DetectSettings
from .start import PoseGrid, pose_free_start, pose_grid


@dataclass
class ViewResult:
    uv: np.ndarray
    sigma: np.ndarray
    status: np.ndarray
    labelling: str  # "marker", "tracked", "nominal-gantry" or "" (failed)
    reason: str  # why the view is not usable ("" when it is)
    rejects: dict
    extra_blobs: int
    P: np.ndarray | None  # fitted 3x4 (world of the phantom file -> pixel), None when alignment failed
    start: str = ""  # "predicted" or "pose-free"
    n_candidates: int = 0

    @property
    def score(self) -> float:
        return float(np.sum(self.status == BB_FOUND)) if self.P is not None else -1.0

    @property
    def usable(self) -> bool:
        """The view aligned and nothing makes it unusable (``reason`` empty)."""
        return self.P is not None and not self.reason


def detect_view(L: np.ndarray, view: Orbit, model: PhantomModel, settings: DetectSettings | None = None, *,
                i0: float | None = None, predicted: np.ndarray | None = None, grid: PoseGrid | None = None,
                pose_free: bool = True, defects: np.ndarray | None = None) -> ViewResult:
    """Detect, label and localise the BBs of one projection ``L`` (line integrals, rows x cols).

    ``view`` is the nominal geometry of this view (a one-view :class:`Orbit`): only its rough
    magnification and panel are used, never the phantom's pose. ``predicted`` is a 3x4 matrix
    predicted from neighbouring views (it starts the alignment; labels follow it); without one, or
    when it does not match, the pose-free start runs (``pose_free``). ``i0`` (photons) gives
    Poisson variances, else the noise is measured.

    Parameters
    ----------
    L : (rows, cols) ndarray
        Line integrals of the projection.
    view : Orbit
        The view's nominal geometry (one view).
    model : PhantomModel
        The phantom (:meth:`PhantomModel.from_phantom`).
    settings : DetectSettings, optional
        The thresholds (default :class:`DetectSettings`).
    i0 : float, optional
        Unattenuated photons per pixel, for Poisson uncertainties.
    predicted : (3, 4) ndarray, optional
        The neighbouring views' prediction of this view's matrix.
    grid : PoseGrid, optional
        The pose-free start's grid (default :func:`pose_grid` of ``view``; a scan passes one).
    pose_free : bool, optional
        Run the pose-free start when there is no prediction or it does not match (default True).
    defects : (rows, cols) bool ndarray, optional
        The panel's defective pixels (True; ``L`` holds interpolated values there): candidates are
        found on ``L`` as it is, the centres give them zero weight (:func:`measure_centres`).
        None (or no pixel True): no defects.

    Returns
    -------
    ViewResult
        The BBs' centres (px), uncertainties (px) and status, the labelling, the fitted matrix
        (None when the view did not align) and why the view is not usable ("" when it is).

    Raises
    ------
    DetectError
        ``L`` of another shape than the view's detector.
    """
    s = settings or DetectSettings()
    det = view.detector
    shape = det.shape
    M = len(model.world)
    uv = np.full((M, 2), np.nan)
    sig = np.full(M, np.nan)
    status = np.full(M, BB_MISSING, int)
    rejects: dict[str, int] = {}
    if L.shape != shape:
        raise DetectError(f"projection shape {L.shape} does not match the detector {shape}")
    if defects is not None and (defects.shape != shape or not defects.any()):
        if defects.shape != shape:
            raise DetectError(f"defect map shape {defects.shape} does not match the detector {shape}")
        defects = None

    def fail(reason, P=None, extra=0, start=""):
        return ViewResult(uv, sig, status, "", reason, rejects, extra, P, start)

    if not np.all(np.isfinite(L)):
        return fail("non-finite pixels")
    if np.ptp(L) == 0:
        return fail("blank frame")
    nominal_radii = shadow_radii(view, model.world, model.diameters)
    nominal_uv = view.project(model.world)[0]
    peak = model.phantom.bb_mu * float(np.min(model.diameters))
    grid = grid or pose_grid(view, model, s)

    axis_dir = model.phantom.pose.apply_dir(np.array([0.0, 1.0, 0.0]))

    def local_axis_angles(P):
        a = project_points(P, model.world - 10 * axis_dir)
        b = project_points(P, model.world + 10 * axis_dir)
        return np.arctan2(b[:, 0] - a[:, 0], b[:, 1] - a[:, 1])

    # ---- stages 1-3: candidates and alignment, from the prediction or pose-free --------------
    al, cands, start, why, extra = _align(L, view, model, s, grid, predicted, pose_free, nominal_radii)
    if al is None:
        return fail(why, extra=extra, start=start)
    P = al.P
    radii = radii_from_P(P, model.world, model.diameters)
    # ---- stage 4: symmetry --------------------------------------------------------------------
    P, labelling = resolve_symmetry(model, P, cands, L, radii, s, shape, predicted=predicted,
                                    nominal_uv=nominal_uv, rejects=rejects)
    # ---- stages 5-7 (again when the measured centres move the prediction: blob centroids of
    # merged shadows bias the alignment's matrix, the measured centres do not) -------------------
    i0_var = (1.0 / i0) if i0 is not None else None
    previous = None
    for attempt in range(3):
        status[:] = BB_MISSING
        uv[:], sig[:] = np.nan, np.nan
        pred = project_points(P, model.world)
        on, merged, dd = predict_status(pred, radii, shape, s)
        status[~on] = BB_OUTSIDE
        status[merged] = BB_MERGED
        meas = measure_centres(cands.T, L, pred, radii, on, merged, dd, s, i0_var, previous,
                               local=(local_axis_angles(P), cands.axis_angle, cands.length),
                               expected=shadow_integral(model.phantom.bb_mu, model.diameters, radii),
                               defects=defects)
        previous = (meas, pred)
        if not any(m.ok for m in meas.values()):
            return fail("no BBs measurable", P, len(cands.uv), start)
        rej_pass: dict[str, int] = {}
        good = check_consistency(model, meas, radii, peak, s, status, rej_pass)
        for j in good:
            uv[j] = meas[j].uv
            sig[j] = meas[j].sigma
            status[j] = BB_FOUND
        if len(good) >= 6 and off_one_plane(model.world[good]):
            P_new = dlt_matrix(uv[good], model.world[good])
            moved = float(np.max(np.linalg.norm(project_points(P_new, model.world[on]) - pred[on], axis=1), initial=0.0))
            P = P_new
            if attempt < 2:
                radii_new = radii_from_P(P, model.world, model.diameters)
                on2, merged2, _ = predict_status(project_points(P, model.world), radii_new, shape, s)
                # again if the prediction moved, or if it changes what is on the panel or merged
                if moved > 0.3 or not (np.array_equal(on2, on) and np.array_equal(merged2, merged)):
                    radii = radii_new
                    continue
        break
    for k, v in rej_pass.items():
        rejects[k] = rejects.get(k, 0) + v
    why = _not_a_camera(P, view, model.world[good], uv[good], sig[good]) if len(good) >= 6 else ""
    if why:
        # a DLT bends to fit a few wrong labels; a real panel's camera has no skew, square pixels
        # and a focal length near the nominal SDD / pitch: these labels are not to be trusted
        status[good] = BB_REJECTED
        uv[good], sig[good] = np.nan, np.nan
        rejects["view's fit is not a physical camera"] = rejects.get("view's fit is not a physical camera", 0) + len(good)
        return fail(f"the fitted projection is not a physical camera ({why}): labels not trusted", None,
                    len(cands.uv), start)
    reason = model.rule.why_not(status == BB_FOUND, model.labels) if model.rule is not None else ""
    extra = max(0, len(cands.uv) - len(good))
    return ViewResult(uv, sig, status, labelling, reason, rejects, extra, P, start, len(cands.uv))


def _align(L: np.ndarray, view: Orbit, model: PhantomModel, s: DetectSettings, grid: PoseGrid,
           predicted: np.ndarray | None, pose_free: bool, nominal_radii: np.ndarray):
    """Stages 1-3 of :func:`detect_view`: candidates and alignment, from the prediction when it
    matches, else pose-free (``pose_free``). Returns (alignment or None, candidates, start, why it
    failed, blobs found when it failed)."""
    shape = view.detector.shape
    axis_dir = model.phantom.pose.apply_dir(np.array([0.0, 1.0, 0.0]))

    def axis_angle_of(P):
        return axis_angle(P, model.phantom.pose.apply(model.centre[None])[0], axis_dir)

    # an achiral phantom (cho24 is: a mirror plane through its axis and the marker) fits a mirrored
    # camera exactly with mirrored labels; only the nominal camera's handedness is physical
    hand0 = handedness(view.matrices()[0], model.world)

    def proper(a):
        return handedness(a.P, model.world) == hand0

    al, cands, start = None, None, ""
    if predicted is not None and np.all(np.isfinite(predicted)):
        radii = radii_from_P(predicted, model.world, model.diameters)
        cands = find_candidates(L, model, radii, s, axis_angle_of(predicted))
        al = refine_alignment(model, cands.uv, P=predicted, gate0=2 * s.gate, settings=s,
                              shift_search=float(np.clip(0.15 * grid.radius, 10.0, 60.0)), radii=radii)
        on_p, merged_p, _ = predict_status(project_points(predicted, model.world[model.align]), radii[model.align], shape, s)
        n_exp = int(np.sum(on_p & ~merged_p))
        if al is not None and (al.n < max(7, 0.6 * n_exp) or not proper(al)):
            al = None
        start = "predicted"
    if al is None:
        if not pose_free:
            return None, None, "predicted", "the prediction from the neighbouring views does not match", 0
        first = find_candidates(L, model, nominal_radii, s, None)
        if len(first.uv) < 4:
            return None, None, "pose-free", "no BBs found", len(first.uv)
        best = None
        for score, q in pose_free_start(first, grid, shape, s):
            a = refine_alignment(model, first.uv, pred_uv=q, gate0=grid.gate, settings=s)
            if a is not None and proper(a) and (best is None or (a.n, -a.rms) > (best.n, -best.rms)):
                best = a
            if best is not None and best.n >= 0.9 * min(len(model.align), len(first.uv)) and best.rms < 0.5:
                break
        if best is None:
            return None, None, "pose-free", "too few shadows match the phantom model in any pose", len(first.uv)
        al, start = best, "pose-free"
        radii = radii_from_P(al.P, model.world, model.diameters)
        cands = find_candidates(L, model, radii, s, axis_angle_of(al.P))
        al2 = refine_alignment(model, cands.uv, P=al.P, gate0=s.gate, settings=s, radii=radii)
        if al2 is not None and proper(al2):
            al = al2
    return al, cands, start, "", 0


def _not_a_camera(P: np.ndarray, view: Orbit, X: np.ndarray, uv: np.ndarray, sig: np.ndarray,
                  sdd_range: tuple[float, float] = (0.6, 1.6)) -> str:
    """"" when the found BBs (world ``X``, centres ``uv`` px, ``sig``) fit a camera of the
    9-parameter model (no skew, the panel's pixels) as well as they fit the DLT ``P``, with an SDD
    near the nominal's; else what is wrong. A DLT has two more degrees of freedom than a panel and
    bends them to fit a few wrong labels; the physical model cannot."""
    from ..camera.refine import refine_view
    from ..geometry import GeometryError
    from ..camera.decompose import params_from_general_matrix_mm

    if P is None or not np.all(np.isfinite(P)):
        return "no matrix"
    det = view.detector
    try:
        p0 = params_from_general_matrix_mm(det.index_to_mm @ P)[0]
    except (GeometryError, np.linalg.LinAlgError) as e:
        return str(e).split(": ", 1)[-1]
    sdd0 = float(view.param("sdd")[0])
    if not sdd_range[0] <= p0[1] / sdd0 <= sdd_range[1]:
        return f"source-detector distance {p0[1] / sdd0:.2f} x the nominal"
    try:
        p, _, _, _, ok = refine_view(p0, uv, np.maximum(sig, 1e-3), X, det, robust=False, max_nfev=100,
                                     statistics=False)
        res = Orbit(p[None], det).project(X)[0] - uv
    except (GeometryError, ValueError, np.linalg.LinAlgError):
        return "the 9-parameter fit failed"
    rms = float(np.sqrt(np.mean(np.sum(res ** 2, 1))))
    rms_dlt = float(np.sqrt(np.mean(np.sum((project_points(P, X) - uv) ** 2, 1))))
    if not ok or rms > max(0.3, 4.0 * rms_dlt):
        return f"a panel's camera leaves {rms:.2f} px RMS where the DLT leaves {rms_dlt:.2f}"
    return ""

"""``cbctcal report``: one self-contained HTML page (PNG figures embedded) plus the PNG files.

What it shows, from whatever inputs it is given (only the flexmap is required):

* the flexmap against gantry angle: source and detector positions in the view's own frame
  (u lateral, v axial, w along the beam), the detector rotations eta / theta / phi, the piercing
  point and SID / SDD, each as the deviation from the nominal orbit after the rigid alignment that
  takes out the phantom's placement; flagged views marked;
* per-view BB residuals and flags;
* with ``baseline``: the drift check of :mod:`cbctcal.compare` (reprojection shift and drift per
  gantry angle against the tolerances);
* with ``volume``: slices through the wire and through each BB ring, the phantom's model BB
  positions overlaid;
* with ``qa`` (the JSON of ``cbctcal qa``): its measurements and, if present, the wire MTF;
* the pass / fail table of every check and the provenance of every input (path, size, SHA-256,
  schema, creation time, the command that made it).

matplotlib draws the figures, each on its own Agg canvas (pyplot and its global backend are not used).
"""

from __future__ import annotations

import base64
import datetime as _dt
import html
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from . import __version__
from .calibrate_checks import calibration_checks
from .geometry import project_points
from .checks import Check
from .errors import CbctcalError
from .figures import Figure, png_bytes, subplots
from .io import ScanInfo
from .measured import BB_FOUND, BB_MERGED, BB_MISSING, BB_OUTSIDE, BB_REJECTED
from .results import Result




class ReportError(CbctcalError):
    """An input the report cannot use."""


@dataclass
class ReportData:
    """What :func:`build_report` gathered for :func:`render_html`: figures (:class:`Figure`), checks
    (:class:`cbctcal.checks.Check`), the provenance of each input, ``(label, value)`` facts and tables."""

    figures: list = field(default_factory=list)
    checks: list = field(default_factory=list)  # Check: every step's part of the verdict
    provenance: list = field(default_factory=list)  # dicts per input
    facts: list = field(default_factory=list)  # (label, value) rows
    tables: list = field(default_factory=list)  # dicts: title, header, rows, caption (e.g. the detection summary)


def _file_info(path: str | Path, role: str, provenance: dict | None = None, hash_limit: int = 512 << 20) -> dict:
    from .io.common import sha256_file

    p = Path(path)
    d = {"role": role, "path": str(p)}
    try:
        st = p.stat()
        d["size_bytes"] = st.st_size
        d["modified"] = _dt.datetime.fromtimestamp(st.st_mtime, _dt.timezone.utc).isoformat(timespec="seconds")
        if st.st_size <= hash_limit:
            d["sha256"] = sha256_file(p)
    except OSError:
        d["note"] = "not readable now"
    for k in ("schema", "schema_version", "created", "creator", "command", "method", "bbs_file", "scan_file"):
        if provenance and provenance.get(k) not in (None, ""):
            d[k] = provenance[k]
    return d


# --------------------------------------------------------------------------------------------
# Figures
# --------------------------------------------------------------------------------------------

def flexmap_figures(fm) -> tuple[list[Figure], dict]:
    """The flexmap's figures: the deviation of the calibrated orbit from the nominal one against
    gantry angle (after the rigid alignment that takes out the phantom's placement), and the per-view
    residuals and flags.

    Parameters
    ----------
    fm : FlexmapFile
        The flexmap, read (:func:`cbctcal.io.read_flexmap`).

    Returns
    -------
    figures : list of Figure
        ``flexmap`` and ``residuals``.
    facts : dict
        Views, flagged views, the residual RMS of the good views (px), flag counts, mean SID and SDD (mm).
    """
    from .calib.common import BAD_FLAGS, flag_words
    from .calib.orbit import align_rigid, fov_grid, phys_difference, physical_local
    from .geometry import transform_orbit
    from .rotations import rotation_angle_deg

    nom = fm.nominal
    g = np.degrees(np.unwrap(nom.param("gantry")))
    bad = (fm.flags & BAD_FLAGS) != 0
    good = ~bad
    grid = fov_grid(nom)
    q, t, _ = align_rigid(fm.orbit, nom, grid, good if good.sum() >= 2 else None)
    al = transform_orbit(fm.orbit, q, t)
    dev = phys_difference(physical_local(al, nom), physical_local(nom, nom))
    pp = al.piercing_points() - nom.piercing_points()
    sid, sdd = al.param("sid"), al.param("sdd")
    panels = [
        ("source position", [("u (lateral)", dev[:, 0]), ("v (axial)", dev[:, 1]), ("w (along beam)", dev[:, 2])], "mm"),
        ("detector centre", [("u (lateral)", dev[:, 3]), ("v (axial)", dev[:, 4]), ("w (along beam)", dev[:, 5])], "mm"),
        ("detector rotations", [("eta (in-plane)", np.degrees(dev[:, 6])), ("theta (tilt about u)", np.degrees(dev[:, 7])),
                                ("phi (tilt about v)", np.degrees(dev[:, 8]))], "deg"),
        ("piercing point", [("u0", pp[:, 0]), ("v0", pp[:, 1])], "px"),
        ("SID and SDD", [("SID - mean", sid - sid.mean()), ("SDD - mean", sdd - sdd.mean())], "mm"),
        ("source azimuth", [("gantry angle - nominal", np.degrees(dev[:, 9]))], "deg"),
    ]
    fig, axes = subplots(2, 3, figsize=(13, 6.5), sharex=True)
    fig.subplots_adjust(left=0.06, right=0.99, bottom=0.08, top=0.9, wspace=0.25, hspace=0.2)
    for ax, (title, series, unit) in zip(axes.ravel(), panels):
        for lab, y in series:
            ax.plot(g, y, ".-", ms=3, lw=0.8, label=lab)
        if bad.any():
            for _, y in series:
                ax.plot(g[bad], y[bad], "x", color="red", ms=6)
        ax.set_title(title, fontsize=10)
        ax.set_ylabel(unit)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper right")
    for ax in axes[-1]:
        ax.set_xlabel("nominal gantry angle (deg)")
    fig.suptitle(f"flexmap ({fm.method}): deviation from the nominal orbit", fontsize=11)
    f1 = Figure("flexmap", "Flexmap against gantry angle",
                "Deviation of the calibrated orbit from the nominal one, after the rigid alignment that takes out the "
                "phantom's placement (rotation {:.3f} deg, translation {} mm). Positions in each view's own frame; "
                "SID/SDD about their means. Red crosses: flagged views.".format(
                    float(rotation_angle_deg(q)),
                    ", ".join(f"{x:.2f}" for x in t)), png_bytes(fig))
    # residuals and flags
    fig, (a1, a2) = subplots(2, 1, figsize=(13, 5), sharex=True, gridspec_kw={"height_ratios": [2, 1]})
    fig.subplots_adjust(left=0.16, right=0.99, bottom=0.1, top=0.97, hspace=0.08)
    a1.plot(g, fm.rms_px, ".-", ms=3, lw=0.8, label="RMS")
    a1.plot(g, fm.max_px, ".", ms=3, label="max")
    a1.set_ylabel("BB residual (px)")
    a1.grid(alpha=0.3)
    a1.legend(fontsize=8, loc="upper right")
    bits = sorted(fm.flag_names)
    for row, b in enumerate(bits):
        on = (fm.flags & b) != 0
        a2.plot(g[on], np.full(on.sum(), row), "s", ms=3, color="red" if b & BAD_FLAGS else "orange")
    a2.set_yticks(range(len(bits)))
    a2.set_yticklabels([fm.flag_names[b] for b in bits], fontsize=7)
    a2.set_ylim(-0.5, len(bits) - 0.5)
    a2.set_xlabel("nominal gantry angle (deg)")
    a2.grid(alpha=0.3)
    counts = {}
    for b in fm.flags:
        for w in flag_words(int(b)):
            counts[w] = counts.get(w, 0) + 1
    f2 = Figure("residuals", "Per-view residuals and flags",
                "BB reprojection residual of each view's fit; below, which flags each view carries "
                "(red: the view's geometry is not a good measurement).", png_bytes(fig))
    facts = {"views": len(fm.orbit), "views_flagged_bad": int(bad.sum()),
             "residual_rms_px (good views)": float(np.sqrt(np.nanmean(fm.rms_px[good] ** 2))) if good.any() else None,
             "flag_counts": counts, "mean_sid_mm": float(sid.mean()), "mean_sdd_mm": float(sdd.mean())}
    return [f1, f2], facts


def compare_figure(c) -> Figure:
    """The drift figure: reprojection shift at the isocentre and the smoothed drift of the gating
    quantities against gantry angle, with compare's tolerances.

    Parameters
    ----------
    c : Comparison
        The comparison (:func:`cbctcal.compare.compare_flexmap_files`).

    Returns
    -------
    Figure
    """
    s = c.summary
    fig, (a1, a2, a3) = subplots(3, 1, figsize=(13, 7.5), sharex=True)
    fig.subplots_adjust(left=0.08, right=0.99, bottom=0.07, top=0.94, hspace=0.1)
    tol_mm, tol_deg = s.tolerances["mm"], s.tolerances["deg"]
    a1.plot(c.gantry_deg, c.shift_mm, ".-", ms=3, lw=0.8)
    a1.axhline(tol_mm, color="red", ls="--", lw=1, label=f"tolerance {tol_mm:g} mm")
    a1.set_ylabel("reprojection shift\nat isocentre (mm)")
    a1.legend(fontsize=8, loc="upper right")
    for ax, names, unit, tol in ((a2, ("source_u", "source_v", "detector_u", "detector_v"), "mm", tol_mm),
                                 (a3, ("eta", "theta", "phi"), "deg", tol_deg)):
        for n in names:
            ax.plot(c.gantry_deg, c.smoothed[n], "-", lw=1, label=n)
        ax.axhline(tol, color="red", ls="--", lw=1)
        ax.axhline(-tol, color="red", ls="--", lw=1)
        ax.set_ylabel(f"drift ({unit})")
        ax.legend(fontsize=7, ncol=4, loc="upper right")
    for ax in (a1, a2, a3):
        ax.grid(alpha=0.3)
    a3.set_xlabel("nominal gantry angle (deg)")
    fig.suptitle(f"drift against the baseline: {s.verdict.upper()}", fontsize=11)
    return Figure("drift", "Drift against the baseline",
                  f"Tonight against {(s.baseline or {}).get('file', 'the baseline')}: reprojection shift of held-out "
                  f"points at the isocentre and drift (moving average over {s.smoothing_deg:g} deg) of the quantities "
                  "that decide the verdict; dashed: tolerances.", png_bytes(fig))


def volume_figures(vf, phantom) -> list[Figure]:
    """Axial slices (constant y) through the wire's middle and through each BB ring, BBs overlaid.

    Parameters
    ----------
    vf : VolumeFile
        The volume, read (:func:`cbctcal.io.read_volume`).
    phantom : Phantom or None
        The phantom whose BBs and wire are overlaid (None: the central slice, nothing overlaid).

    Returns
    -------
    list of Figure
        One figure (``slices``), a panel per slice.
    """
    data, sp, org = vf.data, np.asarray(vf.spacing, float), np.asarray(vf.origin, float)
    ny = data.shape[1]
    ys = org[1] + sp[1] * np.arange(ny)
    extent = [org[0] - sp[0] / 2, org[0] + sp[0] * (data.shape[2] - 0.5),
              org[2] + sp[2] * (data.shape[0] - 0.5), org[2] - sp[2] / 2]
    targets = []
    bbs = phantom.world_bbs() if phantom is not None else np.zeros((0, 3))
    if phantom is not None and phantom.wires:
        w = phantom.wires[0]
        ring = bbs[phantom.bb_labels[:, 0] >= 0, 1] if len(bbs) else np.zeros(0)
        mid = float(np.mean([ring.min(), ring.max()])) if ring.size else float(w.center[1])
        cands = mid + np.array([0.0, 10.0, -10.0, 20.0, -20.0])
        clear = [np.min(np.abs(bbs[:, 1] - y)) if len(bbs) else np.inf for y in cands]
        y_w = float(cands[int(np.argmax(np.array(clear) >= 6.0))]) if max(clear) >= 6.0 else mid
        targets.append(("wire", f"through the wire (y = {y_w:.1f} mm)", y_w))
    if len(bbs):
        ring_y = np.unique(np.round(bbs[phantom.bb_labels[:, 0] >= 0, 1], 3)) if phantom is not None else []
        for k, y in enumerate(ring_y):
            targets.append((f"ring{k}", f"through BB ring {k} (y = {y:.1f} mm)", float(y)))
    if not targets:
        targets.append(("centre", "central slice", float(ys[ny // 2])))
    out = []
    ok = [(n, t, y) for n, t, y in targets if ys[0] - sp[1] / 2 <= y <= ys[-1] + sp[1] / 2]
    if not ok:
        ok = [("centre", "central slice (the phantom lies outside the volume)", float(ys[ny // 2]))]
    fig, axes = subplots(1, len(ok), figsize=(5.0 * len(ok), 4.6), squeeze=False, layout="constrained")
    for ax, (name, title, y) in zip(axes[0], ok):
        j = int(np.clip(np.rint((y - org[1]) / sp[1]), 0, ny - 1))
        im = ax.imshow(data[:, j, :], extent=extent, cmap="gray", origin="upper")
        near = np.abs(bbs[:, 1] - ys[j]) <= max(2.0, sp[1]) if len(bbs) else np.zeros(0, bool)
        if near.any():
            ax.plot(bbs[near, 0], bbs[near, 2], "o", mfc="none", mec="tab:red", ms=9, mew=0.8)
        if name == "wire" and phantom is not None and phantom.wires:
            ax.plot(phantom.wires[0].center[0], phantom.wires[0].center[2], "+", color="tab:cyan", ms=12)
        ax.set_title(f"{title}\nslice j = {j}", fontsize=9)
        ax.set_xlabel("x (mm)")
        ax.set_ylabel("z (mm)")
        fig.colorbar(im, ax=ax, fraction=0.046, label="1/mm")
    out.append(Figure("slices", "Slices through the wire and the BB rings",
                      f"Axial slices of {vf.provenance.get('command', 'the reconstruction')!s} (geometry: "
                      f"{vf.geometry_source}); red circles: the phantom's model BB centres, cyan cross: the wire.",
                      png_bytes(fig)))
    return out


def qa_figure(qa) -> Figure | None:
    """The wire's MTF of a qa file read back (:func:`cbctcal.qa.read_report`), if it has one.

    Parameters
    ----------
    qa : QAFile
        The qa file read back.

    Returns
    -------
    Figure or None
        None when the file has no MTF.
    """
    f, m = qa.mtf_freq_lp_mm, qa.mtf
    if not f or not m:
        return None
    fig, ax = subplots(figsize=(6, 3.6), layout="constrained")
    fv = np.array([np.nan if x is None else x for x in f], float)
    mv = np.array([np.nan if x is None else x for x in m], float)
    ax.plot(fv, mv, "-")
    ax.axhline(0.5, color="gray", lw=0.6, ls=":")
    ax.axhline(0.1, color="gray", lw=0.6, ls=":")
    ax.set_xlabel("spatial frequency (lp/mm)")
    ax.set_ylabel("MTF")
    ax.set_ylim(0, 1.05)
    ax.grid(alpha=0.3)
    return Figure("mtf", "Wire MTF", "Modulation transfer function of the wire (from cbctcal qa).", png_bytes(fig))


# --------------------------------------------------------------------------------------------
# Detection (a cbctcal-bbs file): what detect found, drawn over the projections
# --------------------------------------------------------------------------------------------

#: How each BB status is drawn: code -> (legend text, colour, marker). A found BB sits at its
#: measured centre; every other one where the view's fitted projection puts it.
STATUS_STYLE = {
    BB_FOUND: ("found", "#00d000", "o"),
    BB_MERGED: ("merged (dropped)", "#ff9900", "s"),
    BB_REJECTED: ("rejected", "#ff1a1a", "X"),
    BB_MISSING: ("missing", "#ff33ff", "D"),
    BB_OUTSIDE: ("off the panel", "#3399ff", "v"),
}
FIT_COLOUR = "#00ffff"
#: Most projections drawn (best, worst usable, flagged ones).
MAX_DETECTION_VIEWS = 12
#: Grey window of a projection: these percentiles of its finite line integrals.
WINDOW_PERCENTILES = (0.5, 99.8)


@dataclass
class ViewProjection:
    """One view's fitted projection of the phantom.

    matrix : (3, 4) world mm -> pixel indices (u, v, 1), or None where none could be had.
    source : "detect" (the BB file's ``/bbs/view_matrix``), "dlt" (a normalised DLT fitted here to
        the found BBs, :func:`cbctcal.camera.dlt.dlt_matrix`), "nominal" (no fit: the nominal
        orbit's matrix, where detection expected the phantom) or "".
    rms_px : RMS distance of the found BBs from their fitted projection, px (NaN without a fit).
    n_found : found BBs (the residual's sample).
    """

    matrix: np.ndarray | None
    source: str
    rms_px: float
    n_found: int


def project_matrix(p: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(M, 2) pixel positions of world points (M, 3) mm under a 3x4 matrix; NaN on the source plane
    (:func:`cbctcal.geometry.project_points`).

    Parameters
    ----------
    p : numpy.ndarray
        (3, 4) world mm -> pixel indices (u, v, 1).
    points : numpy.ndarray
        (M, 3) world points, mm.

    Returns
    -------
    numpy.ndarray
        (M, 2) px.
    """
    return project_points(p, points, min_w=1e-12)


def fit_view_projections(det, points: np.ndarray, detector, nominal=None) -> list[ViewProjection]:
    """Every view's fitted projection: the BB file's matrix where it has one, else a DLT to the found
    BBs (at least 6), else the ``nominal`` orbit's matrix (not a fit: no residual), else none.

    Parameters
    ----------
    det : BBDetections
        The detections (``uv`` px, ``status``, optional ``view_matrix``).
    points : numpy.ndarray
        (M, 3) the phantom's BBs in the fixed frame, mm.
    detector : Detector
        The panel (pixel indices <-> detector mm).
    nominal : Orbit or None
        The nominal orbit, for views without a fit.

    Returns
    -------
    list of ViewProjection
        One per view.
    """
    from .camera.dlt import DLTFailure, dlt_matrix

    vm = getattr(det, "view_matrix", None)
    nominal_m = None
    out = []
    for i in range(det.status.shape[0]):
        m = (det.status[i] == BB_FOUND) & np.all(np.isfinite(det.uv[i]), axis=1)
        p, src = None, ""
        if vm is not None and np.all(np.isfinite(vm[i])):
            p, src = np.asarray(vm[i], float), "detect"
        elif m.sum() >= 6:
            xmm = det.uv[i, m] @ detector.index_to_mm[:2, :2].T + detector.index_to_mm[:2, 2]
            try:
                p, src = detector.mm_to_index @ dlt_matrix(xmm, points[m]), "dlt"
            except (DLTFailure, np.linalg.LinAlgError):
                pass
        rms = float("nan")
        if p is None and nominal is not None:
            nominal_m = nominal.matrices() if nominal_m is None else nominal_m
            p, src = nominal_m[i], "nominal"
        elif p is not None and m.any():
            with np.errstate(over="ignore", invalid="ignore"):  # absurd centres: an infinite residual, no warning
                r = project_matrix(p, points[m]) - det.uv[i, m]
                rms = float(np.sqrt(np.mean(np.sum(r ** 2, axis=1))))
        out.append(ViewProjection(p, src, rms, int(m.sum())))
    return out


def choose_views(found: np.ndarray, rms: np.ndarray, view_ok: np.ndarray,
                 limit: int = MAX_DETECTION_VIEWS) -> tuple[list[tuple[int, str, str]], list[int]]:
    """The views to draw: the best and the worst usable one, by the number of BBs found and, among
    views with as many, the fitted projection's residual; then the flagged (not usable) views,
    evenly spaced over the scan if there are more than ``limit`` allows.

    Returns ``[(view, role, why), ...]`` (best, worst, then the flagged in view order) and the
    flagged views left out.

    Parameters
    ----------
    found : numpy.ndarray
        (N,) BBs found per view.
    rms : numpy.ndarray
        (N,) residual of each view's fitted projection, px (NaN: none).
    view_ok : numpy.ndarray
        (N,) bool, the views usable for calibration.
    limit : int
        Most views drawn (:data:`MAX_DETECTION_VIEWS`).

    Returns
    -------
    chosen : list of (int, str, str)
        ``(view, role, why)``.
    left_out : list of int
        The flagged views not drawn.
    """
    found = np.asarray(found, int)
    r = np.where(np.isfinite(rms), rms, np.inf)
    usable = [int(i) for i in np.flatnonzero(view_ok)]
    chosen = []

    def res(i):
        return f"{rms[i]:.3g} px RMS" if np.isfinite(rms[i]) else "none: no fitted projection"

    if usable:
        b = min(usable, key=lambda i: (-found[i], r[i], i))
        tie = sum(found[i] == found[b] for i in usable)
        why = f"best view: the most BBs found ({found[b]}) of the {len(usable)} usable views"
        if tie > 1:
            why += f"; of the {tie} with {found[b]}, the smallest residual ({res(b)})"
        chosen.append((b, "best", why))
        rest = [i for i in usable if i != b]
        if rest:
            w = min(rest, key=lambda i: (found[i], -r[i], i))
            tie = sum(found[i] == found[w] for i in rest)
            why = f"worst usable view: the fewest BBs found ({found[w]}) of the usable views"
            if tie > 1:
                why += f"; of the {tie} with {found[w]}, the largest residual ({res(w)})"
            chosen.append((w, "worst usable", why))
    flagged = [int(i) for i in np.flatnonzero(~np.asarray(view_ok, bool))]
    room = max(0, limit - len(chosen))
    if len(flagged) > room:
        keep = sorted({flagged[k] for k in np.rint(np.linspace(0, len(flagged) - 1, room)).astype(int)}) if room else []
    else:
        keep = flagged
    chosen += [(i, "flagged", "flagged view, not usable for calibration") for i in keep]
    return chosen, [i for i in flagged if i not in keep]


def _ring_curves(phantom) -> list[tuple[np.ndarray, bool]]:
    """World polylines to draw the fitted projection of the phantom: a ring whose BBs lie on one
    circle about the phantom's axis (y in its own frame) as that circle, any other BB group (a
    helix) as a line through its BBs in index order. ``(points (K, 3), closed)``."""
    out = []
    lab = np.asarray(phantom.bb_labels, int)
    for ring in np.unique(lab[lab[:, 0] >= 0, 0]):
        sel = np.flatnonzero(lab[:, 0] == ring)
        sel = sel[np.argsort(lab[sel, 1])]
        p = np.asarray(phantom.bb_positions, float)[sel]
        rad = np.hypot(p[:, 0], p[:, 2])
        if len(sel) >= 3 and np.ptp(p[:, 1]) < 0.5 and np.ptp(rad) < 0.5:
            t = np.linspace(0, 2 * np.pi, 181)
            c = np.stack([rad.mean() * np.sin(t), np.full_like(t, p[:, 1].mean()), rad.mean() * np.cos(t)], 1)
            out.append((phantom.pose.apply(c), True))
        elif len(sel) >= 2:
            out.append((phantom.pose.apply(p), False))
    return out


def _grey_window(img: np.ndarray) -> tuple[float, float]:
    v = img[np.isfinite(img)]
    if v.size == 0:
        return 0.0, 1.0
    lo, hi = (float(x) for x in np.percentile(v, WINDOW_PERCENTILES))
    if not hi - lo > 1e-6:
        lo, hi = lo - 0.5e-3, hi + 0.5e-3
    return lo, hi


def _bb_label(ring: int, index: int) -> str:
    return f"m{index}" if ring < 0 else f"{ring},{index}"


def draw_detection_view(image: np.ndarray, uv: np.ndarray, status: np.ndarray, labels: np.ndarray, detector,
                        points: np.ndarray, proj: ViewProjection, *, phantom=None, title: str = ""):
    """Draw one projection (line integrals, (rows, cols)) with its BBs marked and labelled (ring,
    index) by status (:data:`STATUS_STYLE`) and the fitted projection of the phantom over it.

    Returns ``(figure, axes, artists)``: ``artists`` maps each status code and ``"fit"`` to the
    :class:`matplotlib.lines.Line2D` objects drawn (data coordinates = pixel indices u, v), and
    ``"window"`` to the grey window (line-integral values of black and white).

    Parameters
    ----------
    image : numpy.ndarray
        (rows, cols) the projection's line integrals.
    uv : numpy.ndarray
        (M, 2) the BBs' measured centres, px (NaN where none).
    status : numpy.ndarray
        (M,) their status codes (:mod:`cbctcal.detect`).
    labels : numpy.ndarray
        (M, 2) (ring, index) of each BB.
    detector : Detector
        The panel.
    points : numpy.ndarray
        (M, 3) the BBs in the fixed frame, mm.
    proj : ViewProjection
        The view's fitted projection.
    phantom : Phantom or None
        The phantom, for its rings' curves.
    title : str
        The figure's title.

    Returns
    -------
    figure : matplotlib.figure.Figure
        The figure.
    axes : matplotlib.axes.Axes
        Its axes.
    artists : dict
        Status code or ``"fit"`` -> list of Line2D; ``"window"`` -> (black, white).
    """
    from matplotlib import colormaps
    from matplotlib import patheffects
    from matplotlib.lines import Line2D
    from matplotlib.patches import Rectangle

    nv, nu = image.shape
    aspect = nv / nu
    import textwrap

    fig, ax = subplots(figsize=(8.6, max(3.8, 6.0 * aspect + 1.1)))
    fig.subplots_adjust(left=0.08, right=0.71, bottom=0.1, top=0.9)
    lo, hi = _grey_window(image)
    cmap = colormaps["gray"].with_extremes(bad="#600000")
    ax.imshow(np.ma.masked_invalid(image), cmap=cmap, vmin=lo, vmax=hi, interpolation="nearest")
    mu, mv = 0.06 * nu, 0.06 * nv
    ax.add_patch(Rectangle((-0.5, -0.5), nu, nv, fill=False, ec="#bbbbbb", lw=0.8, ls=":"))
    ax.set_facecolor("#303030")
    ax.set_xlabel("u (column, px)")
    ax.set_ylabel("v (row, px)")
    if title:
        ax.set_title(textwrap.fill(title, 70), fontsize=10)
    artists = {"fit": [], "window": (lo, hi), **{c: [] for c in STATUS_STYLE}}
    pred = project_matrix(proj.matrix, points) if proj.matrix is not None else np.full((len(points), 2), np.nan)
    fit_ls = ":" if proj.source == "nominal" else "--"
    if proj.matrix is not None:
        for curve, closed in _ring_curves(phantom) if phantom is not None else []:
            c = project_matrix(proj.matrix, curve)
            artists["fit"] += ax.plot(c[:, 0], c[:, 1], fit_ls if closed else ":", color=FIT_COLOUR, lw=0.8, alpha=0.8)
        artists["fit"] += ax.plot(pred[:, 0], pred[:, 1], "+", color=FIT_COLOUR, ms=6, mew=0.9, ls="none")
    # where each BB is drawn: a measured centre where there is one, else the fitted projection;
    # off the panel: at the border of the margin drawn
    pos = pred.copy()
    have = np.all(np.isfinite(uv), axis=1) & ((status == BB_FOUND) | (status == BB_REJECTED))
    pos[have] = uv[have]
    out = status == BB_OUTSIDE
    pos[out, 0] = np.clip(pos[out, 0], -0.5 - 0.8 * mu, nu - 0.5 + 0.8 * mu)
    pos[out, 1] = np.clip(pos[out, 1], -0.5 - 0.8 * mv, nv - 0.5 + 0.8 * mv)
    # zoom on the phantom (the whole panel plus the margin at most)
    box = np.array([[-0.5 - mu, -0.5 - mv], [nu - 0.5 + mu, nv - 0.5 + mv]])
    fin = pos[np.all(np.isfinite(pos), axis=1)]
    if len(fin):
        pad = 0.12 * np.ptp(fin, axis=0) + 0.04 * np.array([nu, nv]) + 4
        box = np.stack([np.maximum(box[0], fin.min(0) - pad), np.minimum(box[1], fin.max(0) + pad)])
    ax.set_xlim(box[0, 0], box[1, 0])
    ax.set_ylim(box[1, 1], box[0, 1])  # row 0 at the top
    # labels point away from their ring's projected centre (the near and the far half apart)
    centre = np.full_like(pos, np.nan)
    for ring in np.unique(labels[:, 0]):
        sel = labels[:, 0] == ring
        if ring >= 0 and np.isfinite(pos[sel]).all(axis=1).any():
            centre[sel] = np.nanmean(pos[sel], axis=0)
    stroke = [patheffects.withStroke(linewidth=1.6, foreground="black")]
    for code, (_, colour, marker) in STATUS_STYLE.items():
        sel = np.flatnonzero(status == code)
        if sel.size == 0:
            continue
        artists[code] += ax.plot(pos[sel, 0], pos[sel, 1], marker, ls="none", ms=9, mfc="none", mec=colour, mew=1.3)
        for j in sel:
            if not np.all(np.isfinite(pos[j])):
                continue
            d = pos[j] - centre[j]
            d = d / np.hypot(*d) if np.all(np.isfinite(d)) and np.hypot(*d) > 1e-9 else np.array([0.6, -0.8])
            ax.annotate(_bb_label(*labels[j]), pos[j], xytext=(7 * d[0], -7 * d[1]), textcoords="offset points",
                        fontsize=6.5, color=colour, path_effects=stroke, annotation_clip=True,
                        ha="left" if d[0] > 0.35 else "right" if d[0] < -0.35 else "center",
                        va="top" if d[1] > 0 else "bottom")
    handles = [Line2D([], [], marker=mk, ls="none", ms=8, mfc="none", mec=col, mew=1.3,
                      label=f"{name} ({int(np.sum(status == code))})")
               for code, (name, col, mk) in STATUS_STYLE.items()]
    fit_label = {"nominal": "nominal projection (no fit)", "": "fitted projection (none)"}.get(proj.source,
                                                                                             "fitted projection")
    handles.append(Line2D([], [], marker="+", ls=fit_ls, color=FIT_COLOUR, ms=7, lw=0.8, label=fit_label))
    fig.legend(handles=handles, loc="upper left", bbox_to_anchor=(0.73, 0.9), fontsize=8, title="BBs (ring, index)",
               title_fontsize=8, facecolor="#f4f4f4")
    return fig, ax, artists


def _read_projection(scan: ScanInfo, i: int) -> np.ndarray:
    from .detect import to_line_integral
    from .io import iter_projections

    for _, block in iter_projections(scan.path, chunk=1, start=i, stop=i + 1, allow_nonfinite=True):
        with np.errstate(invalid="ignore"):
            return to_line_integral(block[0], scan.kind, scan.i0)
    raise ReportError(f"{scan.path}: no projection {i}")


@dataclass
class DetectionSection:
    """The report's part on detection (:func:`detection_section`): figures, the detection table,
    facts, checks, the views drawn ``(view, role, why)`` and the flagged views left out."""

    figures: list
    table: dict  # title, header, rows, caption
    facts: list
    checks: list
    chosen: list  # (view, role, why)
    left_out: list  # flagged views not drawn


def detection_section(bf, scan: ScanInfo, *, limit: int = MAX_DETECTION_VIEWS) -> DetectionSection:
    """What detection found (a :class:`cbctcal.io.BBFile`) over the projections of its scan.

    Parameters
    ----------
    bf : BBFile
        The BB file, read (:func:`cbctcal.io.read_bbs`).
    scan : ScanInfo
        Its scan (:func:`cbctcal.io.read_scan_info`): the projections drawn are read from it.
    limit : int
        Most views drawn (:data:`MAX_DETECTION_VIEWS`).

    Returns
    -------
    DetectionSection
        Figures, the detection table, facts, checks and which views were drawn.
    """
    from .detect import summarise

    det, nom = bf.detections, bf.nominal
    points = bf.phantom.world_bbs()
    projs = fit_view_projections(det, points, nom.detector, nom)
    found = np.sum(det.status == BB_FOUND, axis=1)
    rms = np.array([p.rms_px for p in projs])
    chosen, left_out = choose_views(found, rms, det.view_ok, limit)
    reasons = det.notes.get("views_not_ok", {}) or {}
    gantry = np.degrees(nom.param("gantry"))
    width = len(str(max(0, len(nom) - 1)))
    src_text = {"detect": "the view's matrix fitted by detect", "dlt": "a normalised DLT fitted here to the found BBs",
                "nominal": "none (fewer than 6 BBs found and no fitted matrix in the BB file); drawn instead: the "
                           "nominal geometry's projection, where detection expected the phantom",
                "": "none (fewer than 6 BBs found and no fitted matrix in the BB file)"}
    figs = []
    for i, role, why in chosen:
        img = _read_projection(scan, i)
        p = projs[i]
        title = f"view {i} (gantry {gantry[i] % 360:.1f} deg): {role}"
        if not det.view_ok[i]:
            title += " - " + reasons.get(str(i), "no reason recorded")
        fig, _, art = draw_detection_view(img, det.uv[i], det.status[i], det.labels, nom.detector, points, p,
                                          phantom=bf.phantom, title=title)
        counts = ", ".join(f"{int(np.sum(det.status[i] == c))} {STATUS_STYLE[c][0]}" for c in STATUS_STYLE)
        cap = f"{why[0].upper()}{why[1:]}"
        if not det.view_ok[i]:
            cap += f": {reasons.get(str(i), 'no reason recorded')}"
        cap += f". BBs: {counts} (of {det.status.shape[1]}). Fitted projection: {src_text[p.source]}"
        if p.source in ("detect", "dlt"):
            cap += (f", residual {p.rms_px:.3g} px RMS over the {p.n_found} found BBs" if p.n_found else "")
        cap += "."
        lo, hi = art["window"]
        cap += (f" Grey: line integrals -ln(I/I0) from {lo:.3g} (black) to {hi:.3g} (white), the "
                f"{WINDOW_PERCENTILES[0]:g}-{WINDOW_PERCENTILES[1]:g} percentiles; dark red: non-finite pixels. "
                "Found BBs at their measured centres, the others where the fitted projection puts them; "
                "off-panel ones at the edge of the margin.")
        figs.append(Figure(f"detect_view{i:0{width}d}", f"Detection: {title}", cap, png_bytes(fig)))
    s = summarise(det)
    n = s.views
    rows = [("views usable", f"{s.views_ok} of {n}")]
    total = det.status.size
    for c in STATUS_STYLE:
        k = int(np.sum(det.status == c))
        rows.append((f"BBs {STATUS_STYLE[c][0]}", f"{k} ({100.0 * k / total:.1f} % of {total} BB-views)" if total else "0"))
    for k, v in (s.rejections or {}).items():
        rows.append((f"rejected or fallback: {k}", str(v)))
    by_reason: dict[str, list[int]] = {}
    for k, v in reasons.items():
        by_reason.setdefault(str(v), []).append(int(k))
    for why, views in sorted(by_reason.items(), key=lambda kv: -len(kv[1])):
        shown = ", ".join(str(v) for v in sorted(views)[:12]) + (", ..." if len(views) > 12 else "")
        rows.append((f"not usable: {why}", f"{len(views)} view{'s' if len(views) > 1 else ''} ({shown})"))
    drawn = ", ".join(f"{i} ({role})" for i, role, _ in chosen)
    caption = f"Views drawn: {drawn or 'none'}."
    if left_out:
        caption += (f" {len(left_out)} more flagged views not drawn (at most {limit} in all): "
                    + ", ".join(str(v) for v in left_out[:30]) + (", ..." if len(left_out) > 30 else "") + ".")
    table = {"title": "Detection", "header": ("quantity", "value"), "rows": rows, "caption": caption}
    facts = [("detection: labelling", s.labelling),
             ("detection: BBs found per view (min, median)", f"{s.found_per_view_min}, {s.found_per_view_median:g}"),
             ("detection: centre uncertainty, median (px)", s.sigma_median_px)]
    fitted = rms[np.isfinite(rms) & det.view_ok]
    if fitted.size:
        facts.append(("detection: fitted-projection residual of usable views, median (px RMS)", float(np.median(fitted))))
    checks = [Check("detect", "usable views", s.views_ok, "views", 1, s.views_ok >= 1, bound="min")]
    return DetectionSection(figs, table, facts, checks, chosen, left_out)


def _scan_of_bbs(bf, bbs_path, scan) -> Path:
    """The scan whose projections to draw: ``--scan`` or the one the BB file names (as written, or
    beside the BB file)."""
    if scan is not None:
        return Path(scan)
    if not bf.scan_file:
        raise ReportError(f"{bbs_path}: names no scan file; give it with --scan")
    p = Path(bf.scan_file)
    if not p.exists() and not p.is_absolute() and (Path(bbs_path).parent / p.name).exists():
        p = Path(bbs_path).parent / p.name
    if not p.exists():
        raise ReportError(f"{bbs_path}: its scan file {bf.scan_file} is not there; give the scan with --scan")
    return p


# --------------------------------------------------------------------------------------------
# Assembly
# --------------------------------------------------------------------------------------------

def _flexmap_part(rd: ReportData, fm, flexmap) -> None:
    rd.provenance.append(_file_info(flexmap, "flexmap (calibration)", fm.provenance))
    figs, facts = flexmap_figures(fm)
    rd.figures += figs
    rd.facts += [("calibration method", fm.method), *[(k, v) for k, v in facts.items()]]
    for k in ("isocentre_mm", "rotation_axis_direction", "source_circle_radius_mm", "detector_circle_radius_mm",
              "central_ray_miss_rms_mm"):
        if getattr(fm.summary, k) is not None:
            rd.facts.append((k, getattr(fm.summary, k)))
    rd.checks += calibration_checks(fm)
    if fm.accuracy is not None and fm.accuracy.reprojection_mm_iso is not None:
        rd.facts.append(("vs simulated truth: reprojection RMS (mm at isocentre)", fm.accuracy.reprojection_mm_iso.rms))


def check_report_inputs(fm=None, flexmap="", info=None, scan="", vf=None, volume="") -> None:
    """The flexmap, the scan and the volume of a report must come from one scan
    (:func:`cbctcal.io.check_same_scan`). The flexmap's nominal orbit is the scan's; a volume's orbit
    is the geometry it was reconstructed with (nominal, calibrated or true): its views, panel and
    angles within 15 deg (the flex of a C-arm) are compared, not its lengths.

    Parameters
    ----------
    fm : FlexmapFile or None
        The flexmap, read.
    flexmap : str or Path
        Its path (for messages).
    info : ScanInfo or None
        The scan, read.
    scan : str or Path
        Its path.
    vf : VolumeFile or None
        The volume, read.
    volume : str or Path
        Its path.

    Raises
    ------
    ScanMismatchError
        Inputs from different scans (:func:`cbctcal.io.check_same_scan`).
    """
    from .io import check_same_scan

    if fm is not None and info is not None:
        check_same_scan(fm.nominal, info.nominal, f"the flexmap {flexmap}", f"the scan {scan}")
    ref = fm.nominal if fm is not None else (info.nominal if info is not None else None)
    if vf is not None and ref is not None:
        check_same_scan(vf.orbit, ref, f"the volume {volume}", f"the {'flexmap' if fm is not None else 'scan'} "
                        f"{flexmap if fm is not None else scan}", angle_tol_deg=15.0, length_tol_mm=None)


def read_check(source: str, what: str, fn) -> Check:
    """A check that passes when ``fn()`` accepts an input as the command that reads it does
    (``calibrate`` a BB file, ``qa`` a volume), and fails with that command's refusal as its value:
    a failed read is a failed verdict, never a PASS on what the command would refuse.

    Parameters
    ----------
    source : str
        The command whose checks these are (``"calibrate"``, ``"qa"``).
    what : str
        The check's name.
    fn : callable
        Raises :class:`cbctcal.errors.CbctcalError` where the command refuses the input.

    Returns
    -------
    Check
        Value ``"accepted"`` or the refusal's text.
    """
    try:
        fn()
    except CbctcalError as e:
        return Check(source, what, str(e), "", None, False, note=f"{source} refuses it")
    return Check(source, what, "accepted", "", None, True)


def _detection_part(rd: ReportData, bf, bbs, info) -> None:
    from .calibrate import check_detections

    sec = detection_section(bf, info)
    rd.provenance.append(_file_info(bbs, "BB detections (cbctcal-bbs)", {**bf.provenance, "scan_file": bf.scan_file}))
    rd.figures += sec.figures
    rd.tables.append(sec.table)
    rd.facts += sec.facts
    rd.checks += sec.checks
    rd.checks.append(read_check("calibrate", "BB file as calibrate reads it", lambda: check_detections(bf)))


def build_report(flexmap=None, *, baseline=None, scan=None, volume=None, qa=None, bbs=None,
                 compare_kw: dict | None = None) -> ReportData:
    """Read every input first (so that a bad one fails before any plotting), then draw.

    ``flexmap`` or ``bbs`` (a cbctcal-bbs file; its scan is ``scan`` or the one it names) or both;
    a BB file and a flexmap must describe one scan (:func:`cbctcal.io.check_same_scan`).

    Parameters
    ----------
    flexmap : str, Path or None
        The ``cbctcal-flexmap`` file.
    baseline : str, Path or None
        A baseline flexmap: the drift check (needs ``flexmap``).
    scan : str, Path or None
        The scan file.
    volume : str, Path or None
        A ``cbctcal-volume`` file.
    qa : str, Path or None
        A qa JSON file (:func:`cbctcal.qa.read_report`).
    bbs : str, Path or None
        A ``cbctcal-bbs`` file.
    compare_kw : dict or None
        Keywords of :func:`cbctcal.compare.compare_orbits` (``tol_mm``, ``tol_deg``, ...).

    Returns
    -------
    ReportData

    Raises
    ------
    ReportError
        Neither a flexmap nor a BB file, or a baseline without a flexmap.
    FormatError
        An input that cannot be read, or inputs from different scans.
    QAError
        A qa file that is not one.
    """
    from .io import check_same_scan, read_bbs, read_flexmap, read_scan_info, read_volume
    from .qa import read_report

    if flexmap is None and bbs is None:
        raise ReportError("nothing to report: give a flexmap, a BB file (--bbs) or both")
    if flexmap is None and baseline is not None:
        raise ReportError("--baseline compares two flexmaps: give the flexmap too")
    fm = read_flexmap(flexmap) if flexmap is not None else None
    base_fm = read_flexmap(baseline) if baseline is not None else None
    bf = read_bbs(bbs) if bbs is not None else None
    if bf is not None:
        if fm is not None:
            check_same_scan(fm.nominal, bf.nominal, str(flexmap), str(bbs))
        scan = _scan_of_bbs(bf, bbs, scan)
    info = read_scan_info(scan) if scan is not None else None
    if bf is not None:
        check_same_scan(info.nominal, bf.nominal, str(scan), str(bbs))
    vf = read_volume(volume) if volume is not None else None
    check_report_inputs(fm, flexmap, info, scan, vf, volume)
    qd = read_report(qa) if qa is not None else None
    c = None
    if baseline is not None:
        from .compare import compare_flexmap_files

        c = compare_flexmap_files(base_fm, fm, baseline, flexmap, **(compare_kw or {}))

    rd = ReportData()
    if fm is not None:
        _flexmap_part(rd, fm, flexmap)
    if bf is not None:
        _detection_part(rd, bf, bbs, info)
    if c is not None:
        rd.provenance.append(_file_info(baseline, "baseline flexmap", base_fm.provenance))
        rd.figures.append(compare_figure(c))
        rd.checks += c.summary.checks
        al = c.summary.alignment
        if al.applied:
            rd.facts.append(("phantom placement vs baseline", f"{al.rotation_deg:.3f} deg, "
                             + ", ".join(f"{x:.2f}" for x in al.translation_mm) + " mm"))
    if info is not None:
        rd.provenance.append(_file_info(scan, "scan", info.provenance))
        rd.facts.append(("scan", f"{info.n_views} views, {info.nominal.detector.n_u} x {info.nominal.detector.n_v} px, "
                                 f"{info.kind}"))
    if vf is not None:
        from .qa.volume import check_volume

        rd.provenance.append(_file_info(volume, "reconstructed volume", vf.provenance))
        rd.checks.append(read_check("qa", "volume", lambda: check_volume(vf, volume)))
        rd.figures += volume_figures(vf, vf.phantom or (fm.phantom if fm is not None else None)
                                     or (bf.phantom if bf is not None else None))
    if qd is not None:
        rd.provenance.append(_file_info(qa, "qa results (JSON)", {"created": qd.date, "command": qd.input}))
        for m in qd.checks:
            passed = m.passed
            if passed is True and not _finite(m.value):  # a measurement that is not a number never passes
                passed = False
            rd.checks.append(replace(m, passed=passed, decides_verdict=passed is not None))
        f = qa_figure(qd)
        if f is not None:
            rd.figures.append(f)
    return rd


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and bool(np.isfinite(v))


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, dict):
        return ", ".join(f"{k}: {_fmt(x)}" for k, x in v.items()) or "-"
    if isinstance(v, (list, tuple)):
        return ", ".join(_fmt(x) for x in v)
    return str(v)


def render_html(rd: ReportData, title: str) -> str:
    """The self-contained HTML page of a report: verdict, checks, facts, tables, figures (PNG
    embedded) and the inputs' provenance.

    Parameters
    ----------
    rd : ReportData
        What :func:`build_report` gathered.
    title : str
        The page's title.

    Returns
    -------
    str
        The HTML text.
    """
    e = html.escape
    gating = [c for c in rd.checks if c.decides_verdict and c.passed is not None]
    passed = all(c.passed for c in gating)
    now = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
    out = ["<!DOCTYPE html>", "<html lang='en'><head><meta charset='utf-8'>", f"<title>{e(title)}</title>",
           "<style>body{font-family:sans-serif;margin:2em;max-width:1400px}table{border-collapse:collapse;margin:1em 0}"
           "td,th{border:1px solid #ccc;padding:3px 8px;font-size:13px;text-align:left}th{background:#eee}"
           ".pass{color:#060;font-weight:bold}.fail{color:#b00;font-weight:bold}.info{color:#777}"
           "img{max-width:100%;border:1px solid #ddd}figure{margin:1.5em 0}figcaption{font-size:13px;color:#333}"
           "code{font-size:12px}</style></head><body>",
           f"<h1>{e(title)}</h1>",
           f"<p>Verdict: <span class='{'pass' if passed else 'fail'}'>{'PASS' if passed else 'FAIL'}</span> "
           f"({len(gating)} checks decide it). Made {e(now)} by cbctcal {e(__version__)}.</p>",
           "<h2>Checks</h2><table><tr><th>step</th><th>check</th><th>value</th><th>tolerance</th><th>verdict</th></tr>"]
    for c in rd.checks:
        if c.passed is None:
            cls, word = "info", "not checked"
        elif not c.decides_verdict:
            cls, word = "info", "ok (info)" if c.passed else "over (info)"
        else:
            cls, word = ("pass", "PASS") if c.passed else ("fail", "FAIL")
        out.append(f"<tr><td>{e(str(c.source))}</td><td>{e(str(c.name))}</td><td>{e(_fmt(c.value))} "
                   f"{e(str(c.units))}</td><td>{e(c.limit_text)}</td><td class='{cls}'>{word}</td></tr>")
    out.append("</table><h2>Summary</h2><table>")
    for k, v in rd.facts:
        out.append(f"<tr><th>{e(str(k))}</th><td>{e(_fmt(v))}</td></tr>")
    out.append("</table>")
    for t in rd.tables:
        out.append(f"<h2>{e(t['title'])}</h2><table><tr>" + "".join(f"<th>{e(h)}</th>" for h in t["header"]) + "</tr>")
        out += ["<tr>" + "".join(f"<td>{e(_fmt(v))}</td>" for v in row) + "</tr>" for row in t["rows"]]
        out.append(f"</table><p>{e(t.get('caption', ''))}</p>")
    out.append("<h2>Figures</h2>")
    for f in rd.figures:
        b64 = base64.b64encode(f.png).decode()
        out.append(f"<figure><h3>{e(f.title)}</h3><img alt='{e(f.title)}' src='data:image/png;base64,{b64}'>"
                   f"<figcaption>{e(f.caption)}</figcaption></figure>")
    out.append("<h2>Provenance of the inputs</h2><table><tr><th>role</th><th>details</th></tr>")
    for p in rd.provenance:
        rows = "<br>".join(f"<b>{e(k)}</b>: <code>{e(str(v))}</code>" for k, v in p.items() if k != "role")
        out.append(f"<tr><td>{e(p['role'])}</td><td>{rows}</td></tr>")
    out.append("</table></body></html>")
    return "\n".join(out) + "\n"


@dataclass
class ReportResult(Result):
    """What :func:`write_report` wrote (``to_dict()``: what ``cbctcal report --json`` prints).

    Attributes
    ----------
    output : str
        The HTML file.
    figures : list of str
        The PNG files.
    checks : int
        The checks in the report's table.
    passed : bool
        Whether every check that decides the verdict passed.
    failed : list of str
        ``source:name`` of the gating checks that failed.
    """

    output: str
    figures: list
    checks: int
    passed: bool
    failed: list


def write_report(flexmap, output, *, baseline=None, scan=None, volume=None, qa=None, bbs=None, png_dir=None,
                 force: bool = False, title: str | None = None, compare_kw: dict | None = None) -> ReportResult:
    """Build the report and write ``output`` (HTML) and the PNGs (in ``png_dir``, default
    ``<output stem>_figures/`` beside it), atomically. Returns its summary (:class:`ReportResult`).

    Parameters
    ----------
    flexmap : str, Path or None
        The flexmap file (see :func:`build_report` for the inputs).
    output : str or Path
        The HTML file.
    baseline, scan, volume, qa, bbs : str, Path or None
        The other inputs (:func:`build_report`).
    png_dir : str, Path or None
        Where the PNGs go.
    force : bool
        Whether existing outputs may be replaced.
    title : str or None
        The page's title (default ``cbctcal report: <input name>``).
    compare_kw : dict or None
        Keywords of :func:`cbctcal.compare.compare_orbits`.

    Returns
    -------
    ReportResult
        What ``cbctcal report`` prints.

    Raises
    ------
    ReportError
        As :func:`build_report`, or ``png_dir`` is a file.
    FormatError
        An output that exists without ``force`` or cannot be written, or as :func:`build_report`.
    """
    from .io import atomic_outputs, check_outputs

    out = Path(output)
    inputs = [flexmap, baseline, scan, volume, qa, bbs]
    check_outputs([out], inputs, force)
    pdir = Path(png_dir) if png_dir is not None else out.with_name(out.stem + "_figures")
    rd = build_report(flexmap, baseline=baseline, scan=scan, volume=volume, qa=qa, bbs=bbs, compare_kw=compare_kw)
    if pdir.exists() and not pdir.is_dir():
        raise ReportError(f"{pdir} exists and is not a folder")
    pdir.mkdir(parents=True, exist_ok=True)
    pngs = [pdir / f"{f.name}.png" for f in rd.figures]
    text = render_html(rd, title or f"cbctcal report: {Path(flexmap if flexmap is not None else bbs).name}")
    check_outputs([out, *pngs], inputs, force)
    with atomic_outputs([out, *pngs], force) as tmps:
        tmps[0].write_text(text, encoding="utf-8")
        for tmp, f in zip(tmps[1:], rd.figures):
            tmp.write_bytes(f.png)
    gating = [c for c in rd.checks if c.decides_verdict and c.passed is not None]
    return ReportResult(str(out), [str(p) for p in pngs], len(rd.checks), all(c.passed for c in gating),
                        [f"{c.source}:{c.name}" for c in gating if not c.passed])

"""``cbctcal phantom measure`` / ``phantom diff``: a phantom measured by ``calibrate --refine-phantom``.

``measure`` turns the measured BBs stored in one flexmap file, or pooled over several scans of the
same phantom (their joint covariances combined: the error of one scan's measurement averages down
as 1/K over K scans), into a phantom file (schema
``cbctcal-phantom``, kind ``bb-list``) in the phantom's own frame, with each BB's one-sigma
uncertainty (``std_mm``, ignored by readers that do not know it) and the tube, wires, materials and
pose of the phantom it was measured from, so it can be given as ``--phantom`` to later scans.

``diff`` compares two phantom files BB by BB after a robust rigid alignment (a BB that moved must not
drag the alignment): displacement, its uncertainty from the files' ``std_mm`` (if any) and whether it
exceeds the tolerance and 3 sigma.
"""

from __future__ import annotations

import copy
import datetime as _dt
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from scipy.linalg import block_diag

from .calib.common import scaled_pinv
from .errors import CbctcalError
from .rotations import rigid_fit, rotation_angle_deg
from .phantom import MARKER_RING, Phantom, phantom_from_dict
from .results import Result, rfield

if TYPE_CHECKING:
    from .measured import MeasuredPhantom


#: A BB moved (between the scans pooled by ``measure``, or between the two files of ``diff``) when
#: its displacement exceeds this, mm, and k standard deviations (docs/PHANTOM.md, ``--tol``).
DEFAULT_MOVED_TOL_MM = 0.05


class PhantomMeasureError(CbctcalError, ValueError):
    """Flexmaps or phantom files that ``phantom measure`` or ``phantom diff`` cannot use."""


@dataclass
class Measurement:
    """One flexmap's measured BBs, in the frame of the phantom file it was measured from."""

    path: str
    base: Phantom
    points: np.ndarray  # (M, 3) mm
    cov: np.ndarray  # (3M, 3M) mm^2 (block-diagonal when the flexmap has no joint covariance)
    nominal: np.ndarray  # (M, 3) the input phantom's BBs, mm
    gauge: str
    report: dict
    correlated: bool
    prior: np.ndarray | None = None  # (3M, 3M) 1/mm^2: the drawing's prior information in ``cov`` (None: none)


def read_measurement(flexmap_path) -> Measurement:
    """The BBs measured in ``flexmap_path`` (made with ``--refine-phantom``), in the phantom's own frame.

    Parameters
    ----------
    flexmap_path : str or Path
        A ``cbctcal-flexmap`` file written by ``calibrate --refine-phantom``.

    Returns
    -------
    Measurement

    Raises
    ------
    PhantomMeasureError
        The flexmap holds no measured phantom, or no phantom, or BBs that do not match its phantom's.
    FormatError
        Not a readable flexmap file (:func:`cbctcal.io.read_flexmap`).
    """
    from .io import read_flexmap

    fm = read_flexmap(flexmap_path)
    if fm.measured_phantom is None:
        raise PhantomMeasureError(f"{flexmap_path}: no measured phantom in this flexmap; "
                                  "calibrate with --refine-phantom first")
    if fm.phantom is None:
        raise PhantomMeasureError(f"{flexmap_path}: the flexmap holds no phantom to take the tube and pose from")
    return measurement(fm.measured_phantom, fm.phantom, str(flexmap_path))


def measurement(mp: MeasuredPhantom, base: Phantom, name: str = "") -> Measurement:
    """A :class:`Measurement` from a calibration's ``phantom_measured`` (a
    :class:`cbctcal.measured.MeasuredPhantom`, calibration frame, the phantom ``base`` as placed by
    its pose) - as stored in a flexmap or held by a :class:`cbctcal.calibrate.CalibrationResult`.

    Parameters
    ----------
    mp : MeasuredPhantom
        The measured BBs and their covariance (calibration frame, mm).
    base : Phantom
        The phantom they were measured from (its pose maps the phantom frame to the calibration frame).
    name : str
        What the measurement is called (a flexmap's path), in messages.

    Returns
    -------
    Measurement
        In the phantom's own frame.

    Raises
    ------
    PhantomMeasureError
        The measured BBs do not match ``base``'s labels.
    """
    if base.n_bbs != len(mp.points) or not np.array_equal(base.bb_labels, mp.labels):
        raise PhantomMeasureError(f"{name}: the measured BBs do not match the stored phantom's labels")
    m = base.n_bbs
    rot = base.pose.rotation
    off = np.asarray(base.pose.offset, float)
    to_ph = lambda x: (np.asarray(x, float) - off) @ rot  # noqa: E731  R^T (x - offset)
    full = mp.cov_full
    correlated = full is not None
    if not correlated:  # a flexmap written before the joint covariance was kept: measured alone only
        full = block_diag(*np.asarray(mp.cov, float))
    c4 = np.asarray(full, float).reshape(m, 3, m, 3)
    cov = np.einsum("ji,ajbk,kl->aibl", rot, c4, rot).reshape(3 * m, 3 * m)
    pts, nom = to_ph(mp.points), to_ph(mp.nominal_points)
    return Measurement(name, base, pts, 0.5 * (cov + cov.T), nom, str(mp.gauge), mp.report, correlated,
                       _prior_information(mp.report, nom, pts))


def _prior_information(report: dict, nominal: np.ndarray, points: np.ndarray) -> np.ndarray | None:
    """The information (3M, 3M) of the drawing's fabrication-tolerance prior that the joint fit
    added (``report["prior"]``; :class:`cbctcal.calib.bundle.ShapePrior`), at the measured BBs;
    None when the fit had none. Held BBs (never seen) are left out: their positions are the drawing's."""
    from .calib.bundle import ShapePrior

    pr = report.get("prior") or {}
    tol = pr.get("fabrication_tolerance_mm")
    if tol is None:
        return None
    fixed = np.zeros(len(nominal), bool)
    fixed[[int(b) for b in pr.get("bbs_held_at_drawing", [])]] = True
    return ShapePrior(nominal, float(tol), fixed).tolerance_information(points)


def pool_measurements(ms: list[Measurement], *, tol_mm: float = DEFAULT_MOVED_TOL_MM, k_sigma: float = 4.0):
    """Combine several scans' measurements of one phantom: generalised least squares with their joint
    covariances, ``X = (sum C_k^-1)^-1 sum C_k^-1 X_k``.

    The BBs' errors from one scan are dominated by a few correlated modes (docs/CALIBRATE.md, "What
    not knowing the BBs costs, and pooling scans"), and independent scans average them down as
    ``1/K``. All scans must share the input phantom (the same BBs, labels and nominal positions)
    and the gauge. A BB whose measurement in one scan differs from the pooled one by more than
    ``tol_mm`` and ``k_sigma`` standard deviations (the phantom changed between scans) is an error,
    not averaged.
    Returns (points (M, 3), covariance (3M, 3M), per-scan deviations).

    Parameters
    ----------
    ms : list of Measurement
        One or more scans' measurements of one phantom.
    tol_mm : float
        mm (default :data:`DEFAULT_MOVED_TOL_MM`).
    k_sigma : float
        Standard deviations of a scan's difference from the pool.

    Returns
    -------
    points : numpy.ndarray
        (M, 3) the pooled BB positions, mm (phantom frame).
    cov : numpy.ndarray
        (3M, 3M) their covariance, mm^2.
    deviations : list of dict
        Per scan (none for one scan): ``flexmap``, ``rms_deviation_mm``, ``max_deviation_mm`` from the pool.

    Raises
    ------
    PhantomMeasureError
        Scans of different phantoms or gauges, a scan without a joint covariance, or a BB that moved
        between scans.
    """
    first = ms[0]
    for mk in ms[1:]:
        if mk.base.n_bbs != first.base.n_bbs or not np.array_equal(mk.base.bb_labels, first.base.bb_labels):
            raise PhantomMeasureError(f"{mk.path} and {first.path} were measured from phantoms with different BBs "
                                      "or labels")
        if np.max(np.abs(mk.nominal - first.nominal)) > 1e-6:
            raise PhantomMeasureError(f"{mk.path} and {first.path} were measured from different input phantoms "
                                      "(their nominal BBs differ); pool measurements of one phantom file only")
        if mk.gauge != first.gauge:
            raise PhantomMeasureError(f"{mk.path} and {first.path} fix the gauge differently ({mk.gauge!r} vs "
                                      f"{first.gauge!r}); calibrate both with the same --known-distance")
    if len(ms) == 1:
        return first.points.copy(), first.cov.copy(), []
    for mk in ms:
        if not mk.correlated:
            # its 3x3 blocks alone would claim the correlated modes known ~6x better than they are,
            # and that scan would dominate the pool along exactly those modes
            raise PhantomMeasureError(f"{mk.path} holds no joint BB covariance (a flexmap from an older cbctcal): "
                                      "calibrate its BB file again with --refine-phantom to pool it")
    m = first.base.n_bbs
    # information form. Each scan's measurement carries the drawing's prior (the fabrication
    # tolerance, ``Measurement.prior``): it is one piece of knowledge, counted once - each scan's
    # is taken out of its information (and of its mean), the first scan's put back.
    info = np.zeros((3 * m, 3 * m))
    rhs = np.zeros(3 * m)
    for mk in ms:
        ik = scaled_pinv(mk.cov, 1e-13)
        info += ik
        rhs += ik @ mk.points.ravel()
        if mk.prior is not None and mk is not first:
            info -= mk.prior
            rhs -= mk.prior @ mk.nominal.ravel()
    cov = scaled_pinv(info, 1e-13)
    cov = 0.5 * (cov + cov.T)
    pts = (cov @ rhs).reshape(m, 3)
    devs = []
    for mk in ms:
        d = mk.points - pts
        dn = np.linalg.norm(d, axis=1)
        sd = np.sqrt(np.maximum([np.trace(mk.cov[3 * b:3 * b + 3, 3 * b:3 * b + 3] - cov[3 * b:3 * b + 3, 3 * b:3 * b + 3])
                                 for b in range(m)], 0))
        bad = np.flatnonzero((dn > tol_mm) & (dn > k_sigma * sd))
        if bad.size:
            b = int(bad[np.argmax(dn[bad])])
            raise PhantomMeasureError(
                f"BB {b} measured in {mk.path} is {dn[b]:.3f} mm from the pooled position ({len(bad)} BB(s) beyond "
                f"{tol_mm:g} mm): the phantom changed between these scans; measure them one by one and compare "
                "with `cbctcal phantom diff`")
        devs.append({"flexmap": mk.path, "rms_deviation_mm": float(np.sqrt(np.mean(dn ** 2))),
                     "max_deviation_mm": float(dn.max())})
    return pts, cov, devs


def _refuse_repeats(paths) -> None:
    """The same flexmap given twice (as a path, through a link, or as a copy: the same content
    hash) would pool one scan as two and claim it known sqrt(2) better than it is."""
    import os

    for i, a in enumerate(paths):
        for b in paths[:i]:
            try:
                same = os.path.samefile(a, b)
            except OSError:
                same = os.path.abspath(a) == os.path.abspath(b)
            if same:
                raise PhantomMeasureError(f"{a} is given twice (also as {b}): each scan may be pooled once")
    digests: dict[str, str] = {}
    for a in paths:
        h = _content_digest(a)
        if h is None:
            continue  # unreadable: read_measurement says why
        if h in digests:
            raise PhantomMeasureError(f"{a} has the same content as {digests[h]} (SHA-256 {h[:12]}...): a copy of "
                                      "one scan; each scan may be pooled once")
        digests[h] = str(a)


def _content_digest(path) -> str | None:
    """SHA-256 of a file's bytes (:func:`cbctcal.io.common.sha256_file`; None if it cannot be read)."""
    from .io.common import sha256_file

    try:
        return sha256_file(path)
    except OSError:
        return None


def measured_phantom_dict(flexmap_paths, *, tol_mm: float = DEFAULT_MOVED_TOL_MM) -> dict:
    """The phantom-file dict of the BBs measured in one flexmap, or pooled over several scans of the
    same phantom (each made with ``--refine-phantom``; see :func:`pool_measurements`).

    Parameters
    ----------
    flexmap_paths : str, Path or list of them
        The flexmap files (each scan once).
    tol_mm : float
        A BB that moved more than this (mm, and 4 sigma) between the scans is an error
        (:func:`pool_measurements`; default :data:`DEFAULT_MOVED_TOL_MM`).

    Returns
    -------
    dict
        A ``cbctcal-phantom`` file of kind ``bb-list`` (docs/PHANTOM.md), each BB with its ``std_mm``,
        and a ``measured`` block saying where it came from.

    Raises
    ------
    PhantomMeasureError
        No flexmap, a flexmap given twice (or a copy of one), ``tol_mm`` not positive, or what :func:`read_measurement`
        and :func:`pool_measurements` refuse.
    """
    from . import __version__

    paths = [flexmap_paths] if isinstance(flexmap_paths, (str, Path)) else list(flexmap_paths)
    if not paths:
        raise PhantomMeasureError("phantom measure needs at least one flexmap")
    if not tol_mm > 0:
        raise PhantomMeasureError(f"--tol must be positive, got {tol_mm}")
    _refuse_repeats(paths)
    ms = [read_measurement(p) for p in paths]
    for i, a in enumerate(ms):  # a copy rewritten (another file, the same measurement to the last bit)
        for b in ms[:i]:
            if np.array_equal(a.points, b.points):  # False for other shapes
                raise PhantomMeasureError(f"{a.path} holds the same measured BBs as {b.path}, to the last bit: one "
                                          "scan; each scan may be pooled once")
    pos, cov, devs = pool_measurements(ms, tol_mm=tol_mm)
    first = ms[0]
    base = first.base
    m = base.n_bbs
    std = np.sqrt(np.maximum(np.diagonal(cov).reshape(m, 3), 0))
    d = copy.deepcopy(base.source) if base.source else {}
    for k in ("rings", "bbs", "markers"):
        d.pop(k, None)
    bb_mat = (base.source.get("rings", {}) or {}).get("bb_material") or base.source.get("bb_material", "steel")
    bbs, markers = [], []
    for i, (p, s_, dia, lab) in enumerate(zip(pos, std, base.bb_diameters, base.bb_labels)):
        e = {"position": [round(float(x), 6) for x in p], "diameter": float(dia),
             "std_mm": [float(f"{x:.3g}") for x in s_]}
        if lab[0] == MARKER_RING:
            markers.append(e)
        else:
            bbs.append({**e, "ring": int(lab[0]), "index": int(lab[1])})
    src = paths[0] if len(paths) == 1 else f"{len(paths)} scans ({', '.join(str(p) for p in paths)})"
    d.update({
        "schema": "cbctcal-phantom", "schema_version": 1, "units": "mm",
        "name": f"{base.name}-measured",
        "description": f"{base.name} as measured by cbctcal calibrate --refine-phantom from {src} "
                       f"(gauge: {first.gauge}); std_mm: one-sigma uncertainty per coordinate.",
        "kind": "bb-list", "bb_material": bb_mat, "bbs": bbs, "markers": markers,
        "pose": base.pose.to_dict(),
        "measured": {"from_flexmap": str(paths[0]) if len(paths) == 1 else [str(p) for p in paths],
                     "scans": len(paths), "cbctcal_version": __version__,
                     "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
                     "gauge": first.gauge,
                     "bbs_not_fitting": sorted({b for mk in ms for b in mk.report.get("bbs_not_fitting", [])}),
                     "excluded_observations": int(sum(mk.report.get("excluded_observations", 0) for mk in ms)),
                     "bb_shift_from_input_rms_mm": float(np.sqrt(np.mean(np.sum((pos - first.nominal) ** 2, 1)))),
                     **({"scan_deviations": devs} if devs else {})},
    })
    phantom_from_dict(d)  # must read back as a phantom
    return d


@dataclass
class MeasureResult(Result):
    """What :func:`write_measured_phantom` wrote (``to_dict()``: what ``cbctcal phantom measure --json`` prints).

    Attributes
    ----------
    output : str
        The phantom file written.
    phantom : str
        Its name.
    scans : int
        The scans (flexmap files) pooled.
    bbs : int
        Its BBs, markers included.
    bb_std_median_mm, bb_std_max_mm : float
        The median and the largest of the BBs' one-sigma uncertainties, mm.
    bb_shift_from_input_rms_mm : float
        RMS distance of the measured BBs from the phantom file's, mm.
    bbs_not_fitting : list of int
        BBs whose observations did not fit the measurement.
    max_scan_deviation_mm : float or None
        With several scans: the largest deviation of a scan's BB from the pooled position, mm (None,
        and not written, for one scan).
    """

    output: str
    phantom: str
    scans: int
    bbs: int
    bb_std_median_mm: float
    bb_std_max_mm: float
    bb_shift_from_input_rms_mm: float
    bbs_not_fitting: list
    max_scan_deviation_mm: float | None = rfield(None, omit="none")


def write_measured_phantom(flexmap_paths, output, *, force: bool = False,
                           tol_mm: float = DEFAULT_MOVED_TOL_MM) -> MeasureResult:
    """Write :func:`measured_phantom_dict` as a phantom JSON file (atomically); returns its summary.

    Parameters
    ----------
    flexmap_paths : str, Path or list of them
        The flexmap files (each scan once).
    output : str or Path
        The phantom file to write.
    force : bool
        Whether an existing file may be replaced.
    tol_mm : float
        As :func:`measured_phantom_dict` (default :data:`DEFAULT_MOVED_TOL_MM`).

    Returns
    -------
    MeasureResult
        What ``cbctcal phantom measure`` prints.

    Raises
    ------
    PhantomMeasureError
        As :func:`measured_phantom_dict`.
    FormatError
        ``output`` exists without ``force``, or cannot be written.
    """
    from .io import check_output, write_json

    out = check_output(output, force)
    d = measured_phantom_dict(flexmap_paths, tol_mm=tol_mm)
    write_json(out, d, force=force)
    std = np.array([b["std_mm"] for b in d["bbs"] + d["markers"]])
    meas = d["measured"]
    return MeasureResult(
        str(out), d["name"], meas["scans"], len(d["bbs"]) + len(d["markers"]), float(np.median(std)),
        float(std.max()), meas["bb_shift_from_input_rms_mm"], meas["bbs_not_fitting"],
        max(x["max_deviation_mm"] for x in meas["scan_deviations"]) if "scan_deviations" in meas else None)


def _stds(ph: Phantom) -> np.ndarray:
    src = ph.source or {}
    entries = list(src.get("bbs", [])) if src.get("kind") == "bb-list" else []
    if len(entries) + len(src.get("markers", [])) != ph.n_bbs:
        return np.zeros((ph.n_bbs, 3))
    entries += list(src.get("markers", []))
    out = np.zeros((ph.n_bbs, 3))
    for i, e in enumerate(entries):
        s = e.get("std_mm")
        if s is not None:
            try:
                out[i] = np.broadcast_to(np.asarray(s, float), 3)
            except (TypeError, ValueError):
                raise PhantomMeasureError(f"phantom {ph.name!r}: BB {i} has an unreadable std_mm {s!r}") from None
    return out


@dataclass
class DiffAlignment(Result):
    """The rigid alignment of :func:`phantom_diff` (from ``a``'s frame to ``b``'s).

    Attributes
    ----------
    rotation_deg : float
        Its rotation's angle.
    translation_mm : list of float
        Its translation.
    reference_bbs : int
        The BBs it was fitted to (those that did not move).
    """

    rotation_deg: float
    translation_mm: list
    reference_bbs: int


@dataclass
class BBDisplacement(Result):
    """One BB in :func:`phantom_diff`: how far it moved from ``a`` to ``b``, after the alignment.

    Attributes
    ----------
    bb : int
        The BB's index.
    label : list of int
        Its (ring, index).
    displacement_mm : list of float
        Its displacement (x, y, z).
    distance_mm : float
        Its length.
    sigma_mm : float
        The displacement's uncertainty from the files' ``std_mm`` (0 without).
    z : float or None
        ``distance_mm / sigma_mm`` (None without an uncertainty).
    moved : bool
        Over the tolerance and ``k_sigma``.
    """

    bb: int
    label: list
    displacement_mm: list
    distance_mm: float
    sigma_mm: float
    z: float | None
    moved: bool


@dataclass
class PhantomDiffResult(Result):
    """Which BBs moved between two phantoms (:func:`phantom_diff`; ``to_dict()``: what
    ``cbctcal phantom diff --json`` prints).

    Attributes
    ----------
    a, b : str
        The phantoms' names.
    tolerance_mm : float
        A BB moved when its displacement exceeds this ...
    k_sigma : float
        ... and this many standard deviations.
    alignment : DiffAlignment
        The robust rigid alignment.
    rms_distance_mm : float
        RMS distance of the BBs that did not move (NaN when all did).
    moved : list of int
        The BBs that moved.
    bbs : list of BBDisplacement
        Every BB.
    """

    a: str
    b: str
    tolerance_mm: float
    k_sigma: float
    alignment: DiffAlignment
    rms_distance_mm: float
    moved: list
    bbs: list = field(default_factory=list)


def phantom_diff(a: Phantom, b: Phantom, *, tol_mm: float = DEFAULT_MOVED_TOL_MM,
                 k_sigma: float = 3.0) -> PhantomDiffResult:
    """Per-BB displacement from ``a`` to ``b`` (phantom frames) after a robust rigid alignment.

    Parameters
    ----------
    a, b : Phantom
        The two phantoms (same BBs and labels, at least 4).
    tol_mm : float
        A BB moved when its displacement exceeds this, mm (default :data:`DEFAULT_MOVED_TOL_MM`) ...
    k_sigma : float
        ... and this many standard deviations (from the files' ``std_mm``, if any).

    Returns
    -------
    PhantomDiffResult
        The alignment, ``rms_distance_mm`` over the BBs that did not move, ``moved`` (indices) and
        ``bbs`` (per BB: label, displacement and distance mm, sigma mm, z, moved).

    Raises
    ------
    PhantomMeasureError
        Different BBs or labels, fewer than 4 BBs, ``tol_mm`` not positive, or an unreadable ``std_mm``.
    """
    if a.n_bbs != b.n_bbs or not np.array_equal(a.bb_labels, b.bb_labels):
        raise PhantomMeasureError(f"phantoms {a.name!r} and {b.name!r} do not have the same BBs and labels")
    if a.n_bbs < 4:
        raise PhantomMeasureError("a phantom diff needs at least 4 BBs")
    if not tol_mm > 0:
        raise PhantomMeasureError(f"--tol must be positive, got {tol_mm}")
    pa, pb = a.bb_positions, b.bb_positions
    sig = np.sqrt(_stds(a) ** 2 + _stds(b) ** 2)
    sig_n = np.linalg.norm(sig, axis=1)
    inlier = np.ones(a.n_bbs, bool)
    for _ in range(10):
        q, t = rigid_fit(pa[inlier], pb[inlier])
        d = pb - (pa @ q.T + t)
        dn = np.linalg.norm(d, axis=1)
        moved = (dn > tol_mm) & (dn > k_sigma * sig_n)
        new = ~moved
        if new.sum() < 4:
            # more than all-but-3 BBs moved: keep the 4 that moved least as the reference
            new = np.zeros(a.n_bbs, bool)
            new[np.argsort(dn)[:4]] = True
        if np.array_equal(new, inlier):
            break
        inlier = new
    rows = []
    for i in range(a.n_bbs):
        rows.append(BBDisplacement(i, [int(x) for x in a.bb_labels[i]], [float(x) for x in d[i]], float(dn[i]),
                                   float(sig_n[i]), float(dn[i] / sig_n[i]) if sig_n[i] > 0 else None,
                                   bool(moved[i])))
    ang = float(rotation_angle_deg(q))
    return PhantomDiffResult(
        a.name, b.name, tol_mm, k_sigma, DiffAlignment(ang, [float(x) for x in t], int(inlier.sum())),
        float(np.sqrt(np.mean(dn[~moved] ** 2))) if np.any(~moved) else float("nan"),
        [int(i) for i in np.flatnonzero(moved)], rows)

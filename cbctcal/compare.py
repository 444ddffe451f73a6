"""``cbctcal compare``: has the machine drifted? Tonight's flexmap against a baseline flexmap.

For every view of tonight's calibration the baseline is interpolated at tonight's nominal gantry
angle (periodically for a full-circle baseline; views outside a short baseline arc are left out),
tonight's orbit is rigidly aligned to it (the phantom is never put back exactly where it was: a
6-DOF frame change is not drift) and then compared:

* **reprojection shift**: held-out points filling the field of view (not the BBs) are projected
  with both geometries; the per-view RMS shift, in mm at the isocentre (detector mm x SID/SDD),
  is what a reconstruction would smear by. This is the headline check.
* **drift per quantity and gantry angle**: source and detector positions in the view's own frame
  (u lateral, v axial, w along the beam), the detector rotations eta / theta / phi, the piercing
  point, and the 9 RTK parameters. Per-view calibration noise is reduced by a moving average over
  gantry angle (``smooth_deg``) before the maximum is taken.

Tolerances: ``tol_mm`` for lengths, ``tol_deg`` for angles (0.5 mm and 0.1 deg by default). Along
the beam (source_w, detector_w, SID, SDD), at the piercing point (it moves by SDD x the tilt error,
correlation ~0.997) and in the RTK parameters (strongly correlated with each other) a per-view
calibration is poorly determined, so those are reported but do not decide the verdict unless
``strict``: two calibrations of the same scan by different methods differ there by up to ~1 mm. A rigid motion of the whole orbit (a constant gantry-angle offset, the
isocentre moving as a whole) is indistinguishable from phantom placement and is reported as the
alignment, not as drift (``align=False`` to judge it too).

A view filled from its neighbours (flagged, not measured) is never compared and never passes:
each file's coverage is a gating check, with the policy of ``calibrate`` (at most 5 % of the views
filled, no arc wider than 10 deg without a measured view; :func:`cbctcal.calibrate.coverage`).

Two flexmaps from different panels (another pitch, size or origin: a binned and an unbinned
readout of the same machine) are compared in mm: the RTK parameters are in detector millimetres
and the pixel grid only maps them to indices, so tonight's geometry is expressed on the baseline's
panel (the same physical orbit, the baseline's pixel grid) before anything is projected; the
positions, piercing points and reprojection shifts then refer to one detector frame.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, fields

import numpy as np

from .calib.common import BAD_FLAGS
from .checks import Check
from .calib.orbit import align_rigid, fov_grid, phys_difference, physical_local
from .errors import CbctcalError
from .geometry import ANGLE_PARAMS, PARAM_NAMES, Orbit, transform_orbit, wrap_angle

DEFAULT_TOL_MM = 0.5
DEFAULT_TOL_DEG = 0.1
DEFAULT_SMOOTH_DEG = 15.0

#: (name, units, decides the verdict by default)
QUANTITIES: tuple[tuple[str, str, bool], ...] = (
    ("source_u", "mm", True), ("source_v", "mm", True), ("source_w", "mm", False),
    ("detector_u", "mm", True), ("detector_v", "mm", True), ("detector_w", "mm", False),
    ("eta", "deg", True), ("theta", "deg", True), ("phi", "deg", True), ("gantry", "deg", False),
    ("piercing_u", "mm", False), ("piercing_v", "mm", False),
) + tuple((f"rtk_{n}", "deg" if n in ANGLE_PARAMS else "mm", False) for n in PARAM_NAMES)


class CompareError(CbctcalError):
    """Two flexmaps that cannot be compared."""


@dataclass
class CompareSummary(Mapping):
    """The verdict of a comparison, as ``cbctcal compare --json`` prints it (:meth:`to_dict`).

    ``checks``: the reprojection shift, the drift of every quantity (:data:`QUANTITIES`) and the
    coverage of each file, as :class:`cbctcal.checks.Check`; ``failed``: the names of the checks
    that decide the verdict and failed. ``baseline`` / ``tonight``: the files compared (when read
    from files); ``extra``: what a caller adds (e.g. ``vendor_correction``). It also reads as the
    mapping :meth:`to_dict` returns (``summary["failed"]``, ``**summary``), and a caller adds to it
    by key (``summary["vendor_correction"] = ...``: a field if there is one, else ``extra``).
    """

    passed: bool
    verdict: str
    failed: list
    tolerances: dict
    smoothing_deg: float
    strict: bool
    views_compared: int
    views_not_covered: int
    views_flagged_tonight: int
    views_flagged_baseline: int
    views_not_measured_tonight: list
    compared_on: str
    alignment: dict
    reprojection_shift_mm: dict
    checks: list
    baseline: dict | None = None
    tonight: dict | None = None
    note: str | None = None
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        """The summary as the compare JSON writes it (docs/FORMAT.md).

        Returns
        -------
        dict
            The fields in order, the checks as their dicts, ``extra``'s keys at the top level;
            ``baseline``, ``tonight`` and ``note`` only when set.
        """
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "checks":
                out["checks"] = [c.to_dict() for c in v]
            elif f.name == "extra":
                out.update(v)
            elif v is not None or f.name not in ("baseline", "tonight", "note"):
                out[f.name] = v
        return out

    def __getitem__(self, key: str):
        return self.to_dict()[key]

    def __iter__(self):
        return iter(self.to_dict())

    def __len__(self) -> int:
        return len(self.to_dict())

    def __setitem__(self, key: str, value) -> None:
        if key in {f.name for f in fields(self)} - {"extra"}:
            setattr(self, key, value)
        else:
            self.extra[key] = value


@dataclass
class Comparison:
    """Everything :func:`compare_flexmaps` measured; ``summary`` is the verdict (:class:`CompareSummary`)."""

    summary: CompareSummary
    gantry_deg: np.ndarray  # (M,) tonight's nominal gantry angles of the compared views
    views: np.ndarray  # (M,) their indices in tonight's file
    drift: dict  # name -> (M,) raw drift (mm / deg)
    smoothed: dict  # name -> (M,) moving average over gantry angle
    shift_mm: np.ndarray  # (M,) RMS reprojection shift at the isocentre

    @property
    def passed(self) -> bool:
        return bool(self.summary.passed)


# --------------------------------------------------------------------------------------------
# Interpolation over gantry angle
# --------------------------------------------------------------------------------------------

def _coverage(g: np.ndarray) -> tuple[bool, float, float]:
    """Is an orbit's set of angles (radians) a full circle? Returns (full, start, arc) with the
    arc measured from ``start`` counter-clockwise."""
    a = np.sort(np.mod(g, 2 * np.pi))
    if a.size < 2:
        return False, float(a[0]) if a.size else 0.0, 0.0
    gaps = np.diff(np.concatenate([a, a[:1] + 2 * np.pi]))
    k = int(np.argmax(gaps))
    step = float(np.median(gaps))
    full = gaps[k] <= 2.5 * step
    start = float(a[(k + 1) % a.size])
    return bool(full), start, float(2 * np.pi - gaps[k])


def interpolate_over_gantry(g_src: np.ndarray, values: np.ndarray, g_dst: np.ndarray):
    """Linear interpolation of ``values`` (N, K) given at angles ``g_src`` to ``g_dst`` (radians).

    Periodic if the source angles cover the circle; otherwise angles outside the source arc are
    not covered. Returns ``(out (M, K), covered (M,) bool)``.

    Parameters
    ----------
    g_src : numpy.ndarray
        (N,) the source angles, rad.
    values : numpy.ndarray
        (N, K) the values at them.
    g_dst : numpy.ndarray
        (M,) the angles to interpolate at, rad.

    Returns
    -------
    out : numpy.ndarray
        (M, K) the interpolated values.
    covered : numpy.ndarray
        (M,) bool, whether each angle lies within the source arc (all True for a full circle).
    """
    full, start, arc = _coverage(g_src)
    x = np.mod(np.asarray(g_src, float) - start, 2 * np.pi)
    order = np.argsort(x, kind="stable")
    x, v = x[order], np.asarray(values, float)[order]
    xd = np.mod(np.asarray(g_dst, float) - start, 2 * np.pi)
    if full:
        x = np.concatenate([x - 2 * np.pi, x, x + 2 * np.pi])
        v = np.concatenate([v, v, v])
        covered = np.ones(xd.shape, bool)
    else:
        eps = 1e-9
        xd = np.where(xd > 2 * np.pi - eps, xd - 2 * np.pi, xd)
        covered = (xd >= -eps) & (xd <= arc + eps)
    out = np.stack([np.interp(xd, x, v[:, k]) for k in range(v.shape[1])], 1)
    return out, covered


def moving_average(g: np.ndarray, values: np.ndarray, window_deg: float, periodic: bool) -> np.ndarray:
    """Mean of ``values`` (M, K) over the views within +/- window/2 of each view's gantry angle.

    Parameters
    ----------
    g : numpy.ndarray
        (M,) gantry angles, rad.
    values : numpy.ndarray
        (M, K) the values per view.
    window_deg : float
        The window's full width, deg (<= 0: no smoothing).
    periodic : bool
        Whether the angles wrap (a full circle).

    Returns
    -------
    numpy.ndarray
        (M, K) the averages.
    """
    if window_deg <= 0 or len(g) < 2:
        return np.asarray(values, float).copy()
    d = g[:, None] - g[None, :]
    d = np.abs(wrap_angle(d)) if periodic else np.abs(d)
    w = (d <= np.radians(window_deg) / 2 + 1e-12).astype(float)
    return (w @ values) / w.sum(1, keepdims=True)


# --------------------------------------------------------------------------------------------
# The comparison
# --------------------------------------------------------------------------------------------

def _good(fm) -> np.ndarray:
    return (np.asarray(fm.flags, int) & BAD_FLAGS) == 0


def compare_orbits(base: Orbit, base_nominal: Orbit, tonight: Orbit, tonight_nominal: Orbit, *,
                   base_good=None, tonight_good=None, tol_mm: float = DEFAULT_TOL_MM,
                   tol_deg: float = DEFAULT_TOL_DEG, smooth_deg: float = DEFAULT_SMOOTH_DEG,
                   align: bool = True, strict: bool = False, max_filled_fraction: float | None = None,
                   max_gap_deg: float | None = None) -> Comparison:
    """Compare two calibrated orbits view by view at tonight's nominal gantry angles.

    ``base_good`` / ``tonight_good``: the measured views (the others are not compared, and their
    share and largest gap are gating checks against ``max_filled_fraction`` and ``max_gap_deg``,
    default calibrate's). Orbits on different panels are compared on the baseline's panel.

    Parameters
    ----------
    base, base_nominal : Orbit
        The baseline's calibrated and nominal orbits (view for view).
    tonight, tonight_nominal : Orbit
        Tonight's calibrated and nominal orbits (view for view).
    base_good, tonight_good : array_like or None
        (N,) bool, the measured (not filled) views of each (None: all).
    tol_mm : float
        Tolerance of the lengths and the reprojection shift, mm (:data:`DEFAULT_TOL_MM`).
    tol_deg : float
        Tolerance of the angles, deg (:data:`DEFAULT_TOL_DEG`).
    smooth_deg : float
        Width of the moving average over gantry angle, deg (:data:`DEFAULT_SMOOTH_DEG`).
    align : bool
        Rigidly align tonight's orbit to the baseline first (a placement is not drift).
    strict : bool
        Every quantity decides the verdict, not only the well-determined ones.
    max_filled_fraction : float or None
        Coverage policy, a fraction of the views (None: calibrate's
        :data:`cbctcal.calibrate.DEFAULT_MAX_FILLED_FRACTION`).
    max_gap_deg : float or None
        Coverage policy, deg (None: :data:`cbctcal.calibrate.DEFAULT_MAX_GAP_DEG`).

    Returns
    -------
    Comparison
        The verdict (:class:`CompareSummary`) and the per-view drift, smoothed drift and shifts.

    Raises
    ------
    CompareError
        A tolerance not positive, orbits without their nominal view for view, fewer than 2 usable
        baseline views, or no view of tonight's to compare.
    """
    from .calibrate import DEFAULT_MAX_FILLED_FRACTION, DEFAULT_MAX_GAP_DEG

    max_filled_fraction = DEFAULT_MAX_FILLED_FRACTION if max_filled_fraction is None else max_filled_fraction
    max_gap_deg = DEFAULT_MAX_GAP_DEG if max_gap_deg is None else max_gap_deg
    if not (tol_mm > 0 and tol_deg > 0):
        raise CompareError("tolerances must be positive")
    if len(base) != len(base_nominal) or len(tonight) != len(tonight_nominal):
        raise CompareError("each orbit needs its nominal orbit, view for view")
    rebased = not _same_panel(base.detector, tonight.detector)
    if rebased:  # the same physical geometry on the baseline's pixel grid (RTK parameters are in mm)
        tonight, tonight_nominal = Orbit(tonight.params, base.detector), Orbit(tonight_nominal.params, base.detector)
    bg = np.ones(len(base), bool) if base_good is None else np.asarray(base_good, bool)
    tg = np.ones(len(tonight), bool) if tonight_good is None else np.asarray(tonight_good, bool)
    if bg.sum() < 2:
        raise CompareError(f"the baseline has {int(bg.sum())} usable (unflagged) views; at least 2 are needed")
    gt_all = tonight_nominal.param("gantry")
    p_base, covered = _baseline_at(base, base_nominal, bg, gt_all)
    sel = covered & tg
    if sel.sum() < 1:
        raise CompareError("no view of tonight's calibration lies within the baseline's gantry arc"
                           if not covered.any() else "every overlapping view of tonight's calibration is flagged")
    views = np.flatnonzero(sel)
    b_orbit = Orbit(p_base[sel], base.detector)
    t_orbit = tonight[views]
    t_nom = tonight_nominal[views]
    grid = fov_grid(t_nom)
    t_orbit, alignment = _align(t_orbit, b_orbit, grid, align)
    drift = _drift(t_orbit, b_orbit, t_nom)
    gdeg = np.degrees(gt_all[views])
    smoothed = _smoothed(gt_all[views], drift, smooth_deg)
    shift, s_pts = _reprojection_shift(t_orbit, b_orbit, grid)
    checks = _drift_checks(shift, drift, smoothed, gdeg, tol_mm=tol_mm, tol_deg=tol_deg, strict=strict)
    for who, nom, good in (("tonight", tonight_nominal, tg), ("baseline", base_nominal, bg)):
        checks.extend(_coverage_checks(who, nom, good, max_filled_fraction, max_gap_deg))
    failed, verdict = _verdict(checks)
    summary = CompareSummary(
        passed=not failed,
        verdict=verdict,
        failed=failed,
        tolerances={"mm": tol_mm, "deg": tol_deg},
        smoothing_deg=smooth_deg,
        strict=strict,
        views_compared=int(len(views)),
        views_not_covered=int((~covered).sum()),
        views_flagged_tonight=int((covered & ~tg).sum()),
        views_flagged_baseline=int((~bg).sum()),
        views_not_measured_tonight=[int(i) for i in np.flatnonzero(~tg)],
        compared_on="the baseline's panel (tonight's is another)" if rebased else "the common panel",
        alignment=alignment,
        reprojection_shift_mm=_shift_summary(shift, s_pts, gdeg, grid),
        checks=checks,
    )
    return Comparison(summary, gdeg, views, drift, smoothed, shift)


def _baseline_at(base: Orbit, base_nominal: Orbit, bg: np.ndarray, gt_all: np.ndarray):
    """The baseline's parameters at tonight's nominal angles ``gt_all`` (rad): its measured views'
    (``bg``) deviation from nominal and their nominal parameters, interpolated over gantry angle.
    Returns ``(params (M, 9), covered (M,) bool)``."""
    gb = base_nominal.param("gantry")[bg]
    dev = base.params[bg] - base_nominal.params[bg]
    for n in ANGLE_PARAMS:
        k = PARAM_NAMES.index(n)
        dev[:, k] = wrap_angle(dev[:, k])
    nom_b = base_nominal.params[bg].copy()
    vals, covered = interpolate_over_gantry(gb, np.concatenate([dev, nom_b], 1), gt_all)
    gidx = PARAM_NAMES.index("gantry")
    p_base = vals[:, 9:] + vals[:, :9]
    p_base[:, gidx] = gt_all + vals[:, gidx]
    return p_base, covered


def _align(t_orbit: Orbit, b_orbit: Orbit, grid: np.ndarray, align: bool) -> tuple[Orbit, dict]:
    """Tonight's orbit rigidly aligned to the baseline on the FOV points ``grid`` (if ``align`` and
    at least 2 views), and the summary's ``alignment`` entry."""
    alignment = {"applied": bool(align)}
    if align and len(t_orbit) >= 2:
        q, t, rms = align_rigid(t_orbit, b_orbit, grid)
        t_orbit = transform_orbit(t_orbit, q, t)
        alignment.update(rotation_deg=float(np.degrees(np.arccos(np.clip((np.trace(q) - 1) / 2, -1, 1)))),
                         translation_mm=[float(x) for x in t], residual_rms_px=rms)
    elif align:
        alignment["applied"] = False
        alignment["note"] = "one view only: no alignment"
    return t_orbit, alignment


def _drift(t_orbit: Orbit, b_orbit: Orbit, t_nom: Orbit) -> dict[str, np.ndarray]:
    """Tonight minus baseline per view for every name of :data:`QUANTITIES` (mm / deg): the
    positions and rotations in the view's own frame, the piercing points in detector mm and the
    RTK parameters."""
    drift: dict[str, np.ndarray] = {}
    ph = phys_difference(physical_local(t_orbit, t_nom), physical_local(b_orbit, t_nom))
    for i, name in enumerate(("source_u", "source_v", "source_w", "detector_u", "detector_v", "detector_w",
                              "eta", "theta", "phi", "gantry")):
        drift[name] = np.degrees(ph[:, i]) if i >= 6 else ph[:, i]
    pt, td = t_orbit.piercing_points(), t_orbit.detector  # piercing points (px) -> detector mm
    pb, bd = b_orbit.piercing_points(), b_orbit.detector
    drift["piercing_u"] = (td.origin_u + pt[:, 0] * td.pitch_u) - (bd.origin_u + pb[:, 0] * bd.pitch_u)
    drift["piercing_v"] = (td.origin_v + pt[:, 1] * td.pitch_v) - (bd.origin_v + pb[:, 1] * bd.pitch_v)
    dp = t_orbit.params - b_orbit.params
    for i, n in enumerate(PARAM_NAMES):
        drift[f"rtk_{n}"] = np.degrees(wrap_angle(dp[:, i])) if n in ANGLE_PARAMS else dp[:, i]
    return drift


def _smoothed(g: np.ndarray, drift: dict, smooth_deg: float) -> dict[str, np.ndarray]:
    """Each drift's moving average over the compared views' gantry angles ``g`` (rad), periodic
    when they cover the circle."""
    full_t = _coverage(g)[0] if len(g) > 2 else False
    names = [q[0] for q in QUANTITIES]
    stacked = np.stack([drift[n] for n in names], 1)
    sm = moving_average(g, stacked, smooth_deg, full_t)
    return {n: sm[:, i] for i, n in enumerate(names)}


def _reprojection_shift(t_orbit: Orbit, b_orbit: Orbit, grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Reprojection shift of the held-out FOV points, mm at the isocentre: ``(shift (M,), s_pts (M, P))``,
    the per-view RMS over the points and each point's shift."""
    d = t_orbit.project(grid) - b_orbit.project(grid)
    d_mm = np.stack([d[..., 0] * b_orbit.detector.pitch_u, d[..., 1] * b_orbit.detector.pitch_v], -1)
    mag = (b_orbit.param("sid") / b_orbit.param("sdd"))[:, None]
    s_pts = np.linalg.norm(d_mm, axis=-1) * mag  # (M, P)
    shift = np.sqrt(np.mean(s_pts ** 2, axis=1))
    return shift, s_pts


def _drift_checks(shift: np.ndarray, drift: dict, smoothed: dict, gdeg: np.ndarray, *, tol_mm: float,
                  tol_deg: float, strict: bool) -> list[Check]:
    """The reprojection-shift check, then one check per quantity on its smoothed drift's maximum."""
    checks = []
    iw = int(np.argmax(shift))
    checks.append(Check("compare", "reprojection_shift", float(shift[iw]), "mm", tol_mm, bool(shift[iw] <= tol_mm),
                        details={"at_gantry_deg": float(gdeg[iw]),
                                 "statistic": "max over views of the RMS over FOV points, at the isocentre"}))
    for name, units, gate in QUANTITIES:
        tol = tol_deg if units == "deg" else tol_mm
        a = np.abs(smoothed[name])
        i = int(np.argmax(a))
        checks.append(Check("compare", name, float(a[i]), units, tol, bool(a[i] <= tol), bool(gate or strict),
                            details={"at_gantry_deg": float(gdeg[i]), "raw_max": float(np.max(np.abs(drift[name]))),
                                     "mean": float(np.mean(drift[name]))}))
    return checks


def _coverage_checks(who: str, nom: Orbit, good: np.ndarray, max_filled_fraction: float,
                     max_gap_deg: float) -> list[Check]:
    """The two gating coverage checks of one flexmap (``who``: tonight / baseline): the share of
    views filled from neighbours and the widest arc without a measured view."""
    from .calibrate import coverage, coverage_within

    cov = coverage(nom, good, max_filled_fraction=max_filled_fraction, max_gap_deg=max_gap_deg)
    filled_ok, gap_ok = coverage_within(cov)
    at = cov["largest_gap_between_deg"]
    first = float(np.degrees(nom.param("gantry")[cov["filled_views"][0]]) % 360) if cov["filled_views"] else float("nan")
    return [Check("compare", f"filled_views_{who}", 100 * cov["filled_fraction"], "%",
                  100 * max_filled_fraction, filled_ok,
                  details={"at_gantry_deg": first, "views": cov["filled_views"],
                           "statistic": f"views filled from neighbours (not measured, not compared) in the "
                                        f"{who} flexmap"}),
            Check("compare", f"largest_gap_{who}", cov["largest_gap_deg"], "deg", max_gap_deg,
                  gap_ok,
                  details={"at_gantry_deg": float(at[0]) if at else float("nan"),
                           "statistic": f"widest gantry arc without a measured view in the {who} flexmap"})]


def _verdict(checks: list[Check]) -> tuple[list[str], str]:
    """The failed deciding checks' names and the verdict: pass, incomplete (only coverage failed) or drift."""
    failed = [c.name for c in checks if c.decides_verdict and not c.passed]
    coverage_only = bool(failed) and all(n.startswith(("filled_views_", "largest_gap_")) for n in failed)
    return failed, "pass" if not failed else ("incomplete" if coverage_only else "drift")


def _shift_summary(shift: np.ndarray, s_pts: np.ndarray, gdeg: np.ndarray, grid: np.ndarray) -> dict:
    """The summary's ``reprojection_shift_mm`` entry."""
    iw = int(np.argmax(shift))
    return {"max": float(shift.max()), "rms": float(np.sqrt(np.mean(shift ** 2))),
            "worst_point_max": float(s_pts.max()), "at_gantry_deg": float(gdeg[iw]),
            "points": int(grid.shape[0])}


def compare_flexmaps(baseline, tonight, **kw) -> Comparison:
    """Read two ``cbctcal-flexmap`` files and compare them (see :func:`compare_orbits`).

    Parameters
    ----------
    baseline, tonight : str or Path
        The two flexmap files.
    **kw
        Keywords of :func:`compare_orbits` (``tol_mm``, ``tol_deg``, ``smooth_deg``, ...).

    Returns
    -------
    Comparison

    Raises
    ------
    FormatError
        A file that is not a readable flexmap (:func:`cbctcal.io.read_flexmap`).
    CompareError
        As :func:`compare_orbits`.
    """
    from .io import read_flexmap

    return compare_flexmap_files(read_flexmap(baseline), read_flexmap(tonight), baseline, tonight, **kw)


def compare_flexmap_files(b, t, baseline, tonight, **kw) -> Comparison:
    """Compare two flexmaps already read (:class:`cbctcal.io.FlexmapFile`), ``baseline`` and
    ``tonight`` being their paths (for the summary); see :func:`compare_flexmaps`.

    Parameters
    ----------
    b, t : FlexmapFile
        The baseline's and tonight's flexmaps, read.
    baseline, tonight : str or Path
        Their paths.
    **kw
        Keywords of :func:`compare_orbits`.

    Returns
    -------
    Comparison
        With the files' provenance in its summary (``baseline``, ``tonight``) and a ``note`` when
        their panels differ.

    Raises
    ------
    CompareError
        As :func:`compare_orbits`.
    """
    bd, td = b.orbit.detector, t.orbit.detector
    if not _same_panel(bd, td):
        note = (f"detectors differ ({bd.n_u} x {bd.n_v} at {bd.pitch_u:g} mm vs {td.n_u} x {td.n_v} at {td.pitch_u:g} mm): "
                "compared in mm, tonight's geometry expressed on the baseline's panel")
    else:
        note = None
    c = compare_orbits(b.orbit, b.nominal, t.orbit, t.nominal, base_good=_good(b), tonight_good=_good(t), **kw)
    c.summary.baseline, c.summary.tonight = ({"file": str(path), "created": fm.provenance.get("created"),
                                              "method": fm.method, "views": len(fm.orbit),
                                              "command": fm.provenance.get("command"),
                                              "cbctcal_version": fm.provenance.get("cbctcal_version")}
                                             for fm, path in ((b, baseline), (t, tonight)))
    if note:
        c.summary.note = note
    return c


def _same_panel(a, b) -> bool:
    """Whether two detectors have the same pixel grid (size, pitch and origin)."""
    return ((a.n_u, a.n_v) == (b.n_u, b.n_v) and np.allclose([a.pitch_u, a.pitch_v], [b.pitch_u, b.pitch_v], rtol=1e-9)
            and np.allclose([a.origin_u, a.origin_v], [b.origin_u, b.origin_v], rtol=0, atol=1e-6))


def write_drift_table(path, c: Comparison, *, force: bool = False) -> None:
    """Per-view drift as CSV: view, gantry, reprojection shift, then raw and smoothed drift per quantity.

    Parameters
    ----------
    path : str or Path
        The CSV file, written atomically.
    c : Comparison
        The comparison.
    force : bool
        Whether an existing file may be replaced.

    Raises
    ------
    FormatError
        The file exists without ``force``, or cannot be written (:func:`cbctcal.io.atomic_outputs`).
    """
    import csv

    from .io import atomic_outputs

    names = [q[0] for q in QUANTITIES]
    units = {q[0]: q[1] for q in QUANTITIES}
    with atomic_outputs([path], force) as (tmp,):
        with open(tmp, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["view", "nominal_gantry_deg", "reprojection_shift_mm"]
                       + [f"{n}_{units[n]}" for n in names] + [f"{n}_smoothed_{units[n]}" for n in names])
            for i in range(len(c.views)):
                w.writerow([int(c.views[i]), f"{c.gantry_deg[i]:.6f}", f"{c.shift_mm[i]:.6g}"]
                           + [f"{c.drift[n][i]:.6g}" for n in names] + [f"{c.smoothed[n][i]:.6g}" for n in names])

"""The paper's experiment in simulation: full 9-DOF calibration against a single-BB correction.

Cho et al. (Med Phys 32:968, 2005) scanned a thin steel wire on a bench whose source and detector
were perturbed during the rotation and reported that the full calibration improved the wire's FWHM
by 27.5 % and its contrast by 52.8 % over a single-BB correction (Fahrig & Holdsworth 2000).

:func:`run_experiment` does the same in simulation, through the project's own steps and files:
simulate one seeded scan of the cho24 phantom with a flexmap (source and detector perturbed as
functions of gantry angle, plus jitter) -> detect the BBs -> calibrate three ways (``single-bb``,
``refine``, ``smooth``) -> reconstruct five ways (nominal, single-BB, refine, smooth, true geometry)
-> measure each with :mod:`cbctcal.qa` (wire FWHM, contrast, CNR; BB position error after a rigid
fit). Only regions of interest are reconstructed (the wire at a fine voxel, a small cube about
every BB), all five geometries in one pass over the projections, each view filtered once per
geometry.
"""

from __future__ import annotations

import math
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from .checks import Check, finite_or_none
from .errors import CbctcalError
from .geometry import Detector, circular_orbit
from .flex import FlexModel
from .rotations import rigid_fit
from .phantom import Cylinder, load_phantom
from .qa import QASettings, evaluate, measure_bbs, measure_wire, moved_wire, world_wire
from .grid import Volume
from .reconstruct import reconstruct_regions
from .simulate import SCAN_DEFAULTS

#: Cho et al. 2005 (abstract): improvement of the full calibration over a single-BB correction.
PAPER_FWHM_IMPROVEMENT_PCT = 27.5
PAPER_CONTRAST_INCREASE_PCT = 52.8

CASES = ("nominal", "single-bb", "refine", "smooth", "true")
CASE_LABELS = {"nominal": "nominal geometry", "single-bb": "single-BB correction",
               "refine": "full 9-DOF (refine)", "smooth": "full 9-DOF (smooth)", "true": "true geometry"}
FULL = ("refine", "smooth")


class ExperimentError(CbctcalError, ValueError):
    """Settings the experiment cannot run with."""


@dataclass(frozen=True)
class Scenario:
    """The simulated scan and how it is measured (defaults: `cbctcal simulate`'s linac geometry).

    views, cols, rows : the scan's views and the panel's columns and rows.
    pitch : the panel's pixel pitch, mm; ``sid``, ``sdd`` : source-isocentre and source-detector
        distances, mm.
    flexmap, flex_scale : the simulated perturbation (a :meth:`cbctcal.flex.FlexModel.from_spec`
        spec) and a factor on it.
    i0, noise, blur_px, seed : unattenuated photons per pixel, Poisson noise, the Gaussian blur
        (sigma, px) and the simulation's seed.
    phantom : the phantom's name (it needs a wire).
    wire_voxel, wire_slice_step : the wire region's voxel across the wire and its slice step along
        it, mm; ``wire_search`` : the qa search radius about the wire, mm.
    bb_voxel : the BB cubes' voxel, mm (coarser where a smeared BB needs a larger cube).
    window : the reconstruction's filter window.
    """

    views: int = SCAN_DEFAULTS.views
    cols: int = SCAN_DEFAULTS.cols
    rows: int = SCAN_DEFAULTS.rows
    pitch: float = SCAN_DEFAULTS.pitch
    sid: float = 1000.0
    sdd: float = 1536.0
    flexmap: str = SCAN_DEFAULTS.flexmap
    flex_scale: float = SCAN_DEFAULTS.flex_scale
    i0: float = 1e5
    noise: bool = True
    blur_px: float = 0.0
    seed: int = 0
    phantom: str = SCAN_DEFAULTS.phantom
    wire_voxel: float = 0.15
    wire_slice_step: float = 2.5
    wire_search: float = 4.0
    bb_voxel: float = 0.3
    window: str = "ram-lak"

    def __post_init__(self):
        if self.views < 8:
            raise ExperimentError("the experiment needs at least 8 views")
        for k in ("pitch", "wire_voxel", "wire_slice_step", "bb_voxel", "flex_scale", "i0"):
            if not getattr(self, k) > 0:
                raise ExperimentError(f"{k.replace('_', ' ')} must be positive")


@dataclass
class ExperimentResult:
    """Per case a :class:`cbctcal.qa.QAReport`; the improvements and checks; timings (s).

    scenario : the :class:`Scenario` run.
    reports : case (:data:`CASES`) -> its :class:`cbctcal.qa.QAReport`.
    timings : step -> seconds.
    calibration : method -> ``views_good``, ``residual_rms_px`` and ``reprojection_vs_truth_px``.
    workdir : where the intermediate files were kept, None when they were not.
    """

    scenario: Scenario
    reports: dict
    timings: dict
    calibration: dict = field(default_factory=dict)
    workdir: str | None = None

    def value(self, case: str, name: str) -> float:
        """One measurement of one case.

        Parameters
        ----------
        case : str
            One of :data:`CASES`.
        name : str
            A qa measurement's name (e.g. ``"wire_fwhm_mm"``).

        Returns
        -------
        float
            Its value, in the measurement's units.
        """
        return self.reports[case].value(name)

    def improvement(self, full: str) -> dict:
        """In the paper's terms: FWHM improvement and contrast increase of ``full`` over single-BB, %.

        Parameters
        ----------
        full : str
            A full calibration's case, ``"refine"`` or ``"smooth"`` (:data:`FULL`).

        Returns
        -------
        dict
            ``fwhm_improvement_pct`` (``100 (single-bb - full) / single-bb``) and
            ``contrast_increase_pct`` (``100 (full - single-bb) / single-bb``).
        """
        f_sb, f_full = self.value("single-bb", "wire_fwhm_mm"), self.value(full, "wire_fwhm_mm")
        c_sb, c_full = self.value("single-bb", "wire_contrast"), self.value(full, "wire_contrast")
        return {"fwhm_improvement_pct": 100 * (f_sb - f_full) / f_sb,
                "contrast_increase_pct": 100 * (c_full - c_sb) / c_sb}

    def check_list(self) -> list[Check]:
        """The requirements (docs/QA.md, `cbctcal experiment`): full within 3 % of true in FWHM
        and contrast (value: the difference, %); the FWHM ordering true <= full < single-BB < nominal.

        Returns
        -------
        list of Check
            Three per full calibration (:data:`FULL`): FWHM and contrast within 3 % of true, and the
            ordering (true within 1 % above full allowed).
        """
        out = []
        f = {c: self.value(c, "wire_fwhm_mm") for c in CASES}
        k = {c: self.value(c, "wire_contrast") for c in CASES}
        for full in FULL:
            for what, v in (("fwhm", f), ("contrast", k)):
                r = abs(v[full] / v["true"] - 1)
                out.append(Check("experiment", f"{full}_{what}_within_3pct_of_true", 100 * r, "%", 3.0, bool(r <= 0.03)))
            out.append(Check("experiment", f"fwhm_order_true<={full}<single-bb<nominal", None, "", None,
                             bool(f["true"] <= f[full] * 1.01 and f[full] < f["single-bb"] < f["nominal"])))
        return out

    @property
    def passed(self) -> bool:
        return all(c.passed for c in self.check_list())

    def rows(self) -> list[dict]:
        """The experiment's table, one row per case.

        Returns
        -------
        list of dict
            Per case of :data:`CASES`: ``case``, ``label``, ``fwhm_mm`` (and its spread
            ``fwhm_sd_mm``, NaN when not measured), ``fwhm_vs_true_pct``, ``contrast``, ``cnr``,
            ``mtf50_lp_mm``, ``bb_rms_mm``, ``bb_max_mm`` and ``bb_size_ratio``.
        """
        out = []
        f_true = self.value("true", "wire_fwhm_mm")
        for c in CASES:
            r = self.reports[c]
            fw = r.measurement("wire_fwhm_mm")
            out.append({"case": c, "label": CASE_LABELS[c],
                        "fwhm_mm": fw.value,
                        "fwhm_sd_mm": float(fw.details["spread"]) if fw.details.get("spread") is not None else float("nan"),
                        "fwhm_vs_true_pct": 100 * (fw.value / f_true - 1),
                        "contrast": r.value("wire_contrast"), "cnr": r.value("wire_cnr"),
                        "mtf50_lp_mm": r.value("wire_mtf50_lp_mm"),
                        "bb_rms_mm": r.value("bb_error_rms_mm"), "bb_max_mm": r.value("bb_error_max_mm"),
                        "bb_size_ratio": r.value("bb_apparent_size_ratio")})
        return out

    def to_dict(self) -> dict:
        """JSON-ready (what ``cbctcal experiment --json`` prints after ``cbctcal_version``; non-finite
        values as None).

        Returns
        -------
        dict
            ``scenario``, ``rows``, ``improvement_over_single_bb``, ``paper``, ``contrast_reference``,
            ``checks`` (name -> passed), ``passed``, ``calibration``, ``timings_s``, ``workdir``.
        """
        from dataclasses import asdict

        return {"scenario": asdict(self.scenario),
                "rows": [{k: finite_or_none(v) for k, v in r.items()} for r in self.rows()],
                "improvement_over_single_bb": {m: {k: finite_or_none(v) for k, v in self.improvement(m).items()}
                                               for m in FULL},
                "paper": {"fwhm_improvement_pct": PAPER_FWHM_IMPROVEMENT_PCT,
                          "contrast_increase_pct": PAPER_CONTRAST_INCREASE_PCT},
                "contrast_reference": self.reports["true"].wire.contrast_reference_kind,
                "checks": {c.name: c.passed for c in self.check_list()}, "passed": self.passed, "calibration": self.calibration,
                "timings_s": {k: round(v, 2) for k, v in self.timings.items()}, "workdir": self.workdir}


# --------------------------------------------------------------------------------------------
# Regions of interest and the one-pass reconstruction
# --------------------------------------------------------------------------------------------

def wire_roi(w: Cylinder, sc: Scenario, settings: QASettings) -> Volume:
    """The wire's neighbourhood at ``wire_voxel`` (x, z) and ``wire_slice_step`` (y), over its length
    and within the axial field of view (the slab every view sees at the wire's distance from the axis).

    Parameters
    ----------
    w : Cylinder
        The wire as placed in the scan (mm).
    sc : Scenario
        The scan's panel and distances, the voxel and the slice step.
    settings : QASettings
        Its ``search_radius``, ``patch_radius`` and ``end_margin`` (mm) size the region.

    Returns
    -------
    Volume
        The region's grid (mm).
    """
    c = np.asarray(w.center, float)
    half = settings.search_radius + settings.patch_radius + 1.0
    n_xz = int(math.ceil(2 * half / sc.wire_voxel)) + 1
    r_out = float(np.hypot(c[0], c[2])) + half
    fov = sc.rows * sc.pitch / 2 * (sc.sid - r_out) / sc.sdd - 1.0
    reach = min(w.length / 2 - settings.end_margin, fov - abs(c[1]))
    n_y = int(math.floor(2 * reach / sc.wire_slice_step)) + 1
    return Volume.centred((n_xz, n_y, n_xz), (sc.wire_voxel, sc.wire_slice_step, sc.wire_voxel), (c[0], c[1], c[2]))


def bb_rois(centres: np.ndarray, search_radius: np.ndarray, voxel: float) -> list[Volume]:
    """A cube about every BB centre holding :func:`cbctcal.qa.measure_bb`'s search ball.

    Parameters
    ----------
    centres : (M, 3) ndarray
        Where each BB is expected, mm.
    search_radius : float or (M,) ndarray
        The search ball's radius, mm.
    voxel : float
        The cubes' voxel, mm.

    Returns
    -------
    list of Volume
        One grid per BB.
    """
    out = []
    for x, s in zip(centres, np.broadcast_to(search_radius, (len(centres),))):
        n = int(math.ceil(2 * (s + 2 * voxel) / voxel)) + 1
        out.append(Volume.centred((n, n, n), voxel, tuple(float(c) for c in x)))
    return out


def triangulate(orbit, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where each BB lands in a reconstruction with ``orbit``: the point nearest (least squares) to
    the rays from each view's source through the BB's detected centre. ``uv`` (N, M, 2) px, NaN
    where not detected. Returns (M, 3) mm and (M,) the rays' RMS distance from it, mm (how far
    the BB is smeared by this geometry); NaN for a BB seen in fewer than 2 views.

    Parameters
    ----------
    orbit : Orbit
        The geometry (N views).
    uv : (N, M, 2) ndarray
        The BBs' detected centres, px (NaN where not detected).

    Returns
    -------
    points : (M, 3) ndarray
        The rays' meeting point per BB, mm.
    spread : (M,) ndarray
        The rays' RMS distance from it, mm.
    """
    det = orbit.detector
    src = orbit.source_positions()
    du, dv, _ = orbit.detector_axes()
    o = orbit.detector_origins()
    out = np.full((uv.shape[1], 3), np.nan)
    spread = np.full(uv.shape[1], np.nan)
    for m in range(uv.shape[1]):
        ok = np.all(np.isfinite(uv[:, m]), 1)
        if ok.sum() < 2:
            continue
        p = (o[ok] + (det.origin_u + uv[ok, m, 0] * det.pitch_u)[:, None] * du[ok]
             + (det.origin_v + uv[ok, m, 1] * det.pitch_v)[:, None] * dv[ok])
        d = p - src[ok]
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        a = np.eye(3)[None] - d[:, :, None] * d[:, None, :]
        out[m] = np.linalg.solve(a.sum(0), np.einsum("kij,kj->i", a, src[ok]))
        spread[m] = np.sqrt(np.mean(np.sum(np.einsum("kij,kj->ki", a, out[m] - src[ok]) ** 2, 1)))
    return out, spread


# --------------------------------------------------------------------------------------------
# The experiment
# --------------------------------------------------------------------------------------------

#: The files a kept work directory receives.
WORK_FILES = ("scan.h5", "bbs.h5", *(f"flexmap_{m}.h5" for m in ("single-bb", "refine", "smooth")),
              *(f"wire_{c}.h5" for c in CASES))


def run_experiment(sc: Scenario | None = None, *, workdir: str | Path | None = None,
                   settings: QASettings | None = None, force: bool = False,
                   log: Callable[[str], None] | None = None) -> ExperimentResult:
    """Simulate, detect, calibrate, reconstruct five ways and measure (see the module docstring).

    ``workdir``: keep the intermediate files there (:data:`WORK_FILES`: scan, BBs, flexmaps, wire
    volumes; existing ones are refused unless ``force``); default a temporary directory, removed
    afterwards.

    Parameters
    ----------
    sc : Scenario, optional
        The scan and its measurement (default :class:`Scenario`).
    workdir : str or Path, optional
        An existing directory that keeps the intermediate files.
    settings : QASettings, optional
        The wire and BB measurement (default: :class:`~cbctcal.qa.QASettings` with
        ``search_radius = sc.wire_search``).
    force : bool, optional
        Overwrite experiment files already in ``workdir`` (default False).
    log : callable, optional
        Called with one line per step.

    Returns
    -------
    ExperimentResult
        The five cases' qa reports, the calibrations' figures and the timings.

    Raises
    ------
    ExperimentError
        A ``workdir`` that does not exist or already holds experiment files (without ``force``),
        or a phantom without a wire.
    """
    sc = sc or Scenario()
    settings = settings or QASettings(search_radius=sc.wire_search)
    say = log or (lambda s: None)
    if workdir is None:
        with tempfile.TemporaryDirectory(prefix="cbctcal-experiment-") as d:
            return _run(sc, Path(d), settings, say, keep=False)
    wd = Path(workdir)
    if not wd.is_dir():
        raise ExperimentError(f"work directory {wd} does not exist")
    there = [n for n in WORK_FILES if (wd / n).exists()]
    if there and not force:
        raise ExperimentError(f"{wd} already holds {there[0]} (and {len(there) - 1} more experiment files); "
                              "use --force to overwrite them")
    return _run(sc, wd, settings, say, keep=True)


def _run(sc: Scenario, wd: Path, settings: QASettings, say, keep: bool) -> ExperimentResult:
    from .calibrate import calibrate_file
    from .detect import detect_scan
    from .io import read_flexmap, write_bbs
    from .simulate import SimulationSettings, simulate_scan

    t = {}
    t0 = time.perf_counter()
    ph = load_phantom(sc.phantom)
    if not ph.wires:
        raise ExperimentError(f"phantom '{ph.name}' has no wire to measure")
    det = Detector(sc.cols, sc.rows, sc.pitch, sc.pitch)
    nominal = circular_orbit(sc.views, det, sid=sc.sid, sdd=sc.sdd)
    flex = FlexModel.from_spec(sc.flexmap)
    if sc.flex_scale != 1.0:
        flex = flex.scaled(sc.flex_scale)
    scan = wd / "scan.h5"
    say(f"simulate: {sc.views} views of {sc.cols} x {sc.rows} at {sc.pitch} mm, flexmap '{flex.name}', "
        f"I0 {sc.i0:g}, seed {sc.seed}")
    simulate_scan(scan, ph, nominal, flex, SimulationSettings(i0=sc.i0, noise=sc.noise, blur_sigma_px=sc.blur_px,
                                                              seed=sc.seed), force=True, command="cbctcal experiment")
    t["simulate"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    say("detect")
    dets, info = detect_scan(scan)
    bbs = wd / "bbs.h5"
    write_bbs(bbs, dets, info, force=True, command="cbctcal experiment")
    t["detect"] = time.perf_counter() - t0
    orbits = {"nominal": info.nominal}
    calib = {}
    for m in ("single-bb", "refine", "smooth"):
        t0 = time.perf_counter()
        say(f"calibrate --method {m}")
        out = wd / f"flexmap_{m}.h5"
        head = calibrate_file(bbs, out, method=m, force=True, command="cbctcal experiment").headline
        orbits[m] = read_flexmap(out).orbit
        calib[m] = {"views_good": head.views_good, "residual_rms_px": head.residual_rms_px,
                    "reprojection_vs_truth_px": (head.vs_truth or {}).get("reprojection_px")}
        t[f"calibrate {m}"] = time.perf_counter() - t0
    orbits["true"] = info.truth.orbit
    t0 = time.perf_counter()
    model = ph.world_bbs()
    cases, guesses, search, wires = {}, {}, {}, {}
    for case, orbit in orbits.items():
        # Each BB's region is centred where its detected rays meet under this geometry and holds
        # their spread (a wrong geometry smears a BB over several mm); the wire's region is placed
        # by the rigid motion of those points from the model (a wrong geometry also shifts the image).
        g, spread = triangulate(orbit, dets.uv)
        ok = np.all(np.isfinite(g), 1)
        guesses[case] = np.where(ok[:, None], g, model)
        search[case] = ph.bb_diameters + 1.5 + 2 * np.where(ok, spread, 2.0)
        vox = max(sc.bb_voxel, float(np.max(search[case])) / 16)
        rot, tr = rigid_fit(model[ok], g[ok]) if ok.sum() >= 3 else (np.eye(3), np.zeros(3))
        wires[case] = moved_wire(world_wire(ph), rot, tr)
        cases[case] = (orbit, [wire_roi(wires[case], sc, settings), *bb_rois(guesses[case], search[case], vox)])
    wroi = cases["true"][1][0]
    nvox = sum(v.n_voxels for v in cases["true"][1])
    say(f"reconstruct: {len(orbits)} geometries x (wire {wroi.shape[2]} x {wroi.shape[1]} x {wroi.shape[0]} at "
        f"{sc.wire_voxel} mm + {ph.n_bbs} BB cubes at {sc.bb_voxel} mm), {nvox / 1e6:.1f} Mvoxel each")
    vols = reconstruct_regions(scan, cases, window=sc.window)
    t["reconstruct"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    reports = {}
    for case in CASES:
        arrs = vols[case]
        wroi = cases[case][1][0]
        wr = measure_wire(arrs[0], wroi, wires[case], bb_centres=guesses[case], bb_radii=ph.bb_diameters / 2,
                          settings=settings)
        br = measure_bbs(None, None, ph, rois=list(zip(arrs[1:], cases[case][1][1:])), search_radius=search[case],
                         guesses=guesses[case])
        reports[case] = evaluate(wr, br, input=f"{case} ({CASE_LABELS[case]})", info={"geometry": case})
        if keep:
            _save_wire_volume(wd / f"wire_{case}.h5", arrs[0], wroi, orbits[case], case, info, sc)
    t["qa"] = time.perf_counter() - t0
    t["total"] = sum(t.values())
    return ExperimentResult(sc, reports, t, calib, str(wd) if keep else None)


def _save_wire_volume(path, data, grid: Volume, orbit, case: str, info, sc: Scenario) -> None:
    from .io import VolumeFile, write_volume

    write_volume(path, VolumeFile(data, np.array(grid.spacing), np.array(grid.origin), orbit, case,
                                  {"window": sc.window, "region": "wire (cbctcal experiment)"}, info.phantom,
                                  info.truth, str(info.path)), force=True, command="cbctcal experiment")


def format_table(res: ExperimentResult) -> str:
    """The experiment's table as Markdown (for the README and a terminal).

    Parameters
    ----------
    res : ExperimentResult
        A run of :func:`run_experiment`.

    Returns
    -------
    str
        The per-case table and the improvements of the full calibrations beside the paper's.
    """
    lines = ["| case | wire FWHM (mm) | vs true | contrast | CNR | MTF50 (lp/mm) | BB error RMS / max (mm) |",
             "|---|---|---|---|---|---|---|"]
    for r in res.rows():
        lines.append(f"| {r['label']} | {r['fwhm_mm']:.3f} ± {r['fwhm_sd_mm']:.3f} | {r['fwhm_vs_true_pct']:+.1f} % | "
                     f"{r['contrast']:.3f} | {r['cnr']:.1f} | {r['mtf50_lp_mm']:.2f} | "
                     f"{r['bb_rms_mm']:.3f} / {r['bb_max_mm']:.3f} |")
    lines.append("")
    lines.append("| full calibration over single-BB | FWHM improvement | contrast increase |")
    lines.append("|---|---|---|")
    for m in FULL:
        imp = res.improvement(m)
        lines.append(f"| {CASE_LABELS[m]} | {imp['fwhm_improvement_pct']:.1f} % | {imp['contrast_increase_pct']:.1f} % |")
    lines.append(f"| Cho et al. 2005 (bench, measured) | {PAPER_FWHM_IMPROVEMENT_PCT} % | {PAPER_CONTRAST_INCREASE_PCT} % |")
    return "\n".join(lines)

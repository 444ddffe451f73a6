"""Human and machine summaries of files and results (used by the CLI; usable from Python).

:func:`file_summary` (what ``cbctcal info`` prints) gives one :class:`~cbctcal.results.Result` per
kind of file: :class:`ScanSummary`, :class:`BbsSummary`, :class:`FlexmapSummary`,
:class:`VolumeSummary` and :class:`PhantomSummary`; their ``to_dict()`` is ``cbctcal info --json``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .geometry import ANGLE_PARAMS, PARAM_NAMES, wrap_angle
from .flex import FLEX_CHANNELS, FLEX_UNITS
from .io import FormatError, file_schema, read_scan_info
from .results import Result, rfield


@dataclass
class FileProvenance(Result):
    """Where an HDF5 file came from (the first keys of its summary).

    Attributes
    ----------
    file : str
        The file's path.
    schema : str or None
        Its schema (docs/FORMAT.md).
    schema_version : int or None
        The schema's version.
    made_by : str or None
        The program that wrote it (its ``creator``).
    command : str or None
        The command line that made it.
    created : str or None
        When (ISO 8601).
    """

    file: str
    schema: str | None
    schema_version: int | None
    made_by: str | None
    command: str | None
    created: str | None


@dataclass
class OrbitFacts(Result):
    """An orbit in a line: views, gantry range, panel, mean SID and SDD.

    Attributes
    ----------
    views : int
        Its views.
    gantry_deg : list of float
        The smallest and largest gantry angle.
    detector : str
        The panel (``"N x M px at P x Q mm"``).
    sid_mm, sdd_mm : float
        The mean source-isocentre and source-detector distances.
    """

    views: int
    gantry_deg: list
    detector: str
    sid_mm: float
    sdd_mm: float


@dataclass
class DefectSummary(Result):
    """A scan's defect map in numbers (:attr:`ScanSummary.defects`).

    Attributes
    ----------
    defect_pixels : int
        The defective pixels.
    defect_fraction : float
        Their fraction of the panel.
    defects_by_cause : str
        The counts per cause, in a line (``"none"`` when no cause has one).
    defects : dict
        ``total`` and the count per cause.
    """

    defect_pixels: int
    defect_fraction: float
    defects_by_cause: str
    defects: dict


@dataclass
class ScanSummary(Result):
    """A scan file (:func:`scan_summary`).

    Attributes
    ----------
    provenance : FileProvenance
        Where it came from (written in place).
    kind : str
        ``"intensity"`` or ``"line_integral"``.
    i0 : float or None
        Bare-beam counts.
    orbit : OrbitFacts
        The nominal orbit (written in place).
    phantom : str or None
        The phantom's name.
    bbs : int or None
        Its BBs.
    truth : bool
        Whether the scan holds a simulation's truth.
    flexmap : str or None
        A simulated scan's true flexmap's name (None, and not written, otherwise).
    flexmap_peak : dict or None
        Channel -> ``{"max_abs": float, "units": str}`` (with ``flexmap``).
    true_vs_nominal : dict or None
        :func:`deviation_from_nominal` of the true orbit (with ``flexmap``).
    defects : DefectSummary or None
        The defect map's counts (written in place; None, and nothing written, without a map).
    """

    provenance: FileProvenance = rfield(flatten=True)
    kind: str = ""
    i0: float | None = None
    orbit: OrbitFacts = rfield(None, flatten=True)
    phantom: str | None = None
    bbs: int | None = None
    truth: bool = False
    flexmap: str | None = rfield(None, omit="none")
    flexmap_peak: dict | None = rfield(None, omit="none")
    true_vs_nominal: dict | None = rfield(None, omit="none")
    defects: DefectSummary | None = rfield(None, flatten=True)


@dataclass
class BbsSummary(Result):
    """A BB file (:func:`bbs_summary`).

    Attributes
    ----------
    provenance : FileProvenance
        Where it came from (written in place).
    scan_file : str or None
        The scan it was detected in.
    orbit : OrbitFacts
        The nominal orbit (written in place).
    phantom : str
        The phantom's name.
    bbs : int
        Its BBs.
    labelling, found_per_view_min, found_per_view_median, views_ok, views_not_ok, sigma_median_px, status_counts
        As :class:`cbctcal.detect.DetectSummary`.
    labels_ambiguity : str
        What no image of the phantom can tell apart ("" when nothing).
    warnings : list of str
        Detection's warnings.
    truth : bool
        Whether the file holds a simulation's truth.
    """

    provenance: FileProvenance = rfield(flatten=True)
    scan_file: str | None = None
    orbit: OrbitFacts = rfield(None, flatten=True)
    phantom: str = ""
    bbs: int = 0
    labelling: str = ""
    found_per_view_min: int = 0
    found_per_view_median: float = 0.0
    views_ok: int = 0
    views_not_ok: int = 0
    sigma_median_px: float | None = None
    status_counts: dict = rfield(default_factory=dict)
    labels_ambiguity: str = ""
    warnings: list = rfield(default_factory=list)
    truth: bool = False


@dataclass
class FlexmapSummary(Result):
    """A flexmap file (:func:`flexmap_summary`).

    Attributes
    ----------
    provenance : FileProvenance
        Where it came from (written in place).
    bbs_file : str or None
        The BB file it was calibrated from.
    method : str
        The calibration method.
    orbit : OrbitFacts
        The nominal orbit (written in place).
    phantom : str or None
        The phantom's name.
    residual_rms_px_median, residual_rms_px_max : float or None
        The views' BB residuals (RMS, px): median and largest (None without a finite one).
    views_flagged_bad : int
        Views flagged as not calibrated.
    views_filled : int
        Views filled from their neighbours.
    filled_views : list of int
        Those views (the first 1000).
    measured_phantom : bool
        Whether the file holds a phantom measured by ``--refine-phantom``.
    orbit_summary : dict
        What the file's summary says of the orbit, those of ``mean_sid_mm``, ``mean_sdd_mm``,
        ``isocentre_mm``, ``detector_axis_tilt_deg``, ``source_deviation_rms_mm`` and
        ``detector_deviation_rms_mm`` it has (written in place).
    vs_truth : dict or None
        For a simulated scan: the error against the truth per quantity (None, and not written, otherwise).
    """

    provenance: FileProvenance = rfield(flatten=True)
    bbs_file: str | None = None
    method: str = ""
    orbit: OrbitFacts = rfield(None, flatten=True)
    phantom: str | None = None
    residual_rms_px_median: float | None = None
    residual_rms_px_max: float | None = None
    views_flagged_bad: int = 0
    views_filled: int = 0
    filled_views: list = rfield(default_factory=list)
    measured_phantom: bool = False
    orbit_summary: dict = rfield(default_factory=dict, flatten=True)
    vs_truth: dict | None = rfield(None, omit="none")


@dataclass
class VolumeSummary(Result):
    """A volume file (:func:`volume_summary`).

    Attributes
    ----------
    provenance : FileProvenance
        Where it came from (written in place).
    scan_file : str or None
        The scan reconstructed.
    geometry : str or None
        The geometry it was reconstructed with.
    size_xyz : list of int
        Voxels along x, y, z.
    voxel_mm, origin_mm : list of float
        The voxel's size and the first voxel's centre, mm.
    extent_mm : list of list of float
        Per axis, the first and last voxel centre, mm.
    value_range_per_mm : list of float or None
        The smallest and largest finite value, 1/mm (None: none finite).
    nonfinite_voxels : int
        Voxels that are not finite.
    views : int
        Views backprojected.
    phantom : str or None
        The phantom's name.
    truth : bool
        Whether the file holds a simulation's truth.
    settings : dict
        The reconstruction's ``window`` and ``weights``, those the file has (written in place).
    """

    provenance: FileProvenance = rfield(flatten=True)
    scan_file: str | None = None
    geometry: str | None = None
    size_xyz: list = rfield(default_factory=list)
    voxel_mm: list = rfield(default_factory=list)
    origin_mm: list = rfield(default_factory=list)
    extent_mm: list = rfield(default_factory=list)
    value_range_per_mm: list | None = None
    nonfinite_voxels: int = 0
    views: int = 0
    phantom: str | None = None
    truth: bool = False
    settings: dict = rfield(default_factory=dict, flatten=True)


@dataclass
class PhantomSummary(Result):
    """A phantom file (:func:`phantom_summary`).

    Attributes
    ----------
    file : str
        The file, or the built-in phantom's name.
    schema : str or None
        Its schema (``cbctcal-phantom``).
    schema_version : int or None
        The schema's version.
    name, kind, description : str or None
        The phantom's name, kind of layout and description.
    bbs, rings, marker_bbs, wires, tubes : int
        Its BBs, BB rings, marker BBs, wires and tubes.
    bb_diameter_mm : list of float
        The BB diameters (the first 10).
    pose_offset_mm, pose_tilt_deg : list of float
        The pose its file gives.
    """

    file: str
    schema: str | None
    schema_version: int | None
    name: str
    kind: str | None
    description: str | None
    bbs: int
    rings: int
    marker_bbs: int
    wires: int
    tubes: int
    bb_diameter_mm: list
    pose_offset_mm: list
    pose_tilt_deg: list


def file_summary(path: str | Path) -> ScanSummary | BbsSummary | FlexmapSummary | VolumeSummary | PhantomSummary:
    """Any cbctcal file's summary (what ``cbctcal info`` prints): scan, BB file, flexmap, volume
    or phantom JSON, told apart by their ``schema`` (docs/FORMAT.md). Reads and checks the file.

    Parameters
    ----------
    path : str or Path
        The file.

    Returns
    -------
    ScanSummary, BbsSummary, FlexmapSummary, VolumeSummary or PhantomSummary
        The summary of its kind (:func:`scan_summary`, :func:`bbs_summary`, :func:`flexmap_summary`,
        :func:`volume_summary` or :func:`phantom_summary`).

    Raises
    ------
    FormatError
        Not a cbctcal file, or not a valid one of its schema.
    """
    schema = file_schema(path)
    kinds = {"cbctcal-scan": scan_summary, "cbctcal-bbs": bbs_summary, "cbctcal-flexmap": flexmap_summary,
             "cbctcal-volume": volume_summary, "cbctcal-phantom": phantom_summary}
    if schema not in kinds:
        raise FormatError(f"{path} is not a cbctcal file (" + (f"schema {schema!r}, known: {', '.join(kinds)})"
                                                               if schema else "it names no schema)"))
    return kinds[schema](path)


def _provenance(path, prov: dict) -> FileProvenance:
    return FileProvenance(str(path), prov.get("schema"), prov.get("schema_version"), prov.get("creator"),
                          prov.get("command"), prov.get("created"))


def _orbit_facts(nom) -> OrbitFacts:
    det = nom.detector
    g = np.degrees(nom.param("gantry"))
    return OrbitFacts(len(nom), [float(g.min()), float(g.max())],
                      f"{det.n_u} x {det.n_v} px at {det.pitch_u:g} x {det.pitch_v:g} mm",
                      float(np.mean(nom.param("sid"))), float(np.mean(nom.param("sdd"))))


def _finite_stats(a) -> dict:
    """Median and max of the finite values (None when there are none): no warnings on all-NaN."""
    a = np.asarray(a, float)
    a = a[np.isfinite(a)]
    return {"median": float(np.median(a)) if a.size else None, "max": float(a.max()) if a.size else None}


def bbs_summary(path: str | Path) -> BbsSummary:
    """A BB file (``cbctcal detect``): views, BBs found, why some were not, the scan it came from.

    Parameters
    ----------
    path : str or Path
        The file.

    Returns
    -------
    BbsSummary
        The file's provenance (file, schema, schema_version, made_by, command, created) and the
        orbit's, the phantom's and the detections' facts.

    Raises
    ------
    FormatError
        Not a readable, valid file of that kind (docs/FORMAT.md).
    """
    from .detect import summarise
    from .io import read_bbs

    bf = read_bbs(path)
    d = summarise(bf.detections)
    return BbsSummary(
        provenance=_provenance(path, bf.provenance), scan_file=bf.scan_file, orbit=_orbit_facts(bf.nominal),
        phantom=bf.phantom.name, bbs=bf.phantom.n_bbs, labelling=d.labelling,
        found_per_view_min=d.found_per_view_min, found_per_view_median=d.found_per_view_median,
        views_ok=d.views_ok, views_not_ok=d.views_not_ok, sigma_median_px=d.sigma_median_px,
        status_counts=d.status_counts, labels_ambiguity=d.labels.ambiguity, warnings=d.warnings,
        truth=bf.truth is not None)


def flexmap_summary(path: str | Path) -> FlexmapSummary:
    """A flexmap file (``cbctcal calibrate``): method, residuals, flagged and filled views, the
    orbit's summary and, for a simulated scan, the error against the truth.

    Parameters
    ----------
    path : str or Path
        The file.

    Returns
    -------
    FlexmapSummary
        The file's provenance (file, schema, schema_version, made_by, command, created) and the
        method, residuals (px), flagged and filled views, the orbit's summary and ``vs_truth``.

    Raises
    ------
    FormatError
        Not a readable, valid file of that kind (docs/FORMAT.md).
    """
    from .calib.common import BAD_FLAGS, FLAG_FILLED
    from .io import read_flexmap

    fm = read_flexmap(path)
    flags = np.asarray(fm.flags, int)
    filled = np.flatnonzero(flags & FLAG_FILLED)
    res = _finite_stats(fm.rms_px)
    out = FlexmapSummary(
        provenance=_provenance(path, fm.provenance), bbs_file=fm.bbs_file, method=fm.method,
        orbit=_orbit_facts(fm.nominal), phantom=fm.phantom.name if fm.phantom else None,
        residual_rms_px_median=res["median"], residual_rms_px_max=res["max"],
        views_flagged_bad=int(np.sum((flags & BAD_FLAGS) != 0)), views_filled=int(filled.size),
        filled_views=[int(i) for i in filled][:1000], measured_phantom=fm.measured_phantom is not None)
    for k in ("mean_sid_mm", "mean_sdd_mm", "isocentre_mm", "detector_axis_tilt_deg", "source_deviation_rms_mm",
              "detector_deviation_rms_mm"):
        if getattr(fm.summary, k) is not None:
            out.orbit_summary[k] = getattr(fm.summary, k)
    if fm.accuracy is not None and fm.accuracy.to_dict():  # the errors that have an RMS
        out.vs_truth = {k: fm.accuracy.error(k).to_dict() for k in fm.accuracy.rms()}
    return out


def volume_summary(path: str | Path) -> VolumeSummary:
    """A volume file (``cbctcal reconstruct``): size, voxel, extent, the geometry it was made with.

    Parameters
    ----------
    path : str or Path
        The file.

    Returns
    -------
    VolumeSummary
        The file's provenance (file, schema, schema_version, made_by, command, created) and size,
        voxel (mm), extent (mm), value range (1/mm) and the geometry.

    Raises
    ------
    FormatError
        Not a readable, valid file of that kind (docs/FORMAT.md).
    """
    from .io import read_volume

    vf = read_volume(path)
    nz, ny, nx = vf.data.shape
    sp, org = np.asarray(vf.spacing, float), np.asarray(vf.origin, float)
    fin = vf.data[np.isfinite(vf.data)]
    return VolumeSummary(
        provenance=_provenance(path, vf.provenance), scan_file=vf.scan_file, geometry=vf.geometry_source,
        size_xyz=[nx, ny, nz], voxel_mm=sp.tolist(), origin_mm=org.tolist(),
        extent_mm=[[float(org[i]), float(org[i] + (n - 1) * sp[i])] for i, n in enumerate((nx, ny, nz))],
        value_range_per_mm=[float(fin.min()), float(fin.max())] if fin.size else None,
        nonfinite_voxels=int(vf.data.size - fin.size), views=len(vf.orbit),
        phantom=vf.phantom.name if vf.phantom else None, truth=vf.truth is not None,
        settings={k: vf.settings[k] for k in ("window", "weights") if k in vf.settings})


def phantom_summary(path: str | Path) -> PhantomSummary:
    """A phantom file (JSON, ``cbctcal-phantom``): its BBs, rings, wires and pose.

    Parameters
    ----------
    path : str or Path
        A phantom JSON file, or a built-in phantom's name.

    Returns
    -------
    PhantomSummary
        Its schema, name, kind, BBs, rings, wires, tubes, BB diameters (mm) and pose (mm, deg).

    Raises
    ------
    PhantomError
        No such phantom, or not a valid phantom file (docs/PHANTOM.md).
    """
    from .phantom import load_phantom

    ph = load_phantom(path)
    src = ph.source if isinstance(ph.source, dict) else {}
    rings = sorted({int(r) for r in ph.bb_labels[:, 0] if r >= 0})
    return PhantomSummary(
        file=str(path), schema=src.get("schema"), schema_version=src.get("schema_version"), name=ph.name,
        kind=src.get("kind"), description=ph.description, bbs=ph.n_bbs, rings=len(rings),
        marker_bbs=int(np.sum(ph.is_marker)), wires=len(ph.wires), tubes=len(ph.tubes),
        bb_diameter_mm=sorted({float(d) for d in ph.bb_diameters})[:10], pose_offset_mm=list(ph.pose.offset),
        pose_tilt_deg=list(ph.pose.tilt_deg))


def scan_summary(path: str | Path) -> ScanSummary:
    """A scan file's metadata (checks the file on the way).

    Parameters
    ----------
    path : str or Path
        The file.

    Returns
    -------
    ScanSummary
        The file's provenance (file, schema, schema_version, made_by, command, created) and the
        scan's kind, I0, orbit, phantom, for a simulated scan its flexmap's peaks and
        ``true_vs_nominal`` (:func:`deviation_from_nominal`), and its defect map's counts.

    Raises
    ------
    FormatError
        Not a readable, valid file of that kind (docs/FORMAT.md).
    """
    info = read_scan_info(path)
    out = ScanSummary(
        provenance=_provenance(path, info.provenance),
        kind=info.kind,
        i0=info.i0,
        orbit=_orbit_facts(info.nominal),
        phantom=info.phantom.name if info.phantom else None,
        bbs=info.phantom.n_bbs if info.phantom else None,
        truth=info.truth is not None,
    )
    if info.truth is not None and info.truth.flexmap:
        out.flexmap = info.truth.flex_model.get("name", "custom")
        out.flexmap_peak = {c: {"max_abs": float(np.max(np.abs(info.truth.flexmap[c]))), "units": FLEX_UNITS[c]}
                            for c in FLEX_CHANNELS if c in info.truth.flexmap}
        out.true_vs_nominal = deviation_from_nominal(info.nominal, info.truth.orbit)
    if info.defects is not None:
        counts = {"total": int(info.defects.sum()),
                  **{k: int(v) for k, v in info.defect_counts.items() if k != "total"}}
        causes = ", ".join(f"{v} {k}" for k, v in counts.items() if k != "total" and v) or "none"
        out.defects = DefectSummary(counts["total"], counts["total"] / info.defects.size, causes, counts)
    return out


def deviation_from_nominal(nominal, actual) -> dict:
    """Peak per-view deviation of an orbit from the nominal one in physical terms (mm, deg).

    Parameters
    ----------
    nominal : Orbit
        The nominal orbit.
    actual : Orbit
        The orbit compared with it (same views).

    Returns
    -------
    dict
        ``source_mm``, ``detector_mm``, ``piercing_u_mm``, ``piercing_v_mm`` and ``eta_deg``,
        ``theta_deg``, ``phi_deg``: the largest deviation over the views.
    """
    pn, pa = nominal.physical(), actual.physical()
    src = np.linalg.norm(pa["source_position"] - pn["source_position"], axis=1)
    det = np.linalg.norm(pa["detector_center"] - pn["detector_center"], axis=1)
    du = (pa["piercing_u"] - pn["piercing_u"]) * nominal.detector.pitch_u
    dv = (pa["piercing_v"] - pn["piercing_v"]) * nominal.detector.pitch_v
    ang = {k: float(np.degrees(np.max(np.abs(pa[k] - pn[k])))) for k in ("eta", "theta", "phi")}
    return {"source_mm": float(src.max()), "detector_mm": float(det.max()),
            "piercing_u_mm": float(np.abs(du).max()), "piercing_v_mm": float(np.abs(dv).max()),
            **{f"{k}_deg": v for k, v in ang.items()}}


@dataclass
class ParameterRange(Result):
    """One parameter's range over views of calibrated - nominal (:func:`calibration_ranges`): ``min``,
    ``max``, the median standard error (NaN when no view has one) and the units (mm, or deg for angles)."""

    parameter: str
    min: float
    max: float
    median_std_err: float
    units: str


def calibration_ranges(orbit, nominal, std) -> list[ParameterRange]:
    """Per parameter, the range over views of calibrated - nominal and the median standard error
    (what ``cbctcal calibrate`` tabulates): mm, angles wrapped into [-180, 180) degrees.

    Parameters
    ----------
    orbit, nominal : the calibrated and the nominal :class:`~cbctcal.geometry.Orbit` (same views).
    std : (views, 9) standard errors of the parameters, radians for angles (NaN: not estimated).

    Returns
    -------
    list of ParameterRange
        One per parameter of :data:`~cbctcal.geometry.PARAM_NAMES`.
    """
    d = orbit.params - nominal.params
    std = np.asarray(std, float)
    rows = []
    for i, n in enumerate(PARAM_NAMES):
        angle = n in ANGLE_PARAMS
        k = np.degrees(1) if angle else 1.0
        dd = wrap_angle(d[:, i]) if angle else d[:, i]
        se = np.nanmedian(std[:, i]) * k if np.any(np.isfinite(std[:, i])) else float("nan")
        rows.append(ParameterRange(n, dd.min() * k, dd.max() * k, se, "deg" if angle else "mm"))
    return rows


def flexmap_table(peaks: dict, title: str) -> None:
    """Print a flexmap's peak values, one row per channel (a rich table on stdout).

    Parameters
    ----------
    peaks : dict
        Channel -> ``{"max_abs": float, "units": str}`` (:func:`scan_summary`'s ``flexmap_peak``).
    title : str
        The table's title.
    """
    from rich.console import Console
    from rich.table import Table

    t = Table(title=title)
    t.add_column("channel")
    t.add_column("peak |value|", justify="right")
    t.add_column("units")
    for c, d in peaks.items():
        t.add_row(c, f"{d['max_abs']:.3f}", d["units"])
    Console().print(t)

"""Human and machine summaries of files and results (used by the CLI; usable from Python)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .geometry import ANGLE_PARAMS, PARAM_NAMES, wrap_angle
from .flex import FLEX_CHANNELS, FLEX_UNITS
from .io import FormatError, file_schema, read_scan_info


def file_summary(path: str | Path) -> dict:
    """Any cbctcal file's summary (what ``cbctcal info`` prints): scan, BB file, flexmap, volume
    or phantom JSON, told apart by their ``schema`` (docs/FORMAT.md). Reads and checks the file.

    Parameters
    ----------
    path : str or Path
        The file.

    Returns
    -------
    dict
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


def _provenance(path, prov: dict) -> dict:
    return {"file": str(path), "schema": prov.get("schema"), "schema_version": prov.get("schema_version"),
            "made_by": prov.get("creator"), "command": prov.get("command"), "created": prov.get("created")}


def _orbit_facts(nom) -> dict:
    det = nom.detector
    g = np.degrees(nom.param("gantry"))
    return {"views": len(nom), "gantry_deg": [float(g.min()), float(g.max())],
            "detector": f"{det.n_u} x {det.n_v} px at {det.pitch_u:g} x {det.pitch_v:g} mm",
            "sid_mm": float(np.mean(nom.param("sid"))), "sdd_mm": float(np.mean(nom.param("sdd")))}


def _finite_stats(a) -> dict:
    """Median and max of the finite values (None when there are none): no warnings on all-NaN."""
    a = np.asarray(a, float)
    a = a[np.isfinite(a)]
    return {"median": float(np.median(a)) if a.size else None, "max": float(a.max()) if a.size else None}


def bbs_summary(path: str | Path) -> dict:
    """A BB file (``cbctcal detect``): views, BBs found, why some were not, the scan it came from.

    Parameters
    ----------
    path : str or Path
        The file.

    Returns
    -------
    dict
        JSON-serialisable: the file's provenance (file, schema, schema_version, made_by, command,
        created) and the orbit's, the phantom's and the detections' facts.

    Raises
    ------
    FormatError
        Not a readable, valid file of that kind (docs/FORMAT.md).
    """
    from .detect import summarise
    from .io import read_bbs

    bf = read_bbs(path)
    d = summarise(bf.detections)
    return {**_provenance(path, bf.provenance), "scan_file": bf.scan_file, **_orbit_facts(bf.nominal),
            "phantom": bf.phantom.name, "bbs": bf.phantom.n_bbs,
            **{k: d[k] for k in ("labelling", "found_per_view_min", "found_per_view_median", "views_ok",
                                 "views_not_ok", "sigma_median_px", "status_counts")},
            "labels_ambiguity": d["labels"]["ambiguity"], "warnings": d["warnings"],
            "truth": bf.truth is not None}


def flexmap_summary(path: str | Path) -> dict:
    """A flexmap file (``cbctcal calibrate``): method, residuals, flagged and filled views, the
    orbit's summary and, for a simulated scan, the error against the truth.

    Parameters
    ----------
    path : str or Path
        The file.

    Returns
    -------
    dict
        JSON-serialisable: the file's provenance (file, schema, schema_version, made_by, command,
        created) and the method, residuals (px), flagged and filled views, the orbit's summary and ``vs_truth``.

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
    out = {**_provenance(path, fm.provenance), "bbs_file": fm.bbs_file, "method": fm.method,
           **_orbit_facts(fm.nominal), "phantom": fm.phantom.name if fm.phantom else None,
           "residual_rms_px_median": res["median"], "residual_rms_px_max": res["max"],
           "views_flagged_bad": int(np.sum((flags & BAD_FLAGS) != 0)), "views_filled": int(filled.size),
           "filled_views": [int(i) for i in filled][:1000],
           "measured_phantom": fm.measured_phantom is not None}
    for k in ("mean_sid_mm", "mean_sdd_mm", "isocentre_mm", "detector_axis_tilt_deg", "source_deviation_rms_mm",
              "detector_deviation_rms_mm"):
        if k in fm.summary:
            out[k] = fm.summary[k]
    if fm.accuracy:
        out["vs_truth"] = {k: v for k, v in fm.accuracy.items() if isinstance(v, dict) and "rms" in v}
    return out


def volume_summary(path: str | Path) -> dict:
    """A volume file (``cbctcal reconstruct``): size, voxel, extent, the geometry it was made with.

    Parameters
    ----------
    path : str or Path
        The file.

    Returns
    -------
    dict
        JSON-serialisable: the file's provenance (file, schema, schema_version, made_by, command,
        created) and size, voxel (mm), extent (mm), value range (1/mm) and the geometry.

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
    return {**_provenance(path, vf.provenance), "scan_file": vf.scan_file, "geometry": vf.geometry_source,
            "size_xyz": [nx, ny, nz], "voxel_mm": sp.tolist(), "origin_mm": org.tolist(),
            "extent_mm": [[float(org[i]), float(org[i] + (n - 1) * sp[i])] for i, n in enumerate((nx, ny, nz))],
            "value_range_per_mm": [float(fin.min()), float(fin.max())] if fin.size else None,
            "nonfinite_voxels": int(vf.data.size - fin.size), "views": len(vf.orbit),
            "phantom": vf.phantom.name if vf.phantom else None, "truth": vf.truth is not None,
            **{k: vf.settings[k] for k in ("window", "weights") if k in vf.settings}}


def phantom_summary(path: str | Path) -> dict:
    """A phantom file (JSON, ``cbctcal-phantom``): its BBs, rings, wires and pose.

    Parameters
    ----------
    path : str or Path
        A phantom JSON file, or a built-in phantom's name.

    Returns
    -------
    dict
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
    return {"file": str(path), "schema": src.get("schema"), "schema_version": src.get("schema_version"),
            "name": ph.name, "kind": src.get("kind"), "description": ph.description, "bbs": ph.n_bbs,
            "rings": len(rings), "marker_bbs": int(np.sum(ph.is_marker)), "wires": len(ph.wires),
            "tubes": len(ph.tubes), "bb_diameter_mm": sorted({float(d) for d in ph.bb_diameters})[:10],
            "pose_offset_mm": list(ph.pose.offset), "pose_tilt_deg": list(ph.pose.tilt_deg)}


def scan_summary(path: str | Path) -> dict:
    """A scan file's metadata as a JSON-serialisable dict (checks the file on the way).

    Parameters
    ----------
    path : str or Path
        The file.

    Returns
    -------
    dict
        JSON-serialisable: the file's provenance (file, schema, schema_version, made_by, command,
        created) and the scan's kind, I0, orbit, phantom and, for a simulated scan, its flexmap's peaks and ``true_vs_nominal`` (:func:`deviation_from_nominal`).

    Raises
    ------
    FormatError
        Not a readable, valid file of that kind (docs/FORMAT.md).
    """
    info = read_scan_info(path)
    out = {
        **_provenance(path, info.provenance),
        "kind": info.kind,
        "i0": info.i0,
        **_orbit_facts(info.nominal),
        "phantom": info.phantom.name if info.phantom else None,
        "bbs": info.phantom.n_bbs if info.phantom else None,
        "truth": info.truth is not None,
    }
    if info.truth is not None and info.truth.flexmap:
        out["flexmap"] = info.truth.flex_model.get("name", "custom")
        out["flexmap_peak"] = {c: {"max_abs": float(np.max(np.abs(info.truth.flexmap[c]))), "units": FLEX_UNITS[c]}
                               for c in FLEX_CHANNELS if c in info.truth.flexmap}
        dev = deviation_from_nominal(info.nominal, info.truth.orbit)
        out["true_vs_nominal"] = dev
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


def calibration_ranges(orbit, nominal, std) -> list[dict]:
    """Per parameter, the range over views of calibrated - nominal and the median standard error
    (what ``cbctcal calibrate`` tabulates): mm, angles wrapped into [-180, 180) degrees.

    Parameters
    ----------
    orbit, nominal : the calibrated and the nominal :class:`~cbctcal.geometry.Orbit` (same views).
    std : (views, 9) standard errors of the parameters, radians for angles (NaN: not estimated).

    Returns
    -------
    list of dict
        One per parameter of :data:`~cbctcal.geometry.PARAM_NAMES`: ``parameter``, ``min``, ``max``,
        ``median_std_err`` (NaN when no view has one) and ``units``.
    """
    d = orbit.params - nominal.params
    std = np.asarray(std, float)
    rows = []
    for i, n in enumerate(PARAM_NAMES):
        angle = n in ANGLE_PARAMS
        k = np.degrees(1) if angle else 1.0
        dd = wrap_angle(d[:, i]) if angle else d[:, i]
        se = np.nanmedian(std[:, i]) * k if np.any(np.isfinite(std[:, i])) else float("nan")
        rows.append({"parameter": n, "min": dd.min() * k, "max": dd.max() * k, "median_std_err": se,
                     "units": "deg" if angle else "mm"})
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

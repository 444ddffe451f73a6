"""Human and machine summaries of files and results (used by the CLI; usable from Python)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .geometry import FLEX_CHANNELS, FLEX_UNITS
from .io import read_scan_info


def scan_summary(path: str | Path) -> dict:
    """A scan file's metadata as a JSON-serialisable dict (checks the file on the way)."""
    info = read_scan_info(path)
    nom = info.nominal
    det = nom.detector
    g = np.degrees(nom.param("gantry"))
    out = {
        "file": str(path),
        "schema": info.provenance.get("schema"),
        "schema_version": info.provenance.get("schema_version"),
        "made_by": info.provenance.get("creator"),
        "command": info.provenance.get("command"),
        "created": info.provenance.get("created"),
        "kind": info.kind,
        "i0": info.i0,
        "views": info.n_views,
        "gantry_deg": [float(g.min()), float(g.max())],
        "detector": f"{det.n_u} x {det.n_v} px at {det.pitch_u:g} x {det.pitch_v:g} mm",
        "sid_mm": float(np.mean(nom.param("sid"))),
        "sdd_mm": float(np.mean(nom.param("sdd"))),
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
    """Peak per-view deviation of an orbit from the nominal one in physical terms (mm, deg)."""
    pn, pa = nominal.physical(), actual.physical()
    src = np.linalg.norm(pa["source_position"] - pn["source_position"], axis=1)
    det = np.linalg.norm(pa["detector_center"] - pn["detector_center"], axis=1)
    du = (pa["piercing_u"] - pn["piercing_u"]) * nominal.detector.pitch_u
    dv = (pa["piercing_v"] - pn["piercing_v"]) * nominal.detector.pitch_v
    ang = {k: float(np.degrees(np.max(np.abs(pa[k] - pn[k])))) for k in ("eta", "theta", "phi")}
    return {"source_mm": float(src.max()), "detector_mm": float(det.max()),
            "piercing_u_mm": float(np.abs(du).max()), "piercing_v_mm": float(np.abs(dv).max()),
            **{f"{k}_deg": v for k, v in ang.items()}}


def flexmap_table(peaks: dict, title: str) -> None:
    from rich.console import Console
    from rich.table import Table

    t = Table(title=title)
    t.add_column("channel")
    t.add_column("peak |value|", justify="right")
    t.add_column("units")
    for c, d in peaks.items():
        t.add_row(c, f"{d['max_abs']:.3f}", d["units"])
    Console().print(t)

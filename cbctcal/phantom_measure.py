"""``cbctcal phantom measure`` / ``phantom diff``: a phantom measured by ``calibrate --refine-phantom``.

``measure`` turns the measured BBs stored in a flexmap file into a phantom file (schema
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

import numpy as np

from .errors import CbctcalError
from .geometry import rigid_fit
from .phantom import MARKER_RING, Phantom, phantom_from_dict


class PhantomMeasureError(CbctcalError, ValueError):
    pass


def measured_phantom_dict(flexmap_path) -> dict:
    """The phantom-file dict of the BBs measured in ``flexmap_path`` (made with ``--refine-phantom``)."""
    from . import __version__
    from .io import read_flexmap

    fm = read_flexmap(flexmap_path)
    mp = fm.measured_phantom
    if mp is None:
        raise PhantomMeasureError(f"{flexmap_path}: no measured phantom in this flexmap; "
                                  "calibrate with --refine-phantom first")
    base: Phantom | None = fm.phantom
    if base is None:
        raise PhantomMeasureError(f"{flexmap_path}: the flexmap holds no phantom to take the tube and pose from")
    if base.n_bbs != len(mp["points"]) or not np.array_equal(base.bb_labels, mp["labels"]):
        raise PhantomMeasureError(f"{flexmap_path}: the measured BBs do not match the stored phantom's labels")
    rot = base.pose.rotation
    off = np.asarray(base.pose.offset, float)
    pos = (np.asarray(mp["points"], float) - off) @ rot  # R^T (x - offset), phantom frame
    cov = np.einsum("ji,bjk,kl->bil", rot, np.asarray(mp["cov"], float), rot)
    std = np.sqrt(np.maximum(np.diagonal(cov, axis1=1, axis2=2), 0))
    d = copy.deepcopy(base.source) if base.source else {}
    for k in ("rings", "bbs", "markers"):
        d.pop(k, None)
    bb_mat = (base.source.get("rings", {}) or {}).get("bb_material") or base.source.get("bb_material", "steel")
    report = mp.get("report", {})
    bbs, markers = [], []
    for i, (p, s_, dia, lab) in enumerate(zip(pos, std, base.bb_diameters, base.bb_labels)):
        e = {"position": [round(float(x), 6) for x in p], "diameter": float(dia),
             "std_mm": [float(f"{x:.3g}") for x in s_]}
        if lab[0] == MARKER_RING:
            markers.append(e)
        else:
            bbs.append({**e, "ring": int(lab[0]), "index": int(lab[1])})
    d.update({
        "schema": "cbctcal-phantom", "schema_version": 1, "units": "mm",
        "name": f"{base.name}-measured",
        "description": f"{base.name} as measured by cbctcal calibrate --refine-phantom from {flexmap_path} "
                       f"(gauge: {mp.get('gauge', '')}); std_mm: one-sigma uncertainty per coordinate.",
        "kind": "bb-list", "bb_material": bb_mat, "bbs": bbs, "markers": markers,
        "pose": base.pose.to_dict(),
        "measured": {"from_flexmap": str(flexmap_path), "cbctcal_version": __version__,
                     "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
                     "gauge": mp.get("gauge", ""), "bbs_not_fitting": report.get("bbs_not_fitting", []),
                     "excluded_observations": report.get("excluded_observations", 0),
                     "bb_shift_from_input_rms_mm": float(np.sqrt(np.mean(np.sum(
                         (np.asarray(mp["points"]) - np.asarray(mp["nominal_points"])) ** 2, 1))))},
    })
    phantom_from_dict(d)  # must read back as a phantom
    return d


def write_measured_phantom(flexmap_path, output, *, force: bool = False) -> dict:
    from .io import check_output, write_json

    out = check_output(output, force)
    d = measured_phantom_dict(flexmap_path)
    write_json(out, d, force=force)
    std = np.array([b["std_mm"] for b in d["bbs"] + d["markers"]])
    return {"output": str(out), "phantom": d["name"], "bbs": len(d["bbs"]) + len(d["markers"]),
            "bb_std_median_mm": float(np.median(std)), "bb_std_max_mm": float(std.max()),
            "bb_shift_from_input_rms_mm": d["measured"]["bb_shift_from_input_rms_mm"],
            "bbs_not_fitting": d["measured"]["bbs_not_fitting"]}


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


def phantom_diff(a: Phantom, b: Phantom, *, tol_mm: float = 0.05, k_sigma: float = 3.0) -> dict:
    """Per-BB displacement from ``a`` to ``b`` (phantom frames) after a robust rigid alignment."""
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
        rows.append({"bb": i, "label": [int(x) for x in a.bb_labels[i]],
                     "displacement_mm": [float(x) for x in d[i]], "distance_mm": float(dn[i]),
                     "sigma_mm": float(sig_n[i]), "z": float(dn[i] / sig_n[i]) if sig_n[i] > 0 else None,
                     "moved": bool(moved[i])})
    ang = float(np.degrees(np.arccos(np.clip((np.trace(q) - 1) / 2, -1, 1))))
    return {"a": a.name, "b": b.name, "tolerance_mm": tol_mm, "k_sigma": k_sigma,
            "alignment": {"rotation_deg": ang, "translation_mm": [float(x) for x in t],
                          "reference_bbs": int(inlier.sum())},
            "rms_distance_mm": float(np.sqrt(np.mean(dn[~moved] ** 2))) if np.any(~moved) else float("nan"),
            "moved": [int(i) for i in np.flatnonzero(moved)], "bbs": rows}

"""BB detection files (``cbctcal-bbs``, detect -> calibrate; ``docs/FORMAT.md``): :func:`write_bbs`,
:func:`read_bbs` (:class:`BBFile`)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..geometry import Orbit
from ..measured import BB_STATUS, BBDetections
from ..phantom import Phantom
from .common import BBS_SCHEMA, FormatError, file_reader, open_h5, provenance
from .datasets import attr_json, attr_str, optional_group, put, read_dataset, require_group
from .groups import read_orbit, read_phantom, write_orbit, write_phantom
from .scan import ScanInfo, Truth, read_truth, write_truth
from .sink import atomic_h5


@dataclass
class BBFile:
    """A BB file's content: the detections and what they were measured on."""

    detections: BBDetections
    nominal: Orbit
    phantom: Phantom
    truth: Truth | None
    provenance: dict
    scan_file: str


def write_bbs(path: str | Path, det: BBDetections, scan: ScanInfo, *, force: bool = False,
              command: str | None = None) -> None:
    """Write a ``cbctcal-bbs`` file: detections (a :class:`cbctcal.measured.BBDetections`) plus the
    scan's nominal orbit, phantom and truth.

    Parameters
    ----------
    path : str or Path
        The output.
    det : BBDetections
        The detections: centres and sigmas (px), status codes, labels, usable views, and where
        present the per-view matrices and the phantom's pose (mm, deg).
    scan : ScanInfo
        The scan they were measured on (its orbit, phantom and truth are copied).
    force : bool
        Whether an existing file may be replaced.
    command : str, optional
        The provenance (root attribute ``command``).

    Raises
    ------
    FormatError
        A scan that names no phantom, or an output refused (:func:`atomic_h5`).
    """
    if scan.phantom is None:
        raise FormatError(f"{scan.path}: the scan names no phantom")
    with atomic_h5(path, BBS_SCHEMA, force=force, command=command) as f:
        f.attrs["scan_file"] = str(scan.path)
        f.attrs["scan_created"] = str(scan.provenance.get("created", ""))
        write_orbit(f.create_group("geometry"), scan.nominal)
        write_phantom(f.create_group("phantom"), scan.phantom)
        if scan.truth is not None:
            write_truth(f.create_group("truth"), scan.truth)
        g = f.create_group("bbs")
        g.attrs["labelling"] = det.labelling
        g.attrs["notes"] = json.dumps(det.notes, default=float)
        g.attrs["status_codes"] = json.dumps(BB_STATUS)
        put(g, "uv", det.uv, "px", description="BB centre (u = column, v = row), NaN where not found")
        put(g, "sigma", det.sigma, "px", description="one-sigma uncertainty per coordinate")
        put(g, "status", det.status.astype(np.int8), "1", description="see attribute status_codes")
        put(g, "labels", det.labels, "1", columns="ring, index; ring -1 = marker")
        put(g, "view_ok", det.view_ok.astype(bool), "1", description="enough BBs for calibration")
        if det.view_matrix is not None:
            put(g, "view_matrix", det.view_matrix, "px/mm",
                description="3x4 projection fitted to each view's BBs (world mm of the phantom file -> pixel), NaN: none")
        if det.pose is not None:
            pg = g.create_group("phantom_pose")
            pg.attrs["convention"] = str(det.pose.get("convention", ""))
            put(pg, "offset", np.asarray(det.pose["offset_mm"], float), "mm", description="phantom centre, fixed frame")
            put(pg, "offset_std", np.asarray(det.pose["offset_std_mm"], float), "mm")
            put(pg, "tilt", np.array([det.pose["tilt_x_deg"], det.pose["turn_deg"], det.pose["tilt_z_deg"]]), "deg",
                columns="about x, about the phantom axis (turn), about z: R = Ry(turn) Rx(tilt_x) Rz(tilt_z)")
            put(pg, "tilt_std", np.array([det.pose["tilt_x_std_deg"], det.pose["turn_std_deg"],
                                          det.pose["tilt_z_std_deg"]]), "deg")


@file_reader
def read_bbs(path: str | Path) -> BBFile:
    """A ``cbctcal-bbs`` file: its detections as a :class:`cbctcal.measured.BBDetections`.

    Parameters
    ----------
    path : str or Path
        The BB file (``cbctcal detect``'s output).

    Returns
    -------
    BBFile
        The detections, the nominal orbit, the phantom, the truth of a simulated scan (or None),
        the provenance and the scan file's name.

    Raises
    ------
    FormatError
        Not a BB file, or damaged / not laid out as docs/FORMAT.md says (shapes that disagree
        with the orbit and the phantom included).
    """
    p = str(path)
    with open_h5(path, BBS_SCHEMA) as f:
        if "bbs" not in f:
            raise FormatError(f"{p}: no /bbs group")
        g = require_group(f, "bbs", p)
        nominal = read_orbit(require_group(f, "geometry", p, what="the nominal orbit"), p)
        phantom = read_phantom(require_group(f, "phantom", p, what="the phantom"), p)
        n, m = len(nominal), phantom.n_bbs
        uv = read_dataset(g, "uv", p, shape=(n, None, 2))
        if uv.shape[1] != m:
            raise FormatError(f"{p}: /bbs/uv shape {uv.shape} does not match {n} views x {m} BBs of the phantom")
        det = BBDetections(uv, read_dataset(g, "sigma", p, shape=(n, m)),
                           read_dataset(g, "status", p, shape=(n, m), kind="integer").astype(int),
                           read_dataset(g, "labels", p, shape=(m, 2), kind="integer"),
                           read_dataset(g, "view_ok", p, shape=(n,), kind="flag").astype(bool),
                           attr_str(g, "labelling", p), attr_json(g, "notes", p))
        if "view_matrix" in g:
            det.view_matrix = read_dataset(g, "view_matrix", p, shape=(n, 3, 4))
        pg = optional_group(g, "phantom_pose", p)
        if pg is not None:
            off, osd = read_dataset(pg, "offset", p, shape=(3,)), read_dataset(pg, "offset_std", p, shape=(3,))
            tl, tsd = read_dataset(pg, "tilt", p, shape=(3,)), read_dataset(pg, "tilt_std", p, shape=(3,))
            det.pose = {"offset_mm": off.tolist(), "offset_std_mm": osd.tolist(), "tilt_x_deg": float(tl[0]),
                        "turn_deg": float(tl[1]), "tilt_z_deg": float(tl[2]), "tilt_x_std_deg": float(tsd[0]),
                        "turn_std_deg": float(tsd[1]), "tilt_z_std_deg": float(tsd[2]),
                        "convention": attr_str(pg, "convention", p)}
        t = optional_group(f, "truth", p)
        truth = read_truth(t, p) if t is not None else None
        return BBFile(det, nominal, phantom, truth, provenance(f), attr_str(f, "scan_file", p))

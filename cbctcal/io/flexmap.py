"""Flexmap files (``cbctcal-flexmap``, calibrate -> reconstruct / export / QA; ``docs/FORMAT.md``):
:class:`FlexmapFile`, :func:`write_flexmap`, :func:`read_flexmap`, with the measured phantom's group."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from ..geometry import ANGLE_PARAMS, PARAM_NAMES, Orbit
from ..measured import MeasuredPhantom
from ..phantom import Phantom
from .common import FormatError, _reader, open_h5, provenance
from .datasets import _attr_json, _attr_str, _get, _group, _opt_group, put
from .groups import read_orbit, read_phantom, write_orbit, write_phantom
from .scan import Truth, _read_truth, _write_truth
from .sink import atomic_h5

FLEXMAP_SCHEMA = "cbctcal-flexmap"


@dataclass(kw_only=True)
class FlexmapFile:
    """A calibration result: the calibrated orbit and how well each view is known (built with keywords).

    orbit : calibrated orbit (/geometry, readable by :func:`read_orbit` like any orbit).
    nominal : the nominal orbit it was calibrated against (/nominal).
    method : calibration method; std : (N, 9) standard errors (mm, deg for angles in the file,
    radians in memory like the orbit); corr : (N, 9, 9); rms_px, max_px, chi2 : (N,);
    n_bbs, flags : (N,) int; flag_names : bit -> meaning; summary : orbit summary (JSON);
    per_view : extra per-view arrays (name -> (N,) array, units in ``per_view_units``);
    accuracy : errors vs truth (JSON) or None; shared_error : (N, 9, R) or None, the errors the
    views share (``smooth``), as a factor (same units as ``std``): views v and w covary by
    ``shared_error[v] @ shared_error[w].T`` (docs/FORMAT.md).
    """

    orbit: Orbit
    nominal: Orbit
    method: str
    std: np.ndarray
    corr: np.ndarray
    rms_px: np.ndarray
    max_px: np.ndarray
    chi2: np.ndarray
    n_bbs: np.ndarray
    flags: np.ndarray
    flag_names: dict
    summary: dict
    per_view: dict = field(default_factory=dict)
    per_view_units: dict = field(default_factory=dict)
    accuracy: dict | None = None
    details: dict = field(default_factory=dict)
    phantom: Phantom | None = None
    truth: Truth | None = None
    bbs_file: str = ""
    provenance: dict = field(default_factory=dict)
    #: ``calibrate --refine-phantom``: the measured BBs (a :class:`cbctcal.measured.MeasuredPhantom`);
    #: None otherwise.
    measured_phantom: MeasuredPhantom | None = None
    shared_error: np.ndarray | None = None


def write_flexmap(path: str | Path, fm: FlexmapFile, *, force: bool = False, command: str | None = None) -> None:
    """Write a ``cbctcal-flexmap`` file (layout in docs/FORMAT.md).

    Parameters
    ----------
    path : str or Path
        The output.
    fm : FlexmapFile
        The calibration result (standard errors of angles in radians: written in degrees).
    force : bool
        Whether an existing file may be replaced.
    command : str, optional
        The provenance (root attribute ``command``).

    Raises
    ------
    FormatError
        An output refused (:func:`atomic_h5`).
    """
    with atomic_h5(path, FLEXMAP_SCHEMA, force=force, command=command) as f:
        f.attrs["method"] = fm.method
        f.attrs["bbs_file"] = fm.bbs_file
        write_orbit(f.create_group("geometry"), fm.orbit)
        write_orbit(f.create_group("nominal"), fm.nominal)
        if fm.phantom is not None:
            write_phantom(f.create_group("phantom"), fm.phantom)
        if fm.truth is not None:
            _write_truth(f.create_group("truth"), fm.truth)
        c = f.create_group("calibration")
        c.attrs["flag_names"] = json.dumps({str(k): v for k, v in fm.flag_names.items()})
        c.attrs["summary"] = json.dumps(fm.summary, default=float)
        c.attrs["details"] = json.dumps(fm.details, default=float)
        if fm.accuracy is not None:
            c.attrs["accuracy"] = json.dumps(fm.accuracy, default=float)
        std = fm.std.copy()
        for i, n in enumerate(PARAM_NAMES):
            if n in ANGLE_PARAMS:
                std[:, i] = np.degrees(std[:, i])
        put(c, "std", std, "mm or deg", columns=",".join(PARAM_NAMES),
            description="one-sigma standard error of each RTK parameter (angles in deg)")
        put(c, "corr", fm.corr, "1", description="parameter correlation matrix per view")
        if fm.shared_error is not None:
            sh = np.array(fm.shared_error, float)
            for i, n in enumerate(PARAM_NAMES):
                if n in ANGLE_PARAMS:
                    sh[:, i] = np.degrees(sh[:, i])
            put(c, "shared_error", sh, "mm or deg", columns=",".join(PARAM_NAMES),
                description="factor of the errors the views share: cov(v, w) = F[v] F[w]^T (angles in deg)")
        put(c, "residual_rms", fm.rms_px, "px", description="RMS BB reprojection residual")
        put(c, "residual_max", fm.max_px, "px", description="largest BB reprojection residual")
        put(c, "chi2", fm.chi2, "1", description="sum of squared sigma-normalised residuals")
        put(c, "n_bbs", fm.n_bbs.astype(np.int32), "1", description="BBs used")
        put(c, "flags", fm.flags.astype(np.int32), "1", description="bit mask, see attribute flag_names")
        phys = fm.orbit.physical()
        pg = c.create_group("physical")
        for k, v in phys.items():
            ang = k in ("eta", "theta", "phi", "gantry_angle")
            put(pg, k, np.degrees(v) if ang else v,
                "deg" if ang else ("px" if k.startswith("piercing") else "mm"))
        vg = c.create_group("per_view")
        for k, v in fm.per_view.items():
            put(vg, k, np.asarray(v), fm.per_view_units.get(k, "mm"))
        if fm.measured_phantom is not None:
            _write_measured_phantom(f.create_group("phantom_measured"), fm.measured_phantom)


def _write_measured_phantom(g: h5py.Group, mp: MeasuredPhantom) -> None:
    g.attrs["gauge"] = str(mp.gauge)
    g.attrs["report"] = json.dumps(mp.report, default=float)
    put(g, "bb_positions", np.asarray(mp.points, float), "mm",
        description="measured BB centres, calibration frame (the input phantom as placed)")
    put(g, "bb_positions_nominal", np.asarray(mp.nominal_points, float), "mm",
        description="the input phantom's BB centres, same frame")
    put(g, "bb_std", np.asarray(mp.std, float), "mm", description="one-sigma per coordinate")
    put(g, "bb_cov", np.asarray(mp.cov, float), "mm^2", description="3x3 covariance per BB")
    if mp.cov_full is not None:
        put(g, "bb_cov_full", np.asarray(mp.cov_full, float), "mm^2",
            description="joint covariance of all BB coordinates (3M x 3M: x, y, z of BB 0, then BB 1, ...)")
    put(g, "bb_labels", np.asarray(mp.labels, np.int32), "1")
    put(g, "residual", np.asarray(mp.residual_px, float), "px",
        description="2-D reprojection residual of every observation (views x BBs), NaN where not observed")
    put(g, "excluded", np.asarray(mp.excluded, np.int8), "1",
        description="1 where an observation did not fit and was excluded")


def _read_measured_phantom(g: h5py.Group, p: str, n_views: int) -> MeasuredPhantom:
    pts = _get(g, "bb_positions", p, shape=(None, 3), finite=True)
    m = pts.shape[0]
    return MeasuredPhantom(
        points=pts, nominal_points=_get(g, "bb_positions_nominal", p, shape=(m, 3), finite=True),
        std=_get(g, "bb_std", p, shape=(m, 3)), cov=_get(g, "bb_cov", p, shape=(m, 3, 3)),
        cov_full=_get(g, "bb_cov_full", p, shape=(3 * m, 3 * m)) if "bb_cov_full" in g else None,
        labels=_get(g, "bb_labels", p, shape=(m, 2), kind="integer").astype(int),
        residual_px=_get(g, "residual", p), excluded=_get(g, "excluded", p, shape=(n_views, m), kind="flag").astype(bool),
        gauge=_attr_str(g, "gauge", p), report=_attr_json(g, "report", p))


@_reader
def read_flexmap(path: str | Path) -> FlexmapFile:
    """A ``cbctcal-flexmap`` file, checked (docs/FORMAT.md).

    Parameters
    ----------
    path : str or Path
        The flexmap file (``cbctcal calibrate``'s output).

    Returns
    -------
    FlexmapFile
        The calibrated and nominal orbits, per-view standard errors, residuals and flags.
    """
    p = str(path)
    with open_h5(path, FLEXMAP_SCHEMA) as f:
        if "calibration" not in f or "geometry" not in f:
            raise FormatError(f"{p}: missing /calibration or /geometry")
        c = _group(f, "calibration", p)
        orbit = read_orbit(_group(f, "geometry", p, what="the calibrated orbit"), p)
        nominal = read_orbit(_group(f, "nominal", p, what="the nominal orbit"), p)
        n = len(orbit)
        if len(nominal) != n:
            raise FormatError(f"{p}: /geometry has {n} views but /nominal {len(nominal)}")
        std = _get(c, "std", p, shape=(n, 9)).astype(float)
        for i, name in enumerate(PARAM_NAMES):
            if name in ANGLE_PARAMS:
                std[:, i] = np.radians(std[:, i])
        shared = None
        if "shared_error" in c:
            shared = _get(c, "shared_error", p, shape=(n, 9, None)).astype(float)
            for i, name in enumerate(PARAM_NAMES):
                if name in ANGLE_PARAMS:
                    shared[:, i] = np.radians(shared[:, i])
        vg = _opt_group(c, "per_view", p)
        per_view = {k: _get(vg, k, p) for k in vg} if vg is not None else {}
        units = {k: str(vg[k].attrs.get("units", "")) for k in vg} if vg is not None else {}
        acc = _attr_json(c, "accuracy", p) if "accuracy" in c.attrs else None
        flag_names = {}
        for k, v in _attr_json(c, "flag_names", p).items():
            try:
                flag_names[int(k)] = v
            except ValueError:
                raise FormatError(f"{p}: /calibration attribute 'flag_names' has a key {k!r} that is not a bit number") from None
        ph, tr, mp = (_opt_group(f, k, p) for k in ("phantom", "truth", "phantom_measured"))
        return FlexmapFile(
            orbit=orbit, nominal=nominal, method=_attr_str(f, "method", p), std=std,
            corr=_get(c, "corr", p, shape=(n, 9, 9)), rms_px=_get(c, "residual_rms", p, shape=(n,)),
            max_px=_get(c, "residual_max", p, shape=(n,)), chi2=_get(c, "chi2", p, shape=(n,)),
            n_bbs=_get(c, "n_bbs", p, shape=(n,), kind="integer").astype(int),
            flags=_get(c, "flags", p, shape=(n,), kind="integer").astype(int), flag_names=flag_names,
            summary=_attr_json(c, "summary", p), per_view=per_view, per_view_units=units, accuracy=acc,
            details=_attr_json(c, "details", p), phantom=read_phantom(ph, p) if ph is not None else None,
            truth=_read_truth(tr, p) if tr is not None else None, bbs_file=_attr_str(f, "bbs_file", p),
            provenance=provenance(f), measured_phantom=_read_measured_phantom(mp, p, n) if mp is not None else None,
            shared_error=shared)

"""Flexmap files (``cbctcal-flexmap``, calibrate -> reconstruct / export / QA; ``docs/FORMAT.md``):
:class:`FlexmapFile`, :func:`write_flexmap`, :func:`read_flexmap`, with the measured phantom's group,
and the calibration's reports the file stores as JSON attributes, typed: :class:`CalibrationDetails`
(``/calibration`` attribute ``details``), :class:`OrbitSummary` (attribute ``summary``) and
:class:`Accuracy` (attribute ``accuracy``), each read back with its ``from_dict``."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from ..geometry import ANGLE_PARAMS, PARAM_NAMES, Orbit
from ..measured import MeasuredPhantom
from ..phantom import Phantom
from ..results import Result, rfield
from .common import FormatError, file_reader, open_h5, provenance
from .datasets import attr_json, attr_str, optional_group, put, read_dataset, require_group
from .groups import read_orbit, read_phantom, write_orbit, write_phantom
from .scan import Truth, read_truth, write_truth
from .sink import atomic_h5

FLEXMAP_SCHEMA = "cbctcal-flexmap"


def _split(cls, d: dict) -> tuple[dict, dict]:
    """``d``'s items that are ``cls``'s fields (the flattened ones excepted), and the rest, in order."""
    import dataclasses

    names = {f.name for f in dataclasses.fields(cls) if not f.metadata.get("result", {}).get("flatten")}
    return {k: v for k, v in d.items() if k in names}, {k: v for k, v in d.items() if k not in names}


@dataclass
class CalibrationDetails(Result):
    """What a calibration reports beside the orbit (the flexmap's ``details``; docs/FORMAT.md), each
    part written only when the calibration made it, in this order.

    bb : single-bb's BB index.
    refine_starts : refine's per-view starts used (``cho``, ``dlt``, ``nominal``: views).
    subpixel_bias : the sub-pixel phase bias measured and removed (:mod:`cbctcal.calib.phase`).
    phantom_refinement : ``--refine-phantom``'s decision, drawing test and measured BBs' report
        (:func:`cbctcal.calib.refinement.refine_phantom`).
    smooth : smooth's model (``order``, ``cv_scores``, ``steps_at_views``, ``deviating_views``, ...;
        :func:`cbctcal.calib.smooth.smooth_orbit`), written in place (its keys at the top level).
    coverage : the views filled from neighbours and the verdict on them (:func:`cbctcal.calibrate.coverage`).
    orbit_check : the measured orbit against the nominal one (:func:`cbctcal.calibrate.orbit_agreement`).
    extra : the keys of another version's file that are none of these, kept as read (written last).
    """

    bb: int | None = rfield(None, omit="none")
    refine_starts: dict | None = rfield(None, omit="none")
    subpixel_bias: dict | None = rfield(None, omit="none")
    phantom_refinement: dict | None = rfield(None, omit="none")
    smooth: dict = rfield(default_factory=dict, flatten=True)
    coverage: dict | None = rfield(None, omit="none")
    orbit_check: dict | None = rfield(None, omit="none")
    extra: dict = rfield(default_factory=dict, flatten=True)

    #: The keys of smooth's model (:func:`cbctcal.calib.smooth.smooth_orbit`'s details).
    SMOOTH_KEYS = ("order", "cv_scores", "steps_at_views", "deviating_views", "chi2_per_view_median",
                   "n_coefficients", "overdispersion", "jitter_rms")

    @classmethod
    def from_dict(cls, d) -> "CalibrationDetails":
        """The details as a flexmap file (any version) stores them (what :meth:`to_dict` writes).

        Parameters
        ----------
        d : dict
            The ``details`` attribute's JSON (anything else reads as no details).

        Returns
        -------
        CalibrationDetails
            Smooth's keys in ``smooth``, unknown keys in ``extra``, in their order.
        """
        if not isinstance(d, dict):
            return cls()
        known, rest = _split(cls, d)
        smooth = {k: v for k, v in rest.items() if k in cls.SMOOTH_KEYS}
        extra = {k: v for k, v in rest.items() if k not in cls.SMOOTH_KEYS}
        return cls(**known, smooth=smooth, extra=extra)


@dataclass
class Accuracy(Result):
    """A calibration's errors against the truth (the flexmap's ``accuracy``, simulated input only;
    :func:`cbctcal.calib.orbit.accuracy`), after the rigid alignment of the calibrated orbit to the
    true one.

    quantities : each physical quantity's errors over the views (``rms``, ``max``, ``units``), by
        name (:data:`cbctcal.calib.orbit.PHYS_NAMES`), written in place (their names at the top level).
    reprojection_px, reprojection_mm_iso : the reprojection error of points in the field of view, px
        and mm at the isocentre.
    alignment : the rigid motion that aligned the orbits (``rotation_deg``, ``translation_mm``, ``matrix``).
    recovered_pose : the phantom's pose recovered against the simulated one, when the phantom was known.
    phantom_bbs : the measured BBs' errors (:func:`cbctcal.calibrate.phantom_accuracy`), when measured.
    extra : the keys of another version's file that are none of these, kept as read (written last).
    """

    quantities: dict = rfield(default_factory=dict, flatten=True)
    reprojection_px: dict | None = rfield(None, omit="none")
    reprojection_mm_iso: dict | None = rfield(None, omit="none")
    alignment: dict | None = rfield(None, omit="none")
    recovered_pose: dict | None = rfield(None, omit="none")
    phantom_bbs: dict | None = rfield(None, omit="none")
    extra: dict = rfield(default_factory=dict, flatten=True)

    def error(self, name: str) -> dict:
        """The errors of one quantity: a physical one (``quantities``) or ``reprojection_px`` / ``reprojection_mm_iso``.

        Parameters
        ----------
        name : str
            The quantity.

        Returns
        -------
        dict
            ``rms``, ``max``, ``units``.

        Raises
        ------
        KeyError
            No such quantity.
        """
        if name in ("reprojection_px", "reprojection_mm_iso") and getattr(self, name) is not None:
            return getattr(self, name)
        return self.quantities[name]

    def rms(self) -> dict:
        """The RMS error of every quantity that has one (the physical ones, then the reprojections).

        Returns
        -------
        dict
            name -> RMS, in :meth:`to_dict`'s order.
        """
        parts = {**self.quantities, "reprojection_px": self.reprojection_px,
                 "reprojection_mm_iso": self.reprojection_mm_iso}
        return {k: v["rms"] for k, v in parts.items() if isinstance(v, dict) and "rms" in v}

    @classmethod
    def from_dict(cls, d: dict) -> "Accuracy":
        """The errors as :func:`cbctcal.calib.orbit.accuracy` makes them, or a flexmap file stores them.

        Parameters
        ----------
        d : dict
            The errors.

        Returns
        -------
        Accuracy
            The physical quantities (entries with an ``rms``) in ``quantities``; unknown keys in ``extra``.
        """
        known, rest = _split(cls, d)
        quantities = {k: v for k, v in rest.items() if isinstance(v, dict) and "rms" in v}
        extra = {k: v for k, v in rest.items() if k not in quantities}
        return cls(quantities=quantities, **known, extra=extra)


@dataclass
class OrbitSummary(Result):
    """The calibrated orbit's summary (the flexmap's ``summary``; :func:`cbctcal.calib.orbit.orbit_summary`):
    the rotation axis and isocentre in the calibration frame, mean SID and SDD, the trajectories'
    circles and deviations from them, the mean piercing point and the phantom's pose against the axis.
    mm, deg and px as the names say.
    """

    rotation_axis_direction: list
    rotation_axis_point_mm: list
    isocentre_mm: list
    central_ray_miss_rms_mm: float
    mean_sid_mm: float
    mean_sdd_mm: float
    source_circle_radius_mm: float
    detector_circle_radius_mm: float
    detector_axis_tilt_deg: float
    source_deviation_rms_mm: dict
    detector_deviation_rms_mm: dict
    piercing_point_mean_px: list
    #: the phantom's axis tilt and centre against the rotation axis, when the phantom was known
    phantom_pose: dict | None = rfield(None, omit="none")
    #: the keys of another version's file that are none of these, kept as read (written last)
    extra: dict = rfield(default_factory=dict, flatten=True)

    @classmethod
    def from_dict(cls, d: dict) -> "OrbitSummary":
        """The summary as :func:`cbctcal.calib.orbit.orbit_summary` makes it, or a flexmap file stores it.

        Parameters
        ----------
        d : dict
            The summary.

        Returns
        -------
        OrbitSummary
            Unknown keys in ``extra``.
        """
        known, extra = _split(cls, d)
        return cls(**known, extra=extra)


@dataclass(kw_only=True)
class FlexmapFile:
    """A calibration result: the calibrated orbit and how well each view is known (built with keywords).

    orbit : calibrated orbit (/geometry, readable by :func:`read_orbit` like any orbit).
    nominal : the nominal orbit it was calibrated against (/nominal).
    method : calibration method; std : (N, 9) standard errors (mm, deg for angles in the file,
    radians in memory like the orbit); corr : (N, 9, 9); rms_px, max_px, chi2 : (N,);
    n_bbs, flags : (N,) int; flag_names : bit -> meaning; summary : orbit summary (JSON, as read; an
    :class:`OrbitSummary` is written as its dict); details : what the calibration reported
    (:class:`CalibrationDetails`);
    per_view : extra per-view arrays (name -> (N,) array, units in ``per_view_units``);
    accuracy : errors vs truth (JSON, as read; an :class:`Accuracy` is written as its dict) or None;
    shared_error : (N, 9, R) or None, the errors the views share (``smooth``), as a factor (same units
    as ``std``): views v and w covary by ``shared_error[v] @ shared_error[w].T`` (docs/FORMAT.md).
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
    details: CalibrationDetails = field(default_factory=CalibrationDetails)
    phantom: Phantom | None = None
    truth: Truth | None = None
    bbs_file: str = ""
    provenance: dict = field(default_factory=dict)
    #: ``calibrate --refine-phantom``: the measured BBs (a :class:`cbctcal.measured.MeasuredPhantom`);
    #: None otherwise.
    measured_phantom: MeasuredPhantom | None = None
    shared_error: np.ndarray | None = None


def _as_json(x):
    """A report as the file stores it: a result as its dict, a dict (or anything else) as it is."""
    return x.to_dict() if isinstance(x, Result) else x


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
            write_truth(f.create_group("truth"), fm.truth)
        c = f.create_group("calibration")
        c.attrs["flag_names"] = json.dumps({str(k): v for k, v in fm.flag_names.items()})
        c.attrs["summary"] = json.dumps(_as_json(fm.summary), default=float)
        c.attrs["details"] = json.dumps(_as_json(fm.details), default=float)
        if fm.accuracy is not None:
            c.attrs["accuracy"] = json.dumps(_as_json(fm.accuracy), default=float)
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
    pts = read_dataset(g, "bb_positions", p, shape=(None, 3), finite=True)
    m = pts.shape[0]
    return MeasuredPhantom(
        points=pts, nominal_points=read_dataset(g, "bb_positions_nominal", p, shape=(m, 3), finite=True),
        std=read_dataset(g, "bb_std", p, shape=(m, 3)), cov=read_dataset(g, "bb_cov", p, shape=(m, 3, 3)),
        cov_full=read_dataset(g, "bb_cov_full", p, shape=(3 * m, 3 * m)) if "bb_cov_full" in g else None,
        labels=read_dataset(g, "bb_labels", p, shape=(m, 2), kind="integer").astype(int),
        residual_px=read_dataset(g, "residual", p), excluded=read_dataset(g, "excluded", p, shape=(n_views, m), kind="flag").astype(bool),
        gauge=attr_str(g, "gauge", p), report=attr_json(g, "report", p))


@file_reader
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
        c = require_group(f, "calibration", p)
        orbit = read_orbit(require_group(f, "geometry", p, what="the calibrated orbit"), p)
        nominal = read_orbit(require_group(f, "nominal", p, what="the nominal orbit"), p)
        n = len(orbit)
        if len(nominal) != n:
            raise FormatError(f"{p}: /geometry has {n} views but /nominal {len(nominal)}")
        std = read_dataset(c, "std", p, shape=(n, 9)).astype(float)
        for i, name in enumerate(PARAM_NAMES):
            if name in ANGLE_PARAMS:
                std[:, i] = np.radians(std[:, i])
        shared = None
        if "shared_error" in c:
            shared = read_dataset(c, "shared_error", p, shape=(n, 9, None)).astype(float)
            for i, name in enumerate(PARAM_NAMES):
                if name in ANGLE_PARAMS:
                    shared[:, i] = np.radians(shared[:, i])
        vg = optional_group(c, "per_view", p)
        per_view = {k: read_dataset(vg, k, p) for k in vg} if vg is not None else {}
        units = {k: str(vg[k].attrs.get("units", "")) for k in vg} if vg is not None else {}
        acc = attr_json(c, "accuracy", p) if "accuracy" in c.attrs else None
        flag_names = {}
        for k, v in attr_json(c, "flag_names", p).items():
            try:
                flag_names[int(k)] = v
            except ValueError:
                raise FormatError(f"{p}: /calibration attribute 'flag_names' has a key {k!r} that is not a bit number") from None
        ph, tr, mp = (optional_group(f, k, p) for k in ("phantom", "truth", "phantom_measured"))
        return FlexmapFile(
            orbit=orbit, nominal=nominal, method=attr_str(f, "method", p), std=std,
            corr=read_dataset(c, "corr", p, shape=(n, 9, 9)), rms_px=read_dataset(c, "residual_rms", p, shape=(n,)),
            max_px=read_dataset(c, "residual_max", p, shape=(n,)), chi2=read_dataset(c, "chi2", p, shape=(n,)),
            n_bbs=read_dataset(c, "n_bbs", p, shape=(n,), kind="integer").astype(int),
            flags=read_dataset(c, "flags", p, shape=(n,), kind="integer").astype(int), flag_names=flag_names,
            summary=attr_json(c, "summary", p), per_view=per_view, per_view_units=units, accuracy=acc,
            details=CalibrationDetails.from_dict(attr_json(c, "details", p)), phantom=read_phantom(ph, p) if ph is not None else None,
            truth=read_truth(tr, p) if tr is not None else None, bbs_file=attr_str(f, "bbs_file", p),
            provenance=provenance(f), measured_phantom=_read_measured_phantom(mp, p, n) if mp is not None else None,
            shared_error=shared)

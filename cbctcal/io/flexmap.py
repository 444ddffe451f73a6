"""Flexmap files (``cbctcal-flexmap``, calibrate -> reconstruct / export / QA; ``docs/FORMAT.md``):
:class:`FlexmapFile`, :func:`write_flexmap`, :func:`read_flexmap`, with the measured phantom's group,
and the calibration's reports the file stores as JSON attributes, typed: :class:`CalibrationDetails`
(``/calibration`` attribute ``details``), :class:`OrbitSummary` (attribute ``summary``) and
:class:`Accuracy` (attribute ``accuracy``), each read back with its ``from_dict``, and their parts
(:class:`Part`: :class:`SubpixelBias`, :class:`PhantomRefinement` with its :class:`DrawingTest`,
:class:`Coverage`, :class:`OrbitCheck`; :class:`ErrorStats`, :class:`RecoveredPose`, :class:`PhantomBBs`),
each keeping the keys of another version's file it does not know (``extra``) so that a file round-trips."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import ClassVar
from pathlib import Path

import h5py
import numpy as np

from ..geometry import ANGLE_PARAMS, PARAM_NAMES, Orbit
from ..measured import MeasuredPhantom
from ..phantom import Phantom
from ..results import Result, as_read, rfield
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


def _typed(cls, d: dict) -> dict:
    """``d`` (a part's known items, or a whole dict) with the parts ``cls.NESTED`` names read as their
    class (:meth:`Part.from_dict`); a value that is not a mapping moves to the returned ``"extra"``
    (kept as read, written last)."""
    out, extra = dict(d), {}
    for name, sub in cls.NESTED.items():
        if name in out and out[name] is not None:
            if isinstance(out[name], dict):
                out[name] = sub.from_dict(out[name])
            else:
                extra[name] = out.pop(name)
    return {**out, "extra": extra} if extra else out


@dataclass
class Part(Result):
    """A part of a calibration's report as a flexmap file stores it (JSON), read back with
    :meth:`from_dict`. Every field has a default, so a file of another version that lacks a key still
    reads, and is left out when None (``omit="none"``) unless the part was read with that key: a part
    read (even one a step has just made, read from its dict) is written back as read, its keys in their
    order, a null as a null (:func:`cbctcal.results.as_read`). Each subclass ends with ``extra``: the
    keys of another version's file that are none of its fields, kept as read."""

    #: the fields that are parts of their own: field name -> :class:`Part` subclass
    NESTED: ClassVar[dict] = {}

    @classmethod
    def from_dict(cls, d: dict):
        """The part as the file stores it (what :meth:`to_dict` writes).

        Parameters
        ----------
        d : dict
            The part's JSON.

        Returns
        -------
        Part
            Of ``cls``, its nested parts typed, unknown keys in ``extra``; written back as read
            (:func:`cbctcal.results.as_read`).
        """
        known, extra = _split(cls, d)
        known = _typed(cls, known)
        return as_read(cls(**{**known, "extra": {**extra, **known.pop("extra", {})}}), d)


@dataclass
class ErrorStats(Part):
    """Errors over the views (or BBs) of one quantity: ``rms``, ``max`` and ``units``."""

    rms: float | None = rfield(None, omit="none")
    max: float | None = rfield(None, omit="none")
    units: str | None = rfield(None, omit="none")
    extra: dict = rfield(default_factory=dict, flatten=True)


@dataclass
class SubpixelBias(Part):
    """The sub-pixel phase bias measured and removed (the details' ``subpixel_bias``;
    :func:`cbctcal.calib.phase.self_calibrate`): whether a correction was ``applied``, the model
    (:meth:`cbctcal.calib.phase.PhaseBias.to_dict`: ``model``, ``harmonics``, ``coef_px``, ``units``,
    ``rounds``) and, when applied, the correction's RMS and the median sigma before and after, px."""

    applied: bool | None = rfield(None, omit="none")
    model: str | None = rfield(None, omit="none")
    harmonics: list | None = rfield(None, omit="none")
    coef_px: dict | None = rfield(None, omit="none")
    units: str | None = rfield(None, omit="none")
    rounds: list | None = rfield(None, omit="none")
    correction_rms_px: float | None = rfield(None, omit="none")
    sigma_median_before_px: float | None = rfield(None, omit="none")
    sigma_median_after_px: float | None = rfield(None, omit="none")
    extra: dict = rfield(default_factory=dict, flatten=True)


@dataclass
class DrawingTest(Part):
    """The drawing tested against the data (:func:`cbctcal.calib.bundle.drawing_test`): chi-square,
    degrees of freedom and p-value, the residual scale, the systematic floor, the BBs' scatter about the
    drawing and the largest modes (mm)."""

    chi2: float | None = rfield(None, omit="none")
    dof: int | None = rfield(None, omit="none")
    p_value: float | None = rfield(None, omit="none")
    residual_scale2: float | None = rfield(None, omit="none")
    systematic_floor_mm: float | None = rfield(None, omit="none")
    chi2_no_floor: float | None = rfield(None, omit="none")
    data_shift_rms_mm: float | None = rfield(None, omit="none")
    scatter_mm: float | None = rfield(None, omit="none")
    largest_modes: list | None = rfield(None, omit="none")
    extra: dict = rfield(default_factory=dict, flatten=True)


@dataclass
class PhantomRefinement(Part):
    """``--refine-phantom``'s report (the details' ``phantom_refinement``;
    :func:`cbctcal.calib.refinement.refine_phantom`): the decision and why, the mode, the drawing test,
    the prior (the file's tolerance and the width used, null without a prior), the gauge, the BBs held
    unseen and the warnings; when the phantom was measured, the bundle adjustment's report
    (:func:`cbctcal.calib.bundle.outlier_report`: excluded observations per BB and per view, the BBs and
    views that do not fit, the BBs moved, the prior), the optimiser's information and the measured BBs'
    median standard error and RMS shift from the drawing, mm."""

    NESTED: ClassVar[dict] = {"drawing_test": DrawingTest}

    decision: str | None = rfield(None, omit="none")
    why: str | None = rfield(None, omit="none")
    mode: str | None = rfield(None, omit="none")
    drawing_test: DrawingTest | None = rfield(None, omit="none")
    fabrication_tolerance_mm: float | None = rfield(None, omit="none")
    prior_width_mm: float | None = rfield(None, omit="none")
    scatter_mm: float | None = rfield(None, omit="none")
    gauge: dict | None = rfield(None, omit="none")
    bbs_unseen: list | None = rfield(None, omit="none")
    warnings: list | None = rfield(None, omit="none")
    excluded_observations: int | None = rfield(None, omit="none")
    bbs: list | None = rfield(None, omit="none")
    views: list | None = rfield(None, omit="none")
    bbs_not_fitting: list | None = rfield(None, omit="none")
    views_not_fitting: list | None = rfield(None, omit="none")
    bbs_moved: dict | None = rfield(None, omit="none")
    prior: dict | None = rfield(None, omit="none")
    optimiser: dict | None = rfield(None, omit="none")
    bb_std_median_mm: float | None = rfield(None, omit="none")
    bb_shift_rms_mm: float | None = rfield(None, omit="none")
    extra: dict = rfield(default_factory=dict, flatten=True)


@dataclass
class Coverage(Part):
    """Which views were filled from neighbours and whether the calibration is complete (the details'
    ``coverage``; :func:`cbctcal.calibrate.coverage`): the verdict and why not, the views, those filled
    and their fraction, the widest arc without a measured view (deg, and the gantry angles it lies
    between, null when none) and the limits."""

    complete: bool | None = rfield(None, omit="none")
    why_incomplete: str | None = rfield(None, omit="none")
    views: int | None = rfield(None, omit="none")
    views_filled: int | None = rfield(None, omit="none")
    filled_views: list | None = rfield(None, omit="none")
    filled_fraction: float | None = rfield(None, omit="none")
    largest_gap_deg: float | None = rfield(None, omit="none")
    largest_gap_between_deg: list | None = rfield(None, omit="none")
    max_filled_fraction: float | None = rfield(None, omit="none")
    max_gap_deg: float | None = rfield(None, omit="none")
    extra: dict = rfield(default_factory=dict, flatten=True)


@dataclass
class OrbitCheck(Part):
    """The measured orbit against the nominal one (the details' ``orbit_check``;
    :func:`cbctcal.calibrate.orbit_agreement`): whether it agrees and why not, the views that disagree,
    the views checked and the reference view, the largest differences (null where not checked), the
    checks made and the tolerances."""

    agrees: bool | None = rfield(None, omit="none")
    why: str | None = rfield(None, omit="none")
    views: list | None = rfield(None, omit="none")
    checked_views: int | None = rfield(None, omit="none")
    reference_view: int | None = rfield(None, omit="none")
    max_gantry_deg: float | None = rfield(None, omit="none")
    max_sdd_mm: float | None = rfield(None, omit="none")
    max_source_distance_mm: float | None = rfield(None, omit="none")
    max_panel_distance_mm: float | None = rfield(None, omit="none")
    checked: list | None = rfield(None, omit="none")
    gantry_tol_deg: float | None = rfield(None, omit="none")
    distance_tol_mm: float | None = rfield(None, omit="none")
    distance_tol_fraction: float | None = rfield(None, omit="none")
    extra: dict = rfield(default_factory=dict, flatten=True)


@dataclass
class RecoveredPose(Part):
    """The phantom's pose recovered by the calibration, in the true orbit's frame (the accuracy's
    ``recovered_pose``; :func:`cbctcal.calib.orbit.accuracy`): its offset, mm, and axis, and the
    simulated offset it should be (:func:`cbctcal.calibrate.calibrate_detections`), mm."""

    offset_mm: list | None = rfield(None, omit="none")
    axis: list | None = rfield(None, omit="none")
    simulated_offset_mm: list | None = rfield(None, omit="none")
    extra: dict = rfield(default_factory=dict, flatten=True)


@dataclass
class PhantomBBs(Part):
    """The measured BBs' errors against the true ones (the accuracy's ``phantom_bbs``;
    :func:`cbctcal.calibrate.phantom_accuracy`): with the orbit's alignment, and after the best rigid
    and similarity fits of the BBs alone."""

    NESTED: ClassVar[dict] = {"orbit_frame": ErrorStats, "rigid": ErrorStats, "similarity": ErrorStats}

    orbit_frame: ErrorStats | None = rfield(None, omit="none")
    rigid: ErrorStats | None = rfield(None, omit="none")
    similarity: ErrorStats | None = rfield(None, omit="none")
    extra: dict = rfield(default_factory=dict, flatten=True)

    def rms(self) -> dict:
        """The RMS error of each fit that was made.

        Returns
        -------
        dict
            ``orbit_frame``, ``rigid``, ``similarity`` (those present) -> RMS, mm.
        """
        return {k: v.rms for k, v in (("orbit_frame", self.orbit_frame), ("rigid", self.rigid),
                                       ("similarity", self.similarity)) if v is not None}


@dataclass
class CalibrationDetails(Result):
    """What a calibration reports beside the orbit (the flexmap's ``details``; docs/FORMAT.md), each
    part written only when the calibration made it, in this order.

    bb : single-bb's BB index.
    refine_starts : refine's per-view starts used (``cho``, ``dlt``, ``nominal``: views).
    subpixel_bias : the sub-pixel phase bias measured and removed (:class:`SubpixelBias`).
    phantom_refinement : ``--refine-phantom``'s decision, drawing test and measured BBs' report
        (:class:`PhantomRefinement`).
    smooth : smooth's model (``order``, ``cv_scores``, ``steps_at_views``, ``deviating_views``, ...;
        :func:`cbctcal.calib.smooth.smooth_orbit`), written in place (its keys at the top level).
    coverage : the views filled from neighbours and the verdict on them (:class:`Coverage`).
    orbit_check : the measured orbit against the nominal one (:class:`OrbitCheck`).
    extra : the keys of another version's file that are none of these, kept as read (written last).

    Read back (:meth:`from_dict`), it is written as read (:func:`cbctcal.results.as_read`).
    """

    NESTED: ClassVar[dict] = {"subpixel_bias": SubpixelBias, "phantom_refinement": PhantomRefinement,
                              "coverage": Coverage, "orbit_check": OrbitCheck}

    bb: int | None = rfield(None, omit="none")
    refine_starts: dict | None = rfield(None, omit="none")
    subpixel_bias: SubpixelBias | None = rfield(None, omit="none")
    phantom_refinement: PhantomRefinement | None = rfield(None, omit="none")
    smooth: dict = rfield(default_factory=dict, flatten=True)
    coverage: Coverage | None = rfield(None, omit="none")
    orbit_check: OrbitCheck | None = rfield(None, omit="none")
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
            Its parts typed (:class:`SubpixelBias`, :class:`PhantomRefinement`, :class:`Coverage`,
            :class:`OrbitCheck`), smooth's keys in ``smooth``, unknown keys in ``extra``, in their order.
        """
        if not isinstance(d, dict):
            return cls()
        known, rest = _split(cls, d)
        known = _typed(cls, known)
        smooth = {k: v for k, v in rest.items() if k in cls.SMOOTH_KEYS}
        extra = {k: v for k, v in rest.items() if k not in cls.SMOOTH_KEYS}
        return as_read(cls(**{**known, "smooth": smooth, "extra": {**extra, **known.pop("extra", {})}}), d)


@dataclass
class Accuracy(Result):
    """A calibration's errors against the truth (the flexmap's ``accuracy``, simulated input only;
    :func:`cbctcal.calib.orbit.accuracy`), after the rigid alignment of the calibrated orbit to the
    true one.

    quantities : each physical quantity's errors over the views (:class:`ErrorStats`), by name
        (:data:`cbctcal.calib.orbit.PHYS_NAMES`), written in place (their names at the top level).
    reprojection_px, reprojection_mm_iso : the reprojection error of points in the field of view, px
        and mm at the isocentre.
    alignment : the rigid motion that aligned the orbits (``rotation_deg``, ``translation_mm``, ``matrix``).
    recovered_pose : the phantom's pose recovered against the simulated one, when the phantom was known
        (:class:`RecoveredPose`).
    phantom_bbs : the measured BBs' errors (:class:`PhantomBBs`), when measured.
    extra : the keys of another version's file that are none of these, kept as read (written last).
    """

    quantities: dict = rfield(default_factory=dict, flatten=True)
    reprojection_px: ErrorStats | None = rfield(None, omit="none")
    reprojection_mm_iso: ErrorStats | None = rfield(None, omit="none")
    alignment: dict | None = rfield(None, omit="none")
    recovered_pose: RecoveredPose | None = rfield(None, omit="none")
    phantom_bbs: PhantomBBs | None = rfield(None, omit="none")
    extra: dict = rfield(default_factory=dict, flatten=True)

    NESTED: ClassVar[dict] = {"reprojection_px": ErrorStats, "reprojection_mm_iso": ErrorStats,
                              "recovered_pose": RecoveredPose, "phantom_bbs": PhantomBBs}

    def error(self, name: str) -> ErrorStats:
        """The errors of one quantity: a physical one (``quantities``) or ``reprojection_px`` / ``reprojection_mm_iso``.

        Parameters
        ----------
        name : str
            The quantity.

        Returns
        -------
        ErrorStats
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
        return {k: v.rms for k, v in parts.items() if v is not None and v.rms is not None}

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
            The physical quantities (entries with an ``rms``) in ``quantities``, its parts typed
            (:class:`ErrorStats`, :class:`RecoveredPose`, :class:`PhantomBBs`); unknown keys in ``extra``.
        """
        known, rest = _split(cls, d)
        known = _typed(cls, known)
        quantities = {k: ErrorStats.from_dict(v) for k, v in rest.items() if isinstance(v, dict) and "rms" in v}
        extra = {k: v for k, v in rest.items() if k not in quantities}
        return as_read(cls(**{"quantities": quantities, **known, "extra": {**extra, **known.pop("extra", {})}}), d)


@dataclass
class OrbitSummary(Result):
    """The calibrated orbit's summary (the flexmap's ``summary``; :func:`cbctcal.calib.orbit.orbit_summary`):
    the rotation axis and isocentre in the calibration frame, mean SID and SDD, the trajectories'
    circles and deviations from them, the mean piercing point and the phantom's pose against the axis.
    mm, deg and px as the names say.
    """

    #: every key may be missing from another version's file (None: left out)
    rotation_axis_direction: list | None = rfield(None, omit="none")
    rotation_axis_point_mm: list | None = rfield(None, omit="none")
    isocentre_mm: list | None = rfield(None, omit="none")
    central_ray_miss_rms_mm: float | None = rfield(None, omit="none")
    mean_sid_mm: float | None = rfield(None, omit="none")
    mean_sdd_mm: float | None = rfield(None, omit="none")
    source_circle_radius_mm: float | None = rfield(None, omit="none")
    detector_circle_radius_mm: float | None = rfield(None, omit="none")
    detector_axis_tilt_deg: float | None = rfield(None, omit="none")
    source_deviation_rms_mm: dict | None = rfield(None, omit="none")
    detector_deviation_rms_mm: dict | None = rfield(None, omit="none")
    piercing_point_mean_px: list | None = rfield(None, omit="none")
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
            Missing keys None, unknown keys in ``extra``.
        """
        known, extra = _split(cls, d)
        return as_read(cls(**known, extra=extra), d)


@dataclass(kw_only=True)
class FlexmapFile:
    """A calibration result: the calibrated orbit and how well each view is known (built with keywords).

    orbit : calibrated orbit (/geometry, readable by :func:`read_orbit` like any orbit).
    nominal : the nominal orbit it was calibrated against (/nominal).
    method : calibration method; std : (N, 9) standard errors (mm, deg for angles in the file,
    radians in memory like the orbit); corr : (N, 9, 9); rms_px, max_px, chi2 : (N,);
    n_bbs, flags : (N,) int; flag_names : bit -> meaning; summary : orbit summary
    (:class:`OrbitSummary`); details : what the calibration reported (:class:`CalibrationDetails`);
    per_view : extra per-view arrays (name -> (N,) array, units in ``per_view_units``);
    accuracy : errors vs truth (:class:`Accuracy`) or None;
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
    summary: OrbitSummary
    per_view: dict = field(default_factory=dict)
    per_view_units: dict = field(default_factory=dict)
    accuracy: Accuracy | None = None
    details: CalibrationDetails = field(default_factory=CalibrationDetails)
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
            write_truth(f.create_group("truth"), fm.truth)
        c = f.create_group("calibration")
        c.attrs["flag_names"] = json.dumps({str(k): v for k, v in fm.flag_names.items()})
        c.attrs["summary"] = json.dumps(fm.summary.to_dict(), default=float)
        c.attrs["details"] = json.dumps(fm.details.to_dict(), default=float)
        if fm.accuracy is not None:
            c.attrs["accuracy"] = json.dumps(fm.accuracy.to_dict(), default=float)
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


def _mapping(x) -> dict:
    """A report attribute's JSON as a mapping (anything else reads as an empty report)."""
    return x if isinstance(x, dict) else {}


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
        The calibrated and nominal orbits, per-view standard errors, residuals and flags, and the
        reports typed (:class:`OrbitSummary`, :class:`CalibrationDetails`, :class:`Accuracy`).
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
        acc = Accuracy.from_dict(_mapping(attr_json(c, "accuracy", p))) if "accuracy" in c.attrs else None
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
            summary=OrbitSummary.from_dict(_mapping(attr_json(c, "summary", p))), per_view=per_view, per_view_units=units, accuracy=acc,
            details=CalibrationDetails.from_dict(attr_json(c, "details", p)), phantom=read_phantom(ph, p) if ph is not None else None,
            truth=read_truth(tr, p) if tr is not None else None, bbs_file=attr_str(f, "bbs_file", p),
            provenance=provenance(f), measured_phantom=_read_measured_phantom(mp, p, n) if mp is not None else None,
            shared_error=shared)

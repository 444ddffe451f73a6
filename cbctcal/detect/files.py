"""The file entry points: :func:`detect_scan` (a ``cbctcal-scan`` file or its
:class:`~cbctcal.io.ScanInfo`), :func:`summarise` (a :class:`DetectSummary`) and :func:`detect_file`
(writes the ``cbctcal-bbs`` file, returns a :class:`DetectResult`; docs/DETECT.md)."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Callable

import numpy as np

from ..io import ScanInfo, iter_projections, read_scan_info
from ..measured import BB_FOUND, BB_STATUS, BBDetections
from ..phantom import Phantom
from ..results import Result, rfield
from .axis import PhantomPose
from .candidates import describe_noise, noise_report
from .model import PhantomModel
from .scan import detect_projections
from .settings import DetectError, DetectSettings

if TYPE_CHECKING:  # the lag, scatter and model modules load only when detect uses them (--lag / --scatter auto,
    # --centres model)
    from .lag import LagEstimate
    from .psf import ModelCentres
    from .scatter import ScatterEstimate


def detect_scan(scan: ScanInfo | str, *, phantom: Phantom | None = None, settings: DetectSettings | None = None,
                chunk: int = 16, progress: Callable[[int], None] | None = None) -> tuple[BBDetections, ScanInfo]:
    """Detect the BBs of a scan file, reading its projections a chunk at a time. Returns
    (detections, scan info).

    ``phantom`` overrides the phantom stored in the scan (as for a real scan, whose pose nobody
    knows: only the layout is used). The scan's defect map (``/defects``) gives its pixels zero
    weight in the BB centres. Raises :class:`DetectError` when no view yields the phantom's
    BB pattern (no BBs, or a phantom that does not match the scan).

    Parameters
    ----------
    scan : ScanInfo or str
        A scan file's path, or its :class:`~cbctcal.io.ScanInfo` when the caller has read it.
    phantom : Phantom, optional
        Overrides the scan's phantom.
    settings : DetectSettings, optional
        The thresholds (default :class:`DetectSettings`).
    chunk : int, optional
        Views read at a time (default 16).
    progress : callable, optional
        Called with the number of views done since the last call.

    Returns
    -------
    detections : BBDetections
        The labelled BB centres of every view.
    info : ScanInfo
        The scan's info (with ``phantom`` in place of the stored one when given).

    Raises
    ------
    DetectError
        A scan that names no phantom (and none given), projections that cannot be read, or no
        usable view.
    MirroredPanelError
        A mirrored readout (:func:`detect_projections`).
    """
    info = scan if isinstance(scan, ScanInfo) else read_scan_info(scan)
    ph = phantom or info.phantom
    if ph is None:
        raise DetectError(f"{info.path}: the scan names no phantom; give one with --phantom")
    if phantom is not None:
        info = replace(info, phantom=phantom)

    def get(a, b):
        for _, block in iter_projections(info.path, b - a, a, b, allow_nonfinite=True):
            return block
        raise DetectError(f"{info.path}: projections {a}..{b - 1} could not be read")

    det = detect_projections(get, info.nominal, ph, info.kind, info.i0, settings, progress=progress, chunk=chunk,
                             defects=info.defects, lag_imported=_imported_lag(info))
    if not det.view_ok.any():
        found = int(np.sum(det.status == BB_FOUND))
        why = "no BBs were found" if found == 0 else f"only {found} BBs were found and no view has enough"
        first = f"(first reason: {next(iter(det.notes['views_not_ok'].values()), '?')})"
        # what the frames hold: their noise against the BB's expected contrast
        s = settings or DetectSettings()
        n = len(info.nominal)
        look = np.unique(np.round(np.linspace(0, n - 1, min(n, 6))).astype(int))
        rep = noise_report((get(int(i), int(i) + 1)[0] for i in look), (info.nominal[int(i)] for i in look),
                           PhantomModel.from_phantom(ph, s), s, info.kind, info.i0)
        if rep is None:
            raise DetectError(f"{info.path}: {why}; is this a scan of phantom '{ph.name}'? {first}")
        aligned = int(np.sum(np.all(np.isfinite(det.view_matrix), axis=(1, 2)))) if det.view_matrix is not None else 0
        tail = "" if rep["cause"] == "too noisy" or aligned else f"; is this a scan of phantom '{ph.name}'?"
        note = describe_noise(rep, ph.name, aligned, n, det.notes.get("rejections"))
        raise DetectError(f"{info.path}: {why}: {note}{tail} {first}")
    return det, info


def _imported_lag(info: ScanInfo) -> tuple | None:
    """The lag coefficients ``cbctcal import --lag`` corrected (the scan's import settings,
    ``corrections.lag.coefficients``); None when the import corrected none (or made no such record)."""
    lag = (info.import_settings.get("corrections") or {}).get("lag")
    a = lag.get("coefficients") if isinstance(lag, dict) else None
    return tuple(float(x) for x in a) if a else None


def _lag_estimate(d: dict | None) -> "LagEstimate | None":
    """A BB file's ``lag_estimated`` note typed (None without one: ``--lag off``)."""
    if not d:
        return None
    from .lag import LagEstimate

    return LagEstimate.from_fields(d)


def _centres_model(d: dict | None) -> "ModelCentres | None":
    """A BB file's ``centres`` note typed (None without one: ``--centres centroid``)."""
    if not d:
        return None
    from .psf import ModelCentres

    return ModelCentres.from_fields(d)


def _scatter_estimate(d: dict | None) -> "ScatterEstimate | None":
    """A BB file's ``scatter_estimated`` note typed (None without one: ``--scatter off``)."""
    if not d:
        return None
    from .scatter import ScatterEstimate

    return ScatterEstimate.from_fields(d)


@dataclass
class LabelsSummary(Result):
    """What the labels of a scan's detections can and cannot tell (:attr:`DetectSummary.labels`).

    Attributes
    ----------
    ambiguity : str
        What no image of the phantom can tell apart, in words ("" when nothing).
    reported_as : str
        Which of those labellings is given ("" when no pose was measured).
    undecided_views : list of int
        Usable views whose labels no marker decided.
    """

    ambiguity: str = ""
    reported_as: str = ""
    undecided_views: list = field(default_factory=list)


@dataclass
class DetectSummary(Result):
    """A scan's detections in numbers (:func:`summarise`; ``to_dict()`` as ``cbctcal detect --json`` writes them).

    Attributes
    ----------
    views : int
        Views detected.
    bbs_per_view : int
        The phantom's BBs.
    labelling : str
        How the labels were decided (marker, neighbours, pose).
    found_per_view_min : int
        The fewest BBs found in a view.
    found_per_view_median : float
        The median of the BBs found per view.
    views_ok : int
        Views usable for calibration.
    views_not_ok : int
        Views that are not.
    status_counts : dict
        BB status name -> (view, BB) count.
    rejections : dict
        Why centres were rejected or fell back -> count.
    views_not_ok_reasons : dict
        View (a string) -> why it is not usable (the first 50).
    sigma_median_px : float or None
        The median centre uncertainty (None without a found BB).
    phantom_pose : PhantomPose or None
        The phantom's pose as measured (offset, tilts, turn and their standard deviations, as the BB
        file's notes keep it; None when not measured).
    labels : LabelsSummary
        The labels' ambiguity.
    lag_estimated : LagEstimate or None
        ``detect --lag auto``: the lag measured from the scan and whether it was corrected
        (:class:`cbctcal.detect.lag.LagEstimate`); None (not written) with ``--lag off``.
    scatter_estimated : ScatterEstimate or None
        ``detect --scatter auto``: scatter's slope along the phantom's axis as measured, and whether
        it was removed (:class:`cbctcal.detect.scatter.ScatterEstimate`); None (not written) with
        ``--scatter off``.
    centres_model : ModelCentres or None
        ``detect --centres model``: the PSF read from the scan and the fits' counts
        (:class:`cbctcal.detect.psf.ModelCentres`); None (not written) with the centroid.
    warnings : list of str
        Lines for ``cbctcal: warning:``.
    """

    views: int
    bbs_per_view: int
    labelling: str
    found_per_view_min: int
    found_per_view_median: float
    views_ok: int
    views_not_ok: int
    status_counts: dict
    rejections: dict
    views_not_ok_reasons: dict
    sigma_median_px: float | None
    phantom_pose: PhantomPose | None
    labels: LabelsSummary
    warnings: list = field(default_factory=list)
    lag_estimated: LagEstimate | None = rfield(None, omit="none")
    scatter_estimated: ScatterEstimate | None = rfield(None, omit="none")
    centres_model: ModelCentres | None = rfield(None, omit="none")


@dataclass
class DetectResult(Result):
    """What :func:`detect_file` wrote and found (``to_dict()``: what ``cbctcal detect --json`` prints).

    Attributes
    ----------
    output : str
        The BB file written.
    summary : DetectSummary
        The detections in numbers (written in place: its keys follow ``output``).
    """

    output: str
    summary: DetectSummary = rfield(flatten=True)


def summarise(det: BBDetections) -> DetectSummary:
    """The detections in numbers: BBs found per view (min, median), how many dropped and why, bad views, the pose.

    Parameters
    ----------
    det : BBDetections
        The detections of a scan.

    Returns
    -------
    DetectSummary
        Its fields (``to_dict()``: JSON-ready).
    """
    found = np.sum(det.status == BB_FOUND, axis=1)
    counts = {BB_STATUS[c]: int(np.sum(det.status == c)) for c in BB_STATUS}
    bad = det.notes.get("views_not_ok", {})
    return DetectSummary(
        views=int(det.status.shape[0]),
        bbs_per_view=int(det.status.shape[1]),
        labelling=det.labelling,
        found_per_view_min=int(found.min()) if found.size else 0,
        found_per_view_median=float(np.median(found)) if found.size else 0.0,
        views_ok=int(det.view_ok.sum()),
        views_not_ok=int((~det.view_ok).sum()),
        status_counts=counts,
        rejections=det.notes.get("rejections", {}),
        views_not_ok_reasons=dict(list(bad.items())[:50]),
        sigma_median_px=float(np.nanmedian(det.sigma)) if np.isfinite(det.sigma).any() else None,
        phantom_pose=PhantomPose.from_notes(det.notes.get("phantom_pose")),
        labels=LabelsSummary(ambiguity=det.notes.get("labelling_ambiguity", ""),
                             reported_as=(det.notes.get("phantom_pose") or {}).get("reported_as", ""),
                             undecided_views=det.notes.get("views_labels_undecided", [])),
        warnings=det.notes.get("warnings", []),
        lag_estimated=_lag_estimate(det.notes.get("lag_estimated")),
        scatter_estimated=_scatter_estimate(det.notes.get("scatter_estimated")),
        centres_model=_centres_model(det.notes.get("centres")),
    )


def detect_file(scan: ScanInfo | str, output, *, phantom: Phantom | None = None,
                settings: DetectSettings | None = None, force: bool = False,
                progress: Callable[[int], None] | None = None, command: str | None = None) -> DetectResult:
    """Detect the BBs of a scan file and write them as a ``cbctcal-bbs`` file (docs/FORMAT.md).

    Parameters
    ----------
    scan : ScanInfo or str
        A scan file's path, or its :class:`~cbctcal.io.ScanInfo` when the caller has read it.
    output : str or path
        The BB file to write (atomically; an existing one only with ``force``).
    phantom : Phantom, optional
        Overrides the phantom stored in the scan (only its layout is used, see :func:`detect_scan`).
    settings : DetectSettings, optional
        The thresholds (default: its defaults).
    force : bool, optional
        Overwrite an existing ``output`` (default False).
    progress : callable, optional
        Called with the number of views done since the last call.
    command : str, optional
        The provenance the file records (the CLI passes its command line).

    Returns
    -------
    DetectResult
        ``output`` and :func:`summarise` of the detections (what ``cbctcal detect`` prints).

    Raises
    ------
    DetectError
        As :func:`detect_scan` (no phantom, no usable view; :class:`MirroredPanelError` a mirrored
        readout).
    cbctcal.io.FormatError
        An output refused (one that exists, without ``force``).
    """
    from ..io import write_bbs

    det, info = detect_scan(scan, phantom=phantom, settings=settings, progress=progress)
    write_bbs(output, det, info, force=force, command=command)
    return DetectResult(str(output), summarise(det))

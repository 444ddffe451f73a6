"""BB detection: find, label and localise every BB of the phantom in every projection.

Detection is told only the phantom file (its BB layout) and a rough nominal geometry (SID, SDD,
pitch, gantry angles): not the phantom's pose, not the panel's in-plane rotation. Each view goes
through named stages (``docs/DETECT.md`` has the choices and the measurements):

1. :func:`find_candidates` - line integrals, a background that removes the tube and the wire
   (an opening by a line along the projected phantom axis once it is known, the maximum of
   openings along 12 directions before), connected components above a threshold.
2. :func:`pose_free_start` - labels without a prior: the phantom's BBs are projected for a grid of
   3-D orientations (tilt of its axis toward the source, turn about its axis), and every pair of
   candidates votes for the 2-D similarity (in-plane rotation, scale, shift) that maps a pair of
   projected BBs onto it; the best-supported hypotheses are scored on a distance map of the
   candidates. Any panel rotation, phantom offset, tilt, turn and magnification range is covered.
3. :func:`refine_alignment` - Hungarian matching and a robust normalised DLT (3x4 projection
   matrix) iterated to convergence; a prediction from a neighbouring view (the neighbour's matrix
   moved by the nominal gantry step about the measured rotation axis) starts it when there is one.
4. :func:`resolve_symmetry` - the ring set maps onto itself under the phantom's proper symmetries
   (rotations about its axis, half-turns that swap the rings); the marker BB picks one, else the
   neighbouring views' labels, else the nominal geometry.
5. :func:`predict_status` - predicted shadows off the panel are *outside*, touching ones *merged*.
6. :func:`measure_centres` - windowed centroid of the background-free line integrals with an
   annulus-median background, re-centred to convergence, with a propagated uncertainty.
7. :func:`check_consistency` - integral, clutter and leave-one-out DLT tests.

Over the scan (:func:`detect_projections`): a few scout views spread over the scan are started
pose-free; tracking starts from the most confident one and runs both ways, so a bad first view
loses nothing. Afterwards the camera centres of the labelled views give the rotation axis, the
sense of rotation (a mirrored readout turns the wrong way: refused with the flip hint) and the
phantom's pose (offset, tilt, turn, with bootstrap uncertainties); labels that disagree with the
neighbouring views are flagged.

What it returns, :class:`~cbctcal.measured.BBDetections` with the BB status codes, is a record of
:mod:`cbctcal.measured` (what the files hold). The parts: :mod:`.settings` (settings, errors), :mod:`.model`
(the phantom as the detector needs it), :mod:`.candidates` (line integrals, background, stage 1),
:mod:`.matrices` (projection-matrix helpers), :mod:`.start` (stage 2), :mod:`.align` (stages 3-4),
:mod:`.centres` (stages 5-6), :mod:`.consistency` (stage 7), :mod:`.view` (one view), :mod:`.axis`
(rotation axis and phantom pose), :mod:`.neighbours` (labels against the neighbouring views),
:mod:`.scan` (many views), :mod:`.files` (:func:`detect_scan`, :func:`summarise`, :func:`detect_file`).
"""

from __future__ import annotations

from .align import Alignment, refine_alignment, resolve_symmetry
from .candidates import Candidates, background, find_candidates, to_line_integral
from .centres import measure_centres, predict_status, usable_from_truth
from .consistency import check_consistency
from .files import DetectResult, DetectSummary, LabelsSummary, detect_file, detect_scan, summarise
from .model import PhantomModel, Symmetry
from .scan import detect_projections
from .settings import FLIP_HINT, DetectError, DetectSettings, MirroredPanelError
from .start import PoseGrid, pose_free_start, pose_grid
from .view import ViewResult, detect_view

__all__ = ["DetectSettings", "DetectError", "MirroredPanelError", "PhantomModel",
           "to_line_integral", "background",
           "find_candidates", "pose_free_start", "refine_alignment", "resolve_symmetry", "predict_status",
           "measure_centres", "check_consistency", "detect_view", "detect_projections", "detect_scan",
           "summarise", "DetectResult", "DetectSummary", "LabelsSummary",
           # also imported from here (tests, bench, cli)
           "Alignment", "Candidates", "FLIP_HINT",
           "PoseGrid", "Symmetry", "ViewResult", "detect_file", "pose_grid", "usable_from_truth"]

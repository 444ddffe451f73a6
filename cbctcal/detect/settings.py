"""What detection is told: :class:`DetectSettings` (with :data:`CENTRE_MODES` and the mirrored-panel
hint) and the errors it raises. What it gives, :class:`~cbctcal.measured.BBDetections` and the BB
status codes, lives in :mod:`cbctcal.measured` (the records the files hold)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

from ..errors import CbctcalError


class DetectError(CbctcalError, ValueError):
    """Input that detection cannot work on (no BBs at all, a phantom that does not match)."""


class MirroredPanelError(DetectError):
    """The projections are a mirror image of what any pose of the phantom can give."""


#: The ways :class:`DetectSettings` ``centres`` measures a BB's centre: ``"centroid"`` (the windowed
#: centroid, the default) or ``"model"`` (the panel's PSF estimated from the scan and every shadow
#: fitted with the sphere's blurred chord projection, :mod:`cbctcal.detect.psf`).
CENTRE_MODES = ("centroid", "model")
#: What :class:`DetectSettings` ``lag`` does about the panel's first-frame lag left in the projections
#: (:mod:`cbctcal.detect.lag`): ``"off"`` (nothing, the default) or ``"auto"`` (the lag coefficient
#: measured from the scan's BB shadows; the projections corrected and the centres measured again
#: when it is significant).
LAG_MODES = ("off", "auto")
#: What :class:`DetectSettings` ``scatter`` does about scatter's slope along the phantom's axis
#: (:mod:`cbctcal.detect.scatter`): ``"off"`` (nothing, the default) or ``"auto"`` (measured from the
#: background of the tube's image about each ring; the projections corrected and the centres measured
#: again when it is significant).
SCATTER_MODES = ("off", "auto")

FLIP_HINT = ("the panel seems to be read out mirrored (rows or columns reversed): re-import the scan with "
             "`cbctcal import --flip-cols` (or --flip-rows; either one, a panel rotation makes up the other)")


@dataclass(frozen=True)
class DetectSettings:
    """Tunable thresholds (pixels unless stated).

    min_found, min_per_ring : a view needs this many BBs (and this many in every ring) to be
        ``view_ok``; ``None``: from the phantom's layout (:func:`cbctcal.camera.rule.view_rule`,
        the rule calibrate applies).
    window_margin : centroid disc radius = predicted shadow radius + this.
    window_taper : the disc's edge is a raised-cosine ramp this wide (px), centred on that radius
        (0: a hard disc). A hard edge on the pixel grid makes the centroid depend on the sub-pixel
        phase wherever the shadow still has signal at the edge: 0.023 px RMS noise-free with a
        1 px blur, 0.011 px with the ramp (docs/DETECT.md).
    merge_gap : two shadows closer than the sum of their radii plus this are ``merged``.
    gate : matching gate of the alignment once a projection matrix is known.
    max_tilt : largest tilt (deg) of the phantom axis out of the panel plane searched by the
        pose-free start (phantom tilt, panel tilt and the cone angle of an off-centre phantom).
    pose_step : step (deg) of the pose-free start's grid of tilts and turns.
    magnification_range : magnification relative to the nominal geometry's searched by the
        pose-free start (a rough SID/SDD, a phantom off-centre along the beam).
    scout_views : views spread over the scan started pose-free to choose where tracking begins.
    threshold_fraction : a candidate's matched-filter response must reach this fraction of an
        expected BB's (a shadow of central line integral ``mu * d``) ...
    false_candidates : ... and a significance above the noise such that noise alone gives this
        many candidates a view on average (the threshold follows from the panel's size and the
        filter's resolution, ~4.3 standard deviations on 512^2; docs/DETECT.md, "Candidates").
    integral_range : a BB's integral relative to the view's median (magnification corrected).
    max_offset : largest distance (px) between a centroid and the DLT refit of the other BBs.
    max_moved : largest distance (px) a centroid may move from the matched model's prediction
        (raise both for a phantom whose BBs are known to be off its file, e.g. before
        ``calibrate --refine-phantom`` measures it).
    sigma_floor : model error of the centroid for a shadow of radius 2 px, added in quadrature to
        every uncertainty; it scales as ``(2 / r)^2`` (pixel sampling, measured: docs/DETECT.md).
    annulus_fraction : a BB is rejected as clutter when the background-free line integral in the
        annulus around its window reaches this fraction of the expected BB peak ``mu * d``.
    background_length : the background opening's line segment is this many times the largest
        expected shadow diameter long (at least 5 px).
    centres : how centres are measured (:data:`CENTRE_MODES`): ``"centroid"`` (default) or
        ``"model"``: the centroids start a fit of every found shadow (neighbours jointly) with the
        sphere's chord projection blurred by the panel's PSF, estimated once per scan from the
        isolated shadows (docs/DETECT.md, "Centres that model the panel").
    lag : the panel's lag left in the projections (:data:`LAG_MODES`): ``"off"`` (default) or
        ``"auto"``: its coefficient measured from the ghosts of the previous view's shadows (views
        in acquisition order), and when significant the projections corrected and the centres
        measured again (:mod:`cbctcal.detect.lag`; docs/DETECT.md, "Lag left in the projections").
    scatter : scatter's slope along the phantom's axis (:data:`SCATTER_MODES`): ``"off"`` (default) or
        ``"auto"``: measured in each view from the background of the tube's image about the rings,
        and when significant removed from the projections and the centres measured again
        (:mod:`cbctcal.detect.scatter`; docs/DETECT.md, "Scatter's slope under the rings").
    """

    min_found: int | None = None
    min_per_ring: int | None = None
    window_margin: float = 1.0
    window_taper: float = 1.0
    merge_gap: float = 1.75
    gate: float = 4.0
    max_tilt: float = 18.0
    pose_step: float = 3.0
    magnification_range: tuple[float, float] = (0.7, 1.45)
    scout_views: int = 8
    threshold_fraction: float = 0.15
    false_candidates: float = 2.0
    integral_range: tuple[float, float] = (0.7, 1.35)
    annulus_fraction: float = 0.25
    max_offset: float = 0.6
    max_moved: float = 1.0
    sigma_floor: float = 0.004
    background_length: float = 2.5
    centres: str = "centroid"
    lag: str = "off"
    scatter: str = "off"

    def __post_init__(self):
        if self.lag not in LAG_MODES:
            raise DetectError(f"detect setting lag must be one of {', '.join(LAG_MODES)}, not {self.lag!r}")
        if self.scatter not in SCATTER_MODES:
            raise DetectError(f"detect setting scatter must be one of {', '.join(SCATTER_MODES)}, not {self.scatter!r}")
        if self.centres not in CENTRE_MODES:
            raise DetectError(f"detect setting centres must be one of {', '.join(CENTRE_MODES)}, not {self.centres!r}")
        for k, v in asdict(self).items():
            if k in ("centres", "lag", "scatter"):
                continue
            vals = v if isinstance(v, (tuple, list)) else (v,)
            for x in vals:
                if x is not None and (isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x)):
                    raise DetectError(f"detect setting {k} must be a finite number, not {v!r}")
        if (self.min_found is not None and self.min_found < 0) or (self.min_per_ring is not None and self.min_per_ring < 0):
            raise DetectError("minimum BB counts must be >= 0")
        if not (self.window_margin > 0.5 and self.gate > 0):
            raise DetectError("window margin must be > 0.5 px, gate > 0")
        if not 0 <= self.window_taper <= 2 * self.window_margin:
            raise DetectError("window taper must be between 0 and twice the window margin (px)")
        if not (0 <= self.max_tilt <= 45 and 0.5 <= self.pose_step <= 10):
            raise DetectError("max tilt must be in [0, 45] deg and the pose step in [0.5, 10] deg")
        lo, hi = self.magnification_range
        if not 0.2 <= lo <= 1 <= hi <= 5:
            raise DetectError("magnification range must be (lo, hi) with 0.2 <= lo <= 1 <= hi <= 5")
        if not 1 <= self.scout_views <= 1000 or int(self.scout_views) != self.scout_views:
            raise DetectError("scout views must be an integer from 1 to 1000")
        if not (0 < self.threshold_fraction < 1 and 0 < self.false_candidates <= 1000 and self.max_offset > 0
                and self.max_moved > 0 and self.sigma_floor >= 0 and self.background_length >= 1
                and 0 < self.integral_range[0] < 1 < self.integral_range[1] and self.annulus_fraction > 0
                and self.merge_gap >= 0):
            raise DetectError("detect thresholds out of range (see DetectSettings)")

"""Image-quality QA on a reconstructed calibration phantom: wire FWHM, contrast, CNR, MTF, BB positions.

The figures of merit of Cho et al. (Med Phys 32:968, 2005) - the full width at half maximum and the
contrast of a thin steel wire - plus the wire's MTF and the reconstructed BB centres, each checked
against an optional tolerance with its own ``passed`` flag. Exact definitions: ``docs/QA.md``.

Library first: :func:`measure_wire` and :func:`measure_bbs` take an array and its grid
(:class:`cbctcal.reconstruct.Volume`), :func:`evaluate` turns the results into a :class:`QAReport`
with verdicts, :func:`qa_volume` does all of it for a ``cbctcal-volume`` file. The volume layout is
the reconstruction's: ``data[k, j, i]`` at world ``origin + (i, j, k) * spacing`` (mm), rotation
axis y, so an axial slice is ``data[:, j, :]`` (rows z, columns x).

:func:`predict_wire_psf` gives what an ideal-orbit reconstruction of the wire should look like
(pixel aperture, detector blur, ramp band limit and window, interpolation, voxel sampling): the
check that the FWHM measures what it should.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np
from scipy import ndimage, special
from scipy.optimize import least_squares

from . import __version__
from .errors import CbctcalError, one_line
from .phantom import DEFAULT_MU, Cylinder, Phantom
from .geometry import rigid_fit
from .reconstruct import Volume
from .tolerances import TOLERANCES

#: 2 sqrt(2 ln 2): FWHM of a Gaussian of unit standard deviation.
FWHM_PER_SIGMA = 2.0 * math.sqrt(2.0 * math.log(2.0))


class QAError(CbctcalError, ValueError):
    """A volume or a request that QA cannot work on (nothing to measure, bad tolerances)."""


# --------------------------------------------------------------------------------------------
# Settings and tolerances
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class QASettings:
    """How the measurements are made (mm unless stated); defaults documented in docs/QA.md.

    patch_radius : the wire's 2-D Gaussian is fitted on the voxels of a disc of this radius.
    noise_inner : background noise (for the CNR) from the annulus noise_inner <= r <= patch_radius.
    search_radius : the wire is looked for within this distance of its model position.
    bb_search_radius : a BB is looked for within this distance of its model position.
    end_margin : slices closer than this to the wire's ends are not used.
    bb_exclusion : slices within (BB radius + this) of a BB centre are not used for the wire.
    contrast_reference : "auto" (the local background if it is material, else water), "local",
        or an attenuation in 1/mm used as the denominator of the contrast.
    material_background : "auto" calls a background material if it is above this, 1/mm.
    min_slice_fraction : the wire's FWHM, contrast, CNR and MTF are "not measured" (and fail a
        tolerance) when fewer than this fraction of the slices it can be measured on were fitted.
    min_bb_fraction : the BB errors and sizes are "not measured" when fewer than this fraction of
        the phantom's BBs were found.
    bb_min_snr : a BB's peak above the background must exceed this many times the background noise
        (robust standard deviation of its search ball's outer shell) ...
    bb_min_contrast : ... and this fraction of the BB material's attenuation (the phantom's
        ``bb_mu``), and of the median peak of the BBs found; else the BB is "not found".
    """

    patch_radius: float = 4.0
    noise_inner: float = 2.5
    search_radius: float = 8.0
    bb_search_radius: float = 8.0
    end_margin: float = 5.0
    bb_exclusion: float = 2.0
    contrast_reference: str | float = "auto"
    material_background: float = 0.25 * DEFAULT_MU["water"]
    min_slice_fraction: float = 0.5
    min_bb_fraction: float = 0.5
    bb_min_snr: float = 5.0
    bb_min_contrast: float = 0.1

    def __post_init__(self):
        for k in ("min_slice_fraction", "min_bb_fraction", "bb_min_contrast"):
            if not (0 <= getattr(self, k) <= 1):
                raise QAError(f"{k.replace('_', ' ')} must be between 0 and 1, got {getattr(self, k)}")
        if not (self.bb_min_snr >= 0 and np.isfinite(self.bb_min_snr)):
            raise QAError(f"bb min snr must be a finite number >= 0, got {self.bb_min_snr}")
        for k in ("patch_radius", "noise_inner", "search_radius", "bb_search_radius"):
            if not (getattr(self, k) > 0 and np.isfinite(getattr(self, k))):
                raise QAError(f"{k.replace('_', ' ')} must be a positive number of mm, got {getattr(self, k)}")
        if self.noise_inner >= self.patch_radius:
            raise QAError("the noise annulus' inner radius must be smaller than the patch radius")
        cr = self.contrast_reference
        if not (cr in ("auto", "local") or (isinstance(cr, (int, float)) and cr > 0)):
            raise QAError(f"contrast reference must be 'auto', 'local' or a positive attenuation (1/mm), got {cr!r}")




@dataclass(frozen=True)
class Tolerances:
    """Pass/fail limits; ``None`` = not checked (the measurement is reported, ``passed`` is null)."""

    fwhm_max: float | None = None
    contrast_min: float | None = None
    cnr_min: float | None = None
    mtf50_min: float | None = None
    mtf10_min: float | None = None
    bb_error_max: float | None = None
    bb_rms_max: float | None = None
    bb_size_tol: float | None = None

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if v is None:
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or v < 0:
                raise QAError(f"tolerance {f.name} must be a non-negative number, got {v!r}")

    @classmethod
    def from_mapping(cls, d: dict, where: str = "tolerances") -> "Tolerances":
        if not isinstance(d, dict):
            raise QAError(f"{where}: expected a mapping of tolerance names to numbers")
        d = {str(k).replace("-", "_"): v for k, v in d.items()}
        unknown = sorted(set(d) - set(TOLERANCES))
        if unknown:
            raise QAError(f"{where}: unknown tolerance {unknown[0]!r}; known: {', '.join(TOLERANCES)}")
        return cls(**d)

    @classmethod
    def from_file(cls, path: str | Path) -> "Tolerances":
        """A JSON or TOML file of ``name = value`` (names as in :data:`TOLERANCES`, ``-`` or ``_``)."""
        p = Path(path)
        if not p.is_file():
            raise QAError(f"tolerance file {p}: no such file")
        try:
            text = p.read_text()
            if p.suffix.lower() == ".toml":
                import tomllib

                d = tomllib.loads(text)
            else:
                d = json.loads(text)
        except (OSError, UnicodeDecodeError, ValueError) as e:
            raise QAError(f"cannot read tolerance file {p}: {one_line(e)}") from None
        if isinstance(d, dict) and "tolerances" in d and isinstance(d["tolerances"], dict):
            d = d["tolerances"]
        return cls.from_mapping(d, str(p))

    def merged(self, **overrides) -> "Tolerances":
        """A copy with every override that is not None."""
        return Tolerances(**{**asdict(self), **{k: v for k, v in overrides.items() if v is not None}})


# --------------------------------------------------------------------------------------------
# 2-D Gaussian with background
# --------------------------------------------------------------------------------------------

@dataclass
class GaussFit:
    """``B + A exp(-q/2)``, ``q`` the squared Mahalanobis distance from (x0, z0) with standard
    deviations ``sigma_major >= sigma_minor`` (mm) along axes turned by ``angle`` (rad) from x."""

    x0: float
    z0: float
    amplitude: float
    background: float
    sigma_major: float
    sigma_minor: float
    angle: float
    ok: bool
    reason: str = ""
    rms_residual: float = float("nan")

    @property
    def fwhm(self) -> float:
        """FWHM of the circle with the area of the half-maximum ellipse: 2 sqrt(2 ln 2) sqrt(s1 s2)."""
        return FWHM_PER_SIGMA * math.sqrt(self.sigma_major * self.sigma_minor)

    @property
    def peak(self) -> float:
        return self.background + self.amplitude


def _precision(ua, uc, t, a_max):
    a, c = a_max * special.expit(ua), a_max * special.expit(uc)
    return a, math.tanh(t) * math.sqrt(a * c), c


def gaussian_2d(p, x, z, a_max: float = 1e12):
    """Model values at (x, z) for ``p = (x0, z0, A, B, ua, uc, t)``: ``B + A exp(-q/2)`` with
    ``q = a dx^2 + 2 b dx dz + c dz^2``, ``a = a_max expit(ua)``, ``c = a_max expit(uc)``,
    ``b = tanh(t) sqrt(a c)``: positive definite for every ``p``, smooth through the isotropic
    case, and no narrower than ``sigma = 1 / sqrt(a_max)`` along x and z."""
    x0, z0, amp, bg, ua, uc, t = p
    a, b, c = _precision(ua, uc, t, a_max)
    dx, dz = x - x0, z - z0
    return bg + amp * np.exp(-0.5 * (a * dx * dx + 2 * b * dx * dz + c * dz * dz))


def _gauss_jac(p, x, z, a_max):
    x0, z0, amp, bg, ua, uc, t = p
    a, b, c = _precision(ua, uc, t, a_max)
    dx, dz = x - x0, z - z0
    g = np.exp(-0.5 * (a * dx * dx + 2 * b * dx * dz + c * dz * dz))
    ag = amp * g
    j = np.empty((x.size, 7))
    j[:, 0] = ag * (a * dx + b * dz)
    j[:, 1] = ag * (b * dx + c * dz)
    j[:, 2] = g
    j[:, 3] = 1.0
    j[:, 4] = -0.5 * ag * (a * dx * dx + b * dx * dz) * (1 - a / a_max)
    j[:, 5] = -0.5 * ag * (c * dz * dz + b * dx * dz) * (1 - c / a_max)
    j[:, 6] = -ag * (1 - math.tanh(t) ** 2) * math.sqrt(a * c) * dx * dz
    return j


def fit_gaussian_2d(values, x, z, *, x_start: float, z_start: float, background: float | None = None,
                    sigma_start: float | None = None, max_shift: float | None = None,
                    max_sigma: float | None = None) -> GaussFit:
    """Least-squares fit of an elliptical 2-D Gaussian plus a constant background.

    ``values``, ``x``, ``z``: 1-D arrays of samples and their positions (mm). Starts at the given
    centre; the background starts at the median of the outer third of the samples (by distance),
    the width at the second moment of what stands above it. The fit fails (``ok`` False, with a
    reason) if it does not converge, the amplitude is not positive, the centre moved more than
    ``max_shift`` or the larger sigma exceeds ``max_sigma``.
    """
    v = np.asarray(values, float).ravel()
    x = np.asarray(x, float).ravel()
    z = np.asarray(z, float).ravel()
    nan = float("nan")
    if v.size < 10 or not np.all(np.isfinite(v)):
        return GaussFit(nan, nan, nan, nan, nan, nan, nan, False, "too few or non-finite samples")
    r = np.hypot(x - x_start, z - z_start)
    outer = r >= np.quantile(r, 2.0 / 3.0)
    b0 = float(np.median(v[outer])) if background is None else float(background)
    a0 = float(v[np.argmin(r)] - b0)
    if a0 <= 0:
        a0 = float(np.max(v) - b0)
    if sigma_start is None:
        w = np.clip(v - b0, 0, None) * (r < np.quantile(r, 1.0 / 3.0))
        sigma_start = math.sqrt(max(float((w * r * r).sum() / max(w.sum(), 1e-30)) / 2.0, 1e-6))
    spacing = min(_grid_step(x), _grid_step(z))
    # point samples cannot tell a Gaussian narrower than about half a voxel from a spike between
    # voxels: sigma is bounded below there, and a fit that ends on the bound fails
    s_min = 0.5 * spacing
    s0 = max(float(sigma_start), 1.2 * s_min)
    a_max = 1.0 / s_min ** 2
    u0 = float(special.logit((1.0 / s0 ** 2) / a_max))
    p0 = np.array([x_start, z_start, a0 if a0 > 0 else 1e-6, b0, u0, u0, 0.0])

    def fun(p):
        return gaussian_2d(p, x, z, a_max) - v

    try:
        res = least_squares(fun, p0, jac=lambda p: _gauss_jac(p, x, z, a_max), method="lm", max_nfev=400,
                            x_scale=np.array([s0, s0, abs(a0) + 1e-12, abs(a0) + 1e-12, 1.0, 1.0, 0.5]))
    except (ValueError, ArithmeticError, np.linalg.LinAlgError) as e:
        return GaussFit(nan, nan, nan, nan, nan, nan, nan, False, f"fit failed: {one_line(e)}")
    x0, z0, a, b = res.x[:4]
    pa, pb, pc = _precision(*res.x[4:], a_max)
    lam, vec = np.linalg.eigh(np.array([[pa, pb], [pb, pc]]))  # ascending: the major axis first
    if not (np.all(np.isfinite(res.x)) and lam[0] > 0):  # a line of infinite length along one axis
        return GaussFit(nan, nan, nan, nan, nan, nan, nan, False, "no peak (a ridge, not a spot)")
    s1, s2 = 1 / math.sqrt(lam[0]), 1 / math.sqrt(lam[1])
    th = math.atan2(vec[1, 0], vec[0, 0])
    th = (th + math.pi / 2) % math.pi - math.pi / 2
    fit = GaussFit(float(x0), float(z0), float(a), float(b), s1, s2, th, True,
                   rms_residual=float(np.sqrt(np.mean(res.fun ** 2))))
    if max(pa, pc) > 0.95 * a_max:  # on the bound (LM may stop there without converging)
        fit.ok, fit.reason = False, "narrower than the voxels resolve (reconstruct the wire on a finer grid)"
    elif not res.success:
        fit.ok, fit.reason = False, f"fit did not converge ({res.message})"
    elif not a > 0:
        fit.ok, fit.reason = False, "no peak (amplitude <= 0)"
    elif max_shift is not None and math.hypot(x0 - x_start, z0 - z_start) > max_shift:
        fit.ok, fit.reason = False, "the fitted centre left the patch"
    elif max_sigma is not None and s1 > max_sigma:
        fit.ok, fit.reason = False, "wider than the patch allows"
    return fit


def _grid_step(x) -> float:
    u = np.unique(np.round(np.asarray(x, float), 9))
    return float(np.min(np.diff(u))) if u.size > 1 else 1.0


# --------------------------------------------------------------------------------------------
# Wire
# --------------------------------------------------------------------------------------------

@dataclass
class WireResult:
    """Per-slice wire measurements and their summary.

    Per slice (arrays over the slices used, ``y`` mm): fitted centre ``x``, ``z`` (mm), ``fwhm``,
    ``fwhm_major``, ``fwhm_minor`` (mm), ``peak`` and ``background`` (1/mm), ``noise`` (1/mm, the
    standard deviation in the background annulus), ``contrast`` and ``cnr`` (dimensionless), ``ok``.
    ``mtf_freq`` (lp/mm) and ``mtf`` (dimensionless, corrected for the wire's own diameter) from
    the averaged line spread functions; ``mtf50``, ``mtf10`` (lp/mm, NaN when the MTF does not fall
    that low below the Nyquist frequency). ``contrast_reference`` (1/mm) and its kind.
    """

    y: np.ndarray
    x: np.ndarray
    z: np.ndarray
    fwhm: np.ndarray
    fwhm_major: np.ndarray
    fwhm_minor: np.ndarray
    peak: np.ndarray
    background: np.ndarray
    noise: np.ndarray
    contrast: np.ndarray
    cnr: np.ndarray
    ok: np.ndarray
    mtf_freq: np.ndarray
    mtf: np.ndarray
    mtf50: float
    mtf10: float
    nyquist: float
    contrast_reference: float
    contrast_reference_kind: str
    reasons: dict = field(default_factory=dict)
    notes: list = field(default_factory=list)
    lobes: np.ndarray | None = None  # (slices,) bool: more than one lobe (the FWHM is the image's extent)
    mtf_slices: int = 0  # slices the MTF was averaged over (single-lobe fits only)

    @property
    def n_ok(self) -> int:
        return int(np.sum(self.ok))

    @property
    def n_slices(self) -> int:
        """Slices the wire can be measured on (its length, clear of BBs and the volume's edge)."""
        return int(len(self.ok))

    def stats(self, name: str) -> dict:
        """mean, std (spread) and worst (max for widths, min otherwise) over good slices (finite values)."""
        v = getattr(self, name)[self.ok]
        v = v[np.isfinite(v)]  # a CNR without noise (a noise-free image) is undefined
        if v.size == 0:
            return {"mean": float("nan"), "std": float("nan"), "worst": float("nan"), "n": 0}
        worst = float(np.max(v)) if name.startswith("fwhm") else float(np.min(v))
        return {"mean": float(np.mean(v)), "std": float(np.std(v, ddof=1)) if v.size > 1 else 0.0,
                "worst": worst, "n": int(v.size)}


def _wire_axis(wire: Cylinder):
    c = np.asarray(wire.center, float)
    a = np.asarray(wire.axis, float)
    a = a / np.linalg.norm(a)
    if abs(a[1]) < 0.7:
        raise QAError("the wire is not roughly parallel to the rotation axis (y): axial slices cannot cut it")
    return c, a


def wire_slices(grid: Volume, wire: Cylinder, bb_centres=None, bb_radii=None,
                settings: QASettings | None = None) -> tuple[list[int], dict]:
    """Axial slices ``j`` on which the wire can be measured, and why the others cannot (counts)."""
    s = settings or QASettings()
    c, a = _wire_axis(wire)
    ys = grid.axis(1)
    xs, zs = grid.axis(0), grid.axis(2)
    reach = s.patch_radius  # the search is clipped to the part of the volume where a patch fits
    has_bbs = bb_centres is not None and len(bb_centres)
    use, why = [], {}
    for j, y in enumerate(ys):
        t = (y - c[1]) / a[1]
        p = c + t * a
        if abs(t) > wire.length / 2 - s.end_margin:
            reason = "outside the wire's length (or near its ends)"
        elif p[0] - reach < xs[0] or p[0] + reach > xs[-1] or p[2] - reach < zs[0] or p[2] + reach > zs[-1]:
            reason = "wire too near the volume's edge"
        elif has_bbs and np.any(np.abs(np.asarray(bb_centres)[:, 1] - y) < np.asarray(bb_radii) + s.bb_exclusion):
            reason = "a BB in the slice"
        else:
            use.append(j)
            continue
        why[reason] = why.get(reason, 0) + 1
    return use, why


def _slice_coords(grid: Volume):
    xs, zs = grid.axis(0), grid.axis(2)
    X, Z = np.meshgrid(xs, zs)  # slice[k, i]
    return X, Z


def measure_wire(data: np.ndarray, grid: Volume, wire: Cylinder, *, bb_centres=None, bb_radii=None,
                 settings: QASettings | None = None) -> WireResult:
    """Find and fit the wire in every usable axial slice; contrast, CNR and MTF (docs/QA.md)."""
    s = settings or QASettings()
    data = np.asarray(data)
    if data.shape != tuple(grid.shape):
        raise QAError(f"volume array {data.shape} does not match its grid {grid.shape}")
    c, a = _wire_axis(wire)
    use, why = wire_slices(grid, wire, bb_centres, bb_radii, s)
    X, Z = _slice_coords(grid)
    sx, sz = grid.spacing[0], grid.spacing[2]
    ys = grid.axis(1)
    n = len(use)
    out = {k: np.full(n, np.nan) for k in ("y", "x", "z", "fwhm", "fwhm_major", "fwhm_minor", "peak",
                                            "background", "noise", "contrast", "cnr")}
    ok = np.zeros(n, bool)
    lobes = np.zeros(n, bool)
    reasons = dict(why)
    # 1. the peak in each slice, within the search radius of the model position
    R = s.patch_radius
    fits = (X >= X[0, 0] + R) & (X <= X[0, -1] - R) & (Z >= Z[0, 0] + R) & (Z <= Z[-1, 0] - R)
    peaks = np.full((n, 2), np.nan)
    for q, j in enumerate(use):
        y = ys[j]
        p = c + (y - c[1]) / a[1] * a
        sl = np.asarray(data[:, j, :], float)
        sm = ndimage.gaussian_filter(sl, (max(0.5 * 0.25 / sz, 0.5), max(0.5 * 0.25 / sx, 0.5)))
        inside = (np.hypot(X - p[0], Z - p[2]) <= s.search_radius) & fits
        if not np.any(inside):
            continue
        k = np.argmax(np.where(inside, sm, -np.inf))
        peaks[q] = X.flat[k], Z.flat[k]
        out["y"][q] = y
    good_pk = np.all(np.isfinite(peaks), 1)
    if not np.any(good_pk):
        return _empty_wire(reasons, s, sx, sz, out, ok)
    track = np.median(peaks[good_pk], axis=0)
    # 2. fit each slice in a disc about its own peak (or the track, if the peak strays)
    specs = []
    for q, j in enumerate(use):
        if not good_pk[q]:
            continue
        x0, z0 = peaks[q]
        if math.hypot(x0 - track[0], z0 - track[1]) > min(1.5, s.search_radius):
            x0, z0 = track
        sl = np.asarray(data[:, j, :], float)
        r = np.hypot(X - x0, Z - z0)
        disc = r <= s.patch_radius
        if np.ptp(sl[disc]) == 0:
            why = "blank slice (outside the field of view?)"
            reasons[why] = reasons.get(why, 0) + 1
            continue
        f = fit_gaussian_2d(sl[disc], X[disc], Z[disc], x_start=x0, z_start=z0, max_shift=s.patch_radius / 2,
                            max_sigma=s.patch_radius / 2)
        if not f.ok:
            reasons[f.reason] = reasons.get(f.reason, 0) + 1
            continue
        extent = _half_max_extent(sl, X, Z, disc, f, min(sx, sz))
        rr = np.hypot(X - f.x0, Z - f.z0)
        ann = (rr >= s.noise_inner) & (rr <= s.patch_radius) & disc
        noise = float(np.std(sl[ann], ddof=1)) if ann.sum() > 5 else float("nan")
        out["x"][q], out["z"][q] = f.x0, f.z0
        out["fwhm"][q] = f.fwhm
        out["fwhm_major"][q] = FWHM_PER_SIGMA * f.sigma_major
        out["fwhm_minor"][q] = FWHM_PER_SIGMA * f.sigma_minor
        if extent > 1.5 * out["fwhm_major"][q] + 2 * max(sx, sz):  # two lobes (or more): the fit saw one
            lobes[q] = True
            out["fwhm"][q] = out["fwhm_major"][q] = extent
            why = "more than one lobe: the FWHM is the half-maximum region's extent"
            reasons[why] = reasons.get(why, 0) + 1
        out["peak"][q], out["background"][q] = f.peak, f.background
        out["noise"][q] = noise
        out["cnr"][q] = f.amplitude / noise if noise > 0 else float("nan")
        ok[q] = True
        if not lobes[q]:  # a lobe's MTF is not the image's
            specs.append((j, f))
    # 3. contrast: (peak - bg) / reference
    bg_med = float(np.median(out["background"][ok])) if ok.any() else float("nan")
    ref_kind, ref = _contrast_reference(s, bg_med)
    amp = out["peak"] - out["background"]
    out["contrast"] = amp / (out["background"] if ref_kind == "local background" else ref)
    if ref_kind == "local background":
        out["contrast"][~(out["background"] > 0)] = np.nan
    notes = []
    if ref_kind.startswith("water"):
        notes.append(f"the wire's background ({bg_med:.4g} /mm) is not material (air): contrast is relative "
                     f"to water ({ref:g} /mm)")
    # 4. MTF from the averaged, shift-corrected line spread functions
    freq, mtf, nyq = wire_mtf(data, grid, specs, s.patch_radius, wire.radius)
    m50, m10 = mtf_crossing(freq, mtf, 0.5), mtf_crossing(freq, mtf, 0.1)
    return WireResult(**out, ok=ok, mtf_freq=freq, mtf=mtf, mtf50=m50, mtf10=m10, nyquist=nyq,
                      contrast_reference=ref, contrast_reference_kind=ref_kind, reasons=reasons, notes=notes,
                      lobes=lobes, mtf_slices=len(specs))


def _half_max_extent(sl: np.ndarray, X: np.ndarray, Z: np.ndarray, disc: np.ndarray, f: GaussFit,
                     voxel: float) -> float:
    """The extent (mm) of a slice's wire image: the largest distance across the voxels of the patch
    above half the fitted peak over the background (in regions of >= 2 voxels), plus one voxel.
    One Gaussian lobe gives about its FWHM along the major axis; two lobes give their distance
    plus a lobe's width, where the Gaussian fit locks onto one of them and reads sharp."""
    above = disc & (ndimage.gaussian_filter(sl, 0.7) > f.background + 0.5 * f.amplitude)  # smoothed: not noise
    lab, nlab = ndimage.label(above)
    if nlab == 0:
        return 0.0
    sizes = np.bincount(lab.ravel())
    keep = above & (sizes[lab] >= 2)
    if keep.sum() < 2:
        return voxel
    px, pz = X[keep], Z[keep]
    if px.size > 400:  # a broad blob: its convex extent from the outermost voxels is enough
        ang = np.linspace(0, np.pi, 36, endpoint=False)
        proj = np.outer(px, np.cos(ang)) + np.outer(pz, np.sin(ang))
        return float(np.max(proj.max(0) - proj.min(0))) + voxel
    d = np.hypot(px[:, None] - px[None, :], pz[:, None] - pz[None, :])
    return float(d.max()) + voxel


def _contrast_reference(s: QASettings, bg: float) -> tuple[str, float]:
    cr = s.contrast_reference
    if isinstance(cr, (int, float)) and not isinstance(cr, bool):
        return "given", float(cr)
    if cr == "local" or (cr == "auto" and np.isfinite(bg) and bg >= s.material_background):
        return "local background", bg
    return "water (background is air)", DEFAULT_MU["water"]


def _empty_wire(reasons, s, sx, sz, out, ok) -> WireResult:
    nyq = 0.5 / max(sx, sz)
    return WireResult(**out, ok=ok, mtf_freq=np.zeros(0), mtf=np.zeros(0), mtf50=float("nan"), mtf10=float("nan"),
                      nyquist=nyq, contrast_reference=float("nan"), contrast_reference_kind="none",
                      reasons=reasons, notes=["the wire was not found in any slice"])


def wire_transfer(freq, radius: float) -> np.ndarray:
    """Transfer function of the wire's own cross-section (a disc of ``radius`` mm): ``2 J1(x) / x``,
    ``x = 2 pi f r``; along any direction it is the Fourier transform of the disc's projection."""
    x = 2 * np.pi * np.asarray(freq, float) * radius
    with np.errstate(invalid="ignore", divide="ignore"):
        t = np.where(x > 1e-8, 2 * special.j1(x) / np.where(x > 1e-8, x, 1.0), 1.0)
    return t


def wire_mtf(data, grid: Volume, specs, half_width: float, wire_radius: float, n_fft: int = 1024):
    """MTF (lp/mm) from the line spread functions of the fitted slices.

    Per slice: the square patch of +/- ``half_width`` about the voxel nearest the fitted centre, minus
    the fitted background, summed over z (LSF along x) and over x (LSF along z), minus a straight line
    fitted to the LSF where it is at least 0.75 ``half_width`` from the centre. Spectra are shifted
    by the fitted sub-voxel centre, averaged (complex) over slices, normalised at zero frequency; the
    x and z MTFs are averaged on a common grid up to the lower Nyquist frequency and divided by the
    wire's own transfer (:func:`wire_transfer`, kept to where it is >= 0.2).
    """
    sx, sz = grid.spacing[0], grid.spacing[2]
    nyq = 0.5 / max(sx, sz)
    if not specs:
        return np.zeros(0), np.zeros(0), nyq
    xs, zs = grid.axis(0), grid.axis(2)
    hx, hz = max(2, int(round(half_width / sx))), max(2, int(round(half_width / sz)))
    acc = {"x": [], "z": []}
    for j, f in specs:
        i0 = int(round((f.x0 - xs[0]) / sx))
        k0 = int(round((f.z0 - zs[0]) / sz))
        if i0 - hx < 0 or k0 - hz < 0 or i0 + hx >= len(xs) or k0 + hz >= len(zs):
            continue
        patch = np.asarray(data[k0 - hz:k0 + hz + 1, j, i0 - hx:i0 + hx + 1], float) - f.background
        for ax, lsf, d, sp in (("x", patch.sum(0) * sz, f.x0 - xs[i0], sx), ("z", patch.sum(1) * sx, f.z0 - zs[k0], sz)):
            h = (len(lsf) - 1) // 2
            pos = (np.arange(len(lsf)) - h) * sp  # relative to the patch's central voxel
            # what the constant background left (streaks, a slope) is summed over the whole patch
            # and would swamp the wire at low frequency: remove a line fitted to the outer quarters
            tails = np.abs(pos - d) >= 0.75 * half_width
            if tails.sum() >= 4:
                lsf = lsf - np.polyval(np.polyfit(pos[tails], lsf[tails], 1), pos)
            fr = np.fft.rfftfreq(n_fft, sp)
            spec = np.exp(-2j * np.pi * fr[:, None] * (pos - d)[None, :]) @ lsf
            acc[ax].append((fr, spec))
    if not acc["x"] or not acc["z"]:
        return np.zeros(0), np.zeros(0), nyq
    common = np.linspace(0, nyq, 201)
    mt = []
    for ax in ("x", "z"):
        fr = acc[ax][0][0]
        mean = np.mean([sp for _, sp in acc[ax]], axis=0)
        m = np.abs(mean) / abs(mean[0]) if abs(mean[0]) > 0 else np.full(mean.shape, np.nan)
        mt.append(np.interp(common, fr, m))
    mtf = np.mean(mt, axis=0)
    t = wire_transfer(common, wire_radius)
    keep = t >= 0.2
    return common[keep], mtf[keep] / t[keep], nyq


def mtf_crossing(freq, mtf, level: float) -> float:
    """First frequency (linear interpolation) at which the MTF falls to ``level``; NaN if it does not."""
    freq, mtf = np.asarray(freq, float), np.asarray(mtf, float)
    below = np.flatnonzero(mtf <= level)
    if below.size == 0 or below[0] == 0:
        return float("nan")
    i = below[0]
    f0, f1, m0, m1 = freq[i - 1], freq[i], mtf[i - 1], mtf[i]
    return float(f0 + (m0 - level) / (m0 - m1) * (f1 - f0)) if m0 != m1 else float(f1)


# --------------------------------------------------------------------------------------------
# BBs
# --------------------------------------------------------------------------------------------

@dataclass
class BBResult:
    """Reconstructed BB centres against the phantom model after a rigid (6-DOF) fit.

    model, measured : (M, 3) mm (fixed frame; NaN where not measured); found : (M,) bool;
    error : (M,) mm, ``|R model + t - measured|`` after the least-squares rigid fit over the found
    BBs; apparent_diameter, nominal_diameter : (M,) mm; labels : (M, 2);
    rotation_deg, translation_mm : the fitted rigid motion (model -> image).
    """

    labels: np.ndarray
    model: np.ndarray
    measured: np.ndarray
    found: np.ndarray
    error: np.ndarray
    apparent_diameter: np.ndarray
    nominal_diameter: np.ndarray
    rotation_deg: float
    translation_mm: np.ndarray
    rotation_matrix: np.ndarray
    reasons: dict = field(default_factory=dict)
    peak: np.ndarray | None = None  # (M,) 1/mm: the smoothed peak above the background (NaN: not measured)

    @property
    def n_found(self) -> int:
        return int(self.found.sum())

    @property
    def rms(self) -> float:
        e = self.error[self.found & np.isfinite(self.error)]
        return float(np.sqrt(np.mean(e ** 2))) if e.size else float("nan")

    @property
    def max(self) -> float:
        e = self.error[self.found & np.isfinite(self.error)]
        return float(np.max(e)) if e.size else float("nan")

    @property
    def size_error(self) -> float:
        d = np.abs(self.apparent_diameter - self.nominal_diameter)[self.found]
        d = d[np.isfinite(d)]
        return float(np.max(d)) if d.size else float("nan")


def measure_bb(data: np.ndarray, grid: Volume, centre_guess, diameter: float, *,
               search_radius: float = 8.0, min_peak: float = 0.0, min_snr: float = 0.0,
               details: dict | None = None) -> tuple[np.ndarray, float, str]:
    """Sub-voxel centre (mm) and apparent diameter (mm) of one BB near ``centre_guess``.

    Returns ``(centre, apparent_diameter, reason)``; ``reason`` is empty on success, else the centre
    is NaN. The BB is "not in the volume" unless ``guess +/- (d + 0.5 mm)`` is. It is not found when
    its smoothed peak above the background is below ``min_peak`` (1/mm) or ``min_snr`` times the
    background noise (1.4826 x the median absolute deviation of the shell), or when the centre is
    not inside one half-maximum blob (nothing there, or a BB imaged as two). ``details`` (a dict)
    receives ``peak`` (above the background, 1/mm) and ``noise``. Method (docs/QA.md),
    all within the search ball ``|x - guess| <= search_radius`` (clipped to the volume):
    background ``bg`` = median of its outer 1 mm shell; ``peak`` = maximum of the volume smoothed by
    a Gaussian of sigma d/4; centre = centroid of ``max(v - bg - (peak - bg) / 4, 0)``; apparent
    diameter = diameter of the sphere with the volume of the connected region about the centre where
    the trilinear interpolant exceeds half its value at the centre above ``bg``.
    """
    nan3 = np.full(3, np.nan)
    sp = np.asarray(grid.spacing, float)
    org = np.asarray(grid.origin, float)
    shape_xyz = np.array([grid.shape[2], grid.shape[1], grid.shape[0]])
    g = np.asarray(centre_guess, float)
    if not np.all(np.isfinite(g)):
        return nan3, float("nan"), "no position to search at"
    inner_lo = np.floor((g - diameter - 0.5 - org) / sp).astype(int)
    inner_hi = np.ceil((g + diameter + 0.5 - org) / sp).astype(int)
    if np.any(inner_lo < 0) or np.any(inner_hi > shape_xyz - 1):
        return nan3, float("nan"), "not in the volume"
    # the search ball, clipped to the volume
    lo = np.maximum(np.floor((g - search_radius - org) / sp).astype(int), 0)
    hi = np.minimum(np.ceil((g + search_radius - org) / sp).astype(int), shape_xyz - 1)
    sub = np.asarray(data[lo[2]:hi[2] + 1, lo[1]:hi[1] + 1, lo[0]:hi[0] + 1], float)
    o = org + lo * sp  # world of sub[0, 0, 0]
    kk, jj, ii = np.indices(sub.shape)
    P = np.stack([o[0] + ii * sp[0], o[1] + jj * sp[1], o[2] + kk * sp[2]], -1)  # world (x, y, z)
    r = np.linalg.norm(P - g, axis=-1)
    ball = r <= search_radius
    shell = ball & (r >= search_radius - max(1.0, 1.5 * sp.max()))
    bg = float(np.median(sub[shell]))
    noise = 1.4826 * float(np.median(np.abs(sub[shell] - bg)))
    sm = ndimage.gaussian_filter(sub, np.maximum(diameter / 4 / sp[::-1], 0.5))
    peak = float(np.max(sm[ball]))
    if details is not None:
        details.update(peak=peak - bg, noise=noise)
    if not peak > bg:
        return nan3, float("nan"), "no BB above the background"
    if peak - bg < min_peak:
        return nan3, float("nan"), "too faint for a BB of this phantom (absent?)"
    if peak - bg < min_snr * noise:
        return nan3, float("nan"), "not above the noise"
    w = np.clip(sub - bg - 0.25 * (peak - bg), 0, None) * ball
    if w.sum() <= 0:
        return nan3, float("nan"), "no BB above the background"
    c = (P * w[..., None]).reshape(-1, 3).sum(0) / w.sum()
    # apparent size: half-maximum volume on a grid 4x finer than the voxels (trilinear)
    fine = sp / 4
    half = min(diameter, search_radius)
    ax = [np.arange(-half, half + 1e-9, fine[d]) + c[d] for d in range(3)]
    FX, FY, FZ = np.meshgrid(*ax, indexing="ij")
    idx = np.stack([(FZ - o[2]) / sp[2], (FY - o[1]) / sp[1], (FX - o[0]) / sp[0]])
    vals = ndimage.map_coordinates(sub, idx.reshape(3, -1), order=1, mode="nearest").reshape(FX.shape)
    ci = tuple(int(np.argmin(np.abs(a - cc))) for a, cc in zip(ax, c))
    above = vals > bg + 0.5 * (vals[ci] - bg)
    lab, _ = ndimage.label(above)
    if lab[ci] == 0:  # the centroid is not inside a blob: nothing there, or two blobs about it
        return nan3, float("nan"), "not one blob at the centre (absent, or imaged as two)"
    vol = float((lab == lab[ci]).sum()) * float(np.prod(fine))
    return c, float((6 * vol / np.pi) ** (1 / 3)), ""


def measure_bbs(data: np.ndarray | None, grid: Volume | None, phantom: Phantom, *, rois=None,
                search_radius: float = 8.0, guesses=None, min_snr: float = 5.0,
                min_contrast: float = 0.1) -> BBResult:
    """Every phantom BB found in the volume (or in ``rois``: a list of ``(data, grid)`` of which the
    first holding a BB's search region is used), compared with the model after a rigid fit.

    ``guesses`` (M, 3): where to search for each BB (default: its model position);
    ``search_radius``: mm, one value or one per BB. A BB is found only if its peak above the
    background exceeds ``min_snr`` times the noise and ``min_contrast`` times both the phantom's
    BB attenuation and the median peak of the BBs found (:func:`measure_bb`): an absent BB (a
    phantom without its marker) is "not found" and never enters the errors."""
    model = phantom.world_bbs()
    start = model if guesses is None else np.asarray(guesses, float)
    radius = np.broadcast_to(np.asarray(search_radius, float), (len(model),))
    diam = np.asarray(phantom.bb_diameters, float)
    m = len(model)
    meas = np.full((m, 3), np.nan)
    app = np.full(m, np.nan)
    reasons: dict = {}
    sources = list(rois) if rois is not None else [(data, grid)]
    peaks = np.full(m, np.nan)
    min_peak = min_contrast * float(phantom.bb_mu)
    for b in range(m):
        why = "not in the volume"
        for d_arr, g in sources:
            det: dict = {}
            c, dapp, why = measure_bb(d_arr, g, start[b], diam[b], search_radius=float(radius[b]),
                                      min_peak=min_peak, min_snr=min_snr, details=det)
            if why != "not in the volume":
                break
        if why:
            reasons[why] = reasons.get(why, 0) + 1
            continue
        meas[b], app[b], peaks[b] = c, dapp, det.get("peak", np.nan)
    ok = np.all(np.isfinite(meas), 1)
    if ok.sum() >= 3:  # much fainter than the other BBs: not one of them (a blob of noise or the tube)
        faint = ok & (peaks < min_contrast * float(np.median(peaks[ok])))
        for b in np.flatnonzero(faint):
            meas[b], app[b] = np.nan, np.nan
            why = "much fainter than the other BBs (absent?)"
            reasons[why] = reasons.get(why, 0) + 1
    found = np.all(np.isfinite(meas), 1)
    err = np.full(m, np.nan)
    rot, t = np.eye(3), np.zeros(3)
    if found.sum() >= 3 and np.linalg.matrix_rank(model[found] - model[found].mean(0), tol=1e-6) >= 2:
        rot, t = rigid_fit(model[found], meas[found])
        err[found] = np.linalg.norm(model[found] @ rot.T + t - meas[found], axis=1)
    elif found.any():
        reasons["(found, but fewer than 3 BBs or all on a line: no rigid fit)"] = int(found.sum())
    ang = float(np.degrees(np.arccos(np.clip((np.trace(rot) - 1) / 2, -1, 1))))
    return BBResult(phantom.bb_labels.copy(), model, meas, found, err, app, diam, ang, t, rot, reasons,
                    np.where(found, peaks, np.nan))


# --------------------------------------------------------------------------------------------
# Verdicts and report
# --------------------------------------------------------------------------------------------

@dataclass
class Measurement:
    """One reported quantity with its tolerance and verdict (``passed`` None: not checked)."""

    name: str
    value: float
    units: str
    description: str
    spread: float | None = None
    worst: float | None = None
    n: int | None = None
    tolerance: dict | None = None
    passed: bool | None = None
    note: str = ""

    def to_dict(self) -> dict:
        d = asdict(self)
        for k in ("value", "spread", "worst"):
            if isinstance(d[k], float) and not np.isfinite(d[k]):
                d[k] = None
        return d


@dataclass
class QAReport:
    """Everything ``cbctcal qa`` reports: measurements with verdicts, details, provenance."""

    measurements: list
    wire: WireResult | None
    bbs: BBResult | None
    input: str = ""
    info: dict = field(default_factory=dict)
    date: str = field(default_factory=lambda: _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"))

    @property
    def passed(self) -> bool:
        """True unless a checked measurement failed."""
        return all(m.passed is not False for m in self.measurements)

    @property
    def n_checked(self) -> int:
        return sum(m.passed is not None for m in self.measurements)

    def measurement(self, name: str) -> Measurement:
        for m in self.measurements:
            if m.name == name:
                return m
        raise KeyError(name)

    def value(self, name: str) -> float:
        return self.measurement(name).value

    def to_dict(self) -> dict:
        out = {"cbctcal_version": __version__, "date": self.date, "input": self.input, **self.info,
               "passed": self.passed, "checked": self.n_checked,
               "failed": [m.name for m in self.measurements if m.passed is False],
               "measurements": [m.to_dict() for m in self.measurements]}
        if self.wire is not None:
            w = self.wire
            out["wire"] = {
                "slices_used": w.n_ok, "slices_rejected": {k: int(v) for k, v in w.reasons.items()},
                "contrast_reference_per_mm": _num(w.contrast_reference), "contrast_reference": w.contrast_reference_kind,
                "nyquist_lp_mm": _num(w.nyquist), "notes": w.notes,
                "per_slice": {k: [_num(x) for x in getattr(w, k)[w.ok]] for k in
                              ("y", "x", "z", "fwhm", "fwhm_major", "fwhm_minor", "peak", "background", "noise",
                               "contrast", "cnr")},
                "mtf": {"freq_lp_mm": [_num(x) for x in w.mtf_freq[::4]], "mtf": [_num(x) for x in w.mtf[::4]]},
            }
        if self.bbs is not None:
            b = self.bbs
            out["bbs"] = {
                "found": b.n_found, "of": int(len(b.found)), "not_found": {k: int(v) for k, v in b.reasons.items()},
                "rigid_fit": {"rotation_deg": _num(b.rotation_deg), "translation_mm": [_num(x) for x in b.translation_mm]},
                "per_bb": [{"label": [int(x) for x in b.labels[i]], "model_mm": [_num(x) for x in b.model[i]],
                            "measured_mm": [_num(x) for x in b.measured[i]], "error_mm": _num(b.error[i]),
                            "apparent_diameter_mm": _num(b.apparent_diameter[i]),
                            "nominal_diameter_mm": _num(b.nominal_diameter[i])} for i in range(len(b.found))],
            }
        return out


def _num(x):
    x = float(x)
    return x if np.isfinite(x) else None


def evaluate(wire: WireResult | None, bbs: BBResult | None, tolerances: Tolerances | None = None, *,
             input: str = "", info: dict | None = None, min_slice_fraction: float = 0.5,
             min_bb_fraction: float = 0.5) -> QAReport:
    """Measurements with their verdicts. A checked measurement that could not be made fails; so
    does one made on too little: the wire's in fewer than ``min_slice_fraction`` of the slices it
    can be measured on (the MTF: of single-lobe fits), the BBs' with fewer than
    ``min_bb_fraction`` of the phantom's BBs found. Those are reported as not measured (value
    null), with what the few slices or BBs gave in the note."""
    tol = tolerances or Tolerances()
    ms: list[Measurement] = []
    short = {}  # measurement-name prefix -> why it is not measured

    def add(name, value, units, desc, spread=None, worst=None, n=None, why=""):
        for pre, w in short.items():
            if name.startswith(pre):
                got = f"{float(value):.4g}" if np.isfinite(value) else "nothing"
                why = f"not measured: {w} (they gave {got})"
                value, spread, worst = float("nan"), None, None
        ms.append(Measurement(name, float(value), units, desc, spread, worst, n, note=why))

    if wire is not None and wire.n_ok > 0 and wire.n_ok < min_slice_fraction * wire.n_slices:
        short["wire_"] = (f"the wire was fitted in {wire.n_ok} of {wire.n_slices} slices "
                          f"(< {100 * min_slice_fraction:g} %)")
    elif wire is not None and wire.n_ok > 0 and wire.mtf_slices < min_slice_fraction * wire.n_slices:
        short["wire_mtf"] = (f"the LSF came from {wire.mtf_slices} single-lobe slices of {wire.n_slices} "
                             f"(< {100 * min_slice_fraction:g} %)")
    if bbs is not None and 0 < bbs.n_found < min_bb_fraction * len(bbs.found):
        short["bb_"] = f"{bbs.n_found} of {len(bbs.found)} BBs found (< {100 * min_bb_fraction:g} %)"

    if wire is not None and wire.n_ok > 0:
        st = wire.stats("fwhm")
        add("wire_fwhm_mm", st["mean"], "mm", "wire FWHM (2-D Gaussian fit), mean over slices", st["std"],
            st["worst"], st["n"])
        st = wire.stats("contrast")
        add("wire_contrast", st["mean"], "1", f"wire contrast (peak - bg) / {'bg' if wire.contrast_reference_kind == 'local background' else 'reference'}",
            st["std"], st["worst"], st["n"])
        st = wire.stats("cnr")
        add("wire_cnr", st["mean"], "1", "wire CNR (peak - bg) / background noise", st["std"], st["worst"], st["n"])
        if len(wire.mtf_freq) == 0:
            nyq = "not measured: no fitted slice has the wire's whole LSF patch inside the volume"
        else:
            nyq = f"does not fall to this level below Nyquist ({wire.nyquist:.3g} lp/mm)"
        add("wire_mtf50_lp_mm", wire.mtf50, "lp/mm", "MTF50 from the wire's LSF", why=nyq if not np.isfinite(wire.mtf50) else "")
        add("wire_mtf10_lp_mm", wire.mtf10, "lp/mm", "MTF10 from the wire's LSF", why=nyq if not np.isfinite(wire.mtf10) else "")
    if bbs is not None and bbs.n_found > 0:
        why = "" if bbs.n_found >= 3 else f"only {bbs.n_found} BBs found: no rigid fit"
        add("bb_error_rms_mm", bbs.rms, "mm", "BB position error after the rigid fit, RMS", n=bbs.n_found, why=why)
        add("bb_error_max_mm", bbs.max, "mm", "BB position error after the rigid fit, max", n=bbs.n_found, why=why)
        d = bbs.apparent_diameter[bbs.found] / bbs.nominal_diameter[bbs.found]
        add("bb_size_error_mm", bbs.size_error, "mm", "largest |apparent - nominal| BB diameter",
            spread=None, n=bbs.n_found)
        add("bb_apparent_size_ratio", float(np.nanmean(d)) if d.size and np.isfinite(d).any() else float("nan"), "1",
            "apparent / nominal BB diameter, mean", float(np.nanstd(d)) if d.size > 1 else None, n=bbs.n_found)
    by_name = {m.name: m for m in ms}
    for tname, (mname, kind, units, _) in TOLERANCES.items():
        limit = getattr(tol, tname)
        if limit is None:
            continue
        m = by_name.get(mname)
        if m is None:
            what = "the wire" if mname.startswith("wire") else "no BB"
            m = Measurement(mname, float("nan"), units, f"not measured ({what} was not found in the volume)")
            m.note = f"not measured: {'wire' if mname.startswith('wire') else 'BBs'} not found"
            ms.append(m)
            by_name[mname] = m
        m.tolerance = {kind: float(limit)}
        if not np.isfinite(m.value):
            m.passed = False
            m.note = m.note or "not measured"
        else:
            m.passed = bool(m.value <= limit) if kind == "max" else bool(m.value >= limit)
    return QAReport(ms, wire, bbs, input, info or {})


def world_wire(phantom: Phantom, index: int = 0) -> Cylinder:
    """Wire ``index`` of the phantom placed in the fixed frame (after the pose)."""
    if not 0 <= index < len(phantom.wires):
        raise QAError(f"wire {index} does not exist (phantom '{phantom.name}' has {len(phantom.wires)})")
    return phantom.world_cylinders()[2 * len(phantom.tubes) + index]


def moved_wire(wire: Cylinder, rotation, translation) -> Cylinder:
    """The wire moved by a rigid motion ``x -> R x + t`` (e.g. the BBs' rigid fit, model -> image)."""
    r = np.asarray(rotation, float)
    c = r @ np.asarray(wire.center, float) + np.asarray(translation, float)
    return Cylinder(tuple(float(x) for x in c), tuple(float(x) for x in r @ np.asarray(wire.axis, float)),
                    wire.radius, wire.length, wire.mu)


def qa_arrays(data: np.ndarray, grid: Volume, phantom: Phantom, tolerances: Tolerances | None = None, *,
              settings: QASettings | None = None, wire_index: int = 0, input: str = "", info: dict | None = None) -> QAReport:
    """Wire and BB measurements on one volume, with verdicts."""
    return qa_regions([(data, grid)], phantom, tolerances, settings=settings, wire_index=wire_index, input=input,
                      info=info)


def qa_regions(regions, phantom: Phantom, tolerances: Tolerances | None = None, *, settings: QASettings | None = None,
               wire_index: int = 0, input: str = "", info: dict | None = None, names=None) -> QAReport:
    """Wire and BB measurements on one or more volumes of the same reconstruction, with verdicts.

    ``regions``: list of ``(data, grid)``. Each BB, and the wire, is measured in the region of the
    finest voxel that holds it. The wire is looked for where the BBs' rigid fit puts it (the model
    position if there is no fit).
    """
    s = settings or QASettings()
    order = sorted(range(len(regions)), key=lambda i: min(regions[i][1].spacing))
    regs = [regions[i] for i in order]
    names = [names[i] for i in order] if names is not None else [f"region {i}" for i in order]
    bbs = measure_bbs(None, None, phantom, rois=regs, search_radius=s.bb_search_radius, min_snr=s.bb_min_snr,
                      min_contrast=s.bb_min_contrast)
    wire, wire_from, wire_grid = None, None, None
    if phantom.wires:
        w = moved_wire(world_wire(phantom, wire_index), bbs.rotation_matrix, bbs.translation_mm)
        centres = phantom.world_bbs() @ bbs.rotation_matrix.T + bbs.translation_mm
        for (data, grid), nm in zip(regs, names):  # finest first: the first that holds the wire
            r = measure_wire(data, grid, w, bb_centres=centres, bb_radii=phantom.bb_diameters / 2, settings=s)
            if wire is None or (wire.n_ok == 0 and r.n_ok > 0):
                wire, wire_from, wire_grid = r, nm, grid
            if wire.n_ok:
                break
    if (wire is None or wire.n_ok == 0) and bbs.n_found == 0:
        what = "the wire nor any BB" if phantom.wires else "any BB (and the phantom has no wire)"
        why = "; ".join(f"{k} ({v})" for k, v in ({**(wire.reasons if wire else {}), **bbs.reasons}).items())
        raise QAError(f"{input or 'the volume'}: found neither {what} of phantom '{phantom.name}' "
                      f"(is it a reconstruction of this phantom that covers it? {why})")
    if wire is not None and wire.n_ok:
        vox = min(wire_grid.spacing[0], wire_grid.spacing[2])
        if wire.stats("fwhm")["mean"] < 2 * vox:
            wire.notes.append(f"the FWHM is less than 2 voxels ({vox:g} mm): reconstruct the wire on a finer grid "
                              "for a reliable FWHM and MTF")
        if len(regs) > 1:
            wire.notes.append(f"wire measured in {wire_from}")
    return evaluate(wire, bbs, tolerances, input=input, info=info, min_slice_fraction=s.min_slice_fraction,
                    min_bb_fraction=s.min_bb_fraction)


def qa_volume(paths, tolerances: Tolerances | None = None, *, phantom: Phantom | None = None,
              settings: QASettings | None = None, wire_index: int = 0) -> QAReport:
    """QA of one or more ``cbctcal-volume`` files of one reconstruction (e.g. a fine region about the
    wire and a coarser one holding the BBs); the phantom stored in the first, unless given."""
    from .io import read_volume

    paths = [paths] if isinstance(paths, (str, Path)) else list(paths)
    if not paths:
        raise QAError("no volume given")
    regions, vols = [], []
    for path in paths:
        vf = read_volume(path)
        if not np.all(np.isfinite(vf.data)):
            raise QAError(f"{path}: the volume contains NaN or infinity")
        try:
            grid = Volume(tuple(int(x) for x in vf.data.shape), tuple(float(x) for x in vf.spacing),
                          tuple(float(x) for x in vf.origin))
        except CbctcalError as e:
            raise QAError(f"{path}: {e}") from None
        regions.append((vf.data, grid))
        vols.append(vf)
    ph = phantom or next((v.phantom for v in vols if v.phantom is not None), None)
    if ph is None:
        raise QAError(f"{paths[0]}: the volume names no phantom; give one with --phantom")
    geos = {v.geometry_source for v in vols}
    if len(geos) > 1:
        raise QAError(f"the volumes were reconstructed with different geometries ({', '.join(sorted(geos))})")
    one = len(paths) == 1
    info = {"input_created": vols[0].provenance.get("created") if one else [v.provenance.get("created") for v in vols],
            "input_command": vols[0].provenance.get("command") if one else [v.provenance.get("command") for v in vols],
            "geometry": vols[0].geometry_source, "phantom": ph.name,
            "voxel_mm": list(regions[0][1].spacing) if one else [list(g.spacing) for _, g in regions],
            "volume_xyz": ([regions[0][1].shape[2], regions[0][1].shape[1], regions[0][1].shape[0]] if one else
                           [[g.shape[2], g.shape[1], g.shape[0]] for _, g in regions])}
    label = str(paths[0]) if one else ", ".join(str(p) for p in paths)
    rep = qa_regions(regions, ph, tolerances, settings=settings, wire_index=wire_index, input=label, info=info,
                     names=[str(p) for p in paths])
    if not one:
        rep.info["inputs"] = [str(p) for p in paths]
    return rep


def write_report(path: str | Path, report: QAReport, *, force: bool = False) -> None:
    """The JSON report (:meth:`QAReport.to_dict`), written atomically."""
    write_json(path, report.to_dict(), force=force)


def write_json(path: str | Path, data: dict, *, force: bool = False) -> None:
    """JSON written to a temporary name beside ``path`` and renamed into place; an existing file is
    refused unless ``force``."""
    from .io import write_json as _write

    _write(path, data, force=force)


# --------------------------------------------------------------------------------------------
# What an ideal orbit should give (the check of the FWHM measure)
# --------------------------------------------------------------------------------------------

def discrete_gaussian_response(nu, sigma_px: float) -> np.ndarray:
    """Frequency response (``nu`` in cycles per pixel) of :func:`scipy.ndimage.gaussian_filter`'s
    sampled kernel (truncated at 4 sigma, normalised): periodic in ``nu``, unlike a continuous blur."""
    nu = np.asarray(nu, float)
    if sigma_px <= 0:
        return np.ones_like(nu)
    rad = int(4.0 * sigma_px + 0.5)
    n = np.arange(-rad, rad + 1)
    w = np.exp(-0.5 * (n / sigma_px) ** 2)
    w /= w.sum()
    return np.cos(2 * np.pi * nu[..., None] * n).dot(w)


def predicted_transfer(orbit, point, freq, *, wire_radius: float = 0.0, blur_px: float = 0.0,
                       window: str = "ram-lak") -> np.ndarray:
    """Radial transfer function (object space, lp/mm) of the mean FDK image at ``point`` on an
    ideal orbit, averaged over views (docs/QA.md, "Trust in the measure").

    Per view, with the detector pitch seen at the point ``a = pitch_u U / SDD`` (``U``: the point's
    distance from the source along the detector normal) and ``nu = f a`` (cycles per pixel):
    ``H = T_wire(f) sinc(nu) B(nu) R(nu) W(2 d(nu)) sinc^2(nu)`` - the wire's disc, the pixel
    aperture, the sampled Gaussian blur (periodic), the discrete ramp relative to the ideal one
    (``R = d(nu) / nu``, ``d`` the distance of ``nu`` to the nearest integer: the sampled ramp is
    periodic) with its window, and the linear interpolation of the backprojection. Averaging over
    the views' sub-pixel phases removes the aliased terms; what is above the detector's Nyquist
    frequency is the interpolated periodic spectrum.
    """
    f = np.asarray(freq, float)
    m = orbit.matrices()
    m = m / np.linalg.norm(m[:, 2, :3], axis=1)[:, None, None]
    U = np.abs(m[:, 2, :3] @ np.asarray(point, float) + m[:, 2, 3])
    a = orbit.detector.pitch_u * U / orbit.param("sdd")
    nu = f[None, :] * a[:, None]
    dist = np.abs(nu - np.round(nu))
    x = 2 * dist  # the window's argument: frequency over the detector Nyquist frequency, folded
    w = {"ram-lak": np.ones_like(x), "shepp-logan": np.sinc(x / 2), "cosine": np.cos(np.pi * x / 2),
         "hann": 0.5 * (1 + np.cos(np.pi * x))}
    if window not in w:
        raise QAError(f"unknown window {window!r}")
    with np.errstate(invalid="ignore", divide="ignore"):
        ramp = np.where(nu > 1e-12, dist / np.where(nu > 1e-12, nu, 1.0), 1.0)
    h = np.sinc(nu) ** 3 * discrete_gaussian_response(nu, blur_px) * ramp * w[window]
    return wire_transfer(f, wire_radius) * h.mean(0)


def predict_wire_psf(orbit, wire: Cylinder, grid: Volume, y: float, *, blur_px: float = 0.0,
                     window: str = "ram-lak", amplitude: float | None = None) -> np.ndarray:
    """The axial slice (rows z, columns x of ``grid``) an ideal reconstruction of the wire should give:
    the radial PSF ``2 pi int H(f) J0(2 pi f rho) f df`` of :func:`predicted_transfer`, scaled to the
    wire's cross-section integral ``mu pi r^2`` (or ``amplitude``), sampled at the voxel centres."""
    c, a = _wire_axis(wire)
    p = c + (y - c[1]) / a[1] * a
    fmax = 4.0 / (orbit.detector.pitch_u * 0.9 * float(np.min(orbit.param("sid") / orbit.param("sdd"))))
    f = np.linspace(0, fmax, 3001)  # up to 4 cycles per detector pixel: sinc^3 has decayed
    h = predicted_transfer(orbit, p, f, wire_radius=wire.radius, blur_px=blur_px, window=window)
    X, Z = _slice_coords(grid)
    rho = np.hypot(X - p[0], Z - p[2])
    wts = np.full(f.size, f[1] - f[0])
    wts[[0, -1]] *= 0.5
    r1 = np.linspace(0.0, float(rho.max()) + 1e-6, max(200, int(rho.max() / 0.01)))  # radial profile, interpolated
    prof = 2 * np.pi * (special.j0(2 * np.pi * r1[:, None] * f[None, :]) @ (h * f * wts))
    psf = np.interp(rho, r1, prof)
    scale = (wire.mu * np.pi * wire.radius ** 2) if amplitude is None else amplitude
    return psf * scale


def predict_wire_measurement(orbit, wire: Cylinder, grid: Volume, *, blur_px: float = 0.0, window: str = "ram-lak",
                             settings: QASettings | None = None) -> WireResult:
    """:func:`measure_wire` on the predicted (noise-free, ideal-orbit) image of the wire on ``grid``:
    what the measurement should give on a reconstruction of that grid, scan and blur."""
    data = np.empty(grid.shape, np.float32)
    for j, y in enumerate(grid.axis(1)):
        data[:, j, :] = predict_wire_psf(orbit, wire, grid, float(y), blur_px=blur_px, window=window)
    return measure_wire(data, grid, wire, settings=settings)

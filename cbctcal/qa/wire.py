"""The wire: its slices, the 2-D Gaussian fit per slice, contrast, CNR, and the MTF from its line
spread functions (Cho et al., Med Phys 32:968, 2005; docs/QA.md, "Wire")."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage, special

from ..grid import Volume
from ..phantom import DEFAULT_MU, Cylinder, Phantom
from .gauss import FWHM_PER_SIGMA, GaussFit, fit_gaussian_2d
from .settings import QAError, QASettings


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
        """mean, std (spread) and worst (max for widths, min otherwise) over good slices (finite values).

        Parameters
        ----------
        name : str
            A per-slice field: ``fwhm``, ``fwhm_major``, ``fwhm_minor``, ``peak``, ``contrast``, ``cnr``, ...

        Returns
        -------
        dict
            ``mean``, ``std``, ``worst`` (the field's units; NaN with no value) and ``n``.
        """
        v = getattr(self, name)[self.ok]
        v = v[np.isfinite(v)]  # a CNR without noise (a noise-free image) is undefined
        if v.size == 0:
            return {"mean": float("nan"), "std": float("nan"), "worst": float("nan"), "n": 0}
        worst = float(np.max(v)) if name.startswith("fwhm") else float(np.min(v))
        return {"mean": float(np.mean(v)), "std": float(np.std(v, ddof=1)) if v.size > 1 else 0.0,
                "worst": worst, "n": int(v.size)}


def wire_axis(wire: Cylinder):
    """The wire's axis, checked to be roughly parallel to the rotation axis (y) so that axial slices
    cut it.

    Parameters
    ----------
    wire : Cylinder
        The wire.

    Returns
    -------
    tuple of numpy.ndarray
        (a point on the axis, mm; its unit direction).

    Raises
    ------
    QAError
        The wire is more than about 45 deg from the y axis.
    """
    c = np.asarray(wire.center, float)
    a = np.asarray(wire.axis, float)
    a = a / np.linalg.norm(a)
    if abs(a[1]) < 0.7:
        raise QAError("the wire is not roughly parallel to the rotation axis (y): axial slices cannot cut it")
    return c, a


def wire_slices(grid: Volume, wire: Cylinder, bb_centres=None, bb_radii=None,
                settings: QASettings | None = None) -> tuple[list[int], dict]:
    """Axial slices ``j`` on which the wire can be measured, and why the others cannot (counts).

    Parameters
    ----------
    grid : Volume
        The volume's grid.
    wire : Cylinder
        The wire (fixed frame), roughly along y.
    bb_centres : array_like or None
        (M, 3) BB centres, mm: slices within a BB's radius plus :attr:`QASettings.bb_exclusion`
        of one are not used.
    bb_radii : array_like or None
        (M,) their radii, mm.
    settings : QASettings or None
        Default: :class:`QASettings`.

    Returns
    -------
    slices : list of int
        The usable slice indices ``j`` (along y).
    why : dict
        Reason -> number of slices not used for it.

    Raises
    ------
    QAError
        The wire is not roughly parallel to y.
    """
    s = settings or QASettings()
    c, a = wire_axis(wire)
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


def slice_coords(grid: Volume):
    """The x and z coordinates of every voxel of an axial slice.

    Parameters
    ----------
    grid : Volume
        The volume's grid.

    Returns
    -------
    tuple of numpy.ndarray
        (X, Z), mm, each (nz, nx): ``slice[k, i]`` lies at ``(X[k, i], Z[k, i])``.
    """
    xs, zs = grid.axis(0), grid.axis(2)
    X, Z = np.meshgrid(xs, zs)  # slice[k, i]
    return X, Z


def measure_wire(data: np.ndarray, grid: Volume, wire: Cylinder, *, bb_centres=None, bb_radii=None,
                 settings: QASettings | None = None) -> WireResult:
    """Find and fit the wire in every usable axial slice; contrast, CNR and MTF (docs/QA.md).

    Parameters
    ----------
    data : numpy.ndarray
        The volume, (nz, ny, nx), 1/mm.
    grid : Volume
        Its grid.
    wire : Cylinder
        The wire where it is expected (fixed frame), roughly along y.
    bb_centres : array_like or None
        (M, 3) BB centres, mm, whose slices are not used (:func:`wire_slices`).
    bb_radii : array_like or None
        (M,) their radii, mm.
    settings : QASettings or None
        How the wire is measured (default: :class:`QASettings`).

    Returns
    -------
    WireResult

    Raises
    ------
    QAError
        ``data`` does not match ``grid``, or the wire is not roughly parallel to y.
    """
    s = settings or QASettings()
    data = np.asarray(data)
    if data.shape != tuple(grid.shape):
        raise QAError(f"volume array {data.shape} does not match its grid {grid.shape}")
    c, a = wire_axis(wire)
    use, why = wire_slices(grid, wire, bb_centres, bb_radii, s)
    X, Z = slice_coords(grid)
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
    ``x = 2 pi f r``; along any direction it is the Fourier transform of the disc's projection.

    Parameters
    ----------
    freq : array_like
        Frequencies, lp/mm.
    radius : float
        The wire's radius, mm.

    Returns
    -------
    numpy.ndarray
        The transfer at each frequency (1 at 0).
    """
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

    Parameters
    ----------
    data : numpy.ndarray
        The volume, (nz, ny, nx), 1/mm.
    grid : Volume
        Its grid.
    specs : list of (int, GaussFit)
        The fitted slices: index ``j`` and the slice's fit.
    half_width : float
        Half the side of the square patch, mm.
    wire_radius : float
        The wire's radius, mm.
    n_fft : int
        Length of the spectra.

    Returns
    -------
    freq : numpy.ndarray
        lp/mm (empty if no slice could be used).
    mtf : numpy.ndarray
        The MTF at ``freq``.
    nyquist : float
        The lower of the x and z Nyquist frequencies, lp/mm.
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
    """First frequency (linear interpolation) at which the MTF falls to ``level``; NaN if it does not.

    Parameters
    ----------
    freq : array_like
        Frequencies, lp/mm, ascending.
    mtf : array_like
        The MTF at them.
    level : float
        The level, e.g. 0.5 for MTF50.

    Returns
    -------
    float
        lp/mm, or NaN.
    """
    freq, mtf = np.asarray(freq, float), np.asarray(mtf, float)
    below = np.flatnonzero(mtf <= level)
    if below.size == 0 or below[0] == 0:
        return float("nan")
    i = below[0]
    f0, f1, m0, m1 = freq[i - 1], freq[i], mtf[i - 1], mtf[i]
    return float(f0 + (m0 - level) / (m0 - m1) * (f1 - f0)) if m0 != m1 else float(f1)


def world_wire(phantom: Phantom, index: int = 0) -> Cylinder:
    """Wire ``index`` of the phantom placed in the fixed frame (after the pose).

    Parameters
    ----------
    phantom : Phantom
        The phantom (in its pose).
    index : int
        Which of its wires.

    Returns
    -------
    Cylinder

    Raises
    ------
    QAError
        The phantom has no wire ``index``.
    """
    if not 0 <= index < len(phantom.wires):
        raise QAError(f"wire {index} does not exist (phantom '{phantom.name}' has {len(phantom.wires)})")
    return phantom.world_cylinders()[2 * len(phantom.tubes) + index]


def moved_wire(wire: Cylinder, rotation, translation) -> Cylinder:
    """The wire moved by a rigid motion ``x -> R x + t`` (e.g. the BBs' rigid fit, model -> image).

    Parameters
    ----------
    wire : Cylinder
        The wire.
    rotation : array_like
        (3, 3) ``R``.
    translation : array_like
        (3,) ``t``, mm.

    Returns
    -------
    Cylinder
    """
    r = np.asarray(rotation, float)
    c = r @ np.asarray(wire.center, float) + np.asarray(translation, float)
    return Cylinder(tuple(float(x) for x in c), tuple(float(x) for x in r @ np.asarray(wire.axis, float)),
                    wire.radius, wire.length, wire.mu)

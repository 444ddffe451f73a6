"""The phantom's BBs in a reconstruction: sub-voxel centres, apparent sizes, and the errors after
a rigid fit to the model (docs/QA.md, "BBs")."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from ..rotations import rigid_fit, rotation_angle_deg
from ..grid import Volume
from ..phantom import Phantom
from .settings import QASettings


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
               search_radius: float = QASettings.bb_search_radius, min_peak: float = 0.0, min_snr: float = 0.0,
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

    Parameters
    ----------
    data : numpy.ndarray
        The volume, (nz, ny, nx), 1/mm (an h5py dataset also serves: only the search ball is read).
    grid : Volume
        Its grid (origin and spacing, mm).
    centre_guess : array_like
        (3,) where to search, mm (fixed frame).
    diameter : float
        The BB's nominal diameter, mm.
    search_radius : float
        The radius of the search ball, mm (default :attr:`QASettings.bb_search_radius`).
    min_peak : float
        The smallest peak above the background that counts as a BB, 1/mm.
    min_snr : float
        The smallest peak above the background, in units of the background noise.
    details : dict or None
        If given, receives ``peak`` (1/mm, above the background) and ``noise``.

    Returns
    -------
    centre : numpy.ndarray
        (3,) mm, NaN when not found.
    apparent_diameter : float
        mm, NaN when not found.
    reason : str
        Empty when found, else why not.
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
                search_radius: float = QASettings.bb_search_radius, guesses=None,
                min_snr: float = QASettings.bb_min_snr,
                min_contrast: float = QASettings.bb_min_contrast) -> BBResult:
    """Every phantom BB found in the volume (or in ``rois``: a list of ``(data, grid)`` of which the
    first holding a BB's search region is used), compared with the model after a rigid fit.

    ``guesses`` (M, 3): where to search for each BB (default: its model position);
    ``search_radius``: mm, one value or one per BB. A BB is found only if its peak above the
    background exceeds ``min_snr`` times the noise and ``min_contrast`` times both the phantom's
    BB attenuation and the median peak of the BBs found (:func:`measure_bb`): an absent BB (a
    phantom without its marker) is "not found" and never enters the errors.

    Parameters
    ----------
    data : numpy.ndarray or None
        The volume, (nz, ny, nx), 1/mm; None with ``rois``.
    grid : Volume or None
        Its grid; None with ``rois``.
    phantom : Phantom
        The phantom whose BBs (in its pose) are searched for.
    rois : list of (data, Volume) or None
        Regions of one reconstruction, instead of ``data`` and ``grid``.
    search_radius : float or array_like
        mm, one value or (M,) one per BB (default :attr:`QASettings.bb_search_radius`).
    guesses : array_like or None
        (M, 3) where to search for each BB, mm (default: the model positions).
    min_snr : float
        A BB's peak must exceed this many times the background noise (default
        :attr:`QASettings.bb_min_snr`).
    min_contrast : float
        ... and this fraction of the phantom's ``bb_mu`` and of the median peak of the BBs found
        (default :attr:`QASettings.bb_min_contrast`).

    Returns
    -------
    BBResult
        The measured centres, which were found and why the others were not, the errors after the
        rigid fit and the apparent sizes.
    """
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
    ang = float(rotation_angle_deg(rot))
    return BBResult(phantom.bb_labels.copy(), model, meas, found, err, app, diam, ang, t, rot, reasons,
                    np.where(found, peaks, np.nan))

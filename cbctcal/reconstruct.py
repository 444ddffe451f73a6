"""FDK reconstruction driven by per-view 3x4 projection matrices, streamed from the scan file.

For every chunk of views: log-normalise (intensities with I0, or line integrals as they are),
apply the Feldkamp cosine weight and the redundancy weight (1/2 for a full scan, Parker weights for
a short scan, Wang's half-fan weights for a laterally offset panel), ramp-filter along detector rows
with zero padding and an optional window, then backproject voxel by voxel through each view's 3x4
matrix (from :mod:`cbctcal.geometry`) with bilinear interpolation and the 1/U^2 distance weight.

Scale (so that the result is attenuation per mm): with a virtual detector through the isocentre,
``f(x) = sum_k dbeta_k W_k SID_k SDD_k / U_k(x)^2 (cosine-weighted projection * h)(u_k(x), v_k(x))``,
where ``h`` is the band-limited ramp sampled in detector millimetres and ``U`` is the distance from the
source to the voxel along the detector normal; see docs/RECONSTRUCT.md.

Volume layout follows ITK/RTK: the array is indexed ``[k, j, i]`` for world
``(x, y, z) = origin + (i, j, k) * spacing`` (mm); the rotation axis is y, so an axial slice is
``volume[:, j, :]``. The files it writes and reads are :mod:`cbctcal.io`'s: the volume file, its
ImageJ TIFF stack (:func:`cbctcal.io.write_tiff_stack`) and the slab path's scratch file of filtered
projections (:mod:`cbctcal.io.scratch`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numba
import numpy as np
import scipy.fft

from .geometry import Orbit
from .grid import ReconstructionError, Volume
from .projections import KINDS, log_normalise
from .results import Result

WINDOWS = ("ram-lak", "shepp-logan", "cosine", "hann")


def default_volume(orbit: Orbit, voxel: float | None = None, center=(0.0, 0.0, 0.0)) -> Volume:
    """The field of view of the orbit: a cylinder about y seen by every view, at the detector's
    resolution at the isocentre (pitch x SID / SDD) unless ``voxel`` is given.

    Parameters
    ----------
    orbit : Orbit
        The scan's geometry (its mean SID and SDD, its piercing points).
    voxel : float, optional
        The voxel, mm (default: the smaller pitch over the magnification).
    center : tuple of float, optional
        The volume's centre (x, y, z), mm (default the isocentre).

    Returns
    -------
    Volume
        A grid of at least 8 voxels a side (mm).
    """
    det = orbit.detector
    sid = float(np.mean(orbit.param("sid")))
    sdd = float(np.mean(orbit.param("sdd")))
    mag = sdd / sid
    vox = float(voxel) if voxel else min(det.pitch_u, det.pitch_v) / mag
    pp = orbit.piercing_points()
    u0 = det.origin_u + pp[:, 0] * det.pitch_u
    lo, hi = det.origin_u - u0, det.origin_u + (det.n_u - 1) * det.pitch_u - u0
    half = np.where(half_fan_overlap(orbit) is not None, np.maximum(-lo, hi), np.minimum(-lo, hi))
    radius = sid * np.sin(np.arctan(float(np.min(half)) / sdd))
    height = det.n_v * det.pitch_v / mag
    nxz = max(8, int(np.ceil(2 * radius / vox)))
    ny = max(8, int(np.ceil(height / vox)))
    return Volume.centred((nxz, ny, nxz), vox, center)


# --------------------------------------------------------------------------------------------
# Weights
# --------------------------------------------------------------------------------------------

def angular_gaps(orbit: Orbit) -> tuple[np.ndarray, bool]:
    """Per-view angular weight (rad) from the source azimuths, and whether the scan covers 360 deg.

    Interior views get half the distance between their neighbours; on a full circle the gaps wrap.

    Parameters
    ----------
    orbit : Orbit
        The scan's geometry (N views).

    Returns
    -------
    gaps : (N,) ndarray
        The views' angular weights, rad.
    full : bool
        The views cover a full circle.

    Raises
    ------
    ReconstructionError
        Fewer than two views.
    """
    beta = np.unwrap(orbit.source_gantry_angles())
    n = len(beta)
    if n < 2:
        raise ReconstructionError("FDK needs at least two views")
    order = np.argsort(beta)
    b = beta[order]
    step = np.median(np.diff(b))
    span = b[-1] - b[0]
    full = span + step >= 2 * np.pi - 0.5 * abs(step)
    gaps = np.empty(n)
    if full:
        ext = np.concatenate([[b[-1] - 2 * np.pi], b, [b[0] + 2 * np.pi]])
        gaps_sorted = (ext[2:] - ext[:-2]) / 2
    else:
        gaps_sorted = np.empty(n)
        gaps_sorted[1:-1] = (b[2:] - b[:-2]) / 2
        gaps_sorted[0] = b[1] - b[0]
        gaps_sorted[-1] = b[-1] - b[-2]
    gaps[order] = gaps_sorted
    return np.abs(gaps), bool(full)


def half_fan_overlap(orbit: Orbit, tol: float = 0.75) -> tuple[np.ndarray, int] | None:
    """For a laterally offset panel: per view the overlap half-width (mm, detector) and the side
    (+1 if the panel extends toward +u) - or None for a centred panel.

    A panel counts as offset when, over the views' median, its short side (piercing point to the
    nearer edge) is less than ``tol`` of its long side: a few mm of flex or a calibrated piercing
    point off centre do not turn a centred scan into a half-fan one (the few unpaired columns at the
    long edge lie outside the fully sampled field of view).

    Parameters
    ----------
    orbit : Orbit
        The scan's geometry (N views).
    tol : float, optional
        The short side's largest fraction of the long side for an offset panel (default 0.75).

    Returns
    -------
    tuple of ((N,) ndarray, int) or None
        The overlap half-width per view (mm on the detector, at least one pitch) and the side
        (+1 or -1); None for a centred panel.
    """
    det = orbit.detector
    pp = orbit.piercing_points()
    u0 = det.origin_u + pp[:, 0] * det.pitch_u
    left = u0 - det.origin_u
    right = det.origin_u + (det.n_u - 1) * det.pitch_u - u0
    short = np.minimum(left, right)
    if np.median(short) >= tol * np.median(np.maximum(left, right)):
        return None
    side = 1 if np.median(right) > np.median(left) else -1
    return np.maximum(short, det.pitch_u), side


def redundancy_weights(orbit: Orbit, u_mm: np.ndarray, full: bool) -> np.ndarray:
    """(N, n_u) weights W such that conjugate rays sum to one.

    ``u_mm``: detector u coordinate of each column. Full scan, centred panel: 1/2. Full scan, offset
    panel: Wang's smooth weight across the overlap. Short scan: Parker's weights with the
    effective half-fan ``delta = (arc - pi) / 2``; the conjugate of ray (beta, gamma) is
    (beta + pi - 2 gamma, -gamma) with gamma = atan(u / SDD) toward +u.

    Parameters
    ----------
    orbit : Orbit
        The scan's geometry (N views).
    u_mm : (n_u,) ndarray
        The detector u coordinate of each column, mm.
    full : bool
        The scan covers a full circle (:func:`angular_gaps`).

    Returns
    -------
    (N, n_u) ndarray
        The weights.

    Raises
    ------
    ReconstructionError
        A short scan with an offset panel, or an arc shorter than 180 deg plus the fan angle.
    """
    det = orbit.detector
    pp = orbit.piercing_points()
    u0 = det.origin_u + pp[:, 0] * det.pitch_u
    sdd = orbit.param("sdd")
    du = u_mm[None, :] - u0[:, None]
    if full:
        hf = half_fan_overlap(orbit)
        if hf is None:
            return np.full(du.shape, 0.5)
        ov, side = hf
        t = np.clip(side * du / ov[:, None], -1.0, 1.0)
        return np.sin(np.pi / 4 * (1 + t)) ** 2
    if half_fan_overlap(orbit) is not None:
        raise ReconstructionError("a short scan with an offset (half-fan) panel cannot be reconstructed by FDK")
    gamma = np.arctan(du / sdd[:, None])
    beta = np.unwrap(orbit.source_gantry_angles())
    direction = 1.0 if beta[-1] >= beta[0] else -1.0
    b = direction * (beta - beta[0])
    g = -direction * gamma  # Kak & Slaney's sign: the conjugate ray is at beta + pi + 2 g
    arc = float(b.max() - b.min()) + float(np.median(np.abs(np.diff(b))))
    delta = (arc - np.pi) / 2
    gmax = float(np.max(np.abs(g)))
    if delta < gmax - 1e-9:
        raise ReconstructionError(
            f"the arc ({np.degrees(arc):.1f} deg) is shorter than 180 deg plus the fan angle "
            f"({np.degrees(np.pi + 2 * gmax):.1f} deg): not enough data for FDK")
    return parker_weight(b[:, None] - b.min(), g, delta)


def parker_weight(beta, g, delta):
    """Parker's short-scan weight for a scan over [0, pi + 2 delta] (Kak & Slaney's convention:
    the ray (beta, g) is the ray (beta + pi + 2 g, -g)). Weights of conjugate rays sum to one.

    Parameters
    ----------
    beta : float or array_like
        The source angle from the scan's start, rad.
    g : float or array_like
        The ray's fan angle (Kak & Slaney's sign), rad; broadcast against ``beta``.
    delta : float
        The half-fan of the short scan, rad.

    Returns
    -------
    ndarray
        The weights (0 outside [0, pi + 2 delta]), of the broadcast shape.
    """
    beta, g = np.broadcast_arrays(np.asarray(beta, float), np.asarray(g, float))
    w = np.ones(beta.shape)
    r1 = beta < 2 * (delta - g)
    w = np.where(r1, np.sin(np.pi / 4 * beta / np.maximum(delta - g, 1e-12)) ** 2, w)
    r3 = beta > np.pi - 2 * g
    w = np.where(r3, np.sin(np.pi / 4 * np.clip(np.pi + 2 * delta - beta, 0, None) / np.maximum(delta + g, 1e-12)) ** 2,
                 w)
    return np.where((beta < 0) | (beta > np.pi + 2 * delta), 0.0, w)


def ramp_kernel_fft(n_u: int, pitch: float, window: str) -> tuple[np.ndarray, int]:
    """Frequency response of the band-limited ramp (Kak & Slaney's spatial kernel, zero-padded to
    a power of two >= 2 n_u) times the window; returns (rfft of the kernel x pitch, padded length).

    Parameters
    ----------
    n_u : int
        Detector columns.
    pitch : float
        The detector column pitch, mm.
    window : str
        One of :data:`WINDOWS`.

    Returns
    -------
    response : (npad // 2 + 1,) float32 ndarray
        The filter's frequency response.
    npad : int
        The padded length.

    Raises
    ------
    ReconstructionError
        An unknown window.
    """
    if window not in WINDOWS:
        raise ReconstructionError(f"unknown window {window!r}; choose from {', '.join(WINDOWS)}")
    npad = 1 << int(math.ceil(math.log2(2 * n_u)))
    k = np.zeros(npad)
    n = np.arange(1, npad // 2 + 1)
    h = np.where(n % 2 == 1, -1.0 / (np.pi * n * pitch) ** 2, 0.0)
    k[0] = 1.0 / (4 * pitch * pitch)
    k[1:npad // 2 + 1] = h
    k[npad // 2 + 1:] = h[:npad - npad // 2 - 1][::-1]
    resp = np.real(np.fft.rfft(k)) * pitch
    f = np.fft.rfftfreq(npad)  # cycles per sample, 0 .. 0.5
    x = f / 0.5
    if window == "shepp-logan":
        resp *= np.sinc(x / 2)
    elif window == "cosine":
        resp *= np.cos(np.pi * x / 2)
    elif window == "hann":
        resp *= 0.5 * (1 + np.cos(np.pi * x))
    return resp.astype(np.float32), npad


# --------------------------------------------------------------------------------------------
# Backprojection kernel
# --------------------------------------------------------------------------------------------

@numba.njit(inline="always", fastmath=True, cache=True)
def _valid_interval(bu, bv, bw, du, dv, dw, umax, vmax, nx):
    """Indices ix in [0, nx) whose projection (u, v) = ((bu + ix du) / w, (bv + ix dv) / w),
    w = bw + ix dw, lies on the detector [0, umax] x [0, vmax] and in front of the source (w < 0).
    Along a voxel row u and v are monotonic, so with w < 0 each bound is one linear inequality
    c + ix d <= 0 (multiplied through by w)."""
    lo = 0.0
    hi = nx - 1.0
    for t in range(5):
        if t == 0:    # w < 0 (strictly, by a hair)
            c, d = bw + 1e-6, dw
        elif t == 1:  # u >= 0
            c, d = bu, du
        elif t == 2:  # u <= umax
            c, d = umax * bw - bu, umax * dw - du
        elif t == 3:  # v >= 0
            c, d = bv, dv
        else:         # v <= vmax
            c, d = vmax * bw - bv, vmax * dw - dv
        if d > 0:
            hi = min(hi, -c / d)
        elif d < 0:
            lo = max(lo, -c / d)
        elif c > 0:
            hi = -1.0
    if hi < lo:
        return 0, -1
    return max(int(math.ceil(lo - 1e-7)), 0), min(int(math.floor(hi + 1e-7)), nx - 1)


@numba.njit(parallel=True, fastmath=True, cache=True, nogil=True, error_model="numpy", boundscheck=False)
def _backproject(vol, proj, mats, origin, spacing, row0=0, n_v=-1):
    """vol[k, j, i] += sum_views proj(u, v) / w^2, bilinear, (u, v, w) = M (x, y, z, 1).

    ``mats`` rows are pixel-index matrices whose third row has a unit-norm rotation part, so that
    ``-w`` is the distance from the source along the detector normal (w < 0 in front of the source).

    ``proj`` may hold only the detector rows ``row0 .. row0 + proj.shape[1] - 1`` of a panel of
    ``n_v`` rows (a slab's rows, :func:`rows_needed`): u, v and w are computed exactly as for the whole
    panel (the same float32 arithmetic, so the same result), v is kept within the rows held.

    Per voxel row (fixed z, y, view) the range of x that projects onto the detector is found
    analytically, so the inner loops have no branches: the first computes (pixel index, fractions,
    1/w^2) in float32 (SIMD), the second gathers the four neighbours and accumulates.
    """
    nz, ny, nx = vol.shape
    nviews, nv, nu = proj.shape
    if n_v < 0:
        n_v = nv
    umax = nu - 1.0
    vmax = n_v - 1.0
    uclamp = np.float32(umax - 1e-3)
    vclamp = np.float32(min(vmax, row0 + nv - 1.0) - 1e-3)
    vlow = np.float32(row0)
    zero = np.float32(0.0)
    one = np.float32(1.0)
    flat = proj.reshape(nviews, nv * nu)
    for iz in numba.prange(nz):
        z = origin[2] + iz * spacing[2]
        fu_a = np.empty(nx, np.float32)
        fv_a = np.empty(nx, np.float32)
        ww_a = np.empty(nx, np.float32)
        id_a = np.empty(nx, np.int32)
        for k in range(nviews):
            m = mats[k]
            du = m[0, 0] * spacing[0]
            dv = m[1, 0] * spacing[0]
            dw = m[2, 0] * spacing[0]
            du32, dv32, dw32 = np.float32(du), np.float32(dv), np.float32(dw)
            pk = flat[k]
            for iy in range(ny):
                y = origin[1] + iy * spacing[1]
                bu = m[0, 0] * origin[0] + m[0, 1] * y + m[0, 2] * z + m[0, 3]
                bv = m[1, 0] * origin[0] + m[1, 1] * y + m[1, 2] * z + m[1, 3]
                bw = m[2, 0] * origin[0] + m[2, 1] * y + m[2, 2] * z + m[2, 3]
                i0, i1 = _valid_interval(bu, bv, bw, du, dv, dw, umax, vmax, nx)
                n = i1 - i0 + 1
                if n <= 0:
                    continue
                bu32 = np.float32(bu + i0 * du)
                bv32 = np.float32(bv + i0 * dv)
                bw32 = np.float32(bw + i0 * dw)
                for j in range(n):
                    x = np.float32(j)
                    iw = one / (bw32 + x * dw32)
                    u = min(max((bu32 + x * du32) * iw, zero), uclamp)
                    v = min(max((bv32 + x * dv32) * iw, vlow), vclamp)
                    iu = np.int32(u)
                    jv = np.int32(v)
                    fu_a[j] = u - iu
                    fv_a[j] = v - jv
                    id_a[j] = (jv - row0) * nu + iu
                    ww_a[j] = iw * iw
                row = vol[iz, iy]
                for j in range(n):
                    q = id_a[j]
                    fu = fu_a[j]
                    a0 = pk[q]
                    b0 = pk[q + nu]
                    p0 = a0 + fu * (pk[q + 1] - a0)
                    p1 = b0 + fu * (pk[q + nu + 1] - b0)
                    row[i0 + j] += (p0 + fv_a[j] * (p1 - p0)) * ww_a[j]


# --------------------------------------------------------------------------------------------
# FDK
# --------------------------------------------------------------------------------------------

class FDK:
    """Accumulating FDK: feed chunks of projections (any order), read ``volume`` at the end."""

    def __init__(self, orbit: Orbit, volume: Volume, *, kind: str, i0: float | None, window: str = "ram-lak",
                 slab: int | None = None):
        """``slab``: the volume is built ``slab`` rows of y at a time elsewhere (:func:`backproject_slab`):
        this object only weights and filters, and allocates no volume."""
        if kind not in KINDS:
            raise ReconstructionError(f"unknown projection kind {kind!r}")
        if kind == "intensity" and not (i0 and i0 > 0):
            raise ReconstructionError("intensity projections need I0 to be log-normalised")
        self.orbit, self.kind, self.i0 = orbit, kind, i0
        det = orbit.detector
        self.gaps, self.full = angular_gaps(orbit)
        self.u_mm = det.origin_u + det.pitch_u * np.arange(det.n_u)
        v_mm = det.origin_v + det.pitch_v * np.arange(det.n_v)
        self.redundancy = redundancy_weights(orbit, self.u_mm, self.full)
        pp = orbit.piercing_points()
        self.u0 = det.origin_u + pp[:, 0] * det.pitch_u
        self.v0 = det.origin_v + pp[:, 1] * det.pitch_v
        self.v_mm = v_mm
        self.sdd = orbit.param("sdd")
        self.sid = orbit.param("sid")
        self.ramp, self.npad = ramp_kernel_fft(det.n_u, det.pitch_u, window)
        check_fdk_fits(orbit, volume, slab=slab)
        m = orbit.matrices()
        if not np.all(np.isfinite(m)):
            bad = np.flatnonzero(~np.all(np.isfinite(m), axis=(1, 2)))
            raise ReconstructionError(f"the geometry of view(s) {', '.join(map(str, bad[:5]))} is not finite "
                                      "(NaN or infinity): nothing can be backprojected with it")
        m = m / np.linalg.norm(m[:, 2, :3], axis=1)[:, None, None]
        sign = np.where(m[:, 2, 3] < 0, 1.0, -1.0)  # w = z' - sid < 0 in front of the source
        self.mats = m * sign[:, None, None]
        self.volume = np.zeros(volume.shape, np.float32) if slab is None else None
        self._origin = np.array(volume.origin, float)
        self._spacing = np.array(volume.spacing, float)

    def weighted_filtered(self, start: int, block: np.ndarray, rows: int | None = None) -> np.ndarray:
        """Log-normalised, cosine- and redundancy-weighted, ramp-filtered, scaled projections.

        ``rows``: filter that many detector rows at a time (the same result: the filter runs along
        rows), so that the working copies are of ``rows`` rows, not of a whole view.

        Parameters
        ----------
        start : int
            The scan index of the block's first view.
        block : (n, rows, cols) ndarray
            The views' projections (intensities or line integrals, as ``kind``).
        rows : int, optional
            Detector rows filtered at a time (default: a whole view).

        Returns
        -------
        (n, rows, cols) float32 ndarray
            The projections ready to backproject (:meth:`add_filtered`, :func:`backproject_slab`).
        """
        block = np.asarray(block, np.float32)
        if self.kind == "intensity":
            li = log_normalise(block, self.i0, np.float32)
        else:
            li = block.copy()
        out = np.empty_like(li)
        n_v = li.shape[1]
        step = n_v if rows is None else max(1, int(rows))
        for k in range(li.shape[0]):
            i = start + k
            du = self.u_mm - self.u0[i]
            scale = self.gaps[i] * self.sid[i] * self.sdd[i]
            for r in range(0, n_v, step):
                dv = self.v_mm[r:r + step] - self.v0[i]
                cosw = self.sdd[i] / np.sqrt(self.sdd[i] ** 2 + du[None, :] ** 2 + dv[:, None] ** 2)
                row = (li[k, r:r + step] * cosw * self.redundancy[i][None, :]).astype(np.float32)
                spec = scipy.fft.rfft(row, n=self.npad, axis=1, workers=-1)
                spec *= self.ramp[None, :]
                out[k, r:r + step] = (scipy.fft.irfft(spec, n=self.npad, axis=1, workers=-1)[:, :li.shape[2]]
                                      * np.float32(scale))
        return out

    def add(self, start: int, block: np.ndarray) -> None:
        """Weight, filter and backproject the views ``start, start + 1, ...`` of ``block``.

        Parameters
        ----------
        start : int
            The scan index of the block's first view.
        block : (n, rows, cols) ndarray
            The views' projections (intensities or line integrals, as ``kind``).
        """
        self.add_filtered(start, self.weighted_filtered(start, block))

    def add_filtered(self, start: int, filtered: np.ndarray) -> None:
        """Backproject views already weighted and filtered by :meth:`weighted_filtered` (of an FDK
        with the same geometry), e.g. to fill several regions from one filtering.

        Parameters
        ----------
        start : int
            The scan index of the first view.
        filtered : (n, rows, cols) ndarray
            :meth:`weighted_filtered` of those views.
        """
        _backproject(self.volume, np.ascontiguousarray(filtered, np.float32),
                     self.mats[start:start + filtered.shape[0]], self._origin, self._spacing, 0, filtered.shape[1])


#: Backprojection throughput assumed for the time estimate (voxel-views per second): optimistic,
#: so that only jobs that surely cannot finish are refused.
_VOXEL_VIEWS_PER_S = 2e9


def check_fdk_fits(orbit: Orbit, volume: Volume, *, chunk: int = 16, tiff: bool = False,
                   slab: int | None = None) -> None:
    """Refuse, before allocating, a reconstruction that cannot fit in memory or would run for days.

    Memory: the float32 volume (twice with a TIFF, whose slices are a transposed copy) plus a chunk
    of projections in its four working copies (read, log-normalised, filtered, padded spectrum);
    built ``slab`` rows of y at a time, one slab instead of the volume (the TIFF is then written
    slab by slab). Time: voxels x views at an optimistic throughput.

    Parameters
    ----------
    orbit : Orbit
        The scan's geometry (its views and panel).
    volume : Volume
        The volume's grid.
    chunk : int, optional
        Views read at a time (default 16).
    tiff : bool, optional
        The volume is also written as a TIFF (default False).
    slab : int, optional
        The volume is built this many rows of y at a time.

    Raises
    ------
    ReconstructionError
        A volume that does not fit in memory or would take too long
        (:func:`cbctcal.validate.check_fits`).
    """
    from .validate import check_fits

    det = orbit.detector
    n_vox = float(np.prod([float(n) for n in volume.shape]))
    nz, ny, nx = volume.shape
    held = n_vox * 4 * (2 if tiff else 1) if slab is None else n_vox * min(slab, ny) / ny * 4  # volume or one slab
    nbytes = held + min(chunk, len(orbit)) * det.n_u * det.n_v * 4 * 5
    check_fits(f"a {nx} x {ny} x {nz} volume", nbytes, ops=n_vox * len(orbit), ops_per_s=_VOXEL_VIEWS_PER_S,
               error=ReconstructionError, hint="choose a smaller --size or a larger --voxel")


def check_geometry_matches(orbit: Orbit, n_views: int, det, what: str) -> None:
    """Refuse a geometry of another number of views or another panel than the scan's.

    Parameters
    ----------
    orbit : Orbit
        The geometry to reconstruct with.
    n_views : int
        The scan's views.
    det : Detector
        The scan's panel (columns, rows and pitches compared).
    what : str
        The geometry's name in the message (e.g. the flexmap file).

    Raises
    ------
    ReconstructionError
        A different number of views, panel size or pitch.
    """
    if len(orbit) != n_views:
        raise ReconstructionError(f"{what} has {len(orbit)} views but the scan has {n_views}")
    if (orbit.detector.n_u, orbit.detector.n_v) != (det.n_u, det.n_v) or \
            not np.isclose(orbit.detector.pitch_u, det.pitch_u) or not np.isclose(orbit.detector.pitch_v, det.pitch_v):
        raise ReconstructionError(
            f"{what} is for a {orbit.detector.n_u} x {orbit.detector.n_v} panel at {orbit.detector.pitch_u:g} mm, "
            f"the scan's is {det.n_u} x {det.n_v} at {det.pitch_u:g} mm")


def field_of_view(orbit: Orbit, volume: Volume, n: int = 9) -> dict:
    """How much of ``volume`` the views see: of an ``n``-per-axis grid of points spread over it, the
    fraction that lands on the panel, between the source and the panel, in at least half the views (FDK needs
    a point's rays from all around it: half the views for a half-fan or a short scan) and in any view.

    Parameters
    ----------
    orbit : Orbit
        The geometry.
    volume : Volume
        The volume's grid (mm).
    n : int, optional
        Points per axis (default 9; fewer on an axis of fewer voxels).

    Returns
    -------
    dict
        ``seen_by_half_the_views`` and ``seen_by_any_view``: fractions of the points, 0 to 1.
    """
    ax = [volume.origin[i] + volume.spacing[i] * np.linspace(0, volume.shape[2 - i] - 1, min(n, volume.shape[2 - i]))
          for i in range(3)]
    pts = np.stack(np.meshgrid(*ax, indexing="ij"), -1).reshape(-1, 3)
    m = orbit.matrices()
    m = m / np.linalg.norm(m[:, 2, :3], axis=1)[:, None, None]  # -w: distance from the source along the normal
    h = np.einsum("nij,pj->npi", m[:, :, :3], pts) + m[:, None, :, 3]
    w = h[..., 2]
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        u, v = h[..., 0] / w, h[..., 1] / w
    d = orbit.detector
    between = (w < 0) & (-w < orbit.param("sdd")[:, None])  # between the source and the panel
    seen = between & (u >= -0.5) & (u <= d.n_u - 0.5) & (v >= -0.5) & (v <= d.n_v - 0.5)
    return {"seen_by_half_the_views": float(np.mean(seen.mean(0) >= 0.5)), "seen_by_any_view": float(np.mean(seen.any(0)))}


class _DataCheck:
    """What the projections hold, gathered chunk by chunk: an all-zero or negated scan, intensities
    that are all above I0 or line integrals that are all negative cannot mean anything (an error); a
    scan with many non-positive intensities, most intensities above I0 (a wrong I0) or
    negative-looking line integrals gets a warning."""

    #: Intensities above I0 beyond this fraction mean a wrong I0 (with Poisson noise about half of the
    #: bare-beam pixels are above it, and the object's are below).
    ABOVE_I0_WARN = 0.6

    def __init__(self, kind: str, i0: float | None = None):
        self.kind, self.i0, self.n, self.nonpos, self.above, self.lo, self.hi = kind, i0, 0, 0, 0, np.inf, -np.inf

    def add(self, block: np.ndarray) -> None:
        self.n += block.size
        if self.kind == "intensity":
            self.nonpos += int(np.count_nonzero(block <= 0))
            if self.i0:
                self.above += int(np.count_nonzero(block > self.i0))
        self.lo, self.hi = min(self.lo, float(block.min())), max(self.hi, float(block.max()))

    def verdict(self, where: str) -> list[str]:
        if self.n == 0:
            return []
        if self.kind == "intensity":
            if self.nonpos == self.n:
                what = "zero" if self.lo == self.hi == 0 else "zero or negative (negated?)"
                raise ReconstructionError(f"{where}: every intensity is {what}: nothing to reconstruct")
            if self.i0 and self.above == self.n:
                raise ReconstructionError(f"{where}: every intensity is above I0 ({self.lo:.3g} to {self.hi:.3g}, I0 "
                                          f"{self.i0:g}): every line integral would be negative; a wrong I0, or "
                                          "intensities scaled?")
            out = []
            if self.nonpos > 0.01 * self.n:
                out.append(f"{where}: {100 * self.nonpos / self.n:.1f} % of the intensities are zero or negative "
                           "(dead pixels, a wrong dark field?): read as the largest attenuation")
            if self.i0 and self.above > self.ABOVE_I0_WARN * self.n:
                out.append(f"{where}: {100 * self.above / self.n:.1f} % of the intensities are above I0 ({self.i0:g}; up "
                           f"to {self.hi:.3g}): their line integrals are negative; a wrong I0?")
            return out
        if self.lo == self.hi == 0:
            return [f"{where}: every line integral is zero: nothing attenuates, the volume is empty"]
        if self.hi < 0:
            raise ReconstructionError(f"{where}: every line integral is negative (from {self.lo:.3g} to {self.hi:.3g}): "
                                      "negated, or not line integrals?")
        if self.lo < 0 and -self.lo > 2 * max(self.hi, 0.0):
            return [f"{where}: the line integrals are mostly negative (from {self.lo:.3g} to {self.hi:.3g}): "
                    "negated, or intensities stored as line integrals?"]
        return []


def reconstruct_scan(scan_path, orbit: Orbit, volume: Volume | None = None, *, window: str = "ram-lak",
                     chunk: int = 16, progress: Callable[[int], None] | None = None,
                     warnings: list | None = None) -> tuple[np.ndarray, Volume]:
    """FDK of a scan file with the given per-view geometry; projections streamed in chunks.

    A volume no view sees, or projections that cannot mean anything (every intensity zero or
    negative), are refused; ``warnings`` (a list) receives a line for a volume mostly outside the
    field of view and for suspicious projections.

    Parameters
    ----------
    scan_path : str or path
        A ``cbctcal-scan`` file.
    orbit : Orbit
        The geometry (the scan's views and panel).
    volume : Volume, optional
        The volume's grid (default :func:`default_volume` of ``orbit``).
    window : str, optional
        The ramp filter's window (:data:`WINDOWS`; default ``"ram-lak"``).
    chunk : int, optional
        Views read at a time (default 16).
    progress : callable, optional
        Called with the number of views done after each chunk.
    warnings : list, optional
        Receives the warning lines.

    Returns
    -------
    data : (nz, ny, nx) float32 ndarray
        The attenuation, 1/mm (indexed ``[k, j, i]``).
    volume : Volume
        Its grid.

    Raises
    ------
    ReconstructionError
        A geometry of another number of views or panel than the scan's, a volume no view sees, one
        that does not fit, or projections that cannot mean anything.
    """
    from .io import read_scan_info

    info = read_scan_info(scan_path)
    check_geometry_matches(orbit, info.n_views, info.nominal.detector, "the geometry")
    volume = volume or default_volume(orbit)
    out = warnings if warnings is not None else []
    _check_field_of_view(orbit, volume, out)
    fdk = FDK(orbit, volume, kind=info.kind, i0=info.i0, window=window)
    check = _DataCheck(info.kind, info.i0)
    _stream_fdk(scan_path, [[fdk]], chunk=chunk, progress=progress, check=check)
    out += check.verdict(str(scan_path))
    return fdk.volume, volume


def reconstruct_regions(scan_path, cases: dict, *, window: str = "ram-lak", chunk: int = 16,
                        progress: Callable[[int], None] | None = None) -> dict:
    """FDK of one scan with several geometries into several regions, in one pass over the file.

    Each view is weighted and filtered once per geometry (:meth:`FDK.weighted_filtered`) and
    backprojected into every region of that geometry.

    Parameters
    ----------
    scan_path : path
        A ``cbctcal-scan`` file.
    cases : dict
        ``{name: (orbit, [Volume, ...])}``: each geometry and the regions to fill with it.
    window : str
        The ramp filter's window (:data:`WINDOWS`).
    chunk : int
        Views read at a time.
    progress : callable, optional
        Called with the number of views done after each chunk.

    Returns
    -------
    dict
        ``{name: [array per region]}``, float32 (1/mm), each of its region's shape.
    """
    from .io import read_scan_info

    info = read_scan_info(scan_path)
    groups = {}
    for name, (orbit, rois) in cases.items():
        check_geometry_matches(orbit, info.n_views, info.nominal.detector, f"geometry '{name}'")
        groups[name] = [FDK(orbit, v, kind=info.kind, i0=info.i0, window=window) for v in rois]
    _stream_fdk(scan_path, list(groups.values()), chunk=chunk, progress=progress)
    return {name: [f.volume for f in group] for name, group in groups.items()}


def _stream_fdk(scan_path, groups: list, *, chunk: int, progress=None, check: "_DataCheck | None" = None) -> None:
    """The streamed loop: the scan's projections, ``chunk`` views at a time, into ``groups`` (lists of
    FDKs of one geometry each: a view is weighted and filtered once per group, backprojected into each
    FDK of it); ``check`` sees every chunk."""
    from .io import iter_projections

    for start, block in iter_projections(scan_path, chunk=chunk):
        if check is not None:
            check.add(block)
        for group in groups:
            filtered = group[0].weighted_filtered(start, block)
            for fdk in group:
                fdk.add_filtered(start, filtered)
        if progress is not None:
            progress(block.shape[0])


def _check_field_of_view(orbit: Orbit, volume: Volume, out: list) -> None:
    """A volume no view sees is refused; one mostly outside the field of view gets a line in ``out``."""
    fov = field_of_view(orbit, volume)
    desc = (f"the volume ({volume.shape[2]} x {volume.shape[1]} x {volume.shape[0]} voxels about "
            f"({', '.join(f'{o + (n - 1) / 2 * sp:.4g}' for o, n, sp in zip(volume.origin, volume.shape[::-1], volume.spacing))}) mm)")
    if fov["seen_by_any_view"] == 0:
        raise ReconstructionError(f"{desc} lies outside every view's field of view: nothing would be reconstructed "
                                  "(check --center, --size and --voxel)")
    if fov["seen_by_half_the_views"] < 0.25:
        out.append(f"only {100 * fov['seen_by_half_the_views']:.0f} % of {desc} is seen by at least half the views: "
                   "the rest is not reconstructed")


def fdk_arrays(projections: np.ndarray, orbit: Orbit, volume: Volume, *, kind: str = "line_integral",
               i0: float | None = None, window: str = "ram-lak", chunk: int = 16) -> np.ndarray:
    """FDK of in-memory projections (views x rows x cols).

    Parameters
    ----------
    projections : (N, rows, cols) ndarray
        The projections of every view of ``orbit``.
    orbit : Orbit
        The geometry.
    volume : Volume
        The volume's grid (mm).
    kind : str, optional
        ``"line_integral"`` (default) or ``"intensity"`` (needs ``i0``).
    i0 : float, optional
        The unattenuated intensity, for intensities.
    window : str, optional
        The ramp filter's window (:data:`WINDOWS`; default ``"ram-lak"``).
    chunk : int, optional
        Views filtered at a time (default 16).

    Returns
    -------
    (nz, ny, nx) float32 ndarray
        The attenuation, 1/mm.

    Raises
    ------
    ReconstructionError
        An unknown kind or window, intensities without ``i0``, a geometry that is not finite or a
        volume that does not fit.
    """
    fdk = FDK(orbit, volume, kind=kind, i0=i0, window=window)
    for s in range(0, projections.shape[0], chunk):
        fdk.add(s, projections[s:s + chunk])
    return fdk.volume


# --------------------------------------------------------------------------------------------
# Slab by slab (out of core, in-process or on Dask)
# --------------------------------------------------------------------------------------------

#: Rows of y per slab when a Dask scheduler is given without --slab.
DEFAULT_SLAB = 32

#: Detector rows filtered at a time in the slab path's filtering pass (its working copies' size).
FILTER_ROWS = 64


def slab_ranges(ny: int, slab: int) -> list[tuple[int, int]]:
    """The slabs ``[j0, j1)`` of ``slab`` rows of y (the rotation axis) covering ``ny``.

    Parameters
    ----------
    ny : int
        The volume's rows of y.
    slab : int
        Rows per slab (the last one may be shorter).

    Returns
    -------
    list of (int, int)
        The slabs' ``(j0, j1)``.

    Raises
    ------
    ReconstructionError
        ``slab`` below 1.
    """
    if slab < 1:
        raise ReconstructionError(f"--slab must be at least 1 voxel, got {slab}")
    return [(j, min(j + slab, ny)) for j in range(0, ny, slab)]


def slab_volume(volume: Volume, j0: int, j1: int) -> Volume:
    """The rows ``j0 <= j < j1`` of ``volume`` as a volume of their own.

    Parameters
    ----------
    volume : Volume
        The whole volume's grid.
    j0, j1 : int
        The slab's first row and the row after its last.

    Returns
    -------
    Volume
        The slab's grid (same spacing, origin moved along y).
    """
    nz, _, nx = volume.shape
    o = volume.origin
    return Volume((nz, j1 - j0, nx), volume.spacing, (o[0], o[1] + j0 * volume.spacing[1], o[2]))


def rows_needed(mats: np.ndarray, sub: Volume, n_v: int) -> np.ndarray:
    """(N, 2) the first and last detector rows each view's projection of ``sub`` can touch.

    ``v = (m1 . X) / (m2 . X)`` is linear-fractional, so over a box in front of the source (w < 0 at
    all 8 corners, hence everywhere in it) its extremes are at the corners. One row of margin each side
    (bilinear interpolation reads row floor(v) + 1, and no voxel meets the subset's edge clamp); a box
    reaching the source plane needs every row; a view that misses it gets first > last.

    Parameters
    ----------
    mats : (N, 3, 4) ndarray
        The views' matrices as :class:`FDK` holds them (``w < 0`` in front of the source).
    sub : Volume
        The box (a slab, :func:`slab_volume`).
    n_v : int
        The panel's rows.

    Returns
    -------
    (N, 2) int64 ndarray
        Per view the first and last row, clipped to ``0 .. n_v - 1``.
    """
    ax = [(sub.axis(i)[0], sub.axis(i)[-1]) for i in range(3)]
    corners = np.array([[x, y, z, 1.0] for x in ax[0] for y in ax[1] for z in ax[2]])
    h = np.einsum("nij,cj->nci", mats, corners)
    w = h[..., 2]
    out = np.empty((len(mats), 2), np.int64)
    out[:, 0], out[:, 1] = 0, n_v - 1
    front = np.all(w < 0, axis=1)
    v = h[front, :, 1] / w[front]
    out[front, 0] = np.maximum(np.floor(v.min(1)) - 1, 0)
    out[front, 1] = np.minimum(np.ceil(v.max(1)) + 1, n_v - 1)
    return out


def release_free_memory() -> None:
    """Hand the C heap's free pages back to the system (glibc's ``malloc_trim(0)``; nothing where there is
    none). Between the slab path's passes: the filtering pass leaves tens of MB freed but held by the
    allocator (its buffers of a few MB live on the heap and in the FFT threads' arenas), which would
    otherwise count in the peak of the backprojection pass (docs/RECONSTRUCT.md, "Peak memory")."""
    import ctypes

    try:
        trim = ctypes.CDLL(None).malloc_trim
    except (OSError, AttributeError, TypeError):  # not glibc (macOS: no malloc_trim; Windows: no CDLL(None))
        return
    trim(0)


def backproject_slab(filtered_path: str, mats: np.ndarray, shape, spacing, origin, j0: int, j1: int,
                     chunk: int = 16, threads: int | None = None) -> tuple[int, np.ndarray]:
    """Backproject the rows ``j0 <= j < j1`` of a volume from a file of filtered projections
    (:func:`filter_to_file`): ``(j0, slab)``. Per chunk of views only the detector rows the slab
    needs are read (:func:`rows_needed`), into one buffer allocated once for the slab, and
    backprojected as rows of the whole panel.
    A Dask task (module-level, picklable); ``threads`` sets numba's threads in a worker.

    Parameters
    ----------
    filtered_path : str
        The file of filtered projections (readable where the task runs).
    mats : (N, 3, 4) ndarray
        The views' matrices as :class:`FDK` holds them.
    shape : tuple of int
        The whole volume's (nz, ny, nx).
    spacing, origin : tuple of float
        The whole volume's voxel and origin, mm.
    j0, j1 : int
        The slab's first row of y and the row after its last.
    chunk : int, optional
        Views read at a time (default 16).
    threads : int, optional
        Numba threads (default: as they are).

    Returns
    -------
    j0 : int
        The slab's first row.
    slab : (nz, j1 - j0, nx) float32 ndarray
        Its attenuation, 1/mm.

    Raises
    ------
    ReconstructionError
        A ``filtered_path`` this machine cannot read (the message names the host).
    """
    from .io import open_filtered

    if threads:
        numba.set_num_threads(max(1, min(int(threads), numba.config.NUMBA_NUM_THREADS)))
    volume = Volume(tuple(shape), tuple(spacing), tuple(origin))
    sub = slab_volume(volume, j0, j1)
    out = np.zeros(sub.shape, np.float32)
    with open_filtered(filtered_path) as ds:
        n, n_v, _ = ds.shape
        rows = rows_needed(mats, sub, n_v)
        o, sp = np.array(sub.origin, float), np.array(sub.spacing, float)
        blocks = []  # (first view, last view + 1, first row, last row) of each chunk of views
        for s in range(0, n, chunk):
            e = min(n, s + chunk)
            seen = rows[s:e, 0] <= rows[s:e, 1]
            if seen.any():
                blocks.append((s, e, int(rows[s:e, 0][seen].min()), int(rows[s:e, 1][seen].max())))
        buf = np.empty(max([(e - s) * (r1 + 1 - r0) * ds.shape[2] for s, e, r0, r1 in blocks], default=0), np.float32)
        for s, e, r0, r1 in blocks:
            block = buf[:(e - s) * (r1 + 1 - r0) * ds.shape[2]].reshape(e - s, r1 + 1 - r0, ds.shape[2])
            ds.read_direct(block, np.s_[s:e, r0:r1 + 1, :])
            _backproject(out, block, np.ascontiguousarray(mats[s:e], float), o, sp, r0, n_v)
    return j0, out


def filter_to_file(scan_path, fdk: "FDK", path, *, chunk: int = 16, check: "_DataCheck | None" = None) -> None:
    """Weight and filter every projection once (:meth:`FDK.weighted_filtered`), streamed in chunks
    of views, into ``path``: dataset ``filtered`` (views x rows x cols, float32, contiguous: a slab's
    rows of a view are one run of the file, read with no chunk index, chunk cache or B-tree to hold;
    docs/RECONSTRUCT.md).

    Parameters
    ----------
    scan_path : str or path
        A ``cbctcal-scan`` file.
    fdk : FDK
        The weighting and filter (built with ``slab``, it holds no volume).
    path : str or path
        The file to write (created or truncated).
    chunk : int, optional
        Views read at a time (default 16).
    check : _DataCheck, optional
        Sees every chunk of raw projections.
    """
    from .io import create_filtered, iter_projections

    det = fdk.orbit.detector
    with create_filtered(path, (len(fdk.orbit), det.n_v, det.n_u)) as ds:
        for start, block in iter_projections(scan_path, chunk=chunk):
            if check is not None:
                check.add(block)
            ds[start:start + block.shape[0]] = fdk.weighted_filtered(start, block, rows=FILTER_ROWS)


def _volume_chunks(shape, slab: int) -> tuple[int, int, int]:
    """HDF5 chunks of the volume that never straddle two slabs: y the largest divisor of ``slab``
    up to 16, x and z up to 64."""
    nz, ny, nx = shape
    cy = max(d for d in range(1, min(slab, ny, 16) + 1) if slab % d == 0)
    return min(nz, 64), cy, min(nx, 64)


def _reconstruct_slabs(scan_path, output, tiff, info, orbit, volume, vf, *, slab, window, chunk, scratch, scheduler,
                       force, command, progress, warnings) -> tuple[float, list[float]]:
    """Filter once into a temporary file, then backproject slab by slab (in-process, or as Dask tasks
    with ``scheduler``), each slab written into the output as it comes back. (seconds, [min, max])."""
    import time

    from .io import (VOLUME_SCHEMA, atomic_h5, atomic_outputs, check_scratch_space, empty_volume, raise_if_write_failed,
                     scratch_file, write_tiff_stack)

    slabs = slab_ranges(volume.shape[1], slab)
    fdk = FDK(orbit, volume, kind=info.kind, i0=info.i0, window=window, slab=slab)
    cluster = None
    if scheduler is not None:
        from .distributed import DaskSlabs

        cluster = DaskSlabs(scheduler)  # a missing dask or an unreachable scheduler: before any work
    t = time.perf_counter()
    lo, hi = np.inf, -np.inf
    filtered = None
    try:
        filtered = scratch_file(output, scratch)
        check_scratch_space(filtered, orbit)
        check = _DataCheck(info.kind, info.i0)
        filter_to_file(scan_path, fdk, filtered, chunk=1, check=check)  # one view at a time: memory of one
        release_free_memory()  # what the filtering freed, before the slabs' peak
        warnings += check.verdict(str(scan_path))
        if progress is not None:
            progress(0, total=len(slabs))
        args = (str(filtered), fdk.mats, volume.shape, volume.spacing, volume.origin)
        with atomic_outputs([output] + ([tiff] if tiff is not None else []), force) as tmps:  # both or neither
            with atomic_h5(tmps[0], VOLUME_SCHEMA, force=True, command=command) as f:
                ds = empty_volume(f, vf, volume.shape, _volume_chunks(volume.shape, slab))

                def put_slab(j0, data):
                    nonlocal lo, hi
                    ds[:, j0:j0 + data.shape[1], :] = data
                    raise_if_write_failed(f)
                    lo, hi = min(lo, float(data.min())), max(hi, float(data.max()))
                    if progress is not None:
                        progress(1)

                if cluster is None:
                    for j0, j1 in slabs:
                        put_slab(*backproject_slab(*args, j0, j1, chunk))
                else:
                    cluster.map(backproject_slab, [args + (j0, j1, chunk, cluster.threads) for j0, j1 in slabs],
                                put_slab)
                if tiff is not None:
                    write_tiff_stack(tmps[1], ds, volume.spacing, force=True, slabs=slabs)
    finally:
        if filtered is not None:
            filtered.unlink(missing_ok=True)
        if cluster is not None:
            cluster.close()
    return time.perf_counter() - t, [lo, hi]


def resolve_geometry(spec: str, scan_info) -> tuple[Orbit, str, "FlexmapFile | None"]:
    """``nominal`` (the scan's own), ``true`` (a simulated scan's truth) or a flexmap file.

    Parameters
    ----------
    spec : str
        ``"nominal"``, ``"true"`` or a flexmap file's path.
    scan_info : ScanInfo
        The scan's info (:func:`cbctcal.io.read_scan_info`).

    Returns
    -------
    orbit : Orbit
        The geometry.
    source : str
        Its description in the volume file: ``"nominal"``, ``"true"`` or
        ``"flexmap:PATH (method)"``.
    flexmap : FlexmapFile or None
        The flexmap file as read (:func:`cbctcal.io.read_flexmap`); None for ``nominal`` and ``true``.

    Raises
    ------
    ReconstructionError
        ``true`` for a scan that is not simulated, or a ``spec`` that is none of the three.
    cbctcal.io.ScanMismatchError
        A flexmap of another scan's nominal geometry.
    """
    from pathlib import Path

    from .io import check_same_scan, read_flexmap

    if spec == "nominal":
        return scan_info.nominal, "nominal", None
    if spec == "true":
        if scan_info.truth is None:
            raise ReconstructionError(f"{scan_info.path} is not a simulated scan: it has no /truth geometry")
        return scan_info.truth.orbit, "true", None
    if not Path(spec).exists():
        raise ReconstructionError(f"--geometry {spec!r}: expected 'nominal', 'true' or a flexmap file")
    fm = read_flexmap(spec)
    check_same_scan(fm.nominal, scan_info.nominal, f"the flexmap {spec}", f"the scan {scan_info.path}")
    return fm.orbit, f"flexmap:{spec} ({fm.method})", fm


def filled_views_warning(fm, spec: str) -> str | None:
    """A line for a flexmap with views filled from neighbours (their geometry is an estimate).

    Parameters
    ----------
    fm : FlexmapFile or None
        The flexmap as :func:`resolve_geometry` read it (None: ``nominal`` or ``true``).
    spec : str
        The ``--geometry`` value (the flexmap file's path), as the line names it.

    Returns
    -------
    str or None
        The warning; None without a flexmap or for a flexmap without filled views.
    """
    from .calib.common import FLAG_FILLED
    from .calibrate import coverage
    from .views import view_ranges

    if fm is None:
        return None
    filled = (np.asarray(fm.flags, int) & FLAG_FILLED) != 0
    if not filled.any():
        return None
    cov = coverage(fm.nominal, ~filled)
    return (f"{spec}: {int(filled.sum())} of {len(filled)} views were filled from their neighbours (views "
            f"{view_ranges(np.flatnonzero(filled))}; widest arc without a measured view {cov['largest_gap_deg']:.1f} "
            "deg): their geometry is an estimate, not a measurement")


@dataclass
class ReconstructResult(Result):
    """What :func:`reconstruct_to_file` wrote (``to_dict()``: what ``cbctcal reconstruct --json`` prints).

    Attributes
    ----------
    output : str
        The ``cbctcal-volume`` file.
    geometry : str
        The geometry used (:func:`resolve_geometry`'s description of it).
    views : int
        Views backprojected.
    volume_xyz : list of int
        Voxels along x, y, z.
    voxel_mm : list of float
        The voxel's size along x, y, z, mm.
    origin_mm : list of float
        The centre of the first voxel, mm.
    window : str
        The ramp filter's window.
    weights : str
        The redundancy weights (full scan, half-fan or short scan).
    seconds : float
        The reconstruction's wall time.
    mvoxel_view_per_s : float
        Its speed: million voxel-views per second.
    value_range_per_mm : list of float
        The smallest and largest attenuation written, 1/mm.
    tiff : str or None
        The TIFF stack also written (None: none).
    slab : int or None
        Rows of y built at a time (None: in core).
    scheduler : str or None
        The Dask scheduler of the slabs (None: none).
    warnings : list of str
        Lines for ``cbctcal: warning:``.
    """

    output: str
    geometry: str
    views: int
    volume_xyz: list
    voxel_mm: list
    origin_mm: list
    window: str
    weights: str
    seconds: float
    mvoxel_view_per_s: float
    value_range_per_mm: list
    tiff: str | None = None
    slab: int | None = None
    scheduler: str | None = None
    warnings: list = field(default_factory=list)


def reconstruct_to_file(scan_path, output, *, geometry: str = "nominal", volume: Volume | None = None,
                        size=None, voxel: float | None = None, center=(0.0, 0.0, 0.0), window: str = "ram-lak", chunk: int = 16, tiff=None, force: bool = False,
                        command: str | None = None, progress: Callable[[int], None] | None = None,
                        slab: int | None = None, scheduler: str | None = None, scratch=None) -> ReconstructResult:
    """Reconstruct a scan file with the chosen geometry and write a ``cbctcal-volume`` file.

    The volume is ``volume`` if given, else ``size`` (nx, ny, nz) voxels of ``voxel`` mm about
    ``center``, each defaulting to the orbit's field of view (:func:`default_volume`).

    With ``slab`` (rows of y), ``scheduler`` (``local:N`` or ``tcp://HOST:PORT``, Dask) or
    ``scratch`` (the last two: slabs of :data:`DEFAULT_SLAB` unless ``slab``) the volume is never
    held whole: the projections are
    filtered once into a temporary file in ``scratch`` (default: beside the output) and the volume is
    backprojected slab by slab into the output (docs/RECONSTRUCT.md). ``progress`` is then called
    ``progress(0, total=number of slabs)`` once, then ``progress(1)`` per slab written; in core,
    ``progress(views)`` per chunk of views.

    Parameters
    ----------
    scan_path : str or path
        A ``cbctcal-scan`` file.
    output : str or path
        The ``cbctcal-volume`` file to write (atomically; an existing one only with ``force``).
    geometry : str, optional
        ``"nominal"`` (default), ``"true"`` or a flexmap file (:func:`resolve_geometry`).
    volume : Volume, optional
        The volume's grid; overrides ``size``, ``voxel`` and ``center``.
    size : tuple of int, optional
        (nx, ny, nz) voxels.
    voxel : float, optional
        The voxel, mm.
    center : tuple of float, optional
        The volume's centre, mm (default the isocentre).
    window : str, optional
        The ramp filter's window (:data:`WINDOWS`; default ``"ram-lak"``).
    chunk : int, optional
        Views read at a time (default 16).
    tiff : str or path, optional
        Also write the axial slices as an ImageJ TIFF stack here (both outputs or neither).
    force : bool, optional
        Overwrite existing outputs (default False).
    command : str, optional
        The provenance the file records (the CLI passes its command line).
    progress : callable, optional
        As above.
    slab : int, optional
        Rows of y built at a time (out of core).
    scheduler : str, optional
        A Dask scheduler for the slabs (:func:`cbctcal.distributed.parse_scheduler`).
    scratch : str or path, optional
        The folder of the filtered projections' temporary file (implies the slab path).

    Returns
    -------
    ReconstructResult
        What ``cbctcal reconstruct`` prints.

    Raises
    ------
    ReconstructionError
        A geometry that does not match the scan, a volume no view sees or that does not fit, a bad
        ``slab`` or ``scratch``, unusable projections.
    cbctcal.io.FormatError
        An output refused (:func:`cbctcal.io.check_outputs`) or a geometry of another scan.
    cbctcal.distributed.SchedulerError
        A scheduler that cannot be used.
    """
    import time

    from .io import VolumeFile, atomic_outputs, check_outputs, read_scan_info, write_tiff_stack, write_volume

    check_outputs([output, tiff], [scan_path, geometry], force)
    if scheduler is not None:
        from .distributed import parse_scheduler

        parse_scheduler(scheduler)  # a malformed address: one line before any work
    info = read_scan_info(scan_path)
    orbit, source, flexmap = resolve_geometry(geometry, info)
    check_geometry_matches(orbit, info.n_views, info.nominal.detector, f"geometry '{geometry}'")
    if volume is None:
        volume = default_volume(orbit, voxel, center)
        if size is not None:
            volume = Volume.centred(size, volume.spacing[0], center)
    warnings = [w for w in (filled_views_warning(flexmap, geometry),) if w]
    if (scheduler is not None or scratch is not None) and slab is None:
        slab = DEFAULT_SLAB  # a scheduler or a scratch folder is the slab path's: never ignored
    if slab is not None:
        slab = min(int(slab), volume.shape[1])
        slab_ranges(volume.shape[1], slab)  # a slab below 1 is refused here
    check_fdk_fits(orbit, volume, chunk=chunk, tiff=tiff is not None, slab=slab)
    settings = {"window": window, "chunk": chunk, "filter": "ramp (Kak-Slaney spatial kernel, zero-padded)",
                "weights": "full scan 1/2" if angular_gaps(orbit)[1] and half_fan_overlap(orbit) is None
                else ("half-fan (Wang)" if angular_gaps(orbit)[1] else "Parker short scan")}
    if slab is not None:
        _check_field_of_view(orbit, volume, warnings)
        settings["slab"] = slab
        if scheduler is not None:
            settings["scheduler"] = scheduler
        vf = VolumeFile(None, np.array(volume.spacing), np.array(volume.origin), orbit, source, settings,
                        info.phantom, info.truth, str(scan_path))
        elapsed, value_range = _reconstruct_slabs(
            scan_path, output, tiff, info, orbit, volume, vf, slab=slab, window=window, chunk=chunk,
            scratch=scratch, scheduler=scheduler, force=force, command=command, progress=progress,
            warnings=warnings)
    else:
        t = time.perf_counter()
        data, volume = reconstruct_scan(scan_path, orbit, volume, window=window, chunk=chunk, progress=progress,
                                        warnings=warnings)
        elapsed = time.perf_counter() - t
        vf = VolumeFile(data, np.array(volume.spacing), np.array(volume.origin), orbit, source, settings,
                        info.phantom, info.truth, str(scan_path))
        with atomic_outputs([output] + ([tiff] if tiff is not None else []), force) as tmps:  # both or neither
            write_volume(tmps[0], vf, force=True, command=command)
            if tiff is not None:
                write_tiff_stack(tmps[1], data, volume.spacing, force=True)
        value_range = [float(data.min()), float(data.max())]
    return ReconstructResult(
        output=str(output), geometry=source, views=len(orbit),
        volume_xyz=[volume.shape[2], volume.shape[1], volume.shape[0]],
        voxel_mm=list(volume.spacing), origin_mm=list(volume.origin), window=window,
        weights=settings["weights"], seconds=elapsed,
        mvoxel_view_per_s=volume.n_voxels * len(orbit) / 1e6 / max(elapsed, 1e-9),
        value_range_per_mm=value_range, tiff=str(tiff) if tiff else None,
        slab=slab, scheduler=scheduler, warnings=warnings)

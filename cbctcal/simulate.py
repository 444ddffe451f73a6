"""Analytic cone-beam projector for the calibration phantom: exact line integrals, noise, blur.

Every ray's line integral is the exact sum of ``mu * chord`` through each sphere (BB) and each
finite cylinder (the tube's walls, the wires). Each pixel is the mean over ``ss x ss`` rays
through its area (the pixel aperture), with ``ss`` chosen per object so that the thinnest object
(a 0.2 mm wire) is crossed by several rays: spheres are always supersampled over their shadow's
bounding box; cylinders only in pixels where an edge (the wall's silhouette or an end cap) passes
near the pixel, elsewhere one central ray is exact to second order.

Intensity is ``I0 exp(-L)``; optional Gaussian detector blur acts on the intensity (light spread in
the scintillator), then Poisson noise at the bare-beam count ``I0``. Every random number is drawn
from a generator seeded by ``(seed, view)``, so a scan is reproducible and independent of chunking.
"""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from typing import Callable, Iterator

import numba
import numpy as np
from scipy import ndimage

from .errors import CbctcalError
from .validate import format_bytes
from .geometry import Orbit
from .flex import FLEX_CHANNELS, FLEX_UNITS, FlexModel, perturb_orbit
from .io import ScanWriter, Truth, atomic_h5, SCAN_SCHEMA
from .phantom import Phantom
from .projections import KINDS, log_normalise
from .results import Result


class SimulationError(CbctcalError, ValueError):
    """Settings the simulator cannot honour."""

# --------------------------------------------------------------------------------------------
# Kernels
# --------------------------------------------------------------------------------------------


@numba.njit(cache=True, fastmath=False, inline="always")
def _cyl_chord(sx, sy, sz, dx, dy, dz, cyl):
    """Chord length of the line s + t d (|d| = 1) through a finite cylinder.

    ``cyl`` = (cx, cy, cz, ax, ay, az, radius, half_length, mu, ss_u, ss_v, margin).
    Returns (chord, near_edge) where near_edge flags a silhouette or end cap within ``margin``.
    """
    wx, wy, wz = sx - cyl[0], sy - cyl[1], sz - cyl[2]
    ax, ay, az = cyl[3], cyl[4], cyl[5]
    r, h, margin = cyl[6], cyl[7], cyl[11]
    da = dx * ax + dy * ay + dz * az
    wa = wx * ax + wy * ay + wz * az
    # components perpendicular to the axis
    px, py, pz = dx - da * ax, dy - da * ay, dz - da * az
    qx, qy, qz = wx - wa * ax, wy - wa * ay, wz - wa * az
    a = px * px + py * py + pz * pz
    if a < 1e-18:
        return 0.0, False
    b = px * qx + py * qy + pz * qz  # half of B
    c = qx * qx + qy * qy + qz * qz
    # squared distance of closest approach between line and axis
    dist2 = c - b * b / a
    if dist2 < 0.0:
        dist2 = 0.0
    dist = math.sqrt(dist2)
    if dist >= r + margin:
        return 0.0, False
    near = abs(dist - r) < margin
    if dist >= r:
        return 0.0, near
    disc = math.sqrt((r * r - dist2) * a)
    t1 = (-b - disc) / a
    t2 = (-b + disc) / a
    # axial coordinate along the ray: wa + t da, clip to [-h, h]
    z1 = wa + t1 * da
    z2 = wa + t2 * da
    if abs(abs(z1) - h) < margin or abs(abs(z2) - h) < margin:
        near = True
    if abs(da) < 1e-15:
        if abs(wa) > h:
            return 0.0, near
        return t2 - t1, near
    ta = (-h - wa) / da
    tb = (h - wa) / da
    if ta > tb:
        ta, tb = tb, ta
    lo = max(t1, ta)
    hi = min(t2, tb)
    if hi <= lo:
        return 0.0, near
    return hi - lo, near


@numba.njit(cache=True)
def _cyl_sum(sx, sy, sz, ox, oy, oz, cyls, boxes, iu, iv):
    """Sum of mu * chord over the cylinders whose shadow box holds pixel (iu, iv), for the ray s -> o."""
    dx, dy, dz = ox - sx, oy - sy, oz - sz
    n = math.sqrt(dx * dx + dy * dy + dz * dz)
    dx /= n
    dy /= n
    dz /= n
    acc = 0.0
    ss_u = 1.0
    ss_v = 1.0
    for k in range(cyls.shape[0]):
        if iu < boxes[k, 0] or iu > boxes[k, 1] or iv < boxes[k, 2] or iv > boxes[k, 3]:
            continue
        ch, near = _cyl_chord(sx, sy, sz, dx, dy, dz, cyls[k])
        acc += cyls[k, 8] * ch
        if near:
            ss_u = max(ss_u, cyls[k, 9])
            ss_v = max(ss_v, cyls[k, 10])
    return acc, ss_u, ss_v


@numba.njit(cache=True, parallel=True, nogil=True)
def _render_views(src, pix0, du, dv, n_u, n_v, spheres, sphere_boxes, cyls, cyl_boxes, ss_sphere, out):
    """Line integrals for a batch of views.

    src, pix0, du, dv : (B, 3) source, world position of pixel (0, 0), world step per column and row.
    spheres : (M, 5) cx, cy, cz, radius, mu (world). sphere_boxes : (B, M, 4) u0, u1, v0, v1 (inclusive).
    cyls : (K, 12) see _cyl_chord. cyl_boxes : (B, K, 4) pixel boxes holding each cylinder's shadow. out : (B, n_v, n_u) float64, overwritten.
    """
    nb = src.shape[0]
    for b in numba.prange(nb):
        sx, sy, sz = src[b, 0], src[b, 1], src[b, 2]
        for iv in range(n_v):
            for iu in range(n_u):
                ox = pix0[b, 0] + iu * du[b, 0] + iv * dv[b, 0]
                oy = pix0[b, 1] + iu * du[b, 1] + iv * dv[b, 1]
                oz = pix0[b, 2] + iu * du[b, 2] + iv * dv[b, 2]
                val = 0.0
                if cyls.shape[0] > 0:
                    val, fu_need, fv_need = _cyl_sum(sx, sy, sz, ox, oy, oz, cyls, cyl_boxes[b], iu, iv)
                    nsu = int(fu_need)
                    nsv = int(fv_need)
                    if nsu * nsv > 1:
                        acc = 0.0
                        for a in range(nsu):
                            fu = (a + 0.5) / nsu - 0.5
                            for c in range(nsv):
                                fv = (c + 0.5) / nsv - 0.5
                                v2, _, _ = _cyl_sum(sx, sy, sz,
                                                    ox + fu * du[b, 0] + fv * dv[b, 0],
                                                    oy + fu * du[b, 1] + fv * dv[b, 1],
                                                    oz + fu * du[b, 2] + fv * dv[b, 2], cyls, cyl_boxes[b],
                                                    iu, iv)
                                acc += v2
                        val = acc / (nsu * nsv)
                out[b, iv, iu] = val
        # spheres: supersampled over each shadow's bounding box
        inv = 1.0 / (ss_sphere * ss_sphere)
        for m in range(spheres.shape[0]):
            cx, cy, cz, r, mu = spheres[m, 0], spheres[m, 1], spheres[m, 2], spheres[m, 3], spheres[m, 4]
            wx, wy, wz = cx - sx, cy - sy, cz - sz
            w2 = wx * wx + wy * wy + wz * wz
            u0, u1, v0, v1 = sphere_boxes[b, m, 0], sphere_boxes[b, m, 1], sphere_boxes[b, m, 2], sphere_boxes[b, m, 3]
            for iv in range(v0, v1 + 1):
                for iu in range(u0, u1 + 1):
                    acc = 0.0
                    for a in range(ss_sphere):
                        fu = iu + (a + 0.5) / ss_sphere - 0.5
                        for c in range(ss_sphere):
                            fv = iv + (c + 0.5) / ss_sphere - 0.5
                            dx = pix0[b, 0] + fu * du[b, 0] + fv * dv[b, 0] - sx
                            dy = pix0[b, 1] + fu * du[b, 1] + fv * dv[b, 1] - sy
                            dz = pix0[b, 2] + fu * du[b, 2] + fv * dv[b, 2] - sz
                            dn = math.sqrt(dx * dx + dy * dy + dz * dz)
                            proj = (wx * dx + wy * dy + wz * dz) / dn
                            d2 = w2 - proj * proj
                            if d2 < r * r:
                                acc += 2.0 * math.sqrt(r * r - d2)
                    out[b, iv, iu] += mu * acc * inv


# --------------------------------------------------------------------------------------------
# Python driver
# --------------------------------------------------------------------------------------------

#: The gantry's directions of rotation, as `simulate --direction` words them: cw (gantry angle
#: decreasing) and ccw (increasing, RTK's sense: ``circular_orbit(direction=1)``).
DIRECTIONS = ("cw", "ccw")


@dataclass(frozen=True)
class ScanDefaults:
    """The scan ``cbctcal simulate`` renders unless told otherwise (and the experiment's,
    :class:`cbctcal.experiment.Scenario`): a linac kV imager's 360 views of a 512 x 512 panel at
    0.8 mm, its usual flex, the Cho phantom. The orbit's own defaults (arc, SID, SDD) are
    :func:`cbctcal.geometry.circular_orbit`'s."""

    views: int = 360
    cols: int = 512
    rows: int = 512
    pitch: float = 0.8
    flexmap: str = "linac"
    flex_scale: float = 1.0
    phantom: str = "cho24"


#: The defaults themselves (:class:`ScanDefaults`).
SCAN_DEFAULTS = ScanDefaults()


@dataclass(frozen=True)
class SimulationSettings:
    """How projections are rendered.

    i0 : bare-beam photons per pixel (the intensity scale, and the dose that sets the noise).
    noise : draw Poisson counts at ``i0``; without it the expected value is written.
    kind : ``"intensity"`` (counts, I0 exp(-L)) or ``"line_integral"`` (``-ln(I / I0)``).
    blur_sigma_px : Gaussian detector blur (standard deviation, pixels), applied to the intensity.
    ss_sphere : rays per pixel side over BB shadows. samples_across_wire : rays across the
    thinnest cylinder's diameter where it is supersampled (sets that cylinder's ss, capped at 16).
    seed : the noise generator's seed (view k draws from ``(seed, k)``) and the flexmap jitter's.
    ss_tube : rays per pixel side near the edges of a thick cylinder (diameter 5 mm or more).
    """

    i0: float = 1e5
    noise: bool = True
    kind: str = "intensity"
    blur_sigma_px: float = 0.0
    seed: int = 0
    ss_sphere: int = 8
    samples_across_wire: float = 10.0
    ss_tube: int = 4

    def __post_init__(self):
        from .validate import I0_MAX, check_number

        if self.kind not in KINDS:
            raise SimulationError(f"kind must be 'intensity' or 'line_integral', got {self.kind!r}")
        # I0 above I0_MAX: numpy's Poisson sampler refuses a mean near 9e18 (and no panel counts that)
        check_number(self.i0, "I0 (photons per pixel)", 0, I0_MAX, lo_open=True, error=SimulationError)
        check_number(self.blur_sigma_px, "blur (pixels)", 0, error=SimulationError)
        check_number(self.seed, "seed", 0, 2 ** 63 - 1, integer=True, error=SimulationError)
        check_number(self.ss_sphere, "sphere supersampling", 1, 32, integer=True, error=SimulationError)
        check_number(self.samples_across_wire, "samples across a wire", 0, 1000, lo_open=True, error=SimulationError)
        check_number(self.ss_tube, "tube supersampling", 1, 32, integer=True, error=SimulationError)


#: Multiply-adds per second assumed for the blur's time estimate (optimistic: refuse only what
#: surely cannot finish).
_BLUR_MADDS_PER_S = 2e9


#: The least fraction of its float32 size a scan's projections were seen to compress to (gzip with
#: shuffle, :class:`cbctcal.io.ScanWriter`): 14-19 % with Poisson noise at I0 1e5 or 10 (intensities),
#: 3.6-16 % without noise (1024 px and 256 px panels). The disk check assumes these floors, halved or
#: more: a scan is refused only when even that could not fit.
COMPRESSION_FLOOR = {"noise": 0.05, "noise_free": 0.01}

#: Address space a worker thread reserves besides the arrays (a malloc arena and a stack), bytes.
_THREAD_RESERVE = 72 << 20


def _check_disk(output, orbit: Orbit, settings: SimulationSettings) -> None:
    """Refuse a scan whose projections cannot fit on ``output``'s disk even compressed as well as
    :data:`COMPRESSION_FLOOR` allows; nothing for a device, a FIFO or a folder that is not there (the
    output check says so)."""
    import os
    import shutil
    import stat
    from pathlib import Path

    out = Path(output)
    try:
        if out.exists() and not stat.S_ISREG(os.stat(out).st_mode):
            return
        folder = out.resolve().parent
        free = shutil.disk_usage(folder).free
    except (OSError, ValueError):
        return
    det = orbit.detector
    raw = float(len(orbit)) * det.n_u * det.n_v * 4
    floor = COMPRESSION_FLOOR["noise" if settings.noise and settings.i0 >= 100 else "noise_free"]
    if raw * floor > free:
        raise SimulationError(
            f"simulating {len(orbit)} views of {det.n_u} x {det.n_v} px writes {format_bytes(raw, si=True)} of "
            f"float32 projections, at least {format_bytes(raw * floor, si=True)} on disk even compressed "
            f"{1 / floor:g}-fold, more than the {format_bytes(free, si=True)} free in {folder}; fewer --views, a "
            "smaller panel or another output folder")


def check_simulation_fits(orbit: Orbit, settings: SimulationSettings, *, chunk: int = 8, output=None) -> None:
    """Refuse, before rendering, a simulation that cannot fit in memory or on disk, or would run for days.

    A blur wider than the panel (sigma > its larger side) is refused: it would only flatten it.
    Memory: a chunk of views as float64 line integrals and float32 output, plus per worker thread
    the float64 expected counts, blurred counts and noise draw of one view, plus the blur kernel;
    against the available memory and against the address space an ``RLIMIT_AS`` (``ulimit -v``)
    leaves (:func:`cbctcal.validate.address_space_left`, with each thread's arena and stack). Disk:
    with ``output``, the projections compressed as well as :data:`COMPRESSION_FLOOR` allows against the free space of
    its folder. Time: the separable Gaussian blur costs ``2 (2 floor(4 sigma + 0.5) + 1)``
    multiply-adds per pixel and view (scipy.ndimage truncates at 4 sigma).

    Parameters
    ----------
    orbit : Orbit
        The views to render (their number and the panel).
    settings : SimulationSettings
        The rendering (the blur's width).
    chunk : int
        Views rendered at a time (default 8).
    output : str or path, optional
        The scan file to be written (its folder's free space is checked).

    Raises
    ------
    SimulationError
        A blur wider than the panel, or a simulation that would not fit in memory, in the address
        space or on the disk, or would run too long.
    """
    from .validate import check_fits

    det = orbit.detector
    if settings.blur_sigma_px > max(det.n_u, det.n_v):
        raise SimulationError(f"a blur of {settings.blur_sigma_px:g} px (sigma) is wider than the panel "
                              f"({det.n_u} x {det.n_v} px): at most {max(det.n_u, det.n_v)} px")
    npix = float(det.n_u) * float(det.n_v)
    threads = max(1, numba.get_num_threads())
    radius = int(4.0 * settings.blur_sigma_px + 0.5) if settings.blur_sigma_px > 0 else 0
    nbytes = min(chunk, len(orbit)) * npix * 12 + threads * npix * 24 + (2 * radius + 1) * 8 * threads
    madds = len(orbit) * npix * 2 * (2 * radius + 1) if radius else 0.0
    what = (f"simulating {len(orbit)} views of {det.n_u} x {det.n_v} px"
            + (f" with a {settings.blur_sigma_px:g} px blur" if radius else ""))
    hint = "a smaller --blur, panel or fewer --views" if radius else "a smaller panel"
    check_fits(what, nbytes, ops=madds, ops_per_s=_BLUR_MADDS_PER_S, error=SimulationError, hint=hint,
               address_reserve=(threads + 1) * _THREAD_RESERVE)
    if output is not None:
        _check_disk(output, orbit, settings)


def _shadow_boxes(orbit: Orbit, corners: np.ndarray) -> np.ndarray:
    """(N, M, 4) inclusive pixel boxes (u0, u1, v0, v1) holding the shadow of each convex hull.

    ``corners`` (M, C, 3): points whose convex hull contains object m (the shadow of a convex set
    lies within the convex hull of its corners' shadows). Empty boxes are (0, -1, 0, -1).
    """
    det = orbit.detector
    m, c = corners.shape[:2]
    uv = orbit.project(corners.reshape(-1, 3)).reshape(len(orbit), m, c, 2)
    lo = np.floor(uv.min(axis=2)) - 1
    hi = np.ceil(uv.max(axis=2)) + 1
    box = np.stack([lo[..., 0], hi[..., 0], lo[..., 1], hi[..., 1]], -1)
    empty = (hi[..., 0] < 0) | (lo[..., 0] > det.n_u - 1) | (hi[..., 1] < 0) | (lo[..., 1] > det.n_v - 1)
    box[..., 0:2] = np.clip(box[..., 0:2], 0, det.n_u - 1)
    box[..., 2:4] = np.clip(box[..., 2:4], 0, det.n_v - 1)
    box[empty] = (0, -1, 0, -1)
    return box.astype(np.int64)


_CUBE = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], float)


def _sphere_corners(centres: np.ndarray, radii: np.ndarray) -> np.ndarray:
    return centres[:, None, :] + _CUBE[None] * radii[:, None, None] * 1.01


def _cylinder_corners(cyls) -> np.ndarray:
    out = []
    for c in cyls:
        a = np.asarray(c.axis, float)
        e1 = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(a, e1)
        frame = np.stack([e1 * c.radius * 1.01, e2 * c.radius * 1.01, a * c.length / 2 * 1.001])
        out.append(np.asarray(c.center, float) + _CUBE @ frame)
    return np.array(out).reshape(-1, 8, 3)


def _cylinder_table(orbit: Orbit, phantom: Phantom, settings: SimulationSettings) -> np.ndarray:
    """Per-cylinder rows for the kernel, with the supersampling to use near its edges.

    A thin cylinder (a wire) is sampled finely across its projected axis and coarsely along it
    (``samples_across_wire`` rays across its diameter, up to 64 per pixel); a thick one ``ss_tube``
    per side. The direction is taken from the batch's middle view (a batch spans a few degrees).
    """
    det = orbit.detector
    # an edge within one pitch of the pixel's central ray may cross the pixel: the footprint of a
    # pixel at the object is smaller than the pitch (magnification > 1)
    margin = 1.0 * max(det.pitch_u, det.pitch_v)
    mid = orbit[len(orbit) // 2]
    src = mid.source_positions()[0]
    rows = []
    for c in phantom.world_cylinders():
        if c.radius * 2 < 5.0:
            ctr = np.asarray(c.center, float)
            dist = float(np.linalg.norm(ctr - src))
            footprint = max(det.pitch_u, det.pitch_v) * dist / float(mid.param("sdd")[0])
            fine = float(np.clip(np.ceil(settings.samples_across_wire * footprint / (2 * c.radius)), 2, 64))
            ends = mid.project(np.stack([ctr - np.asarray(c.axis), ctr + np.asarray(c.axis)]))[0]
            du, dv = np.abs(ends[1] - ends[0])
            ss_u, ss_v = (fine, 2.0) if dv >= du else (2.0, fine)
        else:
            ss_u = ss_v = float(settings.ss_tube)
        rows.append([*c.center, *c.axis, c.radius, c.length / 2, c.mu, ss_u, ss_v, margin])
    return np.array(rows, float).reshape(-1, 12)


def line_integrals(orbit: Orbit, phantom: Phantom, settings: SimulationSettings | None = None) -> np.ndarray:
    """Noise-free, blur-free line integrals (dimensionless), (N, n_v, n_u) float64.

    Parameters
    ----------
    orbit : Orbit
        The (true) orbit to render.
    phantom : Phantom
        The phantom as placed (its BBs and cylinders, mm; attenuation per mm).
    settings : SimulationSettings, optional
        The supersampling (None: the defaults, no noise, line integrals).

    Returns
    -------
    (N, n_v, n_u) ndarray
        float64 line integrals, one image per view.
    """
    settings = settings or SimulationSettings(noise=False, kind="line_integral")
    det = orbit.detector
    src = orbit.source_positions()
    du_ax, dv_ax, _ = orbit.detector_axes()
    pix0 = orbit.pixel_to_world(np.array(0.0), np.array(0.0)).reshape(-1, 3)
    du = du_ax * det.pitch_u
    dv = dv_ax * det.pitch_v
    centres = phantom.world_bbs()
    radii = phantom.bb_diameters / 2
    spheres = np.concatenate([centres, radii[:, None], np.full((len(radii), 1), phantom.bb_mu)], 1)
    boxes = _shadow_boxes(orbit, _sphere_corners(centres, radii))
    cyls = _cylinder_table(orbit, phantom, settings)
    cyl_boxes = _shadow_boxes(orbit, _cylinder_corners(phantom.world_cylinders()))
    out = np.empty((len(orbit), det.n_v, det.n_u))
    _render_views(src, pix0, du, dv, det.n_u, det.n_v, spheres, boxes, cyls, cyl_boxes, int(settings.ss_sphere), out)
    return out


def render_chunks(orbit: Orbit, phantom: Phantom, settings: SimulationSettings, *, chunk: int = 8,
                  progress: Callable[[int], None] | None = None) -> Iterator[tuple[int, np.ndarray]]:
    """Yield ``(first_view, projections)`` chunks, float32 (views, rows, cols), in the settings' kind.

    Parameters
    ----------
    orbit : Orbit
        The (true) orbit to render.
    phantom : Phantom
        The phantom as placed.
    settings : SimulationSettings
        Intensity or line integrals, I0, noise, blur, seed, supersampling.
    chunk : int
        Views per chunk (default 8; the output does not depend on it).
    progress : callable, optional
        ``progress(k)`` after each chunk of ``k`` views.

    Yields
    ------
    first_view : int
        The chunk's first view.
    projections : (k, n_v, n_u) ndarray
        float32, counts or line integrals (``settings.kind``).

    Raises
    ------
    SimulationError
        A negative seed.
    """
    if settings.seed < 0:
        raise SimulationError("the seed must be >= 0")
    with ThreadPoolExecutor(max(1, numba.get_num_threads())) as pool:
        yield from _render_chunks(orbit, phantom, settings, chunk, progress, pool)


def _render_chunks(orbit, phantom, settings, chunk, progress, pool):
    n = len(orbit)
    for start in range(0, n, chunk):
        stop = min(n, start + chunk)
        li = line_integrals(orbit[start:stop], phantom, settings)
        out = np.empty(li.shape, np.float32)

        def respond(k):
            out[k] = _detector_response(li[k], settings, np.random.default_rng([settings.seed, start + k]))

        list(pool.map(respond, range(stop - start)))  # numpy's Poisson sampler releases the GIL
        if progress is not None:
            progress(stop - start)
        yield start, out


def _detector_response(li: np.ndarray, s: SimulationSettings, rng: np.random.Generator) -> np.ndarray:
    if s.blur_sigma_px == 0 and not s.noise and s.kind == "line_integral":
        return li.astype(np.float32)
    expected = s.i0 * np.exp(-li)
    if s.blur_sigma_px > 0:
        expected = ndimage.gaussian_filter(expected, s.blur_sigma_px, mode="nearest")
    counts = rng.poisson(expected).astype(np.float64) if s.noise else expected
    if s.kind == "intensity":
        return counts.astype(np.float32)
    return log_normalise(counts, s.i0).astype(np.float32)  # no photon: half a photon


@dataclass
class SimulateResult(Result):
    """What :func:`simulate_scan` wrote, as ``cbctcal simulate`` prints it (``to_dict()``: its ``--json``).

    Attributes
    ----------
    output : str
        The scan file written.
    views : int
        Projections rendered.
    detector : dict
        ``cols``, ``rows`` and ``pitch_mm`` (u, v) of the panel.
    phantom : str
        The phantom's name.
    bbs : int
        Its BBs.
    bbs_in_field_fraction : float
        The fraction of the (view, BB) projections that fall on the panel.
    kind : str
        ``"intensity"`` or ``"line_integral"``.
    i0 : float
        Bare-beam photons per pixel.
    noise : bool
        Whether Poisson noise was drawn.
    seed : int
        The seed of the noise and the flexmap's jitter.
    flexmap : str
        The true flexmap's name (``"none"``: the nominal orbit).
    flexmap_peak : dict
        Channel -> ``{"max_abs": float, "units": "mm" or "deg"}``: the flexmap's largest deviation.
    value_range : list of float
        The smallest and largest projection value written.
    warnings : list of str
        BBs off the panel (lines for ``cbctcal: warning:``).
    """

    output: str
    views: int
    detector: dict
    phantom: str
    bbs: int
    bbs_in_field_fraction: float
    kind: str
    i0: float
    noise: bool
    seed: int
    flexmap: str
    flexmap_peak: dict
    value_range: list
    warnings: list = field(default_factory=list)


def simulate_scan(
    output,
    phantom: Phantom,
    nominal: Orbit,
    flex: FlexModel | None,
    settings: SimulationSettings,
    *,
    force: bool = False,
    command: str | None = None,
    progress: Callable[[int], None] | None = None,
    chunk: int = 8,
) -> SimulateResult:
    """Render a scan of ``phantom`` on ``nominal`` perturbed by ``flex`` and write it to ``output``.

    The file holds the projections, the nominal orbit (what the machine believes), and under
    ``/truth`` the true orbit, its matrices, the flexmap channel values and every BB's exact
    projected centre. Returns its summary (:class:`SimulateResult`).

    Parameters
    ----------
    output : str or pathlib.Path
        The ``cbctcal-scan`` HDF5 file to write (docs/FORMAT.md).
    phantom : Phantom
        The phantom as placed.
    nominal : Orbit
        The orbit the machine believes.
    flex : FlexModel or None
        The perturbation of ``nominal`` that gives the true orbit (None: none).
    settings : SimulationSettings
        How the projections are rendered.
    force : bool
        Overwrite an existing ``output`` (default False).
    command : str, optional
        The command line, kept as provenance in the file.
    progress : callable, optional
        ``progress(k)`` after each chunk of ``k`` views.
    chunk : int
        Views rendered at a time (default 8; the output does not depend on it).

    Returns
    -------
    SimulateResult
        What ``cbctcal simulate`` prints (its :meth:`~SimulateResult.to_dict` is the ``--json``).

    Raises
    ------
    SimulationError
        As :func:`check_simulation_fits` (with the output's disk) and :func:`render_chunks`.
    FormatError
        ``output`` refused (it exists without ``force``, or cannot be written), as
        :func:`cbctcal.io.atomic_h5`.
    """
    check_simulation_fits(nominal, settings, chunk=chunk, output=output)
    flex = flex or FlexModel(name="none")
    flex_vals = flex.evaluate(nominal.param("gantry"), settings.seed)
    true_orbit = perturb_orbit(nominal, flex, settings.seed)
    bb_uv = true_orbit.project(phantom.world_bbs())
    with atomic_h5(output, SCAN_SCHEMA, force=force, command=command) as f:
        w = ScanWriter(f, nominal, settings.kind, settings.i0 if (settings.kind == "intensity" or settings.noise) else None)
        w.phantom(phantom)
        w.truth(Truth(true_orbit, bb_uv, flex_vals, flex.to_dict()))
        w.simulation({**asdict(settings), "flexmap": flex.name, "n_views": len(nominal)})
        lo, hi = np.inf, -np.inf
        # compress and write chunk k in a thread while chunk k + 1 renders (both release the GIL)
        with ThreadPoolExecutor(1) as pool:
            pending = None
            for start, block in render_chunks(true_orbit, phantom, settings, chunk=chunk, progress=progress):
                if pending is not None:
                    pending.result()
                pending = pool.submit(w.write, start, block)
                lo, hi = min(lo, float(block.min())), max(hi, float(block.max()))
            if pending is not None:
                pending.result()
    det = nominal.detector
    inside = ((bb_uv[..., 0] >= 0) & (bb_uv[..., 0] <= det.n_u - 1) & (bb_uv[..., 1] >= 0) & (bb_uv[..., 1] <= det.n_v - 1))
    warnings = []
    if not inside.any():
        warnings.append("no BB of the phantom projects onto the panel in any view: the scan cannot be calibrated "
                        "(check the phantom's pose, --sid/--sdd and the panel size)")
    elif inside.mean() < 0.5:
        few = int(np.sum(inside.mean(1) < 0.5))
        warnings.append(f"only {100 * inside.mean():.0f} % of the BB projections fall on the panel ({few} of "
                        f"{len(nominal)} views see fewer than half the BBs)")
    return SimulateResult(
        output=str(output),
        views=len(nominal),
        detector={"cols": det.n_u, "rows": det.n_v, "pitch_mm": [det.pitch_u, det.pitch_v]},
        phantom=phantom.name,
        bbs=phantom.n_bbs,
        bbs_in_field_fraction=float(inside.mean()),
        kind=settings.kind,
        i0=settings.i0,
        noise=settings.noise,
        seed=settings.seed,
        flexmap=flex.name,
        flexmap_peak={c: {"max_abs": float(np.max(np.abs(flex_vals[c]))), "units": FLEX_UNITS[c]} for c in FLEX_CHANNELS},
        value_range=[lo, hi],
        warnings=warnings,
    )

"""Image operations and stage 1 (:func:`find_candidates`): line integrals, the background that removes
the tube and the wire, connected components above a threshold (docs/DETECT.md)."""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np

from ..projections import log_normalise
from .model import PhantomModel
from .settings import DetectError, DetectSettings


def to_line_integral(image: np.ndarray, kind: str, i0: float | None) -> np.ndarray:
    """One projection as line integrals (float64). Intensities need ``i0``
    (:func:`cbctcal.projections.log_normalise`: no photon = half a photon).

    Parameters
    ----------
    image : (rows, cols) ndarray
        The projection.
    kind : str
        ``"intensity"`` or ``"line_integral"`` (the scan's kind).
    i0 : float or None
        The unattenuated intensity, in the image's units; needed for intensities.

    Returns
    -------
    (rows, cols) ndarray
        Line integrals (a copy for ``"line_integral"``).

    Raises
    ------
    DetectError
        An unknown ``kind``, or intensities without a positive, finite ``i0``.
    """
    a = np.asarray(image, dtype=np.float64)
    if kind == "intensity":
        if i0 is None or not (i0 > 0 and math.isfinite(i0)):
            raise DetectError("intensity projections need a positive, finite I0")
        return log_normalise(a, i0)
    if kind == "line_integral":
        return a.copy()
    raise DetectError(f"unknown projection kind {kind!r}")


def _line_kernel(length: int, angle: float) -> np.ndarray:
    """A flat line segment of ``length`` px at ``angle`` (rad) from the image's v axis (vertical)."""
    a = (angle + np.pi / 2) % np.pi - np.pi / 2
    if abs(a) < np.radians(0.25):
        return np.ones((length, 1), np.uint8)
    k = np.zeros((length, length), np.uint8)
    h = (length - 1) / 2.0
    du, dv = h * math.sin(a), h * math.cos(a)
    c = int(round(h))
    cv2.line(k, (int(round(c - du)), int(round(c - dv))), (int(round(c + du)), int(round(c + dv))), 1, 1)
    return k


def background(L: np.ndarray, length: int, angle: float | None = 0.0) -> np.ndarray:
    """Grey-level opening of ``L`` by a line segment along the projected phantom axis.

    ``angle`` (rad) is the axis' direction in the image, measured from the v axis. A BB's shadow
    is shorter than the segment and is removed; the tube's walls and the wire, parallel to the
    axis, are kept exactly (they are constant along it), and so are ramps across it. Openings
    along other directions bias the centroid on the tube wall's ramp (0.02 px RMS; docs/DETECT.md),
    so they serve only the first look at a view whose axis is not known yet (``angle=None``: the
    maximum of openings along 12 directions, which keeps a line-like structure at any angle).

    Parameters
    ----------
    L : (rows, cols) ndarray
        Line integrals of one view.
    length : int
        The segment's length, px.
    angle : float or None, optional
        The projected phantom axis' direction, rad from the v axis (default 0: along the columns);
        None when it is not known.

    Returns
    -------
    (rows, cols) ndarray
        The background (float64); ``L`` minus it holds the BBs' shadows.
    """
    return _opening32(L.astype(np.float32), length, angle).astype(np.float64)


def _opening32(L32: np.ndarray, length: int, angle: float | None) -> np.ndarray:
    """:func:`background` of a float32 image, in float32."""
    if angle is not None:
        return cv2.morphologyEx(L32, cv2.MORPH_OPEN, _line_kernel(length, angle), borderType=cv2.BORDER_REPLICATE)
    out = None
    for k in range(12):
        o = cv2.morphologyEx(L32, cv2.MORPH_OPEN, _line_kernel(length, k * np.pi / 12), borderType=cv2.BORDER_REPLICATE)
        out = o if out is None else np.maximum(out, o, out=out)
    return out


@functools.lru_cache(maxsize=64)
def _matched_filter(r: float, box: int) -> tuple[float, int, int, float, float, float]:
    """The detection filter for a shadow of radius ``r`` px: a Gaussian of the shadow's width (on
    ``T``, whose offset in noise is taken off pixel by pixel) and the same minus the mean over a
    ``box`` px square (on ``L``: zero sum, blind to a smooth background; the figures below are
    this kernel's, within 2 and 5 % of the Gaussian's alone).

    The Gaussian's standard deviation matches the second moment of the sphere's chord profile
    ``sqrt(1 - rho^2 / r^2)`` (``0.2 r^2``) plus a pixel's (``1/12``). Returns (sigma, Gaussian
    size, box size, the kernel's L2 norm, its response at the centre of a unit-peak shadow of
    radius ``r`` (4 x 4 subsamples a pixel), and ``lam``, the square root of the determinant of
    the filtered white noise's gradient covariance per unit variance, 1/px^2)."""
    s1 = math.sqrt(0.2 * r * r + 1.0 / 12.0)
    kg = 2 * int(math.ceil(3.0 * s1)) + 1
    b = max(int(box), kg + 2) | 1
    g = cv2.getGaussianKernel(kg, s1, cv2.CV_64F)[:, 0]
    K = np.zeros((b, b))
    o = (b - kg) // 2
    K[o:o + kg, o:o + kg] = np.outer(g, g)
    K -= 1.0 / (b * b)
    n2 = float((K * K).sum())
    ss = 4
    y = (np.arange(b * ss) + 0.5) / ss - 0.5 - (b - 1) / 2.0
    S = np.sqrt(np.clip(1.0 - (y[:, None] ** 2 + y[None, :] ** 2) / (r * r), 0.0, None)).reshape(b, ss, b, ss).mean((1, 3))
    gy, gx = np.gradient(np.pad(K, 1))
    lam = math.sqrt(float((gx * gx).sum()) * float((gy * gy).sum())) / n2
    return s1, kg, b, math.sqrt(n2), float((K * S).sum()), lam


def false_peak_threshold(n_pixels: float, lam: float, expected: float) -> float:
    """The significance ``u`` (standard deviations) above which a smooth Gaussian noise field has
    ``expected`` peaks: the expected Euler characteristic of the excursion set,
    ``n lam (2 pi)^-3/2 u exp(-u^2/2)`` (Adler; exact in the limit of high ``u``, where every
    excursion is one blob).

    Parameters
    ----------
    n_pixels : float
        The field's area, px.
    lam : float
        The square root of the determinant of its gradient's covariance per unit variance, 1/px^2
        (:func:`_matched_filter`; ``1 / (2 s^2)`` for white noise smoothed by a Gaussian of ``s`` px).
    expected : float
        How many peaks noise alone may give.

    Returns
    -------
    float
        ``u``, at least 3 (at most 12).
    """
    a = n_pixels * lam / (2.0 * math.pi) ** 1.5

    def count(u):
        return a * u * math.exp(-0.5 * u * u)

    lo, hi = 3.0, 12.0
    if count(lo) <= expected:
        return lo
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if count(mid) > expected else (lo, mid)
    return hi


@dataclass
class Candidates:
    """Blobs of one view: centroids (K, 2) px, integrals, areas; oversized ones (clutter) apart.

    The noise figures: ``noise`` is the measured pixel noise of ``L`` on a zero background (its
    standard deviation is ``noise * exp(B / 2)`` on a background ``B``: Poisson's shape; ``1 /
    sqrt(I0)`` for an ideal panel, ``noise_poisson`` when I0 was given); ``noise_median`` the pixel
    noise on the frame's median background; ``snr`` the matched filter's expected significance of
    a BB of central line integral ``peak`` (``mu d``) there; ``z_threshold`` the significance a
    candidate needs (:func:`false_peak_threshold`)."""

    uv: np.ndarray
    integral: np.ndarray
    area: np.ndarray
    clutter: np.ndarray
    T: np.ndarray  # background-free line integrals
    axis_angle: float | None
    length: int = 0  # the opening's segment, px
    noise: float = float("nan")
    noise_median: float = float("nan")
    noise_poisson: float = float("nan")
    snr: float = float("nan")
    z_threshold: float = float("nan")
    peak: float = float("nan")


def _components(T: np.ndarray, idx: np.ndarray, score: np.ndarray, min_area: int, max_area: float):
    """Connected components (8-connected) of the pixels ``idx`` (flat indices into ``T``):
    ``T``-weighted centroids, integrals of ``T``, areas, the flat index of each one's highest
    ``score`` (one value per pixel of ``idx``), and the centroids of oversized ones (clutter) apart."""
    e2, e1 = np.zeros((0, 2)), np.zeros(0)
    if len(idx) == 0:
        return e2, e1, e1, np.zeros(0, int), e2
    mask = np.zeros(T.shape, np.uint8)
    mask.ravel()[idx] = 1
    _, lab = cv2.connectedComponents(mask, connectivity=8)
    n_u = T.shape[1]
    lb = lab.ravel()[idx]
    order = np.lexsort((score, lb))  # by component, then by score
    idx, lb = idx[order], lb[order]
    first = np.r_[0, np.flatnonzero(np.diff(lb)) + 1]
    end = np.r_[first[1:], len(idx)]
    uu, vv = idx % n_u, idx // n_u
    w = T.ravel()[idx]
    s = np.add.reduceat(w, first)
    su, sv = np.add.reduceat(w * uu, first), np.add.reduceat(w * vv, first)
    area = end - first
    side = np.maximum(np.maximum.reduceat(uu, first) - np.minimum.reduceat(uu, first),
                      np.maximum.reduceat(vv, first) - np.minimum.reduceat(vv, first)) + 1
    top = idx[end - 1]
    keep = (area >= min_area) & (s > 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        c = np.stack([su / s, sv / s], 1)
    big = keep & ((area > max_area) | (side > 2.5 * math.sqrt(max_area)))
    ok = keep & ~big
    return c[ok], s[ok], area[ok].astype(float), top[ok], c[big].reshape(-1, 2)


def _noise_scale(B: np.ndarray) -> np.ndarray:
    """How Poisson noise in line integrals grows with the background ``B``: its standard deviation
    is ``c * exp(B / 2)`` (fewer photons arrive), clipped to stay finite."""
    return np.exp(0.5 * np.clip(B, -60.0, 60.0))


def _quantiles(x: np.ndarray, qs) -> np.ndarray:
    x = x[np.isfinite(x)].ravel()
    if x.size < 16:
        return np.full(len(qs), np.nan)
    k = [min(x.size - 1, int(q * x.size)) for q in qs]
    return np.partition(x, k)[k]


def _robust_sigma(x: np.ndarray) -> float:
    """Standard deviation from the interquartile range (robust to the BBs and the clutter)."""
    q = _quantiles(x, (0.25, 0.75))
    return float(q[1] - q[0]) / 1.3490


def _line_offsets(G: np.ndarray, B: np.ndarray, at: np.ndarray, r_in: float, r_out: float,
                  n_dir: int = 12) -> np.ndarray:
    """At the flat pixel indices ``at``, the largest over ``n_dir`` directions of the mean of
    ``W = G / exp(B / 2)`` along the line through the pixel, from ``r_in`` to ``r_out`` px either
    side (the pixel's own neighbourhood, its BB's shadow, left out): the level of ``W`` along
    whichever direction a ridge of the background runs."""
    n_v, n_u = G.shape
    t = np.arange(math.ceil(r_in), math.floor(r_out) + 1, dtype=float)
    if t.size == 0 or len(at) == 0:  # no room beyond the shadow: nothing to say
        return np.full(len(at), -np.inf)
    t = np.r_[-t[::-1], t]
    a = np.arange(n_dir) * np.pi / n_dir
    du, dv = np.sin(a)[:, None] * t[None], np.cos(a)[:, None] * t[None]  # (n_dir, taps)
    u0, v0 = (at % n_u).astype(float), (at // n_u).astype(float)
    uu = np.clip(np.rint(u0[:, None, None] + du[None]), 0, n_u - 1).astype(np.intp)
    vv = np.clip(np.rint(v0[:, None, None] + dv[None]), 0, n_v - 1).astype(np.intp)
    w = G[vv, uu] / _noise_scale(B[vv, uu])
    return w.mean(2).max(1)


def find_candidates(L: np.ndarray, model: PhantomModel, radii: np.ndarray, settings: DetectSettings,
                    axis_angle: float | None, *, i0: float | None = None) -> Candidates:
    """Stage 1: background removal and blobs. ``radii``: expected shadow radii (px) of the BBs.

    ``T = L - background`` (:func:`background`). Blobs are found with a filter matched to the
    BB's predicted shadow (:func:`_matched_filter`) and the noise measured locally: a pixel is a
    candidate where the filtered ``T`` reaches ``threshold_fraction`` of an expected BB's response
    and where both the filtered ``T`` and the filtered ``L`` stand ``u`` standard deviations above
    their noise, ``u`` set so that noise alone gives ``false_candidates`` blobs a view
    (:func:`false_peak_threshold`). The filtered ``L`` is linear, so its noise is Gaussian and the
    count holds; it does not see past the tube's walls and the wire, the filtered ``T`` does.
    The noise of ``L`` is Poisson's, ``var = c^2 exp(B)`` on the background ``B`` (the photons
    that arrive there), with ``c`` measured robustly over the frame (``1 / sqrt(I0)`` for an ideal
    panel; a panel's gain and blur are measured with it). Where the pixel noise is well below the
    threshold (I0 >~ 1e3 on the default panel) the blob's extent is that of ``T`` itself, as the
    shadow is (nearby shadows stay apart). Centroids and integrals are of ``T`` over each blob; the
    sub-pixel centres are measured later, from ``T`` (docs/DETECT.md, "Candidates").

    Parameters
    ----------
    L : (rows, cols) ndarray
        Line integrals of one view.
    model : PhantomModel
        The phantom (its BB attenuation and diameters set the expected peak ``mu * d``).
    radii : (M,) ndarray
        Expected shadow radii of the BBs, px.
    settings : DetectSettings
        Its ``background_length``, ``threshold_fraction``, ``false_candidates`` and
        ``magnification_range``.
    axis_angle : float or None
        The projected phantom axis' direction, rad from the v axis; None when not known yet (the
        opening of :func:`background` along 12 directions, sizes widened by the magnification range).
    i0 : float, optional
        Unattenuated photons per pixel, when known: only for :attr:`Candidates.noise_poisson`,
        the noise Poisson expects (the noise is always measured).

    Returns
    -------
    Candidates
        The blobs' centroids (px), integrals and areas, the oversized ones apart, the
        background-free line integrals ``T`` and the noise figures.
    """
    s = settings
    rmax = float(radii.max()) * (s.magnification_range[1] if axis_angle is None else 1.0)
    length = max(5, int(math.ceil(s.background_length * 2 * rmax)) | 1)
    dmin = float(np.min(model.diameters))
    small = np.isclose(model.diameters, dmin) if len(model.diameters) == len(radii) else np.ones(len(radii), bool)
    r0 = max(0.5, float(np.median(radii[small])))
    s1, kg, box, norm, resp, lam = _matched_filter(round(r0, 2), length)
    rep = cv2.BORDER_REPLICATE
    L32 = L.astype(np.float32)
    GL = cv2.GaussianBlur(L32, (kg, kg), s1, borderType=rep)
    if axis_angle is None:
        # the first look: the 12 openings of L are each biased by its noise, by more on the tube
        # wall's ridge (one direction alone follows it) than where the largest of 12 wins; those
        # of the filtered L much less (the rest: below, _line_offsets)
        B32 = _opening32(GL, length, None)
        G = GL - B32
        T32 = L32 - B32
    else:
        B32 = _opening32(L32, length, axis_angle)
        T32 = L32 - B32
        G = cv2.GaussianBlur(T32, (kg, kg), s1, borderType=rep)
    T = L - B32.astype(np.float64)
    BL = cv2.blur(L32, (box, box), borderType=rep)  # GL - BL: linear, its noise Gaussian; walls and wire in it
    # the statistics, from every step-th pixel: the noise under the null hypothesis (no BB here) is
    # Poisson's on the background's photons, standard deviation c exp(B / 2)
    step = max(1, int(round(math.sqrt(L.size / 16000.0))))
    es = _noise_scale(B32[::step, ::step])
    Ws = G[::step, ::step] / es
    # T = L - opening >= 0: in noise its mean is a multiple of the local noise, taken off pixel by
    # pixel (a box mean would leave part of it on a ridge narrower than the box, whose noise is
    # higher than its surround's: the tube wall's)
    q = _quantiles(Ws, (0.25, 0.5, 0.75))
    off = float(q[1]) if math.isfinite(q[1]) else 0.0
    c = float(q[2] - q[0]) / 1.349 / norm
    cl = _robust_sigma((GL[::step, ::step] - BL[::step, ::step]) / es) / norm
    c, cl = (x if math.isfinite(x) else 0.0 for x in (c, cl))
    z_thr = false_peak_threshold(L.size, lam, s.false_candidates)
    peak = model.phantom.bb_mu * dmin
    e_lo, e_med, e_hi = _quantiles(es, (0.1, 0.5, 0.9))
    # the blob's extent: that of T itself where its pixel noise is well below the threshold (the
    # shadow as it is, nearby shadows kept apart), else that of the filtered T
    if c * e_hi <= s.threshold_fraction * peak / 3.0:
        idx = np.flatnonzero(T32 > s.threshold_fraction * peak)
        ei = _noise_scale(B32.ravel()[idx])
        Fi = G.ravel()[idx] / ei - off
    else:
        e = _noise_scale(B32)
        Ff = G / e - off
        idx = np.flatnonzero(Ff * e > s.threshold_fraction * peak * resp)
        ei, Fi = e.ravel()[idx], Ff.ravel()[idx]
    sig = (Fi > z_thr * c * norm) & (GL.ravel()[idx] - BL.ravel()[idx] > (z_thr * cl * norm) * ei)
    idx, Fi = idx[sig], Fi[sig]
    lo = s.magnification_range[0] if axis_angle is None else 1.0
    area1 = math.pi * (float(np.median(radii)) * lo) ** 2
    area_m = math.pi * rmax ** 2
    C, ints, areas, top, big = _components(T, idx, Fi, max(1, int(0.15 * area1)), 3.0 * area_m)
    if axis_angle is None and len(top):
        # the first look's offset along a ridge of the background, where one is, at each blob's peak
        o = _line_offsets(G, B32, top, r0 + 1.5, 0.5 * length)
        w_top = G.ravel()[top] / _noise_scale(B32.ravel()[top])
        keep = w_top - np.maximum(o, off) > z_thr * c * norm
        C, ints, areas = C[keep], ints[keep], areas[keep]
    cn = max(c, cl)  # the pixel noise (the filtered T's is a little less: the opening takes some)
    snr = peak * resp / (cn * norm * e_med) if cn > 0 else float("inf")
    return Candidates(C, ints, areas, big, T, axis_angle, length, noise=cn, noise_median=cn * e_med,
                      noise_poisson=1.0 / math.sqrt(i0) if i0 else float("nan"), snr=snr, z_threshold=z_thr,
                      peak=peak)


def noise_report(frames, views, model: PhantomModel, settings: DetectSettings, kind: str,
                 i0: float | None) -> dict | None:
    """Why a scan yields no BBs, from a few of its frames: the first look (:func:`find_candidates`
    without an axis) on each, its noise against the BB's expected contrast.

    Parameters
    ----------
    frames : iterable of (rows, cols) ndarray
        Raw projections (as the scan stores them).
    views : iterable of Orbit
        Each frame's nominal geometry (one view each; the phantom file's pose gives the BBs' shadow
        sizes).
    model : PhantomModel
        The phantom.
    settings : DetectSettings
        The thresholds.
    kind, i0 :
        The scan's projection kind and I0 (:func:`to_line_integral`).

    Returns
    -------
    dict or None
        None when no frame could be looked at (none finite, or all blank); else the medians over
        the frames of ``peak`` (the BB's central line integral ``mu d``), ``noise`` (the pixel
        noise of ``L`` on the frames' median background), ``noise_poisson`` (Poisson's at ``i0``
        there, NaN without ``i0``), ``snr`` (a BB's expected matched-filter significance there),
        ``needs`` (the significance a candidate needs), ``candidates`` (significant blobs a frame),
        ``integral_ratio`` (the blobs' median integral over a BB's expected one, NaN without
        blobs), ``frames`` (how many were looked at) and ``cause``: ``"too noisy"``, ``"no
        contrast"`` (nothing stands out of the noise although a BB would), ``"wrong size"``
        (blobs, but of another integral than the phantom's BBs give) or ``"no pattern"``.
    """
    from .matrices import shadow_integral, shadow_radii

    rows = []
    for img, view in zip(frames, views):
        if not np.all(np.isfinite(img)) or np.ptp(img) == 0:
            continue
        L = to_line_integral(img, kind, i0)
        radii = shadow_radii(view, model.world, model.diameters)
        c = find_candidates(L, model, radii, settings, None, i0=i0)
        r0 = float(np.median(radii[np.isclose(model.diameters, np.min(model.diameters))]))
        expected = float(shadow_integral(model.phantom.bb_mu, float(np.min(model.diameters)), r0))
        pois = c.noise_poisson * c.noise_median / c.noise if c.noise > 0 else float("nan")  # on the same background
        rows.append((c.peak, c.noise_median, pois, c.snr, c.z_threshold, len(c.uv),
                     float(np.median(c.integral)) / expected if len(c.integral) else float("nan")))
    if not rows:
        return None
    a = np.array(rows, float)
    med = [float(np.nanmedian(a[:, k])) if np.isfinite(a[:, k]).any() else float("nan") for k in range(a.shape[1])]
    out = dict(zip(("peak", "noise", "noise_poisson", "snr", "needs", "candidates", "integral_ratio"), med))
    out["frames"] = len(rows)
    ratio = out["integral_ratio"]
    if not out["snr"] >= out["needs"]:
        out["cause"] = "too noisy"
    elif out["candidates"] < 4:
        out["cause"] = "no contrast"
    elif not 0.4 <= ratio <= 2.5:
        out["cause"] = "wrong size"
    else:
        out["cause"] = "no pattern"
    return out


def describe_noise(rep: dict, phantom_name: str, aligned: int = 0, views: int = 0,
                   rejections: dict | None = None) -> str:
    """One clause for an error message: the BB's expected contrast, the measured noise, the cause.

    Parameters
    ----------
    rep : dict
        :func:`noise_report`'s result.
    phantom_name : str
        The phantom's name, for the message.
    aligned, views : int, optional
        How many of the scan's views aligned on the phantom's pattern (their BBs then failed the
        centre checks), of how many.
    rejections : dict, optional
        The BBs' rejection reasons and counts (``BBDetections.notes["rejections"]``).

    Returns
    -------
    str
        The clause, without the file's name.
    """
    pois = (f"; Poisson at this I0 expects {rep['noise_poisson']:.3g}" if math.isfinite(rep["noise_poisson"]) else "")
    head = (f"the BB's expected peak line integral {rep['peak']:.2f} (mu d) against a measured noise of "
            f"{rep['noise']:.3g} per pixel{pois} (matched-filter SNR {rep['snr']:.1f}, needs {rep['needs']:.1f}; "
            f"median of {rep['frames']} frames)")
    cause = rep["cause"]
    if cause == "too noisy":
        return f"{head}: too noisy (dose too low?)"
    if aligned:
        top = max((rejections or {}).items(), key=lambda kv: kv[1], default=None)
        most = f" (most often: {top[0]!r}, {top[1]} times)" if top else ""
        return (f"{head}; the phantom's pattern aligned in {aligned} of {views} views, but too few of its BBs passed "
                f"the centre checks{most}")
    if cause == "no contrast":
        return (f"{head}: no contrast (a BB would stand out, nothing does: {rep['candidates']:.0f} blobs a frame; "
                f"no BBs in the beam, or not phantom '{phantom_name}'?)")
    if cause == "wrong size":
        return (f"{head}: wrong size (the {rep['candidates']:.0f} blobs a frame hold {rep['integral_ratio']:.2g} x "
                f"the integral of a BB of phantom '{phantom_name}' in this geometry: another BB size, material or "
                "magnification?)")
    return (f"{head}; {rep['candidates']:.0f} blobs a frame of about a BB's integral, but they do not form the "
            f"pattern of phantom '{phantom_name}'")

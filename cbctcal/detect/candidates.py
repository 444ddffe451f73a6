"""Image operations and stage 1 (:func:`find_candidates`): line integrals, the background that removes
the tube and the wire, connected components above a threshold (docs/DETECT.md)."""

from __future__ import annotations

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
    L32 = L.astype(np.float32)
    if angle is not None:
        return cv2.morphologyEx(L32, cv2.MORPH_OPEN, _line_kernel(length, angle),
                                borderType=cv2.BORDER_REPLICATE).astype(np.float64)
    out = None
    for k in range(12):
        o = cv2.morphologyEx(L32, cv2.MORPH_OPEN, _line_kernel(length, k * np.pi / 12), borderType=cv2.BORDER_REPLICATE)
        out = o if out is None else np.maximum(out, o)
    return out.astype(np.float64)


def _noise_sigma(L: np.ndarray) -> float:
    d = np.diff(L[::2], axis=1)
    return float(1.4826 * np.median(np.abs(d - np.median(d))) / math.sqrt(2))


@dataclass
class Candidates:
    """Blobs of one view: centroids (K, 2) px, integrals, areas; oversized ones (clutter) apart."""

    uv: np.ndarray
    integral: np.ndarray
    area: np.ndarray
    clutter: np.ndarray
    T: np.ndarray  # background-free line integrals
    axis_angle: float | None
    length: int = 0  # the opening's segment, px


def _components(T: np.ndarray, thr: float, min_area: int, max_area: float):
    mask = (T > thr).astype(np.uint8)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    cents, ints, areas, big = [], [], [], []
    for i in range(1, n):
        x, y, w, h, area = stats[i]
        if area < min_area:
            continue
        sub = T[y:y + h, x:x + w] * (lab[y:y + h, x:x + w] == i)
        s = sub.sum()
        if s <= 0:
            continue
        vv, uu = np.mgrid[y:y + h, x:x + w]
        c = ((sub * uu).sum() / s, (sub * vv).sum() / s)
        if area > max_area or max(w, h) > 2.5 * math.sqrt(max_area):
            big.append(c)
            continue
        cents.append(c)
        ints.append(s)
        areas.append(area)
    return np.array(cents, float).reshape(-1, 2), np.array(ints), np.array(areas), np.array(big).reshape(-1, 2)


def find_candidates(L: np.ndarray, model: PhantomModel, radii: np.ndarray, settings: DetectSettings,
                    axis_angle: float | None) -> Candidates:
    """Stage 1: background removal and blobs. ``radii``: expected shadow radii (px) of the BBs.

    Parameters
    ----------
    L : (rows, cols) ndarray
        Line integrals of one view.
    model : PhantomModel
        The phantom (its BB attenuation and diameters set the expected peak ``mu * d``).
    radii : (M,) ndarray
        Expected shadow radii of the BBs, px.
    settings : DetectSettings
        Its ``background_length``, ``threshold_fraction``, ``threshold_sigma`` and
        ``magnification_range``.
    axis_angle : float or None
        The projected phantom axis' direction, rad from the v axis; None when not known yet (the
        opening of :func:`background` along 12 directions, sizes widened by the magnification range).

    Returns
    -------
    Candidates
        The blobs' centroids (px), integrals and areas, the oversized ones apart, and the
        background-free line integrals ``T``.
    """
    s = settings
    rmax = float(radii.max()) * (s.magnification_range[1] if axis_angle is None else 1.0)
    length = max(5, int(math.ceil(s.background_length * 2 * rmax)) | 1)
    T = L - background(L, length, axis_angle)
    sigma_n = _noise_sigma(L)
    peak = model.phantom.bb_mu * float(np.min(model.diameters))
    thr = max(s.threshold_fraction * peak, s.threshold_sigma * sigma_n)
    lo = s.magnification_range[0] if axis_angle is None else 1.0
    area1 = math.pi * (float(np.median(radii)) * lo) ** 2
    area_m = math.pi * rmax ** 2
    C, ints, areas, big = _components(T, thr, max(1, int(0.15 * area1)), 3.0 * area_m)
    return Candidates(C, ints, areas, big, T, axis_angle, length)

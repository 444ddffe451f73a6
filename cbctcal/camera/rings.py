"""A phantom layout's ring structure: its rings 0 and 1, the BB pairs opposite in a ring and across
the rings at one azimuth, and whether the layout is a two-ring one (Cho's closed form applies, and
the view rule counts BBs per ring).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


class ChoFailure(Exception):
    """The closed form is undefined for this view (too few BBs for a step, or degenerate), or the
    phantom has no two rings of >= 5 BBs (:func:`ring_structure`)."""


@dataclass
class RingStructure:
    """Index pairs derived from the phantom's BB positions (generic, not tied to 12 per ring)."""

    rings: list[np.ndarray]             # BB indices of ring 0 and ring 1
    opposite: list[list[tuple[int, int]]]  # per ring: (a, b) with azimuth(b) = azimuth(a) + 180
    across: list[tuple[int, int]]       # (ring-0 BB, ring-1 BB) at the same azimuth
    axis_world: np.ndarray              # unit phantom axis (ring 0 -> ring 1), calibration frame


def ring_structure(points: np.ndarray, labels: np.ndarray) -> RingStructure:
    """The two rings' BBs and the index pairs the closed form uses (opposite BBs in a ring,
    same-azimuth BBs across the rings), from the phantom's BB positions.

    Parameters
    ----------
    points : (M, 3) ndarray
        BB centres, mm (the calibration frame).
    labels : (M, 2) ndarray
        (ring, index) per BB; rings 0 and 1 are used.

    Returns
    -------
    RingStructure
        The rings, their opposite pairs, the pairs across and the phantom axis.

    Raises
    ------
    ChoFailure
        A ring of fewer than 5 BBs.
    """
    rings = [np.flatnonzero(labels[:, 0] == r) for r in (0, 1)]
    if min(len(r) for r in rings) < 5:
        raise ChoFailure("the phantom needs two rings of >= 5 BBs")
    c = [points[r].mean(0) for r in rings]
    axis = c[1] - c[0]
    axis /= np.linalg.norm(axis)
    # in-plane reference for azimuths
    e1 = points[rings[0][0]] - c[0]
    e1 -= axis * (e1 @ axis)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    az = {}
    for ri, r in enumerate(rings):
        for b in r:
            d = points[b] - c[ri]
            az[b] = np.arctan2(d @ e2, d @ e1)
    tol = 0.02  # rad (1 mm at 50 mm): pairs survive a measured phantom whose BBs are a little off

    def same(a, b):
        return abs((a - b + np.pi) % (2 * np.pi) - np.pi) < tol

    opposite = [[(a, b) for a in r for b in r if a < b and same(az[a] + np.pi, az[b])] for r in rings]
    across = [(a, b) for a in rings[0] for b in rings[1] if same(az[a], az[b])]
    return RingStructure(rings, opposite, across, axis)


def two_ring_layout(points: np.ndarray, labels: np.ndarray) -> bool:
    """Whether Cho's closed form applies to the phantom: rings 0 and 1 of >= 5 BBs each, each ring
    (nearly) planar, and at least two BBs of ring 0 at the azimuth of one of ring 1 (step 5 needs
    two such lines). A measured phantom whose BBs are a little off still qualifies.

    Parameters
    ----------
    points : (M, 3) array_like
        BB centres, mm.
    labels : (M, 2) array_like
        (ring, index) per BB.

    Returns
    -------
    bool
        Whether :func:`cbctcal.calib.cho.cho_fit` can be used.
    """
    points, labels = np.asarray(points, float), np.asarray(labels)
    try:
        rs = ring_structure(points, labels)
    except (ChoFailure, FloatingPointError, ZeroDivisionError):
        return False
    for r in rs.rings:
        sv = np.linalg.svd(points[r] - points[r].mean(0), compute_uv=False)
        if not (sv[0] > 0 and sv[2] < 0.1 * sv[1]):
            return False
    return len(rs.across) >= 2

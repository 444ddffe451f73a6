"""How many BBs, and where, a view needs to be calibrated: the one home of that rule (detect and
calibrate), the off-one-plane test behind it, and :class:`CalibrationError`, raised for input that
cannot be calibrated.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import CbctcalError
from .rings import two_ring_layout


class CalibrationError(CbctcalError, ValueError):
    """Input that cannot be calibrated (no usable view, malformed arrays)."""


#: A general (not two-ring) layout's default BBs per view; see :func:`view_rule`.
MIN_TOTAL_GENERAL = 7
#: The DLT start's minimum (11 unknowns, 2 equations per BB); no rule may ask for fewer.
MIN_TOTAL_FLOOR = 6
#: Found BBs are "off one plane" when the smallest principal extent of their positions is at least
#: this fraction of the largest (the DLT and the 9 parameters are undetermined for a plane).
MIN_THICKNESS = 0.05
#: The edge-on alternative of a two-ring view rule (:func:`view_rule`): one ring with this many
#: BBs ...
EDGE_ON_FULL = 10
#: ... and every other ring with at least this many (an edge-on ring's two ends).
EDGE_ON_MIN = 2


def off_one_plane(points: np.ndarray) -> bool:
    """Whether at least :data:`MIN_TOTAL_FLOOR` points are off one plane (and off one line): their
    smallest principal extent is at least :data:`MIN_THICKNESS` of the largest, so a DLT through
    them is determined (:meth:`ViewRule.usable` asks the same of a view's found BBs).

    Parameters
    ----------
    points : array_like, (K, 3)
        Positions, mm (any units: the test is a ratio).

    Returns
    -------
    bool
        At least :data:`MIN_TOTAL_FLOOR` points whose smallest singular value about their mean is
        at least :data:`MIN_THICKNESS` of the largest.
    """
    x = np.asarray(points, float)
    if len(x) < MIN_TOTAL_FLOOR:
        return False
    sv = np.linalg.svd(x - x.mean(0), compute_uv=False)
    return bool(sv[2] >= MIN_THICKNESS * sv[0])


@dataclass(frozen=True)
class ViewRule:
    """How many BBs a view needs to be calibrated: the one home of that rule (detect and calibrate).

    min_total : BBs found in the view, every labelled BB counted (markers included).
    min_per_ring : BBs found in each ring of ``rings`` (0 when the layout has no rings).
    rings : ring ids that must each hold ``min_per_ring`` (``()`` for a general layout).
    points : (M, 3) BB positions, mm, or None; when given, a view's found BBs must also be off
        one plane (smallest principal extent >= :data:`MIN_THICKNESS` of the largest).
    edge_full, edge_min : the edge-on alternative (0: none): a view whose ring falls short of
        ``min_per_ring`` is still usable when another ring holds ``edge_full`` BBs and every ring at
        least ``edge_min`` (a ring seen edge-on merges its near and far BBs and keeps only its ends;
        the open ring's homography and the other ring's BBs off its plane fix the view).
    """

    min_total: int
    min_per_ring: int
    rings: tuple[int, ...]
    points: np.ndarray | None = field(default=None, repr=False, compare=False)
    edge_full: int = 0
    edge_min: int = 0

    def _rings_ok(self, per_ring: np.ndarray) -> np.ndarray:
        """(N,) whether each view's ring counts meet the rule (or its edge-on alternative)."""
        ok = np.all(per_ring >= self.min_per_ring, 1)
        if self.edge_full and per_ring.shape[1]:
            ok |= (per_ring.max(1) >= self.edge_full) & np.all(per_ring >= self.edge_min, 1)
        return ok

    def _ok(self, f: np.ndarray, total: np.ndarray, per_ring: np.ndarray) -> np.ndarray:
        """(N,) the rule on :meth:`_counts`' results: enough BBs, in the rings, off one plane."""
        return (total >= self.min_total) & self._rings_ok(per_ring) & self._thick(f)

    def edge_on(self, found_row: np.ndarray, labels: np.ndarray) -> bool:
        """Whether a usable view is usable by the edge-on alternative only (a ring short of
        ``min_per_ring``).

        Parameters
        ----------
        found_row : ndarray, (M,) bool
            The BBs found in the view.
        labels : ndarray, (M, 2)
            (ring, index) of each BB.

        Returns
        -------
        bool
        """
        f, total, per_ring = self._counts(found_row, labels)
        return bool(self._ok(f, total, per_ring)[0] and np.any(per_ring[0] < self.min_per_ring))

    def _counts(self, found: np.ndarray, labels: np.ndarray):
        f = np.atleast_2d(np.asarray(found, bool))
        lab = np.asarray(labels)
        if f.shape[-1] != lab.shape[0]:
            raise CalibrationError(f"found has {f.shape[-1]} BBs but the labels {lab.shape[0]}")
        per_ring = np.stack([f[:, lab[:, 0] == r].sum(1) for r in self.rings], 1) if self.rings else \
            np.zeros((f.shape[0], 0), int)
        return f, f.sum(1), per_ring

    def _thick(self, f: np.ndarray) -> np.ndarray:
        """(N,) whether each row's found BBs are off one plane (True where no points are known)."""
        if self.points is None:
            return np.ones(f.shape[0], bool)
        x = np.asarray(self.points, float)
        w = f.astype(float)
        n = np.maximum(w.sum(1), 1.0)
        mean = w @ x / n[:, None]
        d = x[None] - mean[:, None]
        cov = np.einsum("nm,nmi,nmj->nij", w, d, d) / n[:, None, None]
        ev = np.linalg.eigvalsh(cov)  # ascending
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.sqrt(np.maximum(ev[:, 0], 0) / ev[:, 2]) >= MIN_THICKNESS

    def usable(self, found: np.ndarray, labels: np.ndarray) -> np.ndarray:
        """found : (N, M) or (M,) bool, the BBs found in each view. Returns (N,) or scalar bool.

        Parameters
        ----------
        found : ndarray, (N, M) or (M,) bool
            The BBs found in each view (or in one view).
        labels : ndarray, (M, 2)
            (ring, index) of each BB; ring -1 = marker.

        Returns
        -------
        ndarray (N,) of bool, or bool
            Whether each view (the one view) meets the rule.

        Raises
        ------
        CalibrationError
            ``found`` and ``labels`` disagree on the number of BBs.
        """
        ok = self._ok(*self._counts(found, labels))
        return ok if np.ndim(found) == 2 else bool(ok[0])

    def why_not(self, found_row: np.ndarray, labels: np.ndarray) -> str:
        """"" when the view is usable, else one readable reason.

        Parameters
        ----------
        found_row : ndarray, (M,) bool
            The BBs found in the view.
        labels : ndarray, (M, 2)
            (ring, index) of each BB.

        Returns
        -------
        str
            ``""``, or e.g. "too few BBs (5 found, need 9; per ring [3, 2], need 4)".
        """
        f, total, per_ring = self._counts(found_row, labels)
        t, pr = int(total[0]), [int(c) for c in per_ring[0]]
        if t < self.min_total or not self._rings_ok(per_ring)[0]:
            ring = f"; per ring {pr}, need {self.min_per_ring}" if self.rings else ""
            if self.rings and self.edge_full and not self._rings_ok(per_ring)[0]:
                ring += f" (or {self.edge_full} in one and {self.edge_min} in the other)"
            return f"too few BBs ({t} found, need {self.min_total}{ring})"
        if not self._thick(f)[0]:
            return (f"the {t} BBs found lie (nearly) in one plane; a view's 9 parameters need BBs off it "
                    f"(smallest extent >= {MIN_THICKNESS:g} of the largest)")
        return ""

    def describe(self) -> str:
        """The rule in words, e.g. ">= 4 BBs in each of rings (0, 1) and >= 9 in all".

        Returns
        -------
        str
            The rule, for messages.
        """
        ring = f">= {self.min_per_ring} BBs in each of rings {self.rings} and " if self.rings else ""
        if self.rings and self.edge_full:
            ring = (f">= {self.min_per_ring} BBs in each of rings {self.rings} (or, a ring edge-on, >= {self.edge_full} "
                    f"in one and >= {self.edge_min} in every other) and ")
        plane = ", not all in one plane" if self.points is not None else ""
        return f"{ring}>= {self.min_total} BBs in all (markers included){plane}"


def view_rule(labels, points, *, min_total: int | None = None, min_per_ring: int | None = None) -> ViewRule:
    """The BBs a view needs, from the phantom's layout (labels (M, 2), points (M, 3) mm).

    * Two-ring (Cho's closed form applies, :func:`cbctcal.camera.rings.two_ring_layout`): >= 4 in
      each of rings 0 and 1 and >= 9 in all. Cho needs 5 per ring for its conics; a view with 4
      starts from the DLT instead (flagged as a fallback). A ring seen edge-on (the phantom's tilt
      cancels the cone angle: its near and far BBs merge, its two ends stay apart) leaves a view
      with one ring whole: >= :data:`EDGE_ON_FULL` in one ring and >= :data:`EDGE_ON_MIN` in the
      other also passes (the open ring's 12 coplanar BBs fix a homography, 8 of the DLT's 11
      unknowns; the other ring's BBs, off that plane, the other 3 with redundancy; the thickness
      test still applies). Overriding ``min_per_ring`` drops this alternative.
    * Any other layout (a ``bb-list`` helix or scattered BBs): >= 7 BBs off one plane, no ring
      counted. The start is a normalised DLT: 11 unknowns, 2 equations per BB, so 6 non-coplanar
      BBs determine it and leave 1 redundant equation; 7 leave 3 for the DLT and 2 * 7 - 9 = 5
      residual degrees of freedom for the 9-parameter refine, enough for its chi-square and the
      robust loss to see a wrong BB. The 9-BB helix (8 + marker) passes with 2 BBs merged or lost.

    ``min_total`` / ``min_per_ring`` override the defaults; ``min_total`` below 6 (the DLT's
    minimum) is refused.

    Parameters
    ----------
    labels : array_like, (M, 2)
        (ring, index) of each BB; ring -1 = marker.
    points : array_like, (M, 3)
        BB positions, mm.
    min_total : int, optional
        BBs per view in all (default: 9 for two rings, :data:`MIN_TOTAL_GENERAL` otherwise).
    min_per_ring : int, optional
        BBs per ring (default: 4 for two rings; no ring is counted for another layout).

    Returns
    -------
    ViewRule
        The rule, holding a read-only copy of ``points`` for the off-one-plane test.

    Raises
    ------
    CalibrationError
        ``min_total`` below :data:`MIN_TOTAL_FLOOR` or ``min_per_ring`` negative.
    """
    lab = np.asarray(labels)
    pts = np.array(points, float)
    pts.setflags(write=False)
    edge = (0, 0)
    if two_ring_layout(pts, lab):
        rings, mt, mpr = (0, 1), 9, 4
        n_ring = min(int(np.sum(lab[:, 0] == r)) for r in rings)
        if min_per_ring is None and n_ring >= EDGE_ON_FULL:
            edge = (EDGE_ON_FULL, EDGE_ON_MIN)
    else:
        rings, mt, mpr = (), MIN_TOTAL_GENERAL, 0
    mt = mt if min_total is None else int(min_total)
    mpr = mpr if min_per_ring is None else int(min_per_ring)
    if mt < MIN_TOTAL_FLOOR:
        raise CalibrationError(f"a view needs at least {MIN_TOTAL_FLOOR} BBs (the DLT start), not {mt}")
    if mpr < 0:
        raise CalibrationError(f"BBs per ring must be >= 0, not {mpr}")
    return ViewRule(mt, mpr if rings else 0, rings, pts, *edge)

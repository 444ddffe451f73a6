"""The phantom as the detector needs it: :class:`PhantomModel` (the BB layout, the rings, the marker,
the shadow sizes) and the proper symmetries of the ring set (docs/DETECT.md)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..camera.rule import ViewRule, view_rule
from ..errors import CbctcalError
from ..geometry import rot_x, rot_y
from ..phantom import MARKER_RING, Phantom
from .settings import DetectError, DetectSettings


@dataclass
class Symmetry:
    """A proper rotation of the phantom frame about ``centre`` that maps a BB set onto itself.

    ``perm[j]`` is the BB that BB ``j`` lands on: ``X[perm[j]] = R (X[j] - c) + c``.
    """

    rotation: np.ndarray
    perm: np.ndarray
    flips_axis: bool

    @property
    def turn(self) -> float:
        """The rotation's angle about the phantom axis (rad, >= 0; of a turn about y alone)."""
        return abs(math.atan2(self.rotation[0, 2], self.rotation[0, 0]))

    @property
    def is_identity(self) -> bool:
        return bool(np.array_equal(self.perm, np.arange(len(self.perm))))


@dataclass
class PhantomModel:
    """World BB positions, sizes, labels and the proper symmetries of the phantom.

    world : (M, 3) BB centres in the file's frame (its pose applied), mm: the frame of every fitted
        projection matrix.
    align : indices of the BBs used to align (the ring BBs when a marker breaks their symmetry,
        else all BBs).
    sym_align : proper symmetries of the alignment set (identity first); ``sym_full`` those of all
        BBs, marker included. Labels are fixed by the images up to ``sym_full``; the marker
        resolves ``sym_align`` down to it.
    """

    phantom: Phantom
    world: np.ndarray
    diameters: np.ndarray
    labels: np.ndarray
    is_marker: np.ndarray
    ring_ids: np.ndarray
    align: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    centre: np.ndarray = field(default_factory=lambda: np.zeros(3))
    sym_align: list = field(default_factory=list)
    sym_full: list = field(default_factory=list)
    rule: ViewRule | None = None
    sym_class: np.ndarray = field(default_factory=lambda: np.zeros(1, int))

    @classmethod
    def from_phantom(cls, phantom: Phantom, settings: "DetectSettings | None" = None) -> "PhantomModel":
        """The model of ``phantom`` that detection aligns on: its BBs, labels and symmetries.

        Parameters
        ----------
        phantom : Phantom
            The phantom file's phantom (BB layout, diameters and labels; its pose places ``world``).
        settings : DetectSettings, optional
            Its ``min_found`` and ``min_per_ring`` set the view rule (default :class:`DetectSettings`).

        Returns
        -------
        PhantomModel
            ``world``, the alignment set and the symmetries of the alignment set and of all BBs.

        Raises
        ------
        DetectError
            A phantom with fewer than 6 BBs to align on, or BB counts its layout cannot meet.
        """
        s = settings or DetectSettings()
        world = phantom.world_bbs()
        labels = np.asarray(phantom.bb_labels, int)
        is_marker = labels[:, 0] == MARKER_RING
        rings = np.unique(labels[~is_marker, 0])
        m = cls(phantom, world, np.asarray(phantom.bb_diameters, float), labels, is_marker, rings)
        p = phantom.bb_positions
        ring = np.flatnonzero(~is_marker)
        m.centre = p[ring].mean(0) if len(ring) else p.mean(0)
        m.sym_full = _symmetries(p, m.diameters, np.arange(len(p)), m.centre)
        sym_ring = _symmetries(p, m.diameters, ring, m.centre) if len(ring) >= 3 else m.sym_full
        if is_marker.any() and len(sym_ring) > len(m.sym_full) and len(ring) >= 6:
            m.align, m.sym_align = ring, sym_ring
        else:
            m.align, m.sym_align = np.arange(len(p)), m.sym_full
        m.sym_class = _classes(p, m.sym_align, np.flatnonzero(is_marker), m.centre)
        try:
            m.rule = view_rule(labels, world, min_total=s.min_found, min_per_ring=s.min_per_ring)
        except CbctcalError as e:
            raise DetectError(str(e)) from None
        if len(m.align) < 6:
            raise DetectError(f"phantom '{phantom.name}' has {len(m.align)} BBs to align on; detection needs >= 6")
        return m

    @property
    def has_marker(self) -> bool:
        """A marker that resolves a symmetry of the ring set."""
        return len(self.sym_align) > len(self.sym_full)

    @property
    def ambiguity(self) -> str:
        """What no image of this phantom can tell apart ("" when every labelling is decided): the
        proper symmetries of all its BBs, marker included, in words."""
        return describe_symmetries(self.sym_full, self.phantom.bb_positions[self.is_marker] - self.centre)

    @property
    def period(self) -> float:
        """Smallest rotation (rad) about the phantom axis that maps the alignment set onto itself."""
        best = 2 * np.pi
        for sy in self.sym_align[1:]:
            if not sy.flips_axis and abs(sy.rotation[1, 1] - 1) < 1e-9:
                best = min(best, sy.turn)
        return best

    def world_transform(self, sym: Symmetry) -> np.ndarray:
        """4x4 world (file frame) transform ``S`` with ``S(world[j]) = world[perm[j]]``.

        Parameters
        ----------
        sym : Symmetry
            One of ``sym_align`` or ``sym_full`` (a rotation about ``centre`` in the phantom frame).

        Returns
        -------
        (4, 4) ndarray
            The homogeneous transform in the world frame (mm), cached per symmetry.
        """
        key = id(sym)
        cache = self.__dict__.setdefault("_wt_cache", {})
        if key not in cache:
            cache[key] = (sym, self._world_transform(sym))
        return cache[key][1]

    def _world_transform(self, sym: Symmetry) -> np.ndarray:
        pr = self.phantom.pose.rotation
        rw = pr @ sym.rotation @ pr.T
        cw = self.phantom.pose.apply(self.centre[None])[0]
        out = np.eye(4)
        out[:3, :3] = rw
        out[:3, 3] = cw - rw @ cw
        return out


def _symmetries(p: np.ndarray, diam: np.ndarray, idx: np.ndarray, c: np.ndarray) -> list[Symmetry]:
    """Proper rotations about ``c`` mapping the BBs ``idx`` onto themselves (equal diameters).

    Candidates: rotations about the phantom axis (y) by 360 k / n, each alone and composed with
    the half-turn about x (which swaps the ends of the axis).
    """
    q = p[idx] - c
    scale = max(1.0, float(np.abs(q).max()))
    az = np.arctan2(q[:, 0], q[:, 2])
    rad = np.hypot(q[:, 0], q[:, 2])
    k0 = int(np.argmax(rad))  # a BB off the axis fixes the rotation about it
    # candidates: the turn about y that takes BB k0 onto BB j, alone or after the half-turn about x
    # (which sends azimuth a to pi - a and y to -y)
    cands = [(az[j] - az[k0], False) for j in range(len(idx))] + [(az[j] + az[k0] - np.pi, True) for j in range(len(idx))]
    out: list[Symmetry] = []
    seen = set()
    for th, flip in cands:
        r = rot_y(th) @ (rot_x(np.pi) if flip else np.eye(3))
        qq = q @ r.T
        d = np.linalg.norm(q[None] - qq[:, None], axis=-1)  # (moved j, target i)
        i = np.argmin(d, 1)
        if np.max(d[np.arange(len(idx)), i]) > max(1e-6 * scale, 0.02) or len(set(i.tolist())) != len(idx):
            continue
        if np.any(diam[idx[i]] != diam[idx]):
            continue
        perm = np.arange(len(p))
        perm[idx] = idx[i]
        key = tuple(perm.tolist())
        if key in seen:
            continue
        seen.add(key)
        out.append(Symmetry(np.array(r, float), perm, bool(flip)))
    out.sort(key=lambda s: not s.is_identity)
    return out


def _classes(p: np.ndarray, syms: list, markers: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Class index of each symmetry of ``syms``: symmetries under which the markers ``markers``
    start from the same places (as a set) are one class (without a marker: one class each)."""
    if len(markers) == 0:
        return np.arange(len(syms))
    q = p[markers] - c
    scale = max(1.0, float(np.abs(p - c).max()))
    keys: list[np.ndarray] = []
    out = np.zeros(len(syms), int)
    for k, sy in enumerate(syms):
        pre = q @ sy.rotation  # R^-1 (x - c), rows: where each marker comes from under this hypothesis
        for n, ref in enumerate(keys):
            d = np.linalg.norm(pre[:, None] - ref[None], axis=-1)
            if np.all(d.min(1) <= 1e-6 * scale) and np.all(d.min(0) <= 1e-6 * scale):
                out[k] = n
                break
        else:
            out[k] = len(keys)
            keys.append(pre)
    return out


def describe_symmetries(syms: list, markers: np.ndarray | None = None) -> str:
    """The non-identity symmetries of ``syms`` in words: turns about the phantom's axis (their
    period) and half-turns that swap its ends (about which radius: the marker's when one lies on it).

    Parameters
    ----------
    syms : list of Symmetry
        Proper symmetries of a BB set (``PhantomModel.sym_full``), identity included or not.
    markers : (K, 3) ndarray, optional
        Marker positions relative to the symmetry centre, mm (a half-turn about a marker's radius is
        named so).

    Returns
    -------
    str
        The symmetries in words; "" for the identity alone.
    """
    rest = [sy for sy in syms if not sy.is_identity]
    if not rest:
        return ""
    turns = [sy for sy in rest if not sy.flips_axis]
    flips = [sy for sy in rest if sy.flips_axis]
    parts = []
    if turns:
        step = min(math.degrees(sy.turn) for sy in turns)
        parts.append(f"turns by {step:.4g} deg about the phantom's axis ({len(turns) + 1} labellings) cannot be told apart")
    if flips:
        where = []
        for sy in flips:
            w, v = np.linalg.eigh(0.5 * (sy.rotation + sy.rotation.T))
            ax = v[:, int(np.argmax(w))]  # the half-turn's axis (eigenvalue 1), in the ring plane
            az = round(math.degrees(math.atan2(ax[0], ax[2])), 6) % 180.0 + 0.0
            on_marker = markers is not None and any(
                np.linalg.norm(np.cross(m, ax)) < 1e-6 * max(1.0, np.linalg.norm(m)) for m in markers)
            where.append(f"the marker's radius (azimuth {az:.4g} deg)" if on_marker else f"the radius at azimuth {az:.4g} deg")
        parts.append("the two ends cannot be told apart: a half-turn about " + (where[0] if len(where) == 1 else
                     f"{len(where)} radii, e.g. " + where[0]))
    return "; ".join(parts)

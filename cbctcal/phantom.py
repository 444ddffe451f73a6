"""Calibration phantoms as data files (``phantoms/*.json``, schema ``cbctcal-phantom`` v1).

A phantom is described in its own frame (mm): the phantom axis is ``+y``, its centre the origin,
and azimuth ``a`` is measured about ``y`` from ``+z`` toward ``+x`` (the gantry-angle sense), so a
point at azimuth ``a`` and radius ``r`` is ``(r sin a, y, r cos a)``. A pose (offset and tilt)
places it in the fixed frame. See ``docs/PHANTOM.md`` for the schema and the BB order.

Two kinds:

* ``two-ring``: ``n_per_ring`` BBs per ring on rings of ``ring_diameter`` at axial positions
  ``ring_y`` (one per ring), BB ``j`` of ring ``r`` at azimuth
  ``start_azimuth + ring_azimuth_offset[r] + 360 j / n_per_ring``. BB order: ring 0's BBs
  ``j = 0..n-1``, then ring 1's, then the marker(s).
* ``bb-list``: a plain list of BBs with positions, diameters and (ring, index) labels; file order.

Both may carry an acrylic tube and any number of wires.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import CbctcalError

from .geometry import rot_x, rot_y, rot_z

SCHEMA = "cbctcal-phantom"
SCHEMA_VERSION = 1


def _phantom_dir() -> Path:
    """The bundled phantoms: ``phantoms/`` of the source tree (editable install, the Makefile's), else
    ``<prefix>/share/cbctcal/phantoms`` where a wheel puts them (pyproject data-files)."""
    import sys

    here = Path(__file__).resolve().parent.parent / "phantoms"
    if here.is_dir():
        return here
    return Path(sys.prefix) / "share" / "cbctcal" / "phantoms"


PHANTOM_DIR = _phantom_dir()
#: Label ring number of a marker BB (not part of a ring).
MARKER_RING = -1

#: Linear attenuation near 80 keV, 1/mm (DOMAIN.md section 5).
DEFAULT_MU = {"steel": 0.47, "pmma": 0.0214, "water": 0.0184, "air": 0.0}


class PhantomError(CbctcalError, ValueError):
    """A phantom file that cannot be read or does not describe a valid phantom."""


@dataclass(frozen=True)
class Pose:
    """Placement of the phantom frame in the fixed frame: ``x_world = R @ x_phantom + offset``.

    ``tilt_deg`` are rotations about the fixed x, y and z axes, applied in the order z, x, y
    (``R = Ry(ty) Rx(tx) Rz(tz)``), degrees.
    """

    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    tilt_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def rotation(self) -> np.ndarray:
        tx, ty, tz = np.radians(self.tilt_deg)
        return rot_y(ty) @ rot_x(tx) @ rot_z(tz)

    def apply(self, pts) -> np.ndarray:
        return np.asarray(pts, float) @ self.rotation.T + np.asarray(self.offset, float)

    def apply_dir(self, d) -> np.ndarray:
        return np.asarray(d, float) @ self.rotation.T

    def to_dict(self) -> dict:
        return {"offset_mm": [float(x) for x in self.offset], "tilt_deg": [float(x) for x in self.tilt_deg]}


@dataclass(frozen=True)
class Cylinder:
    """A finite solid cylinder (a wire, or one wall of a tube): centre, unit axis, radius, length."""

    center: tuple[float, float, float]
    axis: tuple[float, float, float]
    radius: float
    length: float
    mu: float


@dataclass
class Phantom:
    """A resolved phantom, in its own frame, with a pose into the fixed frame.

    Attributes
    ----------
    bb_positions : (N, 3) BB centres in the phantom frame, mm.
    bb_diameters : (N,) mm.
    bb_labels : (N, 2) int, (ring, index); ring ``-1`` marks a marker BB.
    bb_mu : attenuation of the BB material, 1/mm.
    tubes : list of (outer, inner) :class:`Cylinder` pairs; the tube is outer minus inner.
    wires : list of :class:`Cylinder`.
    """

    name: str
    bb_positions: np.ndarray
    bb_diameters: np.ndarray
    bb_labels: np.ndarray
    bb_mu: float
    tubes: list[tuple[Cylinder, Cylinder]] = field(default_factory=list)
    wires: list[Cylinder] = field(default_factory=list)
    pose: Pose = field(default_factory=Pose)
    description: str = ""
    source: dict = field(default_factory=dict)  # the file's content, for provenance

    @property
    def n_bbs(self) -> int:
        return int(self.bb_positions.shape[0])

    @property
    def is_marker(self) -> np.ndarray:
        return self.bb_labels[:, 0] == MARKER_RING

    def world_bbs(self) -> np.ndarray:
        """(N, 3) BB centres in the fixed frame, mm."""
        return self.pose.apply(self.bb_positions)

    def world_cylinders(self) -> list[Cylinder]:
        """Every solid cylinder in the fixed frame; a tube's inner wall has negative attenuation."""
        out = []
        for outer, inner in self.tubes:
            out.append(self._place(outer))
            out.append(self._place(inner, sign=-1.0))
        out.extend(self._place(w) for w in self.wires)
        return out

    def _place(self, c: Cylinder, sign: float = 1.0) -> Cylinder:
        return Cylinder(tuple(self.pose.apply(c.center)), tuple(self.pose.apply_dir(c.axis)),
                        c.radius, c.length, sign * c.mu)

    def with_pose(self, pose: Pose) -> "Phantom":
        src = dict(self.source)
        src["pose"] = pose.to_dict()
        return Phantom(self.name, self.bb_positions, self.bb_diameters, self.bb_labels, self.bb_mu,
                       self.tubes, self.wires, pose, self.description, src)

    def to_json(self) -> str:
        return json.dumps(self.source, indent=2)


def _vec3(x, what: str) -> tuple[float, float, float]:
    try:
        v = tuple(float(a) for a in x)
    except (TypeError, ValueError):
        raise PhantomError(f"{what} must be a list of 3 numbers, got {x!r}") from None
    if len(v) != 3 or not all(np.isfinite(v)):
        raise PhantomError(f"{what} must be 3 finite numbers, got {x!r}")
    return v  # type: ignore[return-value]


def _num(d: dict, key: str, what: str, *, positive: bool = False, default=None) -> float:
    if key not in d:
        if default is not None:
            return float(default)
        raise PhantomError(f"{what}: missing '{key}'")
    try:
        v = float(d[key])
    except (TypeError, ValueError):
        raise PhantomError(f"{what}: '{key}' must be a number, got {d[key]!r}") from None
    if not np.isfinite(v) or (positive and v <= 0):
        raise PhantomError(f"{what}: '{key}' must be {'positive' if positive else 'finite'}, got {v}")
    return v


def _mu(materials: dict, name: str) -> float:
    if name not in materials:
        raise PhantomError(f"unknown material {name!r}; define it under 'materials' (1/mm)")
    return float(materials[name])


def phantom_from_dict(d: dict) -> Phantom:
    """Build a :class:`Phantom` from a parsed phantom file, checking the schema."""
    if not isinstance(d, dict) or d.get("schema") != SCHEMA:
        raise PhantomError(f"not a cbctcal phantom file (expected \"schema\": \"{SCHEMA}\")")
    ver = d.get("schema_version")
    if not isinstance(ver, int) or ver > SCHEMA_VERSION or ver < 1:
        raise PhantomError(f"phantom schema version {ver!r} is not supported (this cbctcal reads 1..{SCHEMA_VERSION})")
    if d.get("units", "mm") != "mm":
        raise PhantomError("phantom files are in mm ('units': 'mm')")
    materials = {**DEFAULT_MU, **d.get("materials", {})}
    kind = d.get("kind")
    pos, dia, lab = [], [], []
    if kind == "two-ring":
        r = d.get("rings")
        if not isinstance(r, dict):
            raise PhantomError("a two-ring phantom needs a 'rings' object")
        n = int(_num(r, "n_per_ring", "rings", positive=True))
        radius = _num(r, "ring_diameter", "rings", positive=True) / 2
        ys = r.get("ring_y")
        if not isinstance(ys, list) or len(ys) < 1:
            raise PhantomError("rings: 'ring_y' must list the axial position of each ring (mm)")
        offs = r.get("ring_azimuth_offset_deg", [0.0] * len(ys))
        if len(offs) != len(ys):
            raise PhantomError("rings: 'ring_azimuth_offset_deg' needs one value per ring")
        start = _num(r, "start_azimuth_deg", "rings", default=0.0)
        bbd = _num(r, "bb_diameter", "rings", positive=True)
        for ri, (y, off) in enumerate(zip(ys, offs)):
            for j in range(n):
                a = np.radians(start + float(off) + 360.0 * j / n)
                pos.append((radius * np.sin(a), float(y), radius * np.cos(a)))
                dia.append(bbd)
                lab.append((ri, j))
        bb_mat = r.get("bb_material", "steel")
    elif kind == "bb-list":
        bbs = d.get("bbs")
        if not isinstance(bbs, list) or not bbs:
            raise PhantomError("a bb-list phantom needs a non-empty 'bbs' list")
        for i, b in enumerate(bbs):
            pos.append(_vec3(b.get("position"), f"bbs[{i}].position"))
            dia.append(_num(b, "diameter", f"bbs[{i}]", positive=True))
            lab.append((int(b.get("ring", 0)), int(b.get("index", i))))
        bb_mat = d.get("bb_material", "steel")
    else:
        raise PhantomError(f"unknown phantom kind {kind!r} (expected 'two-ring' or 'bb-list')")
    for i, m in enumerate(d.get("markers", [])):
        pos.append(_vec3(m.get("position"), f"markers[{i}].position") if "position" in m else
                   _marker_pos(m, i))
        dia.append(_num(m, "diameter", f"markers[{i}]", positive=True))
        lab.append((MARKER_RING, i))
    tubes = []
    for i, t in enumerate(d.get("tubes", [])):
        what = f"tubes[{i}]"
        od = _num(t, "outer_diameter", what, positive=True)
        wall = _num(t, "wall", what, positive=True)
        length = _num(t, "length", what, positive=True)
        if wall >= od / 2:
            raise PhantomError(f"{what}: wall must be thinner than the radius")
        c = _vec3(t.get("center", (0, 0, 0)), f"{what}.center")
        ax = _unit(_vec3(t.get("axis", (0, 1, 0)), f"{what}.axis"), what)
        mu = _mu(materials, t.get("material", "pmma"))
        tubes.append((Cylinder(c, ax, od / 2, length, mu), Cylinder(c, ax, od / 2 - wall, length, mu)))
    wires = []
    for i, w in enumerate(d.get("wires", [])):
        what = f"wires[{i}]"
        c = _vec3(w.get("center", (0, 0, 0)), f"{what}.center")
        ax = _unit(_vec3(w.get("axis", (0, 1, 0)), f"{what}.axis"), what)
        wires.append(Cylinder(c, ax, _num(w, "diameter", what, positive=True) / 2,
                              _num(w, "length", what, positive=True), _mu(materials, w.get("material", "steel"))))
    pd = d.get("pose", {})
    pose = Pose(_vec3(pd.get("offset_mm", (0, 0, 0)), "pose.offset_mm"),
                _vec3(pd.get("tilt_deg", (0, 0, 0)), "pose.tilt_deg"))
    p = np.array(pos, float)
    dd = np.array(dia, float)
    # Overlapping BBs in 3-D would make the chord model (a sum of spheres) wrong.
    dist = np.linalg.norm(p[:, None] - p[None], axis=-1) + np.eye(len(p)) * 1e9
    if np.any(dist < (dd[:, None] + dd[None]) / 2):
        raise PhantomError("two BBs of the phantom overlap in space")
    return Phantom(str(d.get("name", "unnamed")), p, dd, np.array(lab, int), _mu(materials, bb_mat),
                   tubes, wires, pose, str(d.get("description", "")), d)


def _marker_pos(m: dict, i: int):
    what = f"markers[{i}]"
    a = np.radians(_num(m, "azimuth_deg", what))
    r = _num(m, "radius", what)
    return (r * np.sin(a), _num(m, "y", what), r * np.cos(a))


def _unit(v, what):
    n = float(np.linalg.norm(v))
    if n == 0:
        raise PhantomError(f"{what}: axis must be non-zero")
    return tuple(float(x) / n for x in v)


def load_phantom(name_or_path: str | Path) -> Phantom:
    """Load a phantom by name (a file in ``phantoms/``) or by path."""
    s = str(name_or_path)
    path = Path(s)
    if not path.suffix and not path.exists():
        path = PHANTOM_DIR / f"{s}.json"
    if not path.is_file():
        known = ", ".join(sorted(p.stem for p in PHANTOM_DIR.glob("*.json")))
        raise PhantomError(f"phantom {s!r} not found (a path to a .json file, or one of: {known})")
    try:
        d = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise PhantomError(f"cannot read phantom file {path}: {e}") from None
    return phantom_from_dict(d)


def phantom_from_json(text: str) -> Phantom:
    try:
        return phantom_from_dict(json.loads(text))
    except json.JSONDecodeError as e:
        raise PhantomError(f"stored phantom is not valid JSON: {e}") from None

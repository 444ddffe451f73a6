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
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import CbctcalError
from .geometry import rot_x, rot_y, rot_z
from .validate import (
    ANGLE_MAX_DEG, LENGTH_MAX_MM, AnyJSON, Const, List, Map, Num, Obj, Str, ValidationError, Vec3, check_schema,
    load_json, load_json_file,
)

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

#: Fabrication tolerance of a phantom file's BB positions when the file gives none (one sigma per
#: coordinate, mm): the prior of ``calibrate --refine-phantom`` (docs/PHANTOM.md, docs/CALIBRATE.md).
DEFAULT_FABRICATION_TOLERANCE_MM = 0.05

#: Linear attenuation near 80 keV, 1/mm: the NIST mass attenuation coefficients (Hubbell & Seltzer,
#: NISTIR 5632) times density, iron 0.595 cm2/g x 7.87 g/cm3, PMMA 0.180 x 1.19, water 0.184 x 1.00.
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

    @staticmethod
    def angles_of(r) -> np.ndarray:
        """(tx, ty, tz), radians, of a rotation ``r = Ry(ty) Rx(tx) Rz(tz)``: :attr:`rotation`'s inverse.

        Parameters
        ----------
        r : array_like
            (3, 3) a rotation matrix.

        Returns
        -------
        numpy.ndarray
            (3,) ``(tx, ty, tz)``, rad.
        """
        r = np.asarray(r, float)
        tx = math.asin(float(np.clip(-r[1, 2], -1, 1)))
        tz = math.atan2(r[1, 0], r[1, 1])
        ry = r @ (rot_x(tx) @ rot_z(tz)).T
        return np.array([tx, math.atan2(ry[0, 2], ry[2, 2]), tz])

    def apply(self, pts) -> np.ndarray:
        """Points of the phantom frame in the fixed frame: ``R @ x + offset``.

        Parameters
        ----------
        pts : array_like
            (..., 3) points, mm (phantom frame).

        Returns
        -------
        numpy.ndarray
            (..., 3) mm (fixed frame).
        """
        return np.asarray(pts, float) @ self.rotation.T + np.asarray(self.offset, float)

    def apply_dir(self, d) -> np.ndarray:
        """Directions of the phantom frame in the fixed frame: ``R @ d``.

        Parameters
        ----------
        d : array_like
            (..., 3) directions (phantom frame).

        Returns
        -------
        numpy.ndarray
            (..., 3) the rotated directions.
        """
        return np.asarray(d, float) @ self.rotation.T

    def to_dict(self) -> dict:
        """The pose as a phantom file writes it (docs/PHANTOM.md, ``pose``).

        Returns
        -------
        dict
            ``offset_mm`` and ``tilt_deg``, lists of 3 floats.
        """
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
    def fabrication_tolerance_mm(self) -> float:
        """How far (one sigma per coordinate, mm) a BB may be from where the file puts it: the file's
        ``fabrication_tolerance_mm``, else :data:`DEFAULT_FABRICATION_TOLERANCE_MM`."""
        return float(self.source.get("fabrication_tolerance_mm", DEFAULT_FABRICATION_TOLERANCE_MM))

    @property
    def is_marker(self) -> np.ndarray:
        return self.bb_labels[:, 0] == MARKER_RING

    def world_bbs(self) -> np.ndarray:
        """(N, 3) BB centres in the fixed frame, mm.

        Returns
        -------
        numpy.ndarray
            (N, 3) mm, in the order of :attr:`bb_labels`.
        """
        return self.pose.apply(self.bb_positions)

    def world_cylinders(self) -> list[Cylinder]:
        """Every solid cylinder in the fixed frame; a tube's inner wall has negative attenuation.

        Returns
        -------
        list of Cylinder
            Each tube's outer then inner wall, then the wires (fixed frame, mm).
        """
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
        """The same phantom placed by ``pose`` (its file's ``pose`` replaced).

        Parameters
        ----------
        pose : Pose
            The new placement.

        Returns
        -------
        Phantom
        """
        src = dict(self.source)
        src["pose"] = pose.to_dict()
        return Phantom(self.name, self.bb_positions, self.bb_diameters, self.bb_labels, self.bb_mu,
                       self.tubes, self.wires, pose, self.description, src)

    def posed(self, offset=None, tilt_deg=None) -> "Phantom":
        """The phantom with its pose's offset and/or tilt replaced (each alone keeps the file's other
        half), as ``--phantom-offset`` / ``--phantom-tilt`` place it; itself when neither is given.

        Parameters
        ----------
        offset : (3,) sequence of float, optional
            The phantom centre in the fixed frame, mm.
        tilt_deg : (3,) sequence of float, optional
            The tilt about the fixed x, y, z axes, degrees.

        Returns
        -------
        Phantom
        """
        if offset is None and tilt_deg is None:
            return self
        return self.with_pose(Pose(tuple(offset or self.pose.offset), tuple(tilt_deg or self.pose.tilt_deg)))

    def to_json(self) -> str:
        """The phantom file's JSON text (as cbctcal files store it; :func:`phantom_from_json` reads it).

        Returns
        -------
        str
        """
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


# --------------------------------------------------------------------------------------------
# The schema (docs/PHANTOM.md, "Schema (strict)"): every key known, every value typed and in range
# --------------------------------------------------------------------------------------------

#: Most BBs per ring, and in a phantom (the overlap check and every BB loop scale with it).
MAX_PER_RING = 1000
MAX_BBS = 10000
#: Phantoms up to this many BBs are checked for overlaps with a dense distance matrix.
_DENSE_OVERLAP_CHECK = 512
_POS = Num(-LENGTH_MAX_MM, LENGTH_MAX_MM)
_ANG = Num(-ANGLE_MAX_DEG, ANGLE_MAX_DEG)
_DIAM = Num(0, 1000.0, lo_open=True)        # a BB or a wire, mm
_SIZE = Num(0, LENGTH_MAX_MM, lo_open=True)  # a ring, tube or length, mm
_STD = Vec3(0.0, 1000.0)
_MATERIAL = Str(max_len=200)

_RINGS = Obj({
    "n_per_ring": Num(1, MAX_PER_RING, integer=True),
    "ring_diameter": _SIZE,
    "ring_y": List(_POS, min_len=1, max_len=100),
    "start_azimuth_deg": _ANG,
    "ring_azimuth_offset_deg": List(_ANG, max_len=100),
    "bb_diameter": _DIAM,
    "bb_material": _MATERIAL,
}, required=("n_per_ring", "ring_diameter", "ring_y", "bb_diameter"))

_BB = Obj({"position": Vec3(), "diameter": _DIAM, "ring": Num(-1, 100000, integer=True),
           "index": Num(0, 10 ** 9, integer=True), "std_mm": _STD},
          required=("position", "diameter"))

_MARKER = Obj({"position": Vec3(), "azimuth_deg": _ANG, "radius": Num(0, LENGTH_MAX_MM), "y": _POS,
               "diameter": _DIAM, "std_mm": _STD}, required=("diameter",))

_AXIS = Vec3(-1e6, 1e6)
_TUBE = Obj({"outer_diameter": _SIZE, "wall": _SIZE, "length": _SIZE, "center": Vec3(), "axis": _AXIS,
             "material": _MATERIAL}, required=("outer_diameter", "wall", "length"))
_WIRE = Obj({"center": Vec3(), "axis": _AXIS, "diameter": _DIAM, "length": _SIZE, "material": _MATERIAL},
            required=("diameter", "length"))

#: The whole phantom file. ``measured`` is the provenance block ``cbctcal phantom measure`` writes.
PHANTOM_SPEC = Obj({
    "schema": Const(SCHEMA), "schema_version": Num(1, 10 ** 6, integer=True), "units": Const("mm"),
    "name": Str(max_len=500), "description": Str(),
    "kind": Str(("two-ring", "bb-list")),
    "rings": _RINGS,
    "bbs": List(_BB, min_len=1, max_len=MAX_BBS),
    "bb_material": _MATERIAL,
    "markers": List(_MARKER, max_len=1000),
    "tubes": List(_TUBE, max_len=100),
    "wires": List(_WIRE, max_len=100),
    "materials": Map(Num(0, 100.0)),
    "pose": Obj({"offset_mm": Vec3(), "tilt_deg": Vec3(-ANGLE_MAX_DEG, ANGLE_MAX_DEG)}),
    "fabrication_tolerance_mm": Num(0, 1000.0),
    "measured": AnyJSON(),
}, required=("schema", "schema_version", "kind"))


def check_phantom_dict(d) -> None:
    """Validate a parsed phantom file against :data:`PHANTOM_SPEC` and its cross-field rules
    (the kind's own block, one azimuth offset per ring, a marker's position or its azimuth, radius
    and y, unique labels); raises :class:`PhantomError` with one line.

    Parameters
    ----------
    d : object
        The parsed JSON document.

    Raises
    ------
    PhantomError
        Not a valid phantom file (docs/PHANTOM.md).
    """
    if isinstance(d, dict) and d.get("schema") != SCHEMA:
        raise PhantomError(f"not a cbctcal phantom file (expected \"schema\": \"{SCHEMA}\")")
    if isinstance(d, dict) and isinstance(d.get("schema_version"), int) and not isinstance(d["schema_version"], bool) \
            and d["schema_version"] > SCHEMA_VERSION:
        raise PhantomError(f"phantom schema version {d['schema_version']!r} is not supported "
                           f"(this cbctcal reads 1..{SCHEMA_VERSION})")
    if isinstance(d, dict) and d.get("kind") not in ("two-ring", "bb-list"):
        raise PhantomError(f"unknown phantom kind {d.get('kind')!r} (expected 'two-ring' or 'bb-list')")
    try:
        check_schema(d, PHANTOM_SPEC, "phantom")
    except ValidationError as e:
        raise PhantomError(str(e)) from None
    kind = d["kind"]
    if kind == "two-ring":
        if "rings" not in d:
            raise PhantomError("phantom: a two-ring phantom needs a 'rings' object")
        if "bbs" in d:
            raise PhantomError("phantom: 'bbs' belongs to a bb-list phantom, not a two-ring one")
        r = d["rings"]
        if "ring_azimuth_offset_deg" in r and len(r["ring_azimuth_offset_deg"]) != len(r["ring_y"]):
            raise PhantomError("phantom.rings: 'ring_azimuth_offset_deg' needs one value per ring (as 'ring_y')")
        if r["n_per_ring"] * len(r["ring_y"]) > MAX_BBS:
            raise PhantomError(f"phantom.rings: {r['n_per_ring']} x {len(r['ring_y'])} BBs, more than {MAX_BBS}")
        if "bb_material" in d:
            raise PhantomError("phantom: a two-ring phantom's 'bb_material' goes under 'rings'")
    else:
        if "bbs" not in d:
            raise PhantomError("phantom: a bb-list phantom needs a non-empty 'bbs' list")
        if "rings" in d:
            raise PhantomError("phantom: 'rings' belongs to a two-ring phantom, not a bb-list one")
        seen: dict = {}
        for i, b in enumerate(d["bbs"]):
            lab = (b.get("ring", 0), b.get("index", i))
            if lab in seen:
                raise PhantomError(f"phantom.bbs[{i}]: label (ring {lab[0]}, index {lab[1]}) is also bbs[{seen[lab]}]'s")
            seen[lab] = i
    for i, m in enumerate(d.get("markers", [])):
        polar = [k for k in ("azimuth_deg", "radius", "y") if k in m]
        if "position" in m and polar:
            raise PhantomError(f"phantom.markers[{i}]: give 'position' or 'azimuth_deg', 'radius', 'y', not both")
        if "position" not in m and len(polar) != 3:
            raise PhantomError(f"phantom.markers[{i}]: needs 'position', or 'azimuth_deg', 'radius' and 'y'")


def phantom_from_dict(d: dict) -> Phantom:
    """Build a :class:`Phantom` from a parsed phantom file, checking it (:func:`check_phantom_dict`).

    Parameters
    ----------
    d : dict
        The parsed phantom file (docs/PHANTOM.md).

    Returns
    -------
    Phantom

    Raises
    ------
    PhantomError
        Not a valid phantom file.
    """
    if not isinstance(d, dict):
        raise PhantomError(f"not a cbctcal phantom file: the document is {type(d).__name__}, not an object")
    check_phantom_dict(d)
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
    # Overlapping BBs in 3-D would make the chord model (a sum of spheres) wrong. A phantom of a few
    # hundred BBs is checked with its dense distance matrix (every command reads a phantom: no
    # scipy.spatial import, ~11 MB, for it); a larger one with a k-d tree, O(N log N) in memory and
    # time (the dense matrix is not, at MAX_BBS).
    if len(p) <= _DENSE_OVERLAP_CHECK:
        dist = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=-1)
        pairs = zip(*np.nonzero(np.triu(dist <= float(dd.max()), 1)))
    else:
        from scipy.spatial import cKDTree

        pairs = cKDTree(p).query_pairs(float(dd.max()))
    for i, j in sorted(pairs):
        if np.linalg.norm(p[i] - p[j]) < (dd[i] + dd[j]) / 2:
            raise PhantomError(f"BBs {i} and {j} of the phantom overlap in space")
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
    """Load a phantom by name (a file in ``phantoms/``) or by path, strictly (docs/PHANTOM.md, "Schema (strict)").

    Parameters
    ----------
    name_or_path : str or Path
        A bundled phantom's name (``cho24``, ...) or a phantom JSON file.

    Returns
    -------
    Phantom

    Raises
    ------
    PhantomError
        No such phantom or file, or not a valid phantom file.
    """
    s = str(name_or_path)
    path = phantom_path(s)
    if not path.is_file():
        known = ", ".join(sorted(p.stem for p in PHANTOM_DIR.glob("*.json")))
        raise PhantomError(f"phantom {s!r} not found (a path to a .json file, or one of: {known})")
    return load_json_file(path, "phantom", phantom_from_dict, PhantomError, MAX_FILE_BYTES, str(MAX_FILE_BYTES))


def phantom_path(name_or_path: str | Path) -> Path:
    """The file a phantom name or path names: a path with a suffix, or one that exists, as it is;
    else the bundled ``phantoms/NAME.json`` (it may not exist: :func:`load_phantom` says so).

    Parameters
    ----------
    name_or_path : str or Path
        A bundled phantom's name or a phantom JSON file.

    Returns
    -------
    Path
        The file to read.
    """
    path = Path(name_or_path)
    return path if path.suffix or path.exists() else PHANTOM_DIR / f"{name_or_path}.json"


#: A phantom file larger than this is not one (MAX_BBS BBs take ~2 MB).
MAX_FILE_BYTES = 16 * 1024 * 1024


def phantom_from_json(text: str) -> Phantom:
    """A phantom from its JSON text (as stored in cbctcal files), checked as a phantom file is.

    Parameters
    ----------
    text : str
        The phantom file's JSON text.

    Returns
    -------
    Phantom

    Raises
    ------
    PhantomError
        Not JSON, or not a valid phantom file.
    """
    try:
        return phantom_from_dict(load_json(text, "stored phantom"))
    except ValidationError as e:
        raise PhantomError(str(e)) from None

"""Projection geometry: the one place that knows how a world point lands on a pixel.

Frame and parameters follow RTK's ``ThreeDCircularProjectionGeometry`` (the exchange form of open
CBCT software) so that files and results can be handed to RTK, and checked against it:

* Fixed frame (IEC 61217): isocentre at the origin, rotation axis along ``y``, ``x`` lateral,
  ``z`` toward the source at gantry 0. Millimetres.
* Nine parameters per view, in RTK's order: ``sid, sdd, gantry, proj_offset_x, proj_offset_y,
  out_of_plane, in_plane, source_offset_x, source_offset_y``. Angles are radians inside cbctcal
  (degrees only at the user interface and in files).
* RTK rotates the object: ``R = Rz(-in_plane) @ Rx(-out_of_plane) @ Ry(-gantry)`` maps a world point
  into the rotated frame, in which the source is at ``(source_offset_x, source_offset_y, sid)`` and
  the detector plane is ``z = sid - sdd`` with its detector-coordinate origin (the point of detector
  coordinates (0, 0) mm) at ``(proj_offset_x, proj_offset_y, sid - sdd)``; detector ``u`` is the
  rotated ``+x`` axis and ``v`` the rotated ``+y`` axis.
* Pixel indices: ``u`` = column, ``v`` = row, (0, 0) = centre of the first pixel. A
  :class:`Detector` relates them to detector millimetres as RTK's projection image does, through an
  origin (the detector coordinate of pixel (0, 0), in mm) and a pitch: ``u_mm = origin_u + u * pitch_u``.
  By default the panel is centred on detector coordinate (0, 0).

The physical form that users read (source position, detector centre, detector rotations
``eta`` (in-plane, about the detector normal), ``theta`` (tilt about the detector's u axis) and
``phi`` (tilt about its v axis), piercing point, SID, SDD, gantry angle) is derived here too; see
``docs/GEOMETRY.md`` for the definitions.

All per-view functions are vectorised over views: parameters are an ``(N, 9)`` array.

The simulator's flex model lives in :mod:`cbctcal.flex`, generic rotation maths in
:mod:`cbctcal.rotations`, and the camera maths that detection and calibration share (projecting
through 3x4 matrices, the DLT, the Jacobian, single-view refinement) in :mod:`cbctcal.camera`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator

import numpy as np

from .errors import CbctcalError

#: Names of the nine parameters, in RTK's order (and the column order of ``Orbit.params``).
PARAM_NAMES: tuple[str, ...] = (
    "sid",
    "sdd",
    "gantry",
    "proj_offset_x",
    "proj_offset_y",
    "out_of_plane",
    "in_plane",
    "source_offset_x",
    "source_offset_y",
)
#: Units of each parameter inside cbctcal.
PARAM_UNITS: tuple[str, ...] = ("mm", "mm", "rad", "mm", "mm", "rad", "rad", "mm", "mm")
ANGLE_PARAMS = ("gantry", "out_of_plane", "in_plane")
_IDX = {n: i for i, n in enumerate(PARAM_NAMES)}


class GeometryError(CbctcalError, ValueError):
    """A geometry that cannot be represented (not a pinhole camera of the expected kind)."""


# --------------------------------------------------------------------------------------------
# Elementary rotations (vectorised: angle arrays of shape (N,) give (N, 3, 3)).
# --------------------------------------------------------------------------------------------

def rot_x(a) -> np.ndarray:
    """Rotation about ``x`` by ``a`` (right-handed).

    Parameters
    ----------
    a : float or array_like
        Angle(s), rad; shape (N,) gives N matrices.

    Returns
    -------
    ndarray
        (3, 3), or (N, 3, 3) for N angles.
    """
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([o, z, z], -1), np.stack([z, c, -s], -1), np.stack([z, s, c], -1)], -2)


def rot_y(a) -> np.ndarray:
    """Rotation about ``y`` (the gantry axis) by ``a`` (right-handed).

    Parameters
    ----------
    a : float or array_like
        Angle(s), rad; shape (N,) gives N matrices.

    Returns
    -------
    ndarray
        (3, 3), or (N, 3, 3) for N angles.
    """
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2)


def rot_z(a) -> np.ndarray:
    """Rotation about ``z`` by ``a`` (right-handed).

    Parameters
    ----------
    a : float or array_like
        Angle(s), rad; shape (N,) gives N matrices.

    Returns
    -------
    ndarray
        (3, 3), or (N, 3, 3) for N angles.
    """
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def wrap_angle(a):
    """Wrap radians into [-pi, pi).

    Parameters
    ----------
    a : float or array_like
        Angle(s), rad.

    Returns
    -------
    ndarray
        The angles wrapped, rad, of ``a``'s shape.
    """
    return (np.asarray(a, dtype=float) + np.pi) % (2 * np.pi) - np.pi


# --------------------------------------------------------------------------------------------
# Detector
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Detector:
    """A flat panel: size in pixels, pitch and the detector coordinate of pixel (0, 0).

    Parameters
    ----------
    n_u, n_v : int
        Columns and rows.
    pitch_u, pitch_v : float
        Pixel pitch along u (columns) and v (rows), mm.
    origin_u, origin_v : float or None
        Detector coordinate (mm) of the centre of pixel (0, 0), RTK's projection-image origin.
        ``None`` centres the panel on detector coordinate (0, 0): ``-(n - 1) / 2 * pitch``.
    """

    n_u: int
    n_v: int
    pitch_u: float
    pitch_v: float
    origin_u: float | None = None
    origin_v: float | None = None

    def __post_init__(self):
        if int(self.n_u) < 1 or int(self.n_v) < 1:
            raise GeometryError(f"detector size must be positive, got {self.n_u} x {self.n_v}")
        if not (self.pitch_u > 0 and self.pitch_v > 0):
            raise GeometryError(f"pixel pitch must be positive, got {self.pitch_u} x {self.pitch_v} mm")
        object.__setattr__(self, "n_u", int(self.n_u))
        object.__setattr__(self, "n_v", int(self.n_v))
        if self.origin_u is None:
            object.__setattr__(self, "origin_u", -(self.n_u - 1) / 2.0 * self.pitch_u)
        if self.origin_v is None:
            object.__setattr__(self, "origin_v", -(self.n_v - 1) / 2.0 * self.pitch_v)

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, cols) of one projection image."""
        return (self.n_v, self.n_u)

    @property
    def index_to_mm(self) -> np.ndarray:
        """3x3 homogeneous map from pixel indices (u, v, 1) to detector mm (u, v, 1)."""
        return np.array([[self.pitch_u, 0.0, self.origin_u], [0.0, self.pitch_v, self.origin_v], [0.0, 0.0, 1.0]])

    @property
    def mm_to_index(self) -> np.ndarray:
        """3x3 homogeneous map from detector mm to pixel indices."""
        return np.array(
            [
                [1.0 / self.pitch_u, 0.0, -self.origin_u / self.pitch_u],
                [0.0, 1.0 / self.pitch_v, -self.origin_v / self.pitch_v],
                [0.0, 0.0, 1.0],
            ]
        )

    @property
    def center_mm(self) -> np.ndarray:
        """Detector coordinates (mm) of the panel's physical centre."""
        return np.array([self.origin_u + (self.n_u - 1) / 2.0 * self.pitch_u,
                         self.origin_v + (self.n_v - 1) / 2.0 * self.pitch_v])

    def to_dict(self) -> dict:
        """The panel as a dict of its fields (the form :class:`Detector` takes as keywords).

        Returns
        -------
        dict
            ``n_u``, ``n_v``, ``pitch_u``, ``pitch_v`` (mm), ``origin_u``, ``origin_v`` (mm).
        """
        return dict(n_u=self.n_u, n_v=self.n_v, pitch_u=self.pitch_u, pitch_v=self.pitch_v,
                    origin_u=self.origin_u, origin_v=self.origin_v)


# --------------------------------------------------------------------------------------------
# Parameters <-> matrices (vectorised core)
# --------------------------------------------------------------------------------------------

def as_params(params) -> np.ndarray:
    """Per-view parameters checked and shaped (N, 9) (one view's (9,) becomes (1, 9)).

    Parameters
    ----------
    params : (N, 9) or (9,) array_like
        RTK parameters (:data:`PARAM_NAMES`), mm and rad.

    Returns
    -------
    (N, 9) ndarray
        The parameters, float.

    Raises
    ------
    GeometryError
        Parameters not of shape (N, 9).
    """
    p = np.asarray(params, dtype=float)
    if p.ndim == 1:
        p = p[None, :]
    if p.ndim != 2 or p.shape[1] != 9:
        raise GeometryError(f"geometry parameters must have shape (N, 9), got {np.shape(params)}")
    return p


def rotation_matrices(params) -> np.ndarray:
    """RTK's rotation ``Rz(-in) Rx(-out) Ry(-gantry)`` per view, (N, 3, 3): world -> rotated frame.

    Parameters
    ----------
    params : (N, 9) or (9,) array_like
        RTK parameters (:data:`PARAM_NAMES`), mm and rad.

    Returns
    -------
    (N, 3, 3) ndarray
        The rotations; rows are the detector's u, v and normal (toward the source) in world.

    Raises
    ------
    GeometryError
        Parameters not of shape (N, 9).
    """
    p = as_params(params)
    return rot_z(-p[:, 6]) @ rot_x(-p[:, 5]) @ rot_y(-p[:, 2])


def matrices_mm(params) -> np.ndarray:
    """RTK's 3x4 projection matrices (world mm -> detector mm, homogeneous), (N, 3, 4).

    Equal to ``ThreeDCircularProjectionGeometry.GetMatrix(i)``: the third row is the rotated
    frame's ``z - sid`` (negative in front of the source), the first two rows give
    ``-sdd * (x - sx)`` and ``-sdd * (y - sy)`` plus the offset of the source over the panel.

    Parameters
    ----------
    params : (N, 9) or (9,) array_like
        RTK parameters (:data:`PARAM_NAMES`), mm and rad.

    Returns
    -------
    (N, 3, 4) ndarray
        The matrices, world mm (homogeneous) -> detector mm (homogeneous).

    Raises
    ------
    GeometryError
        Parameters not of shape (N, 9).
    """
    p = as_params(params)
    r = rotation_matrices(p)
    sid, sdd = p[:, 0], p[:, 1]
    px, py, sx, sy = p[:, 3], p[:, 4], p[:, 7], p[:, 8]
    n = p.shape[0]
    m = np.zeros((n, 3, 4))
    m[:, 2, :3] = r[:, 2]
    m[:, 2, 3] = -sid
    for row, s_off, p_off in ((0, sx, px), (1, sy, py)):
        m[:, row, :3] = -sdd[:, None] * r[:, row] + (s_off - p_off)[:, None] * r[:, 2]
        m[:, row, 3] = sdd * s_off - (s_off - p_off) * sid
    return m


def matrices_pixel(params, detector: Detector) -> np.ndarray:
    """3x4 projection matrices from world mm (homogeneous) to pixel indices (u = column, v = row).

    Parameters
    ----------
    params : (N, 9) or (9,) array_like
        RTK parameters (:data:`PARAM_NAMES`), mm and rad.
    detector : Detector
        The panel (pitch and origin).

    Returns
    -------
    (N, 3, 4) ndarray
        The matrices.
    """
    return detector.mm_to_index @ matrices_mm(params)


def euler_from_rotation(r) -> np.ndarray:
    """Invert ``R = Rz(-in) Rx(-out) Ry(-gantry)``: returns (N, 3) ``gantry, out_of_plane, in_plane``.

    Angles are wrapped to [-pi, pi); ``out_of_plane`` lies in [-pi/2, pi/2].

    Parameters
    ----------
    r : (N, 3, 3) or (3, 3) array_like
        Rotations, world -> rotated frame.

    Returns
    -------
    (N, 3) ndarray
        ``gantry``, ``out_of_plane``, ``in_plane``, rad.
    """
    r = np.asarray(r, dtype=float).reshape(-1, 3, 3)
    b = np.arcsin(np.clip(r[:, 2, 1], -1.0, 1.0))  # -out
    c = np.arctan2(-r[:, 2, 0], r[:, 2, 2])  # -gantry
    a = np.arctan2(-r[:, 0, 1], r[:, 1, 1])  # -in
    return np.stack([wrap_angle(-c), wrap_angle(-b), wrap_angle(-a)], -1)


def params_from_matrices_mm(m, *, tol: float = 1e-6) -> np.ndarray:
    """Decompose RTK-style 3x4 matrices (world mm -> detector mm) into the 9 parameters, (N, 9).

    The matrix may carry any non-zero scale. It must be a pinhole camera with square, unskewed
    pixels in mm (equal focal lengths and no skew to within ``tol`` relative), as every
    parameter set of the 9-parameter model gives; otherwise :class:`GeometryError` is raised.

    Parameters
    ----------
    m : (N, 3, 4) or (3, 4) array_like
        Matrices, world mm -> detector mm (homogeneous), any non-zero scale.
    tol : float
        Relative tolerance of unequal focal lengths and skew (default 1e-6).

    Returns
    -------
    (N, 9) ndarray
        RTK parameters (:data:`PARAM_NAMES`), mm and rad.

    Raises
    ------
    GeometryError
        A degenerate matrix, unequal focal lengths or skew beyond ``tol``, or a mirrored detector.
    """
    m = np.asarray(m, dtype=float).reshape(-1, 3, 4)
    out = np.empty((m.shape[0], 9))
    for i, mi in enumerate(m):
        nrm = np.linalg.norm(mi[2, :3])
        if not np.isfinite(nrm) or nrm == 0:
            raise GeometryError(f"view {i}: degenerate projection matrix")
        mi = mi / nrm
        if mi[2, 3] > 0:  # sid = -m[2, 3] must be positive
            mi = -mi
        r2 = mi[2, :3]
        sid = -mi[2, 3]
        d0 = mi[0, :3] @ r2  # sx - px
        d1 = mi[1, :3] @ r2  # sy - py
        a0 = mi[0, :3] - d0 * r2  # -sdd * r0
        a1 = mi[1, :3] - d1 * r2  # -sdd * r1
        f0, f1 = np.linalg.norm(a0), np.linalg.norm(a1)
        if abs(f0 - f1) > tol * max(f0, f1) or abs(a0 @ a1) > tol * f0 * f1:
            raise GeometryError(
                f"view {i}: matrix has unequal focal lengths or skew "
                f"({f0:.6g} vs {f1:.6g} mm, skew {a0 @ a1 / (f0 * f1):.3g}); not a 9-parameter geometry")
        sdd = 0.5 * (f0 + f1)
        r0, r1 = -a0 / f0, -a1 / f1
        rot = np.stack([r0, r1, r2])
        if np.linalg.det(rot) < 0:
            raise GeometryError(f"view {i}: matrix implies a mirrored detector (u x v points away from the source)")
        # Re-orthonormalise (polar decomposition) against round-off.
        uu, _, vt = np.linalg.svd(rot)
        rot = uu @ vt
        sx = (mi[0, 3] + d0 * sid) / sdd
        sy = (mi[1, 3] + d1 * sid) / sdd
        g, out_, in_ = euler_from_rotation(rot)[0]
        out[i] = (sid, sdd, g, sx - d0, sy - d1, out_, in_, sx, sy)
    return out


def params_from_matrices_pixel(m, detector: Detector, **kw) -> np.ndarray:
    """Decompose pixel-index 3x4 matrices into the 9 parameters under the detector's known pitch.

    Parameters
    ----------
    m : (N, 3, 4) or (3, 4) array_like
        Matrices, world mm -> pixel indices (homogeneous), any non-zero scale.
    detector : Detector
        The panel (pitch and origin).
    **kw
        ``tol``, as :func:`params_from_matrices_mm`.

    Returns
    -------
    (N, 9) ndarray
        RTK parameters (:data:`PARAM_NAMES`), mm and rad.

    Raises
    ------
    GeometryError
        As :func:`params_from_matrices_mm`.
    """
    return params_from_matrices_mm(detector.index_to_mm @ np.asarray(m, dtype=float).reshape(-1, 3, 4), **kw)


def params_from_source_detector(source, det_origin, u_axis, v_axis, *, tol: float = 1e-6) -> np.ndarray:
    """9 parameters from world vectors, as RTK's ``AddProjection(source, detector, row, column)``.

    Parameters
    ----------
    source : (N, 3) source positions, mm.
    det_origin : (N, 3) world position of detector coordinate (0, 0) mm.
    u_axis, v_axis : (N, 3) unit vectors of the detector's u (column) and v (row) directions.
    tol : float
        Tolerance of the axes' unit length and orthogonality (default 1e-6).

    Returns
    -------
    (N, 9) ndarray
        RTK parameters (:data:`PARAM_NAMES`), mm and rad.

    Raises
    ------
    GeometryError
        Axes not orthonormal within ``tol``, or the source not on the +normal side of the
        isocentre and of the detector.
    """
    s = np.asarray(source, float).reshape(-1, 3)
    d = np.asarray(det_origin, float).reshape(-1, 3)
    u = np.asarray(u_axis, float).reshape(-1, 3)
    v = np.asarray(v_axis, float).reshape(-1, 3)
    nu, nv = np.linalg.norm(u, axis=1), np.linalg.norm(v, axis=1)
    if np.any(np.abs(nu - 1) > tol) or np.any(np.abs(nv - 1) > tol) or np.any(np.abs(np.sum(u * v, 1)) > tol):
        raise GeometryError("detector u and v axes must be orthonormal")
    w = np.cross(u, v)
    rot = np.stack([u, v, w], axis=1)  # rows: world -> rotated
    ang = euler_from_rotation(rot)
    s_r = np.einsum("nij,nj->ni", rot, s)
    d_r = np.einsum("nij,nj->ni", rot, d)
    sid = s_r[:, 2]
    sdd = sid - d_r[:, 2]
    if np.any(sid <= 0) or np.any(sdd <= 0):
        raise GeometryError("the source must be on the +normal side of the isocentre and of the detector")
    return np.stack([sid, sdd, ang[:, 0], d_r[:, 0], d_r[:, 1], ang[:, 1], ang[:, 2], s_r[:, 0], s_r[:, 1]], -1)


def project_points(matrices, points, *, min_w: float | None = None) -> np.ndarray:
    """Pixel (or detector) positions of world points under one 3x4 matrix or a stack of them.

    Parameters
    ----------
    matrices : (3, 4) or (N, 3, 4) array_like
        Homogeneous projection matrices (world -> (u, v, 1)).
    points : (M, 3) array_like
        World points.
    min_w : float, optional
        Where given, points whose third homogeneous coordinate is at most this in magnitude (on the
        source plane) are NaN; otherwise the division is done as is (inf or NaN there, no warning).

    Returns
    -------
    (M, 2) or (N, M, 2) ndarray
        The projected positions (u, v), one row per point (per matrix, for a stack).

    Notes
    -----
    The one copy of this arithmetic: :meth:`Orbit.project`, detection's camera fits and the
    report's drawing all project through it.
    """
    m = np.asarray(matrices, float)
    x = np.asarray(points, float).reshape(-1, 3)
    h = np.concatenate([x, np.ones((x.shape[0], 1))], 1)
    q = h @ m.T if m.ndim == 2 else np.einsum("nij,mj->nmi", m, h)
    w = q[..., 2:3]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = q[..., :2] / w
    if min_w is not None:
        uv = np.where(np.abs(w) > min_w, uv, np.nan)
    return uv


def camera_centre(matrix) -> np.ndarray:
    """The camera centre (the source, world mm) of a 3x4 projection matrix: the point it projects to
    nothing, ``-M^-1 p4`` (exact for any intrinsics).

    Parameters
    ----------
    matrix : (3, 4) array_like
        A projection matrix (world -> (u, v, 1)).

    Returns
    -------
    (3,) ndarray
        The camera centre.
    """
    m = np.asarray(matrix, float)
    return -np.linalg.solve(m[:, :3], m[:, 3])


# --------------------------------------------------------------------------------------------
# Orbit: N views sharing one detector
# --------------------------------------------------------------------------------------------

@dataclass
class Orbit:
    """The geometry of a scan: one row of 9 RTK parameters per view, and the detector.

    ``params`` columns follow :data:`PARAM_NAMES` (mm and radians).
    """

    params: np.ndarray
    detector: Detector

    def __post_init__(self):
        self.params = as_params(self.params).copy()
        if not np.all(np.isfinite(self.params)):
            raise GeometryError("geometry parameters contain NaN or infinity")
        if np.any(self.params[:, 0] <= 0) or np.any(self.params[:, 1] <= 0):
            raise GeometryError("SID and SDD must be positive")

    # -- construction -------------------------------------------------------------------------
    @classmethod
    def from_matrices(cls, matrices, detector: Detector) -> "Orbit":
        """From pixel-index 3x4 matrices (any scale), decomposed under the detector's pitch.

        Parameters
        ----------
        matrices : (N, 3, 4) array_like
            World mm -> pixel indices (homogeneous).
        detector : Detector
            The panel.

        Returns
        -------
        Orbit
            The orbit.

        Raises
        ------
        GeometryError
            As :func:`params_from_matrices_mm`.
        """
        return cls(params_from_matrices_pixel(matrices, detector), detector)

    @classmethod
    def from_source_detector(cls, source, det_origin, u_axis, v_axis, detector: Detector) -> "Orbit":
        """From world vectors per view, as RTK's ``AddProjection`` (:func:`params_from_source_detector`).

        Parameters
        ----------
        source : (N, 3) array_like
            Source positions, mm.
        det_origin : (N, 3) array_like
            World position of detector coordinate (0, 0), mm.
        u_axis, v_axis : (N, 3) array_like
            Unit vectors of the detector's u (column) and v (row) directions.
        detector : Detector
            The panel.

        Returns
        -------
        Orbit
            The orbit.

        Raises
        ------
        GeometryError
            As :func:`params_from_source_detector`.
        """
        return cls(params_from_source_detector(source, det_origin, u_axis, v_axis), detector)

    @classmethod
    def from_rtk_degrees(cls, table: dict, detector: Detector) -> "Orbit":
        """From a dict of RTK parameter arrays with angles in degrees (keys: :data:`PARAM_NAMES`).

        Parameters
        ----------
        table : dict
            ``{name: (N,) array or scalar}``, mm and deg; a parameter not given is 0.
        detector : Detector
            The panel.

        Returns
        -------
        Orbit
            The orbit (angles in rad).

        Raises
        ------
        GeometryError
            An unknown parameter name, or parameters the orbit refuses (non-finite, SID or SDD not
            positive).
        """
        n = max(np.size(v) for v in table.values())
        p = np.zeros((n, 9))
        for k, v in table.items():
            if k not in _IDX:
                raise GeometryError(f"unknown geometry parameter {k!r}")
            p[:, _IDX[k]] = np.radians(v) if k in ANGLE_PARAMS else v
        return cls(p, detector)

    # -- basic access -------------------------------------------------------------------------
    def __len__(self) -> int:
        return self.params.shape[0]

    def __getitem__(self, idx) -> "Orbit":
        p = self.params[idx]
        return Orbit(np.atleast_2d(p), self.detector)

    def __iter__(self) -> Iterator["Orbit"]:
        for i in range(len(self)):
            yield self[i]

    def param(self, name: str) -> np.ndarray:
        """One parameter's column.

        Parameters
        ----------
        name : str
            One of :data:`PARAM_NAMES`.

        Returns
        -------
        (N,) ndarray
            Its values per view (a view of ``params``), mm or rad.
        """
        return self.params[:, _IDX[name]]

    def rtk_degrees(self) -> dict[str, np.ndarray]:
        """The 9 parameters as a dict with angles in degrees, RTK's file convention (mod 360 not applied).

        Returns
        -------
        dict
            ``{name: (N,) ndarray}`` for :data:`PARAM_NAMES`, mm and deg.
        """
        return {n: (np.degrees(self.params[:, i]) if n in ANGLE_PARAMS else self.params[:, i].copy())
                for i, n in enumerate(PARAM_NAMES)}

    # -- matrices -----------------------------------------------------------------------------
    def rotations(self) -> np.ndarray:
        """Each view's rotation, world -> rotated frame (:func:`rotation_matrices`).

        Returns
        -------
        (N, 3, 3) ndarray
            Rows: the detector's u, v and normal (toward the source) in world.
        """
        return rotation_matrices(self.params)

    def matrices_mm(self) -> np.ndarray:
        """RTK's projection matrices, world mm -> detector mm (:func:`matrices_mm`).

        Returns
        -------
        (N, 3, 4) ndarray
            The matrices.
        """
        return matrices_mm(self.params)

    def matrices(self) -> np.ndarray:
        """(N, 3, 4) world mm -> pixel indices.

        Returns
        -------
        (N, 3, 4) ndarray
            The matrices (:func:`matrices_pixel`).
        """
        return matrices_pixel(self.params, self.detector)

    def project(self, points) -> np.ndarray:
        """Project world points (M, 3) in every view: (N, M, 2) pixel indices (u, v).

        Parameters
        ----------
        points : (M, 3) array_like
            World points, mm.

        Returns
        -------
        (N, M, 2) ndarray
            Pixel indices (u = column, v = row).
        """
        return project_points(self.matrices(), points)

    # -- physical form ------------------------------------------------------------------------
    def source_positions(self) -> np.ndarray:
        """(N, 3) world source positions, mm.

        Returns
        -------
        (N, 3) ndarray
            The positions, mm.
        """
        p = self.params
        s_r = np.stack([p[:, 7], p[:, 8], p[:, 0]], -1)
        return np.einsum("nji,nj->ni", self.rotations(), s_r)

    def detector_axes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World unit vectors (u, v, normal toward the source), each (N, 3).

        Returns
        -------
        u, v, normal : (N, 3) ndarray
            The detector's axes in world.
        """
        r = self.rotations()
        return r[:, 0, :], r[:, 1, :], r[:, 2, :]

    def detector_origins(self) -> np.ndarray:
        """(N, 3) world position of detector coordinate (0, 0) mm.

        Returns
        -------
        (N, 3) ndarray
            The positions, mm.
        """
        p = self.params
        d_r = np.stack([p[:, 3], p[:, 4], p[:, 0] - p[:, 1]], -1)
        return np.einsum("nji,nj->ni", self.rotations(), d_r)

    def pixel_to_world(self, u, v) -> np.ndarray:
        """World position of pixel indices (u, v) on each view's panel: (N, ..., 3).

        Parameters
        ----------
        u, v : float or array_like
            Pixel indices (column, row), of one shape.

        Returns
        -------
        (N, ..., 3) ndarray
            World positions, mm, per view and per pixel.
        """
        u = np.asarray(u, float)
        v = np.asarray(v, float)
        du, dv, _ = self.detector_axes()
        d = self.detector
        um = d.origin_u + u * d.pitch_u
        vm = d.origin_v + v * d.pitch_v
        o = self.detector_origins()
        ex = (Ellipsis,) + (None,) * u.ndim + (slice(None),)
        return o[ex] + um[None, ..., None] * du[ex] + vm[None, ..., None] * dv[ex]

    def detector_centers(self) -> np.ndarray:
        """(N, 3) world position of the panel's physical centre.

        Returns
        -------
        (N, 3) ndarray
            The positions, mm.
        """
        c = self.detector.center_mm
        du, dv, _ = self.detector_axes()
        return self.detector_origins() + c[0] * du + c[1] * dv

    def piercing_points(self) -> np.ndarray:
        """(N, 2) pixel indices (u0, v0) of the foot of the perpendicular from the source on the panel.

        Returns
        -------
        (N, 2) ndarray
            Pixel indices.
        """
        p = self.params
        mm = np.stack([p[:, 7] - p[:, 3], p[:, 8] - p[:, 4], np.ones(len(self))], -1)
        return (mm @ self.detector.mm_to_index.T)[:, :2]

    def source_gantry_angles(self) -> np.ndarray:
        """(N,) azimuth of the source about the rotation axis (y), radians: ``atan2(x_s, z_s)``.

        Returns
        -------
        (N,) ndarray
            The azimuths, rad.
        """
        s = self.source_positions()
        return np.arctan2(s[:, 0], s[:, 2])

    def detector_rotations(self) -> np.ndarray:
        """(N, 3) detector rotations ``eta, theta, phi`` (radians) relative to the ideal panel.

        The ideal panel at gantry angle ``g`` (the source azimuth) has axes ``Ry(g) (ex, ey, ez)``.
        The actual axes are ``Ry(g) Ry(phi) Rx(theta) Rz(eta) (ex, ey, ez)``: ``eta`` is the
        in-plane rotation about the detector normal, ``theta`` the tilt about the u (lateral)
        axis and ``phi`` the tilt about the v (axial) axis. In RTK terms ``eta = in_plane``,
        ``theta = out_of_plane`` and ``phi = gantry - source azimuth``.

        Returns
        -------
        (N, 3) ndarray
            ``eta``, ``theta``, ``phi``, rad.
        """
        p = self.params
        phi = wrap_angle(p[:, 2] - self.source_gantry_angles())
        return np.stack([p[:, 6], p[:, 5], phi], -1)

    def physical(self) -> dict[str, np.ndarray]:
        """Physical quantities per view, mm and radians (see :meth:`detector_rotations`).

        Returns
        -------
        dict
            ``source_position``, ``detector_center`` ((N, 3) mm), ``eta``, ``theta``, ``phi`` (rad),
            ``piercing_u``, ``piercing_v`` (px), ``sid``, ``sdd``, ``source_isocentre_distance``
            (mm) and ``gantry_angle`` (rad, the source's azimuth), each per view.
        """
        src = self.source_positions()
        det = self.detector_centers()
        pp = self.piercing_points()
        rot = self.detector_rotations()
        return {
            "source_position": src,
            "detector_center": det,
            "eta": rot[:, 0],
            "theta": rot[:, 1],
            "phi": rot[:, 2],
            "piercing_u": pp[:, 0],
            "piercing_v": pp[:, 1],
            "sid": self.param("sid").copy(),
            "sdd": self.param("sdd").copy(),
            "source_isocentre_distance": np.linalg.norm(src, axis=1),
            "gantry_angle": self.source_gantry_angles(),
        }


# --------------------------------------------------------------------------------------------
# Orbit generators
# --------------------------------------------------------------------------------------------

def circular_orbit(
    n_views: int,
    detector: Detector,
    *,
    sid: float = 1000.0,
    sdd: float = 1536.0,
    arc_deg: float = 360.0,
    start_deg: float = 0.0,
    lateral_offset: float = 0.0,
    direction: int = 1,
) -> Orbit:
    """The ideal circular orbit: ``n_views`` equally spaced over ``arc_deg`` (end excluded for 360).

    ``lateral_offset`` (mm) shifts the panel along u for a half-fan scan (RTK's ProjectionOffsetX).
    ``direction`` is +1 (gantry angle increasing) or -1.

    Parameters
    ----------
    n_views : int
        Number of views (>= 1).
    detector : Detector
        The panel.
    sid, sdd : float
        Source to isocentre and source to detector, mm (default 1000, 1536; 0 < SID < SDD).
    arc_deg : float
        The arc, deg (default 360: the last view one step short of the first).
    start_deg : float
        Gantry angle of the first view, deg (default 0).
    lateral_offset : float
        RTK's ProjectionOffsetX of every view, mm (default 0).
    direction : int
        +1 or -1 (default +1).

    Returns
    -------
    Orbit
        The orbit.

    Raises
    ------
    GeometryError
        No views, a direction other than +1 / -1, or not 0 < SID < SDD.
    """
    if n_views < 1:
        raise GeometryError("an orbit needs at least one view")
    if direction not in (1, -1):
        raise GeometryError("direction must be +1 or -1")
    if not (0 < sid < sdd and np.isfinite(sdd)):
        raise GeometryError(f"need 0 < SID < SDD (the detector beyond the isocentre), got SID {sid} mm, SDD {sdd} mm")
    full = abs(abs(arc_deg) - 360.0) < 1e-9
    step = arc_deg / n_views if (full or n_views == 1) else arc_deg / (n_views - 1)
    ang = np.radians(start_deg + direction * step * np.arange(n_views))
    p = np.zeros((n_views, 9))
    p[:, 0], p[:, 1], p[:, 2], p[:, 3] = sid, sdd, ang, lateral_offset
    return Orbit(p, detector)


def transform_orbit(orbit: Orbit, rotation, translation) -> Orbit:
    """The same physical orbit expressed in a new frame with ``x_new = rotation @ x_old + translation``.

    Parameters
    ----------
    orbit : Orbit
        The orbit.
    rotation : (3, 3) array_like
        The rotation.
    translation : (3,) array_like
        The translation, mm.

    Returns
    -------
    Orbit
        The orbit in the new frame, on the same detector.
    """
    q = np.asarray(rotation, float).reshape(3, 3)
    t = np.asarray(translation, float).reshape(3)
    src = orbit.source_positions() @ q.T + t
    org = orbit.detector_origins() @ q.T + t
    u, v, _ = orbit.detector_axes()
    return Orbit.from_source_detector(src, org, u @ q.T, v @ q.T, orbit.detector)

"""The groups several files share (``docs/FORMAT.md``): an orbit (:func:`write_orbit`,
:func:`read_orbit`; :func:`check_same_scan` for two orbits of one scan) and a phantom
(:func:`write_phantom`, :func:`read_phantom`)."""

from __future__ import annotations

import h5py
import numpy as np

from ..errors import CbctcalError
from ..geometry import ANGLE_PARAMS, PARAM_NAMES, Detector, Orbit
from ..phantom import Phantom, phantom_from_json
from .common import FormatError
from .datasets import attr_str, dataset_name, read_dataset, read_scalar, put


def write_orbit(group: h5py.Group, orbit: Orbit) -> None:
    """An orbit: the 9 RTK parameters per view (mm, degrees), the detector and the pixel matrices.

    Parameters
    ----------
    group : h5py.Group
        An empty group (``/geometry``, ``/truth/geometry``, ...), laid out as docs/FORMAT.md says.
    orbit : Orbit
        The geometry.
    """
    group.attrs["convention"] = "RTK ThreeDCircularProjectionGeometry; IEC 61217 fixed frame; see docs/GEOMETRY.md"
    table = orbit.rtk_degrees()
    for n in PARAM_NAMES:
        put(group, n, table[n], "deg" if n in ANGLE_PARAMS else "mm")
    put(group, "matrices", orbit.matrices(), "px per homogeneous mm",
        description="world (x, y, z, 1) mm -> (u, v, 1) pixel indices; u = column, v = row, (0, 0) = first pixel centre")
    d = group.create_group("detector")
    put(d, "n_u", orbit.detector.n_u, "px", description="columns")
    put(d, "n_v", orbit.detector.n_v, "px", description="rows")
    for k in ("pitch_u", "pitch_v"):
        put(d, k, getattr(orbit.detector, k), "mm")
    for k in ("origin_u", "origin_v"):
        put(d, k, getattr(orbit.detector, k), "mm", description="detector coordinate of pixel (0, 0)")


def read_orbit(group: h5py.Group, path: str = "") -> Orbit:
    """An orbit written by :func:`write_orbit`: every dataset checked (type, shape, finite, range).

    Parameters
    ----------
    group : h5py.Group
        The orbit's group.
    path : str
        The file's name, for messages.

    Returns
    -------
    Orbit
        The geometry (angles converted to radians inside).

    Raises
    ------
    FormatError
        A missing detector or parameter, a wrong type or shape, NaN or infinity, views of
        unequal number or none, or values out of range (the limits ``cbctcal import`` applies
        too: :func:`cbctcal.validate.check_orbit_values`, :data:`~cbctcal.validate.PITCH_MAX_MM`,
        :data:`~cbctcal.validate.PANEL_MAX_PX`, :data:`~cbctcal.validate.LENGTH_MAX_MM`).
    """
    from ..validate import LENGTH_MAX_MM, PANEL_MAX_PX, PITCH_MAX_MM, check_orbit_values

    d = group.get("detector")
    if d is None:
        raise FormatError(f"{path}: {group.name} has no detector")
    if not isinstance(d, h5py.Group):
        raise FormatError(f"{path}: {group.name}/detector is a dataset, not a group")
    det = Detector(read_scalar(d, "n_u", path, 1, PANEL_MAX_PX, integer=True),
                   read_scalar(d, "n_v", path, 1, PANEL_MAX_PX, integer=True),
                   read_scalar(d, "pitch_u", path, 0, PITCH_MAX_MM, lo_open=True),
                   read_scalar(d, "pitch_v", path, 0, PITCH_MAX_MM, lo_open=True),
                   read_scalar(d, "origin_u", path, -LENGTH_MAX_MM, LENGTH_MAX_MM),
                   read_scalar(d, "origin_v", path, -LENGTH_MAX_MM, LENGTH_MAX_MM))
    table = {}
    for n in PARAM_NAMES:
        a = read_dataset(group, n, path, finite=True)
        if a.ndim > 1:
            raise FormatError(f"{path}: {dataset_name(group, n)} has shape {a.shape}, expected (N,)")
        table[n] = np.atleast_1d(a).astype(float)
    lengths = {len(v) for v in table.values()}
    if len(lengths) != 1:
        raise FormatError(f"{path}: the datasets of {group.name} list different numbers of views "
                          f"({', '.join(f'{k} {len(v)}' for k, v in table.items())})")
    if lengths == {0}:
        raise FormatError(f"{path}: {group.name} has no views")
    check_orbit_values(table, path, name=lambda n: dataset_name(group, n), error=FormatError)
    return Orbit.from_rtk_degrees(table, det)


class ScanMismatchError(FormatError):
    """Two files that should describe one scan (a flexmap and the scan it is applied to, the
    inputs of a report) describe different ones."""


def check_same_scan(a: Orbit, b: Orbit, what_a: str, what_b: str, *, angle_tol_deg: float | None = None,
                    length_tol_mm: float | None = 1.0) -> None:
    """Refuse two orbits that are not the nominal orbit of one scan (or of one reproducible protocol).

    Compared view by view: the number of views, the panel (columns, rows, pitch, origin), every
    angle (gantry, out-of-plane, in-plane: wrapped, within ``angle_tol_deg``, default 0.5 deg or a
    quarter of the gantry step if that is smaller) and, unless ``length_tol_mm`` is None, SID, SDD
    and the source and panel offsets (within ``length_tol_mm``). A flexmap made from a 180 deg scan,
    or from one that started at 0 deg, applied to a 360 deg scan or one starting at 90 deg, fails.
    Pass a calibrated orbit (not a nominal one) with ``length_tol_mm=None`` and a loose angle
    tolerance: it differs from its nominal orbit by the flex.

    Raises :class:`ScanMismatchError` naming ``what_a`` and ``what_b`` and the first difference.

    Parameters
    ----------
    a, b : Orbit
        The two orbits.
    what_a, what_b : str
        What each is, for the message (e.g. ``"flexmap f.h5"``, ``"scan s.h5"``).
    angle_tol_deg : float, optional
        Angle tolerance, deg; default 0.5 deg or a quarter of ``b``'s gantry step if smaller.
    length_tol_mm : float or None
        Distance and offset tolerance, mm; None: lengths not compared.

    Raises
    ------
    ScanMismatchError
        The first difference found.
    """
    from ..geometry import wrap_angle

    head = f"{what_a} and {what_b} are not from one scan"
    if len(a) != len(b):
        raise ScanMismatchError(f"{head}: {len(a)} views against {len(b)}")
    da, db = a.detector, b.detector
    if (da.n_u, da.n_v) != (db.n_u, db.n_v) or not np.allclose([da.pitch_u, da.pitch_v], [db.pitch_u, db.pitch_v],
                                                               rtol=1e-6, atol=0):
        raise ScanMismatchError(f"{head}: panel {da.n_u} x {da.n_v} px at {da.pitch_u:g} x {da.pitch_v:g} mm against "
                                f"{db.n_u} x {db.n_v} px at {db.pitch_u:g} x {db.pitch_v:g} mm")
    if not np.allclose([da.origin_u, da.origin_v], [db.origin_u, db.origin_v], rtol=0, atol=1e-3 * da.pitch_u):
        raise ScanMismatchError(f"{head}: panel origin ({da.origin_u:g}, {da.origin_v:g}) mm against "
                                f"({db.origin_u:g}, {db.origin_v:g}) mm")
    if angle_tol_deg is None:
        g = np.sort(np.mod(b.param("gantry"), 2 * np.pi))
        step = float(np.median(np.diff(g))) if len(g) > 1 else np.inf
        angle_tol_deg = min(0.5, np.degrees(step) / 4) if step > 0 else 0.5
    for name in ANGLE_PARAMS:
        d = np.degrees(np.abs(wrap_angle(a.param(name) - b.param(name))))
        if d.max() > angle_tol_deg:
            i = int(np.flatnonzero(d > angle_tol_deg)[0])
            raise ScanMismatchError(f"{head}: view {i} {name} {np.degrees(a.param(name)[i]) % 360:.4g} deg against "
                                    f"{np.degrees(b.param(name)[i]) % 360:.4g} deg (tolerance {angle_tol_deg:.3g} deg)")
    if length_tol_mm is not None:
        for name in PARAM_NAMES:
            if name in ANGLE_PARAMS:
                continue
            d = np.abs(a.param(name) - b.param(name))
            if d.max() > length_tol_mm:
                i = int(np.flatnonzero(d > length_tol_mm)[0])
                raise ScanMismatchError(f"{head}: view {i} {name} {a.param(name)[i]:.6g} mm against "
                                        f"{b.param(name)[i]:.6g} mm (tolerance {length_tol_mm:g} mm)")


def write_phantom(group: h5py.Group, phantom: Phantom) -> None:
    """A phantom: its JSON description (docs/PHANTOM.md) and its BBs, as placed and in its own frame.

    Parameters
    ----------
    group : h5py.Group
        An empty group (``/phantom``).
    phantom : Phantom
        The phantom, with its pose.
    """
    group.attrs["phantom_json"] = phantom.to_json()
    group.attrs["name"] = phantom.name
    put(group, "bb_positions", phantom.world_bbs(), "mm", frame="fixed (world) frame, after the pose")
    put(group, "bb_positions_phantom", phantom.bb_positions, "mm", frame="phantom frame")
    put(group, "bb_diameters", phantom.bb_diameters, "mm")
    put(group, "bb_labels", phantom.bb_labels, "1", columns="ring, index; ring -1 = marker")


def read_phantom(group: h5py.Group, path: str = "") -> Phantom:
    """The phantom :func:`write_phantom` wrote, from its JSON description (checked as a phantom file is).

    Parameters
    ----------
    group : h5py.Group
        The phantom's group.
    path : str
        The file's name, for messages.

    Returns
    -------
    Phantom
        The phantom, with its pose.

    Raises
    ------
    FormatError
        No description, or one that is not a valid phantom.
    """
    if "phantom_json" not in group.attrs:
        raise FormatError(f"{path}: {group.name} holds no phantom description")
    text = attr_str(group, "phantom_json", path)
    try:
        return phantom_from_json(text)
    except CbctcalError as e:
        raise FormatError(f"{path}: {group.name}: {e}") from None

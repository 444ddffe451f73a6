"""The nominal geometry (what the machine believes) from flags: a circular orbit of SID, SDD, pixel
pitch, detector origin and offset, start angle and step or an angles file, and direction
(:func:`orbit_from_flags`, :func:`read_angles_file`); and the check that gantry angles advance, which
every source of a nominal geometry passes (:func:`check_angles_advance`). All conventions are
:mod:`cbctcal.geometry`'s.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..errors import one_line
from ..geometry import Detector, Orbit
from .common import ImportFormatError

#: The gantry's directions of rotation, as `import --direction` words them (ccw: angle increasing).
DIRECTIONS = ("ccw", "cw")


def read_angles_file(path: str | Path) -> np.ndarray:
    """Gantry angles in degrees, one per projection: whitespace/comma separated, '#' comments.

    Parameters
    ----------
    path : str or Path
        The text file (``--angles``).

    Returns
    -------
    ndarray, (N,)
        The angles, deg.

    Raises
    ------
    ImportFormatError
        A missing or unreadable file, a value that is not a finite number, or no angles.
    """
    p = Path(path)
    if not p.is_file():
        raise ImportFormatError(f"angles file {p}: no such file")
    vals: list[float] = []
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise ImportFormatError(f"angles file {p}: cannot read it ({one_line(e)})") from None
    for ln, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        for tok in re.split(r"[\s,;]+", line):
            if not tok:
                continue
            try:
                v = float(tok)
            except ValueError:
                raise ImportFormatError(f"angles file {p}, line {ln}: {tok!r} is not a number") from None
            if not np.isfinite(v):
                raise ImportFormatError(f"angles file {p}, line {ln}: {tok!r} is not finite")
            vals.append(v)
    if not vals:
        raise ImportFormatError(f"angles file {p} holds no angles")
    return np.array(vals)


def orbit_from_flags(n_views: int, detector: Detector, *, sid: float, sdd: float, start_deg: float = 0.0,
                     step_deg: float | None = None, angles_deg=None, direction: int = 1,
                     detector_offset=(0.0, 0.0)) -> Orbit:
    """A circular nominal orbit: RTK parameters with the given gantry angles (degrees).

    Parameters
    ----------
    n_views : int
        The number of projections.
    detector : Detector
        The panel.
    sid, sdd : float
        Source-isocentre and source-detector distances, mm (``0 < sid < sdd``).
    start_deg : float
        The first gantry angle, deg.
    step_deg : float, optional
        The step between views, deg; default 360 / ``n_views``.
    angles_deg : array_like, optional
        Every view's gantry angle, deg (``--angles``); replaces start, step and direction.
    direction : int
        +1 (counter-clockwise) or -1 (clockwise).
    detector_offset : (float, float)
        RTK ProjectionOffsetX/Y of every view, mm.

    Returns
    -------
    Orbit
        The nominal orbit (no out-of-plane or in-plane angle, no source offset).

    Raises
    ------
    ImportFormatError
        Angles that do not number ``n_views`` or do not advance, a bad direction, a step or start
        not finite, or not ``0 < sid < sdd``.
    """
    if angles_deg is not None:
        g = np.asarray(angles_deg, float)
        if g.size != n_views:
            raise ImportFormatError(f"the angles file gives {g.size} angles for {n_views} projections")
    else:
        if direction not in (1, -1):
            raise ImportFormatError("direction must be +1 (ccw) or -1 (cw)")
        step = 360.0 / n_views if step_deg is None else float(step_deg)
        if not (np.isfinite(step) and np.isfinite(start_deg)):
            raise ImportFormatError(f"--start and --step must be finite, got {start_deg} and {step}")
        if n_views > 1 and step == 0:
            raise ImportFormatError(f"--step 0: all {n_views} projections would be at {start_deg:g} deg; the gantry "
                                    "angle must advance (give the step, or --angles FILE)")
        g = start_deg + direction * step * np.arange(n_views)
    check_angles_advance(g, "the gantry angles")
    if not (sid > 0 and sdd > sid):
        raise ImportFormatError(f"need 0 < SID < SDD, got SID {sid} mm, SDD {sdd} mm")
    table = {"sid": np.full(n_views, float(sid)), "sdd": np.full(n_views, float(sdd)), "gantry": g,
             "proj_offset_x": np.full(n_views, float(detector_offset[0])),
             "proj_offset_y": np.full(n_views, float(detector_offset[1]))}
    return Orbit.from_rtk_degrees(table, detector)


def check_angles_advance(g_deg, what: str) -> None:
    """Refuse gantry angles (deg) that do not advance: all equal (a misspelt angle tag read as 0, a
    zero step), which would calibrate every view against the same nominal gantry.

    Parameters
    ----------
    g_deg : array_like
        Gantry angles, deg.
    what : str
        Where they come from, for the message.

    Raises
    ------
    ImportFormatError
        More than one angle, all within 1e-6 deg of each other.
    """
    g = np.asarray(g_deg, float)
    if g.size > 1 and float(np.ptp(g)) < 1e-6:
        raise ImportFormatError(f"{what}: all {g.size} projections are at {g[0]:g} deg; the gantry angle must advance")

"""The nominal geometry from an RTK ``ThreeDCircularProjectionGeometry`` XML file, read as RTK's
reader reads it (:func:`read_rtk_geometry`), with the projection image's origin and spacing given as
flags as RTK needs them (:func:`orbit_from_rtk_xml`). All conventions are :mod:`cbctcal.geometry`'s.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from ..geometry import PARAM_NAMES, Detector, GeometryError, Orbit
from .common import ImportFormatError, xml_float, xml_root
from .nominal import check_angles_advance

#: RTK XML element -> our parameter name (RTK's reader compares names case-insensitively).
RTK_XML_PARAMS = {
    "sourcetoisocenterdistance": "sid",
    "sourcetodetectordistance": "sdd",
    "gantryangle": "gantry",
    "angle": "gantry",  # RTK's backward-compatible name
    "projectionoffsetx": "proj_offset_x",
    "projectionoffsety": "proj_offset_y",
    "outofplaneangle": "out_of_plane",
    "inplaneangle": "in_plane",
    "sourceoffsetx": "source_offset_x",
    "sourceoffsety": "source_offset_y",
}


#: The other elements RTK's reader knows (rtkThreeDCircularProjectionGeometryXMLFileReader): read
#: and checked (the cylindrical radius), or read and not used here (the collimation).
RTK_XML_OTHER = ("RadiusCylindricalDetector", "CollimationUInf", "CollimationUSup", "CollimationVInf",
                 "CollimationVSup", "Matrix", "Projection")
RTK_XML_KNOWN = ("SourceToIsocenterDistance", "SourceToDetectorDistance", "GantryAngle", "Angle", "ProjectionOffsetX",
                 "ProjectionOffsetY", "OutOfPlaneAngle", "InPlaneAngle", "SourceOffsetX", "SourceOffsetY") + RTK_XML_OTHER


def _unknown_tag(tag: str, where: str) -> ImportFormatError:
    import difflib

    near = difflib.get_close_matches(tag.lower(), [k.lower() for k in RTK_XML_KNOWN], n=1, cutoff=0.6)
    hint = f" (did you mean <{next(k for k in RTK_XML_KNOWN if k.lower() == near[0])}>?)" if near else ""
    return ImportFormatError(f"{where}: unknown element <{tag}>{hint}; RTK would ignore it and read the parameter "
                             "as 0. Known: " + ", ".join(RTK_XML_KNOWN))


def read_rtk_geometry(path: str | Path) -> tuple[np.ndarray, np.ndarray | None, dict]:
    """Read an RTK ``ThreeDCircularProjectionGeometry`` XML file (version 2 or 3).

    Returns ``(table, matrices, notes)``: ``table`` (N, 9) in :data:`PARAM_NAMES` order with angles
    in degrees, ``matrices`` (N, 3, 4) as written in the file (world mm -> detector mm; NaN where a
    projection has none) and notes on what was ignored. As RTK's reader does, a parameter given at
    the top applies to every projection and one given in a projection stays in force for the
    following ones; parameters never given are 0.

    Parameters
    ----------
    path : str or Path
        The XML file.

    Returns
    -------
    table : ndarray, (N, 9)
        RTK parameters per projection, mm and deg.
    matrices : ndarray, (N, 3, 4)
        The file's ``<Matrix>`` per projection (NaN where none).
    notes : dict
        ``version``, ``projections`` and any ``ignored_elements``.

    Raises
    ------
    ImportFormatError
        A missing, unreadable or malformed file, another root element or version, an unknown
        element (the near miss suggested), a value that is not a finite number, a malformed
        matrix, a cylindrical detector, no projection, angles that do not advance, or a parallel
        beam (SDD 0).
    """
    p = Path(path)
    root = xml_root(p, "RTK geometry")
    if root.tag != "RTKThreeDCircularGeometry":
        raise ImportFormatError(f"RTK geometry {p}: root element is <{root.tag}>, expected <RTKThreeDCircularGeometry>")
    try:
        version = int(root.attrib.get("version", "0"))
    except ValueError:
        version = 0
    if version not in (2, 3):
        raise ImportFormatError(f"RTK geometry {p}: version {root.attrib.get('version')!r} not supported (2 or 3)")
    state = {n: 0.0 for n in PARAM_NAMES}
    rows, mats, ignored = [], [], set()

    def take(el: ET.Element, where: str) -> None:
        tag = el.tag.lower()
        if tag in RTK_XML_PARAMS:
            state[RTK_XML_PARAMS[tag]] = xml_float(el, where)
        elif tag == "radiuscylindricaldetector":
            if xml_float(el, where) != 0.0:
                raise ImportFormatError(f"RTK geometry {p}: cylindrical detectors (RadiusCylindricalDetector) "
                                        "are not supported; cbctcal models a flat panel")
        elif tag.startswith("collimation") and tag in {k.lower() for k in RTK_XML_OTHER}:
            ignored.add(el.tag)  # read by RTK, not used by cbctcal: noted
        elif tag != "matrix":
            raise _unknown_tag(el.tag, where)

    for el in root:
        if el.tag.lower() != "projection":
            take(el, f"RTK geometry {p}")
            continue
        where = f"RTK geometry {p}, projection {len(rows)}"
        m = None
        for sub in el:
            if sub.tag.lower() == "matrix":
                try:
                    vals = [float(t) for t in (sub.text or "").split()]
                except ValueError:
                    raise ImportFormatError(f"{where}: <Matrix> holds a non-number") from None
                if len(vals) != 12:
                    raise ImportFormatError(f"{where}: <Matrix> has {len(vals)} numbers, expected 12")
                if not np.all(np.isfinite(vals)):  # NaN would switch the matrix check off
                    raise ImportFormatError(f"{where}: <Matrix> holds NaN or infinity")
                m = np.array(vals).reshape(3, 4)
            else:
                take(sub, where)
        rows.append([state[n] for n in PARAM_NAMES])
        mats.append(m if m is not None else np.full((3, 4), np.nan))
    if not rows:
        raise ImportFormatError(f"RTK geometry {p} holds no <Projection>")
    table = np.array(rows)
    check_angles_advance(table[:, PARAM_NAMES.index("gantry")], f"RTK geometry {p}")
    if np.any(table[:, 1] == 0):
        raise ImportFormatError(f"RTK geometry {p}: SourceToDetectorDistance 0 is RTK's parallel beam; "
                                "cbctcal needs a cone-beam geometry")
    notes = {"version": version, "projections": len(rows)}
    if ignored:
        notes["ignored_elements"] = sorted(ignored)
    return table, np.array(mats), notes


def orbit_from_rtk_xml(path: str | Path, detector: Detector) -> tuple[Orbit, dict]:
    """The nominal orbit from an RTK XML file; each ``<Matrix>`` is checked against the parameters.

    RTK's own reader refuses a file whose matrix differs from the one its parameters give by more
    than 0.001 in any entry; so does this.

    Parameters
    ----------
    path : str or Path
        The XML file.
    detector : Detector
        The panel (the XML holds no image origin or spacing).

    Returns
    -------
    orbit : Orbit
        The nominal orbit.
    notes : dict
        :func:`read_rtk_geometry`'s notes, with ``matrix_max_difference`` and
        ``projections_with_matrix``.

    Raises
    ------
    ImportFormatError
        What :func:`read_rtk_geometry` refuses, parameters beyond what a cbctcal file holds or
        with SDD <= SID (:func:`cbctcal.validate.check_orbit_values`), parameters that are not a
        valid geometry, or a matrix that disagrees with its parameters.
    """
    from ..validate import check_orbit_values

    table, mats, notes = read_rtk_geometry(path)
    deg = {n: table[:, i] for i, n in enumerate(PARAM_NAMES)}
    check_orbit_values(deg, f"RTK geometry {path}", view=lambda k: f"projection {k}", sdd_beyond_sid=True,
                       error=ImportFormatError)
    try:
        orbit = Orbit.from_rtk_degrees(deg, detector)
    except GeometryError as e:
        raise ImportFormatError(f"RTK geometry {path}: {e}") from None
    ours = orbit.matrices_mm()
    have = ~np.isnan(mats[:, 0, 0])  # a projection without <Matrix> (a given one is finite: read_rtk_geometry)
    if have.any():
        err = np.abs(mats[have] - ours[have]).max(axis=(1, 2))
        if not np.all(err <= 1e-3):  # NaN fails too
            i = int(np.flatnonzero(have)[np.argmax(err)])
            raise ImportFormatError(f"RTK geometry {path}: projection {i}'s <Matrix> does not match its parameters "
                                    f"(largest difference {err.max():.3g}); the file is inconsistent")
        notes["matrix_max_difference"] = float(err.max())
    notes["projections_with_matrix"] = int(have.sum())
    return orbit, notes

"""The nominal geometry the machines write, as RTK's geometry readers read it (docs/INTEROP.md).

* **Varian OBI** (``.hnd`` / ``.hnc`` frames): the acquisition's XML information file gives, by
  element name anywhere in the file (case-insensitive, the last one wins), ``CalibratedSAD``
  (SID), ``CalibratedSID`` (SDD), ``CalibratedDetectorOffsetX`` / ``Y`` and, for ``FanType``
  ``HalfFan``, ``DetectorPosLat`` added to the X offset; each frame's gantry angle is its header's
  CT projection angle, as is (RTK's ``VarianObiGeometryReader``). ``FanType`` must be ``HalfFan``
  or ``FullFan`` (RTK reads any other value as a full fan); white space around ``HalfFan`` is
  read as a half fan with a warning (RTK compares the text with its white space: a full fan).
* **Varian TrueBeam / ProBeam** (``.xim`` frames): ``Scan.xml`` gives ``SAD`` (SID) and ``SID``
  (SDD); each frame's gantry angle is ``180 - KVSourceRtn`` and its panel offsets are
  ``KVDetectorLat`` and ``KVDetectorLng`` (cm, so x 10 to mm) (RTK's
  ``VarianProBeamGeometryReader``).
* **Elekta XVI 5** (``_Frames.xml``): one ``<Frame>`` per projection; at each frame's end the
  current ``GantryAngle`` (+ 360 if negative), ``-UCentre`` and ``-VCentre`` (the panel centre,
  negated into RTK's offsets) make a projection; SID 1000 mm and SDD 1536 mm (not in the file)
  (RTK's ``ElektaXVI5GeometryXMLFileReader``). Every frame must give the three (RTK keeps the
  frame before's value of a missing or misspelt one: ``<GantryAngel>`` reads as the previous
  angle); an element near one of their names is refused with the near miss. Pixel pitch of HIS
  frames: ``409.6 / size`` mm per axis
  (RTK's ``HisImageIO``).

The per-frame panel offsets are the vendor's own correction of the panel position (Elekta's
U/V centres from its flexmap calibration, Varian's per-frame detector positions); they are kept
as ``vendor_offsets_mm`` in the scan's import settings.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np

from .common import ImportFormatError, xml_float, xml_root

VENDORS = ("varian-obi", "varian-probeam", "elekta-xvi", "dicom")  # dicom: the frames' positioner (dicom.py)
ELEKTA_SID, ELEKTA_SDD = 1000.0, 1536.0  # RTK's ElektaXVI5GeometryXMLFileReader: not in _Frames.xml
ELEKTA_PANEL_MM = 409.6  # RTK's HisImageIO: spacing = 409.6 / size

#: The elements RTK's Elekta reader reads, and the misspellings it accepts (anonymised files).
ELEKTA_ANGLE = {"gantryangle", "angle", "antryangle", "gantryngle"}
ELEKTA_U = {"ucentre", "uentre"}
ELEKTA_V = {"vcentre", "ventre"}


def _tag(el: ET.Element) -> str:
    """An element's name without its namespace (``{uri}Frame`` -> ``Frame``)."""
    return el.tag.rsplit("}", 1)[-1]


def _elements(path, what: str, names: dict[str, str]) -> dict:
    """Values of the named elements anywhere in an XML file (case-insensitive; the last wins).
    ``names`` maps an element name to 'number' or 'text'."""
    root = xml_root(path, what)
    low = {k.lower(): (k, t) for k, t in names.items()}
    out: dict = {}
    for el in root.iter():
        tag = _tag(el).lower()
        if tag in low:
            k, t = low[tag]
            out[k] = xml_float(el, f"{what} {path}") if t == "number" else (el.text or "")  # text as RTK reads it
    return out


#: The values of OBI's ``FanType`` and Scan.xml's ``Fan`` (compared case-insensitively, as RTK does).
FAN_VALUES = ("HalfFan", "FullFan")


def _fan(d: dict, key: str, what: str, path, hint: str) -> str:
    """``d[key]`` (a fan type) as ``"half"`` or ``"full"``; a value other than :data:`FAN_VALUES`
    (white space aside) refused, ``hint`` saying what it would change."""
    raw = d[key]
    v = raw.strip()
    if v.lower() not in {f.lower() for f in FAN_VALUES}:
        raise ImportFormatError(f"{what} {path}: <{key}> holds {raw!r}, not one of {', '.join(FAN_VALUES)} ({hint})")
    return "half" if v.lower() == "halffan" else "full"


def read_obi_xml(path) -> dict:
    """Varian OBI acquisition XML: the values RTK's ``VarianObiXMLFileReader`` keeps.

    Parameters
    ----------
    path : str or pathlib.Path
        The XML file.

    Returns
    -------
    dict
        The elements found, by name: numbers (mm for the distances and offsets) and ``FanType``.

    Raises
    ------
    ImportFormatError
        No such file, XML not well formed or unreadable, or a number element that holds no
        finite number.
    """
    names = {k: "number" for k in ("GantryRtnSpeed", "CalibratedSAD", "CalibratedSID", "CalibratedDetectorOffsetX",
                                   "CalibratedDetectorOffsetY", "DetectorSizeX", "DetectorSizeY", "DetectorPosLat")}
    names["FanType"] = "text"
    return _elements(path, "Varian OBI XML", names)


def read_scan_xml(path) -> dict:
    """Varian TrueBeam / ProBeam ``Scan.xml``: the values RTK's ``VarianProBeamXMLFileReader`` keeps.

    Parameters
    ----------
    path : str or pathlib.Path
        The ``Scan.xml`` file.

    Returns
    -------
    dict
        The elements found, by name: numbers (``SAD``, ``SID`` mm; angles deg, ``Velocity`` deg/s,
        ``FrameRate`` 1/s) and ``Fan``.

    Raises
    ------
    ImportFormatError
        As :func:`read_obi_xml`.
    """
    names = {k: "number" for k in ("Velocity", "SAD", "SID", "SourceAngleOffset", "ImagerSizeX", "ImagerSizeY",
                                   "ImagerResX", "ImagerResY", "ImagerLat", "StartAngle", "StopAngle", "FrameRate")}
    names["Fan"] = "text"
    return _elements(path, "Varian Scan.xml", names)


def _need(d: dict, keys, what: str, path) -> None:
    miss = [k for k in keys if k not in d]
    if miss:
        raise ImportFormatError(f"{what} {path}: no <{miss[0]}> element (RTK's reader needs "
                                + ", ".join(f"<{k}>" for k in keys) + ")")


def obi_geometry(xml_path, angles_deg) -> tuple[dict, dict]:
    """RTK parameter table (degrees) of a Varian OBI scan: the XML file and the frames' angles.

    Parameters
    ----------
    xml_path : str or pathlib.Path
        The acquisition's XML information file.
    angles_deg : array_like
        (N,) each frame's CT projection angle, deg.

    Returns
    -------
    table : dict
        Per frame, numpy arrays: ``sid``, ``sdd`` (mm), ``gantry`` (deg), ``proj_offset_x``,
        ``proj_offset_y`` (mm; a half fan's X offset includes ``DetectorPosLat``).
    notes : dict
        The XML values read and the fan (``half`` / ``full``).

    Raises
    ------
    ImportFormatError
        As :func:`read_obi_xml`, an element RTK's reader needs missing, or a ``FanType`` other
        than :data:`FAN_VALUES`.
    """
    d = read_obi_xml(xml_path)
    _need(d, ("CalibratedSAD", "CalibratedSID", "FanType", "CalibratedDetectorOffsetX", "CalibratedDetectorOffsetY"),
          "Varian OBI XML", xml_path)
    offx = d["CalibratedDetectorOffsetX"]
    half = _fan(d, "FanType", "Varian OBI XML", xml_path, "RTK's reader takes any value but HalfFan for a full fan, "
                "without DetectorPosLat: which is the scan's?") == "half"
    warnings = []
    if half:
        _need(d, ("DetectorPosLat",), "Varian OBI XML (half fan)", xml_path)
        offx += d["DetectorPosLat"]
        if d["FanType"] != d["FanType"].strip():
            warnings.append(f"Varian OBI XML {xml_path}: <FanType> is {d['FanType']!r}: read as HalfFan (panel offset "
                            f"x {offx:g} mm, DetectorPosLat included); RTK's VarianObiGeometryReader compares the text "
                            f"with its white space and reads a full fan ({d['CalibratedDetectorOffsetX']:g} mm, "
                            f"{abs(d['DetectorPosLat']):g} mm apart)")
    n = len(angles_deg)
    table = {"sid": np.full(n, d["CalibratedSAD"]), "sdd": np.full(n, d["CalibratedSID"]),
             "gantry": np.asarray(angles_deg, float), "proj_offset_x": np.full(n, offx),
             "proj_offset_y": np.full(n, d["CalibratedDetectorOffsetY"])}
    notes = {"xml": {k: v for k, v in d.items()}, "fan": "half" if half else "full"}
    if warnings:
        notes["warnings"] = warnings
    return table, notes


#: How far the number of .xim frames may be from the one Scan.xml's arc, velocity and frame rate
#: make (the gantry ramps up and down; frames are dropped): beyond it the files are not that scan.
SCAN_FRAME_COUNT_TOLERANCE = 0.10


def expected_frames(d: dict) -> float | None:
    """Frames a TrueBeam scan makes by its Scan.xml: ``|StopAngle - StartAngle| / |Velocity| x
    FrameRate``; None where Scan.xml does not give all four (or the arc is 0: a full circle
    written as the same angle twice).

    Parameters
    ----------
    d : dict
        The values of :func:`read_scan_xml`.

    Returns
    -------
    float or None
        The expected number of frames, or None.
    """
    if not all(k in d for k in ("StartAngle", "StopAngle", "Velocity", "FrameRate")):
        return None
    arc, v, rate = abs(d["StopAngle"] - d["StartAngle"]), abs(d["Velocity"]), d["FrameRate"]
    if arc < 1.0 or v <= 0 or rate <= 0:
        return None
    return arc / v * rate


def check_frame_count(d: dict, xml_path, counts, files) -> None:
    """Refuse .xim frames whose number is not the one Scan.xml's scan makes, within
    :data:`SCAN_FRAME_COUNT_TOLERANCE` (``counts``: the frames with pixels, and all the files
    with the empty ones: either may match).

    Parameters
    ----------
    d : dict
        The values of :func:`read_scan_xml`.
    xml_path : str or pathlib.Path
        The ``Scan.xml`` file, for the message.
    counts : sequence of int
        The frame counts to try, the first the frames with pixels.
    files : sequence
        The frames' files, for the message.

    Raises
    ------
    ImportFormatError
        No count within the tolerance of :func:`expected_frames` (nothing is checked when it is
        None).
    """
    want = expected_frames(d)
    if want is None:
        return
    tol = max(3.0, SCAN_FRAME_COUNT_TOLERANCE * want)
    if any(abs(n - want) <= tol for n in counts):
        return
    span = f" ({files[0]} ... {files[-1]})" if files else ""
    raise ImportFormatError(f"Varian Scan.xml {xml_path}: its scan makes about {want:.0f} frames (StartAngle "
                            f"{d['StartAngle']:g} to StopAngle {d['StopAngle']:g} deg at Velocity {d['Velocity']:g} "
                            f"deg/s, FrameRate {d['FrameRate']:g}/s), the input has {counts[0]} .xim frames{span}: "
                            "frames missing or added, or the Scan.xml of another scan")


def probeam_geometry(xml_path, properties: list[dict], files: list, n_files: int | None = None) -> tuple[dict, dict]:
    """RTK parameter table (degrees) of a TrueBeam / ProBeam scan: Scan.xml and each frame's XIM
    properties (``KVSourceRtn`` deg, ``KVDetectorLat`` / ``KVDetectorLng`` cm). The number of
    frames must be the one Scan.xml's scan makes (:func:`check_frame_count`; ``n_files``: the
    files with the empty frames).

    Parameters
    ----------
    xml_path : str or pathlib.Path
        The ``Scan.xml`` file.
    properties : list of dict
        Each (non-empty) frame's XIM properties.
    files : list
        Each frame's file, for the messages.
    n_files : int or None
        The number of files including the empty frames (None: not known).

    Returns
    -------
    table : dict
        Per frame, numpy arrays: ``sid``, ``sdd`` (mm), ``gantry`` (deg, ``180 - KVSourceRtn``),
        ``proj_offset_x``, ``proj_offset_y`` (mm).
    notes : dict
        The XML values read and, when the frames give it, the range of ``KVDetectorVrt`` (mm,
        read, not used).

    Raises
    ------
    ImportFormatError
        As :func:`read_scan_xml` and :func:`check_frame_count`; ``SAD`` or ``SID`` missing, a
        ``Fan`` other than :data:`FAN_VALUES`, or a frame without its geometry properties.
    """
    d = read_scan_xml(xml_path)
    _need(d, ("SAD", "SID"), "Varian Scan.xml", xml_path)
    if "Fan" in d:  # not used (each frame's KVDetectorLat places the panel, as in RTK): an unknown value is a
        _fan(d, "Fan", "Varian Scan.xml", xml_path,  # Scan.xml of a kind cbctcal does not know
             "the panel's place comes from each frame's KVDetectorLat, but an unknown Fan means a Scan.xml cbctcal "
             "does not know: is this a TrueBeam / ProBeam Scan.xml?")
    check_frame_count(d, xml_path, [len(properties)] + ([n_files] if n_files is not None else []), files)
    rows = []
    for props, f in zip(properties, files):
        miss = [k for k in ("KVSourceRtn", "KVDetectorLat", "KVDetectorLng") if k not in props]
        if miss:
            raise ImportFormatError(f"{f}: XIM file has no {miss[0]} property (its frame's geometry)")
        rows.append((180.0 - props["KVSourceRtn"], 10.0 * props["KVDetectorLat"], 10.0 * props["KVDetectorLng"]))
    r = np.array(rows, float).reshape(-1, 3)
    n = len(r)
    table = {"sid": np.full(n, d["SAD"]), "sdd": np.full(n, d["SID"]), "gantry": r[:, 0],
             "proj_offset_x": r[:, 1], "proj_offset_y": r[:, 2]}
    vrt = [10.0 * p["KVDetectorVrt"] for p in properties if "KVDetectorVrt" in p]
    notes = {"xml": dict(d)}
    if vrt:
        notes["kv_detector_vrt_mm_range"] = [float(min(vrt)), float(max(vrt))]  # read, not used (as RTK)
    return table, notes


def elekta_geometry(frames_xml) -> tuple[dict, dict]:
    """RTK parameter table (degrees) from an Elekta XVI 5 ``_Frames.xml``, as RTK's reader makes it.

    Parameters
    ----------
    frames_xml : str or pathlib.Path
        The ``_Frames.xml`` file.

    Returns
    -------
    table : dict
        Per frame, numpy arrays: ``sid``, ``sdd`` (mm, :data:`ELEKTA_SID`, :data:`ELEKTA_SDD`),
        ``gantry`` (deg), ``proj_offset_x``, ``proj_offset_y`` (mm, the negated U/V centres).
    notes : dict
        ``frames``: their number.

    Raises
    ------
    ImportFormatError
        No such file, XML not well formed, too large or too deep, or unreadable, a value not a
        finite number, no ``<Frame>``, or a frame that does not give its ``GantryAngle``,
        ``UCentre`` and ``VCentre`` (:func:`check_elekta_frame`).
    """
    root = xml_root(frames_xml, "Elekta _Frames.xml")
    where = f"Elekta _Frames.xml {frames_xml}"
    for k, fr in enumerate(el for el in root.iter() if _tag(el).lower() == "frame"):
        check_elekta_frame(fr, k, where)
    g = u = v = 0.0
    rows = []
    for el in _end_order(root):
        tag = _tag(el).lower()
        if tag in ELEKTA_ANGLE:
            g = xml_float(el, where)
            if g < 0:
                g += 360.0
        elif tag in ELEKTA_U:
            u = -xml_float(el, where)
        elif tag in ELEKTA_V:
            v = -xml_float(el, where)
        elif tag == "frame":
            rows.append((g, u, v))
    if not rows:
        raise ImportFormatError(f"{where} holds no <Frame>")
    r = np.array(rows)
    n = len(r)
    table = {"sid": np.full(n, ELEKTA_SID), "sdd": np.full(n, ELEKTA_SDD), "gantry": r[:, 0],
             "proj_offset_x": r[:, 1], "proj_offset_y": r[:, 2]}
    return table, {"frames": n}


#: The canonical names of what a ``<Frame>`` must give (a near miss of one is refused).
ELEKTA_FRAME_ELEMENTS = {"GantryAngle": ELEKTA_ANGLE, "UCentre": ELEKTA_U, "VCentre": ELEKTA_V}


def check_elekta_frame(frame: ET.Element, k: int, where: str) -> None:
    """Refuse a ``<Frame>`` of ``_Frames.xml`` that does not give its ``GantryAngle``, ``UCentre``
    and ``VCentre`` (or RTK's accepted spellings), or that holds an element whose name is near one
    of them (``<GantryAngel>``): RTK's reader would give that frame the previous frame's value.

    Parameters
    ----------
    frame : xml.etree.ElementTree.Element
        The ``<Frame>`` element.
    k : int
        Its index among the frames (0 the first), for the message.
    where : str
        The file, the message's start.

    Raises
    ------
    ImportFormatError
        A near miss (named, with what it is near), or a missing element.
    """
    import difflib

    tags = [_tag(el) for el in frame.iter() if el is not frame]
    seq = next((el.text.strip() for el in frame.iter() if _tag(el).lower() == "seq" and el.text), None)
    which = f"<Frame> {k + 1}" + (f" (Seq {seq})" if seq else "")
    known = {t for spellings in ELEKTA_FRAME_ELEMENTS.values() for t in spellings}
    canon = list(ELEKTA_FRAME_ELEMENTS)
    for t in tags:
        if t.lower() in known:
            continue
        near = difflib.get_close_matches(t.lower(), [c.lower() for c in canon], n=1, cutoff=0.75)
        if near:
            name = next(c for c in canon if c.lower() == near[0])
            raise ImportFormatError(f"{where}: {which}: unknown element <{t}> (did you mean <{name}>?); RTK's reader "
                                    f"ignores it and keeps the previous frame's {name}")
    low = {t.lower() for t in tags}
    for name, spellings in ELEKTA_FRAME_ELEMENTS.items():
        if not low & spellings:
            raise ImportFormatError(f"{where}: {which} gives no <{name}>; RTK's reader would keep the previous "
                                    f"frame's value: every frame must give <{'>, <'.join(canon)}>")


def _end_order(root: ET.Element):
    """Elements in the order their end tags come (children before their parent), as an XML
    parser's end-element callback sees them (iteratively: any depth)."""
    stack = [(root, iter(root))]
    while stack:
        el, children = stack[-1]
        child = next(children, None)
        if child is None:
            stack.pop()
            yield el
        else:
            stack.append((child, iter(child)))


def check_monotonic(angles_deg, files, what: str) -> None:
    """Refuse gantry angles that step against the scan's direction (steps taken modulo 360 into
    (-180, 180]; the direction is the sign of the median step), naming the first offending file.

    Parameters
    ----------
    angles_deg : array_like
        (N,) the frames' gantry angles, deg (fewer than 3: nothing is checked).
    files : sequence
        Each frame's file, for the message.
    what : str
        What the angles are, the message's start.

    Raises
    ------
    ImportFormatError
        A step against the scan's direction.
    """
    g = np.asarray(angles_deg, float)
    if g.size < 3:
        return
    d = (np.diff(g) + 180.0) % 360.0 - 180.0
    s = np.sign(np.median(d))
    if s == 0:
        return  # all equal: check_angles_advance says it
    back = np.flatnonzero(d * s < 0)
    if back.size:
        k = int(back[0]) + 1
        raise ImportFormatError(f"{what}: the gantry angle goes back at frame {k} ({files[k]}: {g[k]:g} deg after "
                                f"{g[k - 1]:g} deg in a {'ccw' if s > 0 else 'cw'} scan): frames out of order or an "
                                "angle damaged")

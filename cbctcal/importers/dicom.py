"""DICOM projection images (RT Image, XA, DX, CR, secondary capture: any single-sample image), one
frame per file or multi-frame, read with pydicom (the optional extra ``cbctcal[dicom]``).

Pixels are the stored values through the modality LUT when the file gives one (``RescaleSlope``,
``RescaleIntercept``); frames are read one at a time. The pixel pitch is ``ImagePlanePixelSpacing``
(RT Image) or ``ImagerPixelSpacing`` (XA, DX, CR), in the file's (row, column) order. Refused:
a file without the ``DICM`` preamble, more than one sample per pixel, pixel data shorter than
``Rows x Columns x NumberOfFrames`` pixels (truncated), a compressed transfer syntax pydicom
cannot decode here.

Geometry (:func:`positioner_geometry`, docs/INTEROP.md "DICOM"): a C-arm's frames (XA, RF, or
Positioner Type CARM) carry the positioner's primary and secondary angles and the source to
isocentre and source to detector distances, per file, per frame through the angle increments, or
in the (enhanced) functional groups; ``cbctcal import`` makes the nominal orbit from them when no
geometry flags say otherwise (DICOM PS3.3 C.8.7.5 for the angles' definitions).
"""

from __future__ import annotations

import warnings
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from ..errors import one_line
from .common import ImportFormatError, VarianFrameInfo


def _pydicom():
    try:
        import pydicom
    except ImportError:
        raise ImportFormatError("DICOM files need pydicom: pip install 'cbctcal[dicom]'") from None
    return pydicom


#: The largest value a scan file stores (float32): a modality LUT beyond it is a damaged header.
FLOAT32_MAX = float(np.finfo(np.float32).max)


@contextmanager
def _pydicom_notes(path: Path, notes: list | None):
    """pydicom's warnings while reading ``path``: kept as notes (``(kind, line)`` pairs, for the
    import's ``cbctcal: warning:`` lines), never printed by Python; ``notes`` None drops them."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        yield
    if notes is None:
        return
    for w in caught:
        msg = one_line(w.message) if isinstance(w.message, BaseException) else str(w.message).strip()
        if "Number of Frames" in msg and "'0'" in msg:
            continue  # NumberOfFrames 0: open_dicom says it in its own words
        note = (f"pydicom: {msg}", f"{Path(path).name}: pydicom: {msg}")
        if note not in notes:
            notes.append(note)


def is_dicom(path: Path) -> bool:
    """Whether a file starts as a DICOM Part 10 file does: ``DICM`` at byte 128.

    Parameters
    ----------
    path : pathlib.Path
        The file.

    Returns
    -------
    bool
        True when bytes 128..131 are ``DICM``.
    """
    with open(path, "rb") as f:
        head = f.read(132)
    return len(head) == 132 and head[128:132] == b"DICM"


def open_dicom(path: Path) -> tuple[VarianFrameInfo, int]:
    """Frame shape, pixel type, pitch and header values of a DICOM file, and its frame count.

    Parameters
    ----------
    path : pathlib.Path
        The DICOM file.

    Returns
    -------
    info : VarianFrameInfo
        Frame shape (rows, cols), pixel type (float64 when a modality LUT applies), pitch (u, v) mm
        (0 where the file does not say), the gantry angle (deg, NaN when not given) and the header
        values read (``meta``; ``meta["notes"]``: what the import warns of, pydicom's warnings
        among them, as ``(kind, line)`` pairs).
    frames : int
        Its number of frames.

    Raises
    ------
    ImportFormatError
        pydicom missing, not a (readable) DICOM file, no pixel data, more than one sample per pixel,
        a damaged header or truncated pixel data, a modality LUT (``RescaleSlope`` /
        ``RescaleIntercept``) not finite, of slope 0 or beyond the float32 range a scan stores, or
        ``NumberOfFrames`` 0 with pixel data other than one frame (pydicom reads it as 1: it is
        read so, with a warning, only when the pixel data is exactly one frame).
    """
    pydicom = _pydicom()
    if not is_dicom(path):
        raise ImportFormatError(f"{path}: not a DICOM file (no 'DICM' at byte 128)")
    notes: list = []
    try:
        with _pydicom_notes(path, notes):
            ds = pydicom.dcmread(path, defer_size=1024)
    except Exception as e:  # pydicom raises many kinds on damaged files
        raise ImportFormatError(f"{path}: not a readable DICOM file ({one_line(e)})") from None
    if "PixelData" not in ds:
        raise ImportFormatError(f"{path}: DICOM file holds no pixel data")
    try:
        rows, cols = int(ds.get("Rows", 0)), int(ds.get("Columns", 0))
        nf = ds.get("NumberOfFrames", None)
        frames = 1 if nf is None or nf == "" else int(nf)
        spp = int(ds.get("SamplesPerPixel", 1))
        bits = int(ds.get("BitsAllocated", 0))
    except (TypeError, ValueError) as e:
        raise ImportFormatError(f"{path}: DICOM header value not an integer ({one_line(e)}): damaged header") from None
    ts = ds.file_meta.get("TransferSyntaxUID")
    if frames == 0 and rows > 0 and cols > 0 and bits in (8, 16, 32):
        one = rows * cols * bits // 8
        have = _pixel_bytes(ds) if ts is not None and not ts.is_compressed else None
        if have is None or not one <= have <= one + 1:  # (+1: the pad byte of an odd length)
            raise ImportFormatError(f"{path}: DICOM header gives NumberOfFrames 0 (at least 1 is valid) and "
                                    + (f"{have} bytes of pixel data, not one {rows} x {cols} frame: damaged header"
                                       if have is not None else "compressed pixel data: how many frames? damaged header"))
        notes.append(("dicom-frames-0", f"{Path(path).name}: NumberOfFrames 0 (invalid: at least 1); its pixel data is "
                                        "one frame, read as one (as pydicom reads it)"))
        frames = 1
    if spp != 1:
        raise ImportFormatError(f"{path}: DICOM image has {spp} samples per pixel; projections are greyscale")
    if rows < 1 or cols < 1 or frames < 1 or bits not in (8, 16, 32):
        raise ImportFormatError(f"{path}: DICOM header gives {frames} frame(s) of {rows} x {cols} at {bits} bits: "
                                "damaged header")
    if ts is not None and not ts.is_compressed:
        have = _pixel_bytes(ds)
        need = rows * cols * frames * bits // 8
        if have < need:
            raise ImportFormatError(f"{path}: DICOM pixel data is {have} bytes, its header ({frames} frame(s) of "
                                    f"{rows} x {cols} at {bits} bits) needs {need}: file truncated or header damaged")
    signed = int(ds.get("PixelRepresentation", 0)) == 1
    slope, icpt = _rescale(ds, path, bits, signed)
    dtype = np.dtype(f"<{'i' if signed else 'u'}{bits // 8}") if (slope, icpt) == (1.0, 0.0) else np.dtype("<f8")
    spacing = ds.get("ImagePlanePixelSpacing", None) or ds.get("ImagerPixelSpacing", None)
    pitch = (float(spacing[1]), float(spacing[0])) if spacing is not None and len(spacing) == 2 else (0.0, 0.0)
    meta = {"modality": str(ds.get("Modality", "")), "sop_class": str(ds.get("SOPClassUID", "")),
            "transfer_syntax": str(ts), "frames": frames, "bits_allocated": bits, "signed": signed,
            "rescale": [slope, icpt], "notes": notes}
    for key in ("GantryAngle", "RTImageSID", "RadiationMachineSAD", "PositionerPrimaryAngle",
                "DistanceSourceToDetector", "DistanceSourceToPatient"):
        if key in ds and ds.get(key) is not None and not isinstance(ds.get(key), pydicom.sequence.Sequence):
            try:
                meta[key] = float(ds.get(key))
            except (TypeError, ValueError):
                pass
    return VarianFrameInfo((rows, cols), dtype, pitch, meta.get("GantryAngle", float("nan")), meta), frames


def _pixel_bytes(ds) -> int:
    """The length of a dataset's (deferred or read) pixel data, bytes."""
    return ds["PixelData"].length if hasattr(ds["PixelData"], "length") else len(ds.PixelData)


def _rescale(ds, path: Path, bits: int, signed: bool) -> tuple[float, float]:
    """(RescaleSlope, RescaleIntercept), 1 and 0 where not given; refused when not finite, a slope
    of 0, or values beyond float32 (what a scan file stores) for the pixel type's range."""
    out = []
    for key, default in (("RescaleSlope", 1.0), ("RescaleIntercept", 0.0)):
        v = ds.get(key, None)
        try:
            out.append(default if v is None or v == "" else float(v))
        except (TypeError, ValueError):
            raise ImportFormatError(f"{path}: DICOM {key} holds {v!r}, not a number: damaged header") from None
    slope, icpt = out
    if not (np.isfinite(slope) and np.isfinite(icpt)) or slope == 0:
        raise ImportFormatError(f"{path}: DICOM RescaleSlope {slope:g}, RescaleIntercept {icpt:g}: not a modality LUT "
                                "(finite, the slope not 0): damaged header")
    top = float(2 ** (bits - 1) if signed else 2 ** bits - 1)
    reach = abs(slope) * top + abs(icpt)
    if reach > FLOAT32_MAX:
        raise ImportFormatError(f"{path}: DICOM RescaleSlope {slope:g} and RescaleIntercept {icpt:g} map the {bits}-bit "
                                f"pixels to values up to {reach:.3g}, beyond the float32 range a scan stores "
                                f"({FLOAT32_MAX:.3g}): damaged header")
    return slope, icpt


def iter_dicom_frames(path: Path, notes: list | None = None):
    """Every frame of a DICOM file, in order, one at a time (modality LUT applied when given).

    Parameters
    ----------
    path : pathlib.Path
        The DICOM file.
    notes : list, optional
        Where pydicom's warnings go, as ``(kind, line)`` pairs (None: dropped); Python never
        prints them.

    Yields
    ------
    numpy.ndarray
        (rows, cols) one frame: the stored values, or float64 through the modality LUT.

    Raises
    ------
    ImportFormatError
        As :func:`open_dicom`; a frame that is not 2-D or cannot be decoded, or fewer or more
        frames than the header says.
    """
    pydicom = _pydicom()
    from pydicom.pixels import iter_pixels

    info, frames = open_dicom(path)
    slope, icpt = info.meta["rescale"]
    k = 0
    try:
        it = iter_pixels(path)
        while True:
            with _pydicom_notes(path, notes):
                a = next(it, None)
            if a is None:
                break
            a = np.asarray(a)
            if a.ndim != 2:
                raise ImportFormatError(f"{path}: DICOM frame {k} has shape {a.shape}; projections are 2-D")
            yield a if (slope, icpt) == (1.0, 0.0) else a * slope + icpt
            k += 1
    except ImportFormatError:
        raise
    except Exception as e:
        raise ImportFormatError(f"{path}: cannot decode DICOM frame {k} ({one_line(e)}; pydicom "
                                f"{pydicom.__version__})") from None
    if k != frames:
        raise ImportFormatError(f"{path}: DICOM file decodes to {k} frames, its header says {frames}")


# --------------------------------------------------------------------------------------------
# Geometry: the positioner of each frame (docs/INTEROP.md, "DICOM")
# --------------------------------------------------------------------------------------------

#: How PositionerPrimary/SecondaryAngleIncrement (0018,1520/1521) are read: ``relative``, frame k's
#: angle is the Positioner Primary (Secondary) Angle plus the k-th value; ``steps``, plus the sum
#: of the values up to the k-th (the change from frame to frame).
INCREMENTS = ("relative", "steps")


def _value(item, key: str) -> float:
    v = item.get(key, None) if item is not None else None
    if v is None or v == "":
        return float("nan")
    try:
        return float(v)
    except (TypeError, ValueError):
        return float("nan")


def _groups(item, out_row: np.ndarray) -> None:
    """Positioner angles and distances of one functional-groups item (enhanced XA / XRF:
    Positioner Position Sequence (0018,9405), X-Ray Geometry Sequence (0018,9476))."""
    for seq, keys in (("PositionerPositionSequence", ((0, "PositionerPrimaryAngle"), (1, "PositionerSecondaryAngle"))),
                      ("XRayGeometrySequence", ((2, "DistanceSourceToIsocenter"), (3, "DistanceSourceToDetector")))):
        s = item.get(seq, None)
        if s:
            for col, key in keys:
                v = _value(s[0], key)
                if np.isfinite(v):
                    out_row[col] = v


def positioner_frames(path: Path, increments: str = "relative") -> tuple[np.ndarray, str]:
    """Each frame's (primary angle, secondary angle, source-isocentre, source-detector) of a DICOM
    file (degrees, mm; NaN where the file does not say), and where they came from.

    Read, later ones overriding: the file's Positioner Primary / Secondary Angle (0018,1510/1511),
    Distance Source to Patient (0018,1111; XA: the source to the isocentre) or to Isocenter
    (0018,9402), Distance Source to Detector (0018,1110); the angle increments (0018,1520/1521), one
    value per frame (``increments``: see :data:`INCREMENTS`); the Shared, then the Per-frame
    Functional Groups (5200,9229 / 5200,9230).

    Parameters
    ----------
    path : pathlib.Path
        The DICOM file.
    increments : str
        How the angle increments are read, one of :data:`INCREMENTS` (default ``relative``).

    Returns
    -------
    frames : numpy.ndarray
        (n_frames, 4) primary angle (deg), secondary angle (deg), source to isocentre (mm),
        source to detector (mm); NaN where not given.
    how : str
        Where the values came from (positioner attributes, angle increments or per-frame
        functional groups).

    Raises
    ------
    ImportFormatError
        An unknown ``increments``, an unreadable file, increments that are not numbers, not one
        per frame or without their angle, or a per-frame sequence not one item per frame.
    """
    pydicom = _pydicom()
    if increments not in INCREMENTS:
        raise ImportFormatError(f"unknown --dicom-increments {increments!r}; choose from {', '.join(INCREMENTS)}")
    try:
        with _pydicom_notes(path, None):  # (open_dicom has said pydicom's warnings of this file)
            ds = pydicom.dcmread(path, stop_before_pixels=True)
    except Exception as e:
        raise ImportFormatError(f"{path}: not a readable DICOM file ({one_line(e)})") from None
    n = int(ds.get("NumberOfFrames", 1) or 1)
    sid = _value(ds, "DistanceSourceToPatient")
    sid = sid if np.isfinite(sid) else _value(ds, "DistanceSourceToIsocenter")
    out = np.tile([_value(ds, "PositionerPrimaryAngle"), _value(ds, "PositionerSecondaryAngle"), sid,
                   _value(ds, "DistanceSourceToDetector")], (n, 1))
    how = "positioner attributes"
    for col, key in ((0, "PositionerPrimaryAngleIncrement"), (1, "PositionerSecondaryAngleIncrement")):
        if key not in ds or ds[key].value in (None, ""):
            continue
        try:
            inc = np.atleast_1d(np.asarray(ds[key].value, float))
        except (TypeError, ValueError):
            raise ImportFormatError(f"{path}: {key} holds {ds[key].value!r}, not numbers") from None
        if inc.size != n:
            raise ImportFormatError(f"{path}: {key} has {inc.size} values for its {n} frames")
        if not np.isfinite(out[0, col]):
            raise ImportFormatError(f"{path}: {key} is given without the angle it increments "
                                    f"({key.replace('Increment', '')})")
        out[:, col] += np.cumsum(inc) if increments == "steps" else inc
        how = f"positioner angle increments ({increments})"
    shared = ds.get("SharedFunctionalGroupsSequence", None)
    if shared:
        for row in out:
            _groups(shared[0], row)
    per = ds.get("PerFrameFunctionalGroupsSequence", None)
    if per:
        if len(per) != n:
            raise ImportFormatError(f"{path}: its Per-frame Functional Groups Sequence has {len(per)} items for its "
                                    f"{n} frames")
        for row, item in zip(out, per):
            _groups(item, row)
        how = "per-frame functional groups"
    return out, how


def has_positioner(path: Path) -> bool:
    """Whether a DICOM file gives its (first) frame's positioner primary angle, as a C-arm's: an
    XA or RF image, or a Positioner Type (0018,1508) CARM (a mammographic positioner's angles mean
    another thing).

    Parameters
    ----------
    path : pathlib.Path
        The DICOM file.

    Returns
    -------
    bool
        True for a C-arm frame with a primary angle, or when its positioner is there but cannot
        be read (the geometry reader then says why); False otherwise.
    """
    pydicom = _pydicom()
    try:
        with _pydicom_notes(path, None):
            ds = pydicom.dcmread(path, stop_before_pixels=True, specific_tags=["Modality", "PositionerType"])
        ptype = str(ds.get("PositionerType", "") or "").upper()
        if not (ptype == "CARM" or (not ptype and str(ds.get("Modality", "")).upper() in ("XA", "RF"))):
            return False
        return bool(np.isfinite(positioner_frames(path)[0][0, 0]))
    except ImportFormatError:
        return True  # let the geometry reader say what is wrong
    except Exception:
        return False  # open_dicom has read it: unreadable here means no positioner


def positioner_geometry(paths, frames_per_file, files, increments: str = "relative") -> tuple[dict, dict]:
    """RTK parameter table (degrees) of DICOM frames from their positioner (DICOM PS3.3 C.8.7.5):
    the primary angle (RAO -90 .. LAO +90, in the transaxial plane, 0 perpendicular to the chest)
    and the secondary angle (CAU .. CRA +90, the beam's tilt out of the transaxial plane toward
    the head) of the X-ray beam (source to detector). In cbctcal's frame taken as the patient's
    (x to the patient's left, y to the head, z anterior; DICOM LPS (x, y, z) = (x, -z, y) here),
    the detector lies along ``(cos b sin a, sin b, cos b cos a)`` from the isocentre, so
    gantry = primary + 180 deg, out-of-plane = secondary, in-plane 0, no offsets; SID the source to
    the isocentre, SDD the source to the detector. Missing values are NaN (a flag must give them);
    a missing secondary angle is 0.

    Parameters
    ----------
    paths : sequence of pathlib.Path
        The DICOM files, in order.
    frames_per_file : sequence of int
        Each file's frame count (its pixels').
    files : sequence of str
        The name of each frame's file (frame by frame), for the messages.
    increments : str
        How the angle increments are read, one of :data:`INCREMENTS` (default ``relative``).

    Returns
    -------
    table : dict
        RTK parameters per frame, numpy arrays: ``sid``, ``sdd`` (mm), ``gantry``, ``out_of_plane``
        (deg), ``proj_offset_x``, ``proj_offset_y`` (mm, 0).
    notes : dict
        How it was read: the sources, ``increments``, the convention, the angles' ranges (deg).

    Raises
    ------
    ImportFormatError
        As :func:`positioner_frames`; a file's positioner frames not its pixel frames, a frame
        without a primary angle, or increments that look read the wrong way (``increments``).
    """
    rows, hows = [], set()
    for p, n in zip(paths, frames_per_file):
        f, how = positioner_frames(p, increments)
        if len(f) != n:
            raise ImportFormatError(f"{p}: its positioner gives {len(f)} frames, its pixels {n}")
        rows.append(f)
        hows.add(how)
    r = np.concatenate(rows)
    missing_secondary = bool(np.isnan(r[:, 1]).any())
    r[np.isnan(r[:, 1]), 1] = 0.0
    if not np.isfinite(r[:, 0]).all():
        k = int(np.flatnonzero(~np.isfinite(r[:, 0]))[0])
        raise ImportFormatError(f"{files[k]}: DICOM frame {k} gives no Positioner Primary Angle (0018,1510) while "
                                "others do")
    table = {"sid": r[:, 2], "sdd": r[:, 3], "gantry": r[:, 0] + 180.0, "out_of_plane": r[:, 1],
             "proj_offset_x": np.zeros(len(r)), "proj_offset_y": np.zeros(len(r))}
    arc = float(np.abs(np.diff(r[:, 0])).sum()) if len(r) > 1 else 0.0
    if len(r) > 2 and arc > 720.0:
        raise ImportFormatError(f"{files[0]}: the positioner's primary angle sweeps {arc:.0f} deg over "
                                f"{len(r)} frames read as --dicom-increments {increments}: "
                                + ("the increments are each frame's angle from the first: try --dicom-increments "
                                   "relative" if increments == "steps" else "the file is damaged"))
    if (len(r) > 2 and increments == "relative" and np.median(np.abs(np.diff(r[:, 0]))) == 0
            and any("increments" in h for h in hows)):  # most frames at their neighbour's angle
        raise ImportFormatError(f"{files[0]}: most frames have their neighbour's primary angle (read as "
                                "--dicom-increments relative, each frame's angle from the first): the increments look "
                                "like steps from frame to frame: try --dicom-increments steps")
    notes = {"positioner_from": sorted(hows), "increments": increments,
             "convention": "gantry = PositionerPrimaryAngle + 180, out_of_plane = PositionerSecondaryAngle "
                           "(x patient left, y head, z anterior)",
             "primary_angle_deg_range": [float(r[:, 0].min()), float(r[:, 0].max())],
             "secondary_angle_deg_range": [float(r[:, 1].min()), float(r[:, 1].max())]}
    if missing_secondary:
        notes["secondary_angle"] = "not given: 0"
    return table, notes

"""Varian projection files: OBI ``.hnd`` (lossless compressed) and ``.hnc`` (uncompressed), and
TrueBeam / ProBeam ``.xim`` (compressed or not). All little-endian.

**HND / HNC header** (488 bytes of fields, read field after field without padding; byte offsets):
0 file type (32 chars), 32 file length (uint32), 36 checksum spec (4 chars), 40 checksum (uint32),
44 creation date (8), 52 time (8), 60 patient id (16), 76 patient serial (uint32), 80 series id
(16), 96 series serial, 100 slice id (16), 116 slice serial, **120 SizeX, 124 SizeY** (uint32:
columns, rows), 128 slice z (float64), 136 modality (16), 152 window, 156 level, 160 pixel offset
(uint32), 164 image type (4), then 40 float64 from 168: gantry rotation, SAD, SFD, collimator X1,
X2, Y1, Y2, rotation, field X, Y, blades X1, X2, Y1, Y2, IDU position lng, lat, vrt, rtn,
patient support angle, table top eccentric angle, couch vrt, lng, lat, **IDU resolution X, Y**
(pixel pitch, mm; offsets 352, 360), image resolution X, Y, energy, dose rate, kV, mA, meterset,
acquisition adjustment, **CT projection angle** (offset 432: the gantry angle of the frame),
CT norm chamber, gating time tag, gating 4D info X, Y, Z, time.

* ``.hnc``: ``SizeX * SizeY`` uint16 pixels from byte 512.
* ``.hnd``: from byte 1024 a lookup table of ``floor((SizeY - 1) * SizeX / 4)`` bytes, then the
  first row and one more pixel as uint32, then one signed difference per remaining pixel, of 1, 2
  or 4 bytes as the table says (2 bits per difference, low bits first: 0, 1, 2 = 1, 2, 4 bytes). A
  pixel is its difference plus the prediction ``left + above - above-left`` (in the flat raster:
  ``p[k-1] + p[k-SizeX] - p[k-SizeX-1]``), modulo 2^32. There are ``(SizeY - 1) * SizeX - 1``
  differences: when ``(SizeY - 1) * SizeX`` is a multiple of 4 the table has one code more (the
  last is not used; its bytes may be missing from the file, up to 3); when it is one more than a
  multiple of 4, exactly one code per difference (RTK decodes every pixel: checked bit for bit);
  two or three more, the table codes too few (RTK leaves the last pixels undefined: refused).
  Which of ``.hnd`` and ``.hnc`` a file is, its layout says (an ``.hnc`` is exactly its pixels
  after 512 bytes, an ``.hnd`` exactly what its lookup table announces after 1024): a file named
  one and laid out as the other is refused (RTK reads it by its suffix, as garbage).

**XIM** (byte offsets): 0 ``"VMS.XI"`` + 2 bytes, 8 format version, 12 width, 16 height, 20 bits
per pixel, 24 bytes per pixel, 28 compression indicator (int32 each). Compressed (1): lookup table
size (int32) and table, compressed buffer size (int32; it holds the first row + 1 as int32 then
the differences, coded as in ``.hnd``), uncompressed buffer size (int32). Uncompressed (0): buffer
size (int32) and ``width * height`` pixels of ``bytes per pixel`` each. Then a histogram (count,
int32 each) and the properties: count, then per property name length, name, type (int32) and
value: 0 int32, 1 float64, 2 length + chars, 4 length in bytes + float64s, 5 length in bytes +
int32s. The properties read: ``PixelWidth`` / ``PixelHeight`` (cm), ``KVSourceRtn`` (the kV
source angle, degrees), ``KVDetectorLat`` / ``KVDetectorLng`` / ``KVDetectorVrt`` (cm). A frame of
size 0 x 0 is an empty frame: it is skipped, with a warning (RTK 2.7 cannot read such a file at all:
its ``XimImageIO.CanReadFile`` refuses a 0 x 0 image, so its ProBeam geometry reader fails on a
file list that holds one; its source gives such a frame the angle 6000 for its geometry reader to
skip, a path that 2.7's ``CanReadFile`` never lets it reach).
"""

from __future__ import annotations

import struct
from pathlib import Path

import numba
import numpy as np

from ..errors import one_line
from .common import ImportFormatError, VarianFrameInfo

VARIAN_HEADER = struct.Struct("<32sI4sI8s8s16sI16sI16sIIId16sIII4s40d")
VARIAN_FIELDS = (
    "file_type", "file_length", "checksum_spec", "checksum", "creation_date", "creation_time", "patient_id",
    "patient_ser", "series_id", "series_ser", "slice_id", "slice_ser", "size_x", "size_y", "slice_z_pos",
    "modality", "window", "level", "pixel_offset", "image_type",
    "gantry_rtn", "sad", "sfd", "coll_x1", "coll_x2", "coll_y1", "coll_y2", "coll_rtn", "field_x", "field_y",
    "blade_x1", "blade_x2", "blade_y1", "blade_y2", "idu_pos_lng", "idu_pos_lat", "idu_pos_vrt", "idu_pos_rtn",
    "patient_support_angle", "table_top_eccentric_angle", "couch_vrt", "couch_lng", "couch_lat",
    "idu_resolution_x", "idu_resolution_y", "image_resolution_x", "image_resolution_y", "energy", "dose_rate",
    "xray_kv", "xray_ma", "meterset_exposure", "acq_adjustment", "ct_projection_angle", "ct_norm_chamber",
    "gating_time_tag", "gating_4d_x", "gating_4d_y", "gating_4d_z", "gating_4d_time",
)
HNC_DATA_OFFSET = 512
HND_DATA_OFFSET = 1024
XIM_MAGIC = b"VMS.XI"
XIM_EMPTY_ANGLE = 6000.0  # what RTK's XimImageIO source gives an empty frame (2.7's CanReadFile refuses it first)
MAX_SIDE = 1 << 15  # a panel side beyond this is a damaged header, not a panel

_CODE_BYTES = np.array([1, 2, 4, 0], np.int64)
#: Each lookup-table byte's four 2-bit codes (low bits first), and their byte counts.
_CODES_OF_BYTE = np.array([[(v >> s) & 3 for s in (0, 2, 4, 6)] for v in range(256)], np.uint8)
_BYTES_OF_BYTE = _CODE_BYTES[_CODES_OF_BYTE].astype(np.uint8)
_SUM_OF_BYTE = _BYTES_OF_BYTE.sum(axis=1, dtype=np.int64)  # bytes of a lookup byte's four differences


def read_varian_header(path: Path, data_offset: int) -> dict:
    """The fields of an ``.hnd`` / ``.hnc`` header (see the module docstring), checked.

    Parameters
    ----------
    path : pathlib.Path
        The file.
    data_offset : int
        Where its pixels start: :data:`HND_DATA_OFFSET` (``.hnd``) or :data:`HNC_DATA_OFFSET`
        (``.hnc``); it names the kind in the messages.

    Returns
    -------
    dict
        Each of :data:`VARIAN_FIELDS` and its value (strings without their padding).

    Raises
    ------
    ImportFormatError
        A file shorter than the header, or a header that gives an image side outside 1 ..
        :data:`MAX_SIDE`.
    """
    with open(path, "rb") as f:
        h = f.read(VARIAN_HEADER.size)
    kind = "HND" if data_offset == HND_DATA_OFFSET else "HNC"
    if len(h) < VARIAN_HEADER.size:
        raise ImportFormatError(f"{path}: too short for a Varian {kind} file ({len(h)} bytes, its header is "
                                f"{VARIAN_HEADER.size})")
    d = dict(zip(VARIAN_FIELDS, VARIAN_HEADER.unpack(h)))
    for k, v in list(d.items()):
        if isinstance(v, bytes):
            d[k] = v.split(b"\0", 1)[0].decode("latin-1").strip()
    nx, ny = d["size_x"], d["size_y"]
    if not (1 <= nx <= MAX_SIDE and 1 <= ny <= MAX_SIDE):
        raise ImportFormatError(f"{path}: Varian {kind} header gives a {nx} x {ny} image (SizeX x SizeY at bytes "
                                "120, 124): not a Varian projection, or a damaged header")
    return d


def _header_meta(d: dict) -> dict:
    keep = ("file_type", "file_length", "size_x", "size_y", "ct_projection_angle", "gantry_rtn", "sad", "sfd",
            "idu_resolution_x", "idu_resolution_y", "idu_pos_lng", "idu_pos_lat", "idu_pos_vrt", "xray_kv", "xray_ma",
            "ct_norm_chamber")
    return {k: d[k] for k in keep}


def compressed_size(lut: np.ndarray) -> int:
    """Bytes of differences a lookup table announces (a code 3 counts 0: refused by decode).

    Parameters
    ----------
    lut : numpy.ndarray
        The lookup table, uint8, four 2-bit codes a byte.

    Returns
    -------
    int
        The number of bytes of differences.
    """
    return int(np.bincount(np.asarray(lut, np.uint8), minlength=256) @ _SUM_OF_BYTE)


def decode_predictive(lut: np.ndarray, seed: np.ndarray, body: bytes, nx: int, ny: int, where: str) -> np.ndarray:
    """Varian's lossless compression undone: (ny, nx) uint32.

    ``seed`` holds the first ``nx + 1`` pixels, ``body`` the differences (missing trailing bytes
    read as 0, as RTK's zero-filled buffer reads them); each pixel is its difference plus
    ``left + above - above-left``, modulo 2^32. The codes after the last pixel are not used.

    Parameters
    ----------
    lut : numpy.ndarray
        The lookup table, uint8 (see the module docstring).
    seed : numpy.ndarray
        The first ``nx + 1`` pixels, uint32.
    body : bytes
        The differences.
    nx, ny : int
        The image's columns and rows.
    where : str
        The file's name, for the messages.

    Returns
    -------
    numpy.ndarray
        (ny, nx) uint32, the pixels.

    Raises
    ------
    ImportFormatError
        A lookup table too short for the image, or a code 3 (damaged file).
    """
    n = nx * ny
    ndiff = n - nx - 1
    lut = np.ascontiguousarray(lut, np.uint8)
    if 4 * lut.size < ndiff:
        raise ImportFormatError(f"{where}: its lookup table codes {4 * lut.size} pixel differences, the {nx} x {ny} "
                                f"image needs {ndiff}: damaged file")
    out = np.empty(n, np.uint32)
    k = _undo_prediction(lut, np.frombuffer(body, np.uint8), np.ascontiguousarray(seed, np.uint32), nx, n, out)
    if k < 0:
        raise ImportFormatError(f"{where}: invalid compression code 3 for pixel {-k}: damaged file")
    return out.reshape(ny, nx)


@numba.njit(cache=True, nogil=True)
def _undo_prediction(lut, body, seed, nx, n, out):
    """The decoding loop (see :func:`decode_predictive`); returns -k for a code 3 at pixel k."""
    for i in range(nx + 1):
        out[i] = seed[i]
    j = 0
    k = nx + 1
    nb = body.size
    for li in range(lut.size):
        v = np.int64(lut[li])
        for s in range(4):
            if k >= n:
                return k
            code = (v >> (2 * s)) & 3
            if code == 3:
                return -k
            w = 1 << code  # 1, 2 or 4 bytes
            x = np.int64(0)
            for t in range(w):
                if j + t < nb:
                    x |= np.int64(body[j + t]) << (8 * t)
            if x >= (np.int64(1) << (8 * w - 1)):  # signed
                x -= np.int64(1) << (8 * w)
            p = x + np.int64(out[k - 1]) + np.int64(out[k - nx]) - np.int64(out[k - nx - 1])
            out[k] = np.uint32(p & 0xFFFFFFFF)
            k += 1
            j += w
    return k


# --------------------------------------------------------------------------------------------
# HND / HNC
# --------------------------------------------------------------------------------------------

def open_hnc(path: Path) -> VarianFrameInfo:
    """What the header of an ``.hnc`` file (uncompressed uint16) says, checked against its size.

    Parameters
    ----------
    path : pathlib.Path
        The ``.hnc`` file.

    Returns
    -------
    VarianFrameInfo
        Shape (SizeY, SizeX), uint16, the pitch (IDU resolution X, Y; mm), the CT projection angle
        (deg) and the header values (``trailing_bytes`` when the file is longer than its pixels).

    Raises
    ------
    ImportFormatError
        As :func:`read_varian_header`, a file laid out as a compressed ``.hnd`` (a renamed file:
        RTK would read its compressed bytes as pixels), or a file too short for its pixels.
    """
    d = read_varian_header(path, HNC_DATA_OFFSET)
    nx, ny = d["size_x"], d["size_y"]
    size = path.stat().st_size
    need = HNC_DATA_OFFSET + 2 * nx * ny
    meta = _header_meta(d)
    if size != need:
        hnd = _hnd_fit(path, nx, ny, size)
        if hnd is not None:
            raise ImportFormatError(f"{path}: named .hnc (uncompressed: {need} bytes, the {nx} x {ny} pixels from byte "
                                    f"{HNC_DATA_OFFSET}) but laid out as a compressed .hnd ({size} bytes: a {hnd[0]}-byte "
                                    f"lookup table from byte {HND_DATA_OFFSET} and the {hnd[1]} bytes of differences it "
                                    "announces): give it the .hnd suffix, or --format hnd")
    if size < need:
        raise ImportFormatError(f"{path}: HNC file is {size} bytes, its header ({nx} x {ny} uint16 pixels from byte "
                                f"{HNC_DATA_OFFSET}) needs {need}: file truncated or header damaged")
    if size > need:
        meta["trailing_bytes"] = size - need
    return VarianFrameInfo((ny, nx), np.dtype("<u2"), (d["idu_resolution_x"], d["idu_resolution_y"]),
                           d["ct_projection_angle"], meta)


def read_hnc(path: Path) -> np.ndarray:
    """The pixels of an ``.hnc`` file.

    Parameters
    ----------
    path : pathlib.Path
        The ``.hnc`` file.

    Returns
    -------
    numpy.ndarray
        (SizeY, SizeX) uint16.

    Raises
    ------
    ImportFormatError
        As :func:`open_hnc`, or a truncated frame.
    """
    info = open_hnc(path)
    ny, nx = info.shape
    with open(path, "rb") as f:
        f.seek(HNC_DATA_OFFSET)
        buf = f.read(2 * nx * ny)
    if len(buf) != 2 * nx * ny:
        raise ImportFormatError(f"{path}: HNC frame is truncated")
    return np.frombuffer(buf, "<u2").reshape(ny, nx)


def _hnd_lut(path: Path, nx: int, ny: int, size: int) -> tuple[int, int, int, int] | None:
    """(lookup table size, bytes of differences, file size the layout needs, bytes the unused
    last code may lack) of an ``.hnd`` layout of ``nx x ny`` pixels in a file of ``size`` bytes;
    None when the size cannot hold the table and the first row."""
    nlut = nx * (ny - 1) // 4
    if size < HND_DATA_OFFSET + nlut + 4 * (nx + 1):
        return None
    with open(path, "rb") as f:
        f.seek(HND_DATA_OFFSET)
        lut = np.frombuffer(f.read(nlut), np.uint8)
    total = compressed_size(lut)
    # (rows - 1) x cols a multiple of 4: the last code is not used (up to 3 of its bytes may be
    # missing, as RTK allows); one more than a multiple of 4: every code is a difference
    return nlut, total, HND_DATA_OFFSET + nlut + 4 * (nx + 1) + total, 3 if (nx * (ny - 1)) % 4 == 0 else 0


def _hnd_fit(path: Path, nx: int, ny: int, size: int) -> tuple[int, int] | None:
    """(lookup table size, bytes of differences) when a file of ``size`` bytes is exactly an
    ``.hnd`` of ``nx x ny`` pixels (its table, first row and the differences the table announces,
    nothing more), else None."""
    if ny < 2 or (nx * (ny - 1)) % 4 > 1:
        return None
    t = _hnd_lut(path, nx, ny, size)
    if t is None:
        return None
    nlut, total, need, slack = t
    return (nlut, total) if need - slack <= size <= need else None


def _hnd_layout(path: Path, d: dict) -> tuple[int, int]:
    """(lookup table size, bytes of differences) of an ``.hnd`` file, checked against its size."""
    nx, ny = d["size_x"], d["size_y"]
    size = path.stat().st_size
    if ny < 2 or (nx * (ny - 1)) % 4 > 1:
        r = (nx * (ny - 1)) % 4
        raise ImportFormatError(f"{path}: HND image of {nx} x {ny} pixels: " + (
            "the compressed layout needs at least 2 rows" if ny < 2 else
            f"(rows - 1) x columns = {nx * (ny - 1)} is {r} more than a multiple of 4, so its lookup table "
            f"({nx * (ny - 1) // 4} bytes) codes {4 - r} differences fewer than the pixels need (RTK's reader leaves "
            "the last pixels undefined)"))
    hnc = size == HNC_DATA_OFFSET + 2 * nx * ny
    t = _hnd_lut(path, nx, ny, size)
    if t is None:
        if hnc:
            raise _named_hnd_laid_out_hnc(path, nx, ny, size)
        raise ImportFormatError(f"{path}: HND file is {size} bytes, too short for the {nx} x {ny} image its header "
                                f"gives (a {nx * (ny - 1) // 4}-byte lookup table and the first row from byte "
                                f"{HND_DATA_OFFSET}): file truncated or header damaged")
    nlut, total, need, slack = t
    if hnc and not need - slack <= size <= need:  # exactly an .hnc's size, and not exactly an .hnd's
        raise _named_hnd_laid_out_hnc(path, nx, ny, size)
    if size < need - slack:
        raise ImportFormatError(f"{path}: HND file is {size} bytes, its header and lookup table ({nx} x {ny} pixels, "
                                f"{total} bytes of differences) need {need}: file truncated or header damaged")
    return nlut, total


def _named_hnd_laid_out_hnc(path: Path, nx: int, ny: int, size: int) -> ImportFormatError:
    return ImportFormatError(f"{path}: named .hnd (compressed) but laid out as an uncompressed .hnc ({size} bytes: "
                             f"the {nx} x {ny} uint16 pixels from byte {HNC_DATA_OFFSET}, exactly): give it the .hnc "
                             "suffix, or --format hnc")


def open_hnd(path: Path) -> VarianFrameInfo:
    """What the header of an ``.hnd`` file (compressed) says, its layout checked against its size.

    Parameters
    ----------
    path : pathlib.Path
        The ``.hnd`` file.

    Returns
    -------
    VarianFrameInfo
        Shape (SizeY, SizeX), uint32, the pitch (IDU resolution X, Y; mm), the CT projection angle
        (deg) and the header values (``trailing_bytes`` when the file is longer than its data).

    Raises
    ------
    ImportFormatError
        As :func:`read_varian_header`; an image size the compressed layout cannot hold, or a file
        too short for its lookup table and differences.
    """
    d = read_varian_header(path, HND_DATA_OFFSET)
    nlut, total = _hnd_layout(path, d)
    meta = _header_meta(d)
    extra = path.stat().st_size - (HND_DATA_OFFSET + nlut + 4 * (d["size_x"] + 1) + total)
    if extra > 0:
        meta["trailing_bytes"] = extra
    return VarianFrameInfo((d["size_y"], d["size_x"]), np.dtype("<u4"),
                           (d["idu_resolution_x"], d["idu_resolution_y"]), d["ct_projection_angle"], meta)


def read_hnd(path: Path) -> np.ndarray:
    """The pixels of an ``.hnd`` file, decompressed (:func:`decode_predictive`).

    Parameters
    ----------
    path : pathlib.Path
        The ``.hnd`` file.

    Returns
    -------
    numpy.ndarray
        (SizeY, SizeX) uint32.

    Raises
    ------
    ImportFormatError
        As :func:`open_hnd` and :func:`decode_predictive`.
    """
    d = read_varian_header(path, HND_DATA_OFFSET)
    nlut, total = _hnd_layout(path, d)
    nx, ny = d["size_x"], d["size_y"]
    with open(path, "rb") as f:
        f.seek(HND_DATA_OFFSET)
        lut = np.frombuffer(f.read(nlut), np.uint8)
        seed = np.frombuffer(f.read(4 * (nx + 1)), "<u4")
        body = f.read(total)
    return decode_predictive(lut, seed, body, nx, ny, str(path))


# --------------------------------------------------------------------------------------------
# XIM
# --------------------------------------------------------------------------------------------

class _Reader:
    """Little-endian fields from a bytes buffer, each read checked against the end."""

    def __init__(self, data: bytes, path: Path):
        self.data, self.pos, self.path = data, 0, path

    def take(self, n: int, what: str) -> bytes:
        if n < 0 or self.pos + n > len(self.data):
            raise ImportFormatError(f"{self.path}: XIM file ends inside its {what} (byte {self.pos}, needs {n} more, "
                                    f"file is {len(self.data)} bytes): file truncated or a size field damaged")
        b = self.data[self.pos:self.pos + n]
        self.pos += n
        return b

    def i32(self, what: str) -> int:
        return struct.unpack("<i", self.take(4, what))[0]

    def f64(self, what: str) -> float:
        return struct.unpack("<d", self.take(8, what))[0]


XIM_PROPERTIES = {"PixelWidth", "PixelHeight", "KVSourceRtn", "KVDetectorLat", "KVDetectorLng", "KVDetectorVrt",
                  "KVSourceVrt", "KVSourceLat", "KVSourceLng", "GantryRtn", "KVKiloVolts", "KVMilliAmperes",
                  "KVNormChamber"}


def _parse_xim(path: Path, decode: bool):
    try:
        data = path.read_bytes()
    except OSError as e:
        raise ImportFormatError(f"{path}: cannot read it ({one_line(e)})") from None
    r = _Reader(data, path)
    magic = r.take(8, "header")
    if not magic.startswith(XIM_MAGIC):
        raise ImportFormatError(f"{path}: not a XIM file (starts with {magic[:6]!r}, expected {XIM_MAGIC!r})")
    version, nx, ny, bits, bpp, comp = (r.i32("header") for _ in range(6))
    meta = {"format_version": version, "width": nx, "height": ny, "bits_per_pixel": bits, "bytes_per_pixel": bpp,
            "compressed": bool(comp)}
    if not (0 <= nx <= MAX_SIDE and 0 <= ny <= MAX_SIDE) or (nx == 0) != (ny == 0):
        raise ImportFormatError(f"{path}: XIM header gives a {nx} x {ny} image: damaged header")
    n = nx * ny
    pixels = None
    if comp == 1:
        if n and ny < 2:
            raise ImportFormatError(f"{path}: compressed XIM of {nx} x {ny} pixels: the layout needs 2 rows or more")
        nlut = r.i32("lookup table size")
        if n and nlut != -(-(n - nx - 1) // 4):
            raise ImportFormatError(f"{path}: XIM lookup table has {nlut} bytes, a {nx} x {ny} image needs "
                                    f"{-(-(n - nx - 1) // 4)}: damaged header")
        lut = np.frombuffer(r.take(nlut, "lookup table"), np.uint8)
        cbs = r.i32("compressed buffer size")
        start = r.pos
        if n:
            total = compressed_size(lut)
            if cbs < max(4 * (nx + 1), 4 * (nx + 1) + total - 3):
                raise ImportFormatError(f"{path}: XIM compressed buffer is {cbs} bytes, its lookup table needs "
                                        f"{4 * (nx + 1) + total}: damaged file")
        r.take(cbs, "compressed pixel buffer")
        if n and decode:
            seed = np.frombuffer(data, "<u4", nx + 1, start)
            body = data[start + 4 * (nx + 1):start + 4 * (nx + 1) + total]  # RTK reads on past the buffer
            pixels = decode_predictive(lut, seed, body, nx, ny, str(path))
        meta["uncompressed_size"] = r.i32("uncompressed buffer size")
    elif comp == 0:
        ubs = r.i32("pixel buffer size")
        if n and (bpp not in (1, 2, 4) or ubs != n * bpp):
            raise ImportFormatError(f"{path}: uncompressed XIM of {nx} x {ny} pixels of {bpp} bytes holds a {ubs}-byte "
                                    "pixel buffer: damaged header (1, 2 or 4 bytes per pixel)")
        buf = r.take(ubs, "pixel buffer")
        if decode and n:
            pixels = np.frombuffer(buf, f"<u{bpp}").reshape(ny, nx)
    else:
        raise ImportFormatError(f"{path}: XIM compression indicator {comp} (expected 0 or 1)")
    bins = r.i32("histogram size")
    r.take(4 * bins, "histogram")
    nprop = r.i32("property count")
    props: dict = {}
    for k in range(nprop):
        ln = r.i32(f"property {k}'s name length")
        if not 0 < ln <= 256:
            raise ImportFormatError(f"{path}: XIM property {k}'s name is {ln} bytes long: damaged file")
        name = r.take(ln, f"property {k}'s name").split(b"\0", 1)[0].decode("latin-1")
        typ = r.i32(f"property {name}'s type")
        if typ == 0:
            val = r.i32(f"property {name}")
        elif typ == 1:
            val = r.f64(f"property {name}")
        elif typ in (2, 4, 5):
            vl = r.i32(f"property {name}'s length")
            raw = r.take(vl, f"property {name}")
            val = (raw.split(b"\0", 1)[0].decode("latin-1") if typ == 2 else
                   np.frombuffer(raw, "<f8" if typ == 4 else "<i4", vl // (8 if typ == 4 else 4)).tolist())
        else:  # RTK's reader stops here too
            meta["properties_unread"] = f"type {typ} at property {k} ({name}) and after"
            break
        if name in XIM_PROPERTIES and typ in (0, 1):
            props[name] = float(val)
    meta["properties"] = props
    return nx, ny, bpp, comp, pixels, meta


def open_xim(path: Path) -> VarianFrameInfo:
    """What a ``.xim`` file says (its header, buffers' sizes and properties), without decoding.

    Parameters
    ----------
    path : pathlib.Path
        The ``.xim`` file.

    Returns
    -------
    VarianFrameInfo
        Shape (height, width), the pixel type (uint32 when compressed), the pitch (PixelWidth,
        PixelHeight; cm in the file, mm here), the angle ``KVSourceRtn`` (deg; NaN when absent)
        and the header values and properties; a 0 x 0 frame is ``empty`` with angle
        :data:`XIM_EMPTY_ANGLE`.

    Raises
    ------
    ImportFormatError
        An unreadable file, not a XIM file, a damaged header or size field, or a file that ends
        inside a field.
    """
    nx, ny, bpp, comp, _, meta = _parse_xim(path, decode=False)
    props = meta["properties"]
    if nx == 0:
        return VarianFrameInfo((0, 0), np.dtype("<u4"), (0.0, 0.0), XIM_EMPTY_ANGLE, meta, empty=True)
    dtype = np.dtype("<u4") if comp == 1 else np.dtype(f"<u{bpp}")
    pitch = (10.0 * props.get("PixelWidth", 0.0), 10.0 * props.get("PixelHeight", 0.0))
    return VarianFrameInfo((ny, nx), dtype, pitch, props.get("KVSourceRtn", float("nan")), meta)


def read_xim(path: Path) -> np.ndarray:
    """The pixels of a ``.xim`` file, decompressed when compressed (:func:`decode_predictive`).

    Parameters
    ----------
    path : pathlib.Path
        The ``.xim`` file.

    Returns
    -------
    numpy.ndarray
        (height, width), uint32 (compressed) or unsigned of the file's bytes per pixel.

    Raises
    ------
    ImportFormatError
        As :func:`open_xim` and :func:`decode_predictive`, or an empty (0 x 0) frame.
    """
    nx, ny, _, _, pixels, _ = _parse_xim(path, decode=True)
    if pixels is None:
        raise ImportFormatError(f"{path}: an empty XIM frame (0 x 0) has no pixels")
    return pixels

"""``cbctcal import``: projections from a real imager, and its nominal geometry, into a scan file.

Readers (each checks what it can and says in one line what it cannot read):

* **TIFF**: a multi-page TIFF (one page per projection) or a folder of single- or multi-page TIFFs
  (files in natural order: ``p2.tif`` before ``p10.tif``), read with tifffile. Pages must be 2-D,
  one sample per pixel.
* **raw**: headerless or fixed-header binary files of ``rows x cols`` frames of a given dtype and
  endianness (C order: a frame is ``rows`` rows of ``cols`` values), optionally each frame after a
  header of its own (``--raw-frame-header``: a time stamp or gantry angle, as some imagers write).
  The number of frames per file follows from its size, which must be
  ``header + k * (frame_header + rows * cols * itemsize)`` exactly.
* **HIS** (Heimann / PerkinElmer, as exported by Elekta XVI): a 68-byte file header (marker
  0x7000, header size 68), an image header whose size the file header gives (32 bytes in the
  files we know, 100 bytes in all), then ``NrOfFrames`` frames of little-endian uint16. The
  frame size comes from the bounding rectangle ``ULX, ULY, BRX, BRY``; as RTK's ``HisImageIO``
  reads it, columns = ``BRY - ULY + 1`` and rows = ``BRX - ULX + 1``.

Intensities are dark- and flat-corrected, ``I = (raw - dark) / (flat - dark) * I0`` with
``I0 = median(flat - dark)`` (bare-beam counts per pixel) unless ``--i0`` is given; without a flat
field, ``--i0`` is required. Line integrals are stored as read.

The nominal geometry (what the machine believes) comes from flags (a circular orbit: SID, SDD,
pixel pitch, detector origin and offset, start angle and step or an angles file, direction) or from
an RTK ``ThreeDCircularProjectionGeometry`` XML file, with the projection image's origin and
spacing given as flags as RTK needs them. All conventions are :mod:`cbctcal.geometry`'s.
"""

from __future__ import annotations

import functools
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator, Sequence

import numpy as np

from .errors import CbctcalError, one_line
from .geometry import PARAM_NAMES, Detector, GeometryError, Orbit

TIFF_SUFFIXES = (".tif", ".tiff")
HIS_SUFFIXES = (".his",)
FORMATS = ("auto", "tiff", "raw", "his", "hnd", "hnc", "xim", "dicom")
DICOM_SUFFIXES = (".dcm", ".dicom")
VENDOR_FORMATS = ("hnd", "hnc", "xim")
#: Each format's file suffixes, in the order ``auto`` tries them (a raw file has none).
SUFFIXES = {"tiff": TIFF_SUFFIXES, "his": HIS_SUFFIXES, **{f: (f".{f}",) for f in VENDOR_FORMATS},
            "dicom": DICOM_SUFFIXES}
DTYPES = ("uint8", "uint16", "int16", "uint32", "int32", "float32", "float64")

HIS_FILE_ID = 0x7000
HIS_HEADER_INFO_SIZE = 68
HIS_TYPE_UINT16 = 4


class ImportFormatError(CbctcalError):
    """Input files that cannot be read as the projections or geometry they claim to be."""


# --------------------------------------------------------------------------------------------
# Frame sources
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class RawSpec:
    """How to read a raw file: frame shape (rows, cols), dtype, byte order, the file's header size
    and the size of the header before each frame (bytes)."""

    rows: int
    cols: int
    dtype: str = "uint16"
    endian: str = "little"
    header: int = 0
    frame_header: int = 0

    def numpy_dtype(self) -> np.dtype:
        """The frames' numpy dtype, byte order included.

        Returns
        -------
        numpy.dtype
            ``dtype`` with ``endian``'s byte order.

        Raises
        ------
        ImportFormatError
            A dtype not in :data:`DTYPES` or an endianness other than little or big.
        """
        if self.dtype not in DTYPES:
            raise ImportFormatError(f"unsupported raw dtype {self.dtype!r}; choose from {', '.join(DTYPES)}")
        if self.endian not in ("little", "big"):
            raise ImportFormatError(f"raw endianness must be 'little' or 'big', got {self.endian!r}")
        return np.dtype(self.dtype).newbyteorder("<" if self.endian == "little" else ">")


@dataclass
class FrameSource:
    """One input file holding ``n_frames`` frames of ``shape`` (rows, cols)."""

    path: Path
    fmt: str
    n_frames: int
    shape: tuple[int, int]
    dtype: np.dtype
    offset: int = 0  # raw / HIS: byte offset of frame 0 (after its own header, if any)
    meta: dict = field(default_factory=dict)
    gap: int = 0  # raw: bytes between two frames (each frame's own header)
    decode: Callable[[Path], Iterator[np.ndarray]] | None = None  # Varian, DICOM: the file's frames, decoded
    angle_deg: float | None = None  # Varian files: the frame's angle as its header gives it
    pitch: tuple[float, float] | None = None  # Varian, DICOM: pixel pitch (u, v) from the header, mm
    #: What the reader noticed and the import warns of: (kind, line) pairs; lines of one kind from
    #: several files are said once (:meth:`FrameStack.notes`). DICOM decoding adds pydicom's warnings.
    notes: list = field(default_factory=list)

    def frames(self) -> Iterator[np.ndarray]:
        """Every frame in order, as float64 (rows, cols); the file stays open while iterating.

        Yields
        ------
        ndarray, (rows, cols)
            One frame, float64, as stored (raw detector values).

        Raises
        ------
        ImportFormatError
            A page or decoded frame of another shape, a truncated frame, or a file that cannot
            be read.
        """
        if self.fmt == "tiff":
            import tifffile

            k = 0
            try:
                with tifffile.TiffFile(self.path) as tf:
                    for k in range(self.n_frames):
                        a = np.asarray(tf.pages[k].asarray())
                        if a.shape != self.shape:
                            raise ImportFormatError(f"{self.path}: page {k} is {a.shape}, page 0 was {self.shape}")
                        yield a.astype(np.float64)
            except ImportFormatError:
                raise
            except Exception as e:  # tifffile raises many kinds on damaged files
                raise ImportFormatError(f"{self.path}: cannot read TIFF page {k}: {one_line(e)}") from None
            return
        if self.decode is not None:
            for k, a in enumerate(self.decode(self.path)):
                if a.shape != self.shape:
                    raise ImportFormatError(f"{self.path}: decoded frame {k} is {a.shape}, its header said {self.shape}")
                yield a.astype(np.float64)
            return
        n = self.shape[0] * self.shape[1]
        try:
            with open(self.path, "rb") as f:
                f.seek(self.offset)
                for k in range(self.n_frames):
                    if k and self.gap:
                        f.seek(self.gap, 1)
                    buf = f.read(n * self.dtype.itemsize)
                    if len(buf) != n * self.dtype.itemsize:
                        raise ImportFormatError(f"{self.path}: frame {k} is truncated")
                    yield np.frombuffer(buf, self.dtype).reshape(self.shape).astype(np.float64)
        except OSError as e:
            raise ImportFormatError(f"{self.path}: cannot read it ({one_line(e)})") from None


def _natural_key(p: Path):
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", p.name)]


def expand_inputs(paths: Sequence[str | Path], fmt: str = "auto") -> list[Path]:
    """Files in order: explicit files as given, a folder's files of the format in natural order.

    Parameters
    ----------
    paths : sequence of str or Path
        Files and folders, as the command line gives them.
    fmt : str
        One of :data:`FORMATS`; it picks a folder's files by suffix (``auto``: the one format whose
        suffixes the folder's files have; ``raw``: every file not hidden).

    Returns
    -------
    list of Path
        The files, each folder's in natural order (``p2`` before ``p10``).

    Raises
    ------
    ImportFormatError
        No inputs, a folder without files of the format, a folder (``auto``) that holds files of
        several formats (their counts named: which are the scan's?), a path that is missing or not
        a regular file.
    """
    out: list[Path] = []
    if not paths:
        raise ImportFormatError("no input files given")
    for s in paths:
        p = Path(s)
        if p.is_dir():
            entries = [q for q in p.iterdir() if q.is_file() and not q.name.startswith(".")]
            if fmt == "auto":
                by_format = {f: [q for q in entries if q.suffix.lower() in sfx] for f, sfx in SUFFIXES.items()}
                present = sorted(((f, q) for f, q in by_format.items() if q), key=lambda t: -len(t[1]))
                if len(present) > 1:
                    raise ImportFormatError(
                        f"{p}: the folder holds projections of {len(present)} formats ("
                        + ", ".join(f"{len(q)} {f.upper()}" for f, q in present) + "): which are the scan's? give "
                        f"--format (e.g. --format {present[0][0]}: the other files are left out) or move the others out")
                files = present[0][1] if present else []
            else:
                sfx = SUFFIXES.get(fmt)  # None (raw): every file
                files = [q for q in entries if sfx is None or q.suffix.lower() in sfx]
            if not files:
                raise ImportFormatError(f"{p}: folder holds no "
                                        f"{'TIFF, HIS, HND, HNC, XIM or DICOM' if fmt == 'auto' else fmt.upper()} files")
            out.extend(sorted(files, key=_natural_key))
        elif p.is_file():
            out.append(p)
        elif p.exists():
            raise ImportFormatError(f"{p} is not a regular file")
        else:
            raise ImportFormatError(f"{p}: no such file or folder")
    return out


def detect_format(path: Path, fmt: str) -> str:
    """The format of one input: ``fmt`` unless ``"auto"``, else from the suffix, else the magic bytes.

    Parameters
    ----------
    path : Path
        The file.
    fmt : str
        One of :data:`FORMATS`.

    Returns
    -------
    str
        ``tiff``, ``his``, ``hnd``, ``hnc``, ``xim``, ``dicom`` or ``raw`` (what nothing else
        claims).
    """
    if fmt != "auto":
        return fmt
    sfx = path.suffix.lower()
    for name, suffixes in SUFFIXES.items():
        if sfx in suffixes:
            return name
    with open(path, "rb") as f:
        head = f.read(132)
    if head[:4] in (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+"):
        return "tiff"
    if head.startswith(b"VMS.XI"):
        return "xim"
    if head[128:132] == b"DICM":
        return "dicom"
    if len(head) >= 4 and int.from_bytes(head[:2], "little") == HIS_FILE_ID:
        return "his"
    return "raw"


def open_tiff(path: Path) -> FrameSource:
    """A TIFF file: one frame per page, its pages checked against the file's size (a truncated file
    is refused here, not part-way through the import).

    Parameters
    ----------
    path : Path
        The file.

    Returns
    -------
    FrameSource
        Its pages' count, shape and pixel type.

    Raises
    ------
    ImportFormatError
        Not a readable TIFF, no pages, a damaged or truncated file, pages that are not 2-D
        greyscale, or an unsupported pixel type.
    """
    import tifffile

    import logging

    class _Catch(logging.Handler):  # tifffile logs (not raises) a broken page chain and stops there
        def __init__(self):
            super().__init__(logging.WARNING)
            self.messages: list[str] = []

        def emit(self, record):
            self.messages.append(record.getMessage())

    catch = _Catch()
    log = logging.getLogger("tifffile")
    log.addHandler(catch)
    size = path.stat().st_size
    try:
        with tifffile.TiffFile(path) as tf:
            n = len(tf.pages)
            if n == 0:
                raise ImportFormatError(f"{path}: not a readable TIFF file (no image pages: truncated or damaged?)")
            page = tf.pages[0]
            shape, dtype = tuple(int(s) for s in page.shape), np.dtype(page.dtype)
            bad = [m for m in catch.messages if "invalid" in m.lower() or "corrupt" in m.lower()]
            if bad:
                raise ImportFormatError(f"{path}: damaged TIFF file after page {n - 1} ({bad[0].split('> ')[-1]})")
            try:
                declared = int(np.prod(tf.series[0].shape) // max(1, int(np.prod(page.shape))))
            except Exception:
                declared = n
            if len(tf.series) == 1 and declared > n:
                raise ImportFormatError(f"{path}: TIFF file declares {declared} images but holds {n}: truncated")
            for k in range(n):
                p = tf.pages[k]
                ends = [o + c for o, c in zip(p.dataoffsets, p.databytecounts)]
                if ends and max(ends) > size:
                    raise ImportFormatError(f"{path}: TIFF page {k} runs past the end of the file: truncated")
    except ImportFormatError:
        raise
    except Exception as e:
        raise ImportFormatError(f"{path}: not a readable TIFF file ({one_line(e)})") from None
    finally:
        log.removeHandler(catch)
    if len(shape) != 2:
        raise ImportFormatError(f"{path}: TIFF pages must be 2-D greyscale images, page 0 has shape {shape}")
    if dtype.kind not in "uif":
        raise ImportFormatError(f"{path}: unsupported TIFF pixel type {dtype}")
    return FrameSource(path, "tiff", n, shape, dtype)


def open_raw(path: Path, spec: RawSpec | None) -> FrameSource:
    """A raw file read as ``spec`` says: the number of frames follows from its size.

    Parameters
    ----------
    path : Path
        The file.
    spec : RawSpec or None
        Frame shape, dtype, byte order and header sizes (None: refused, a raw file needs them).

    Returns
    -------
    FrameSource
        The frames' count, shape, dtype and offsets.

    Raises
    ------
    ImportFormatError
        No ``spec``, a shape or header size out of range, or a size that is not the header plus
        whole frames.
    """
    if spec is None:
        raise ImportFormatError(f"{path}: a raw file needs --raw-shape ROWS COLS (and --raw-dtype, --raw-endian, "
                                "--raw-header if not uint16, little-endian, no header)")
    if spec.rows < 1 or spec.cols < 1:
        raise ImportFormatError(f"raw frame shape must be positive, got {spec.rows} x {spec.cols}")
    if spec.header < 0 or spec.frame_header < 0:
        raise ImportFormatError(f"raw header sizes must be >= 0, got {spec.header} and {spec.frame_header} per frame")
    dt = spec.numpy_dtype()
    size = path.stat().st_size
    frame = spec.rows * spec.cols * dt.itemsize
    step = frame + spec.frame_header
    data = size - spec.header
    if data <= 0 or data % step:
        each = f"{spec.frame_header}-byte header and " if spec.frame_header else ""
        raise ImportFormatError(
            f"{path}: {size} bytes is not a {spec.header}-byte header plus whole frames ({each}{spec.rows} x "
            f"{spec.cols} {spec.dtype}, {step} bytes each): check --raw-shape, --raw-dtype, --raw-header and "
            "--raw-frame-header")
    return FrameSource(path, "raw", data // step, (spec.rows, spec.cols), dt, spec.header + spec.frame_header,
                       {"dtype": spec.dtype, "endian": spec.endian, "header": spec.header,
                        "frame_header": spec.frame_header}, gap=spec.frame_header)


def read_his_header(path: Path) -> dict:
    """The fields of a HIS file header that locate the frames (little-endian).

    Parameters
    ----------
    path : Path
        The file.

    Returns
    -------
    dict
        ``file_type``, ``header_size``, ``header_version``, ``file_size``, ``image_header_size``,
        ``ulx``, ``uly``, ``brx``, ``bry`` (the bounding rectangle, px), ``n_frames``,
        ``correction``, ``integration_time_us``, ``type_of_numbers``.

    Raises
    ------
    ImportFormatError
        A file too short, without the HIS marker, or with another header size.
    """
    with open(path, "rb") as f:
        h = f.read(HIS_HEADER_INFO_SIZE)
    if len(h) < HIS_HEADER_INFO_SIZE:
        raise ImportFormatError(f"{path}: too short for a HIS file ({len(h)} bytes, header is {HIS_HEADER_INFO_SIZE})")

    def u16(o):
        return int.from_bytes(h[o:o + 2], "little")

    file_type, header_size = u16(0), u16(2)
    if file_type != HIS_FILE_ID:
        raise ImportFormatError(f"{path}: not a HIS file (file type marker 0x{file_type:04x}, expected 0x{HIS_FILE_ID:04x})")
    if header_size != HIS_HEADER_INFO_SIZE:
        raise ImportFormatError(f"{path}: unsupported HIS header size {header_size} (expected {HIS_HEADER_INFO_SIZE})")
    return {
        "file_type": file_type,
        "header_size": header_size,
        "header_version": u16(4),
        "file_size": int.from_bytes(h[6:10], "little"),
        "image_header_size": u16(10),
        "ulx": u16(12), "uly": u16(14), "brx": u16(16), "bry": u16(18),
        "n_frames": u16(20),
        "correction": u16(22),
        "integration_time_us": float(np.frombuffer(h[24:32], "<f8")[0]),
        "type_of_numbers": u16(32),
    }


def open_his(path: Path) -> FrameSource:
    """A HIS file: ``NrOfFrames`` uint16 frames after the headers (the module docstring has the layout).

    Parameters
    ----------
    path : Path
        The file.

    Returns
    -------
    FrameSource
        The frames' count, shape (rows = ``BRX - ULX + 1``, columns = ``BRY - ULY + 1``) and offset;
        bytes after the last frame are read past, as RTK's ``HisImageIO`` does, recorded
        (``trailing_bytes``) and noted for a warning.

    Raises
    ------
    ImportFormatError
        A header that is not HIS's, an empty rectangle, a pixel type other than uint16, no
        frames, or a file shorter than the header's frames (truncated).
    """
    hd = read_his_header(path)
    cols = hd["bry"] - hd["uly"] + 1
    rows = hd["brx"] - hd["ulx"] + 1
    if cols < 1 or rows < 1:
        raise ImportFormatError(f"{path}: HIS image rectangle ULX {hd['ulx']}, ULY {hd['uly']}, BRX {hd['brx']}, "
                                f"BRY {hd['bry']} is empty")
    if hd["type_of_numbers"] != HIS_TYPE_UINT16:
        raise ImportFormatError(f"{path}: HIS pixel type code {hd['type_of_numbers']} is not supported "
                                f"(only {HIS_TYPE_UINT16}: 16-bit unsigned)")
    n = hd["n_frames"]
    if n < 1:
        raise ImportFormatError(f"{path}: HIS header says it holds {n} frames")
    offset = HIS_HEADER_INFO_SIZE + hd["image_header_size"]
    size = path.stat().st_size
    need = offset + n * rows * cols * 2
    if size < need:
        raise ImportFormatError(f"{path}: HIS file is {size} bytes, its header ({n} frame(s) of {rows} x {cols} "
                                f"uint16 after {offset} header bytes) needs {need}: file truncated or damaged")
    meta = {k: hd[k] for k in ("header_version", "image_header_size", "n_frames", "correction",
                               "integration_time_us")}
    if hd["file_size"] not in (0, size):
        meta["file_size_field_mismatch"] = hd["file_size"]
    notes = []
    if size > need:  # RTK's HisImageIO reads the header's frames and stops: so do we, and say it
        extra = size - need
        meta["trailing_bytes"] = extra
        whole = extra // (rows * cols * 2)
        more = (f"; that is {whole} more whole frame(s) of {rows} x {cols}: is its frame count ({n}) right?"
                if whole and extra % (rows * cols * 2) == 0 else "")
        notes.append(("his-trailing", f"{path.name} has {extra} bytes after its {n} frame(s), read as its header "
                                      f"says (as RTK's HisImageIO reads it){more}"))
    return FrameSource(path, "his", n, (rows, cols), np.dtype("<u2"), offset, meta, notes=notes)


def open_varian(path: Path, fmt: str) -> FrameSource:
    """A Varian ``.hnd``, ``.hnc`` or ``.xim`` file: one frame (none for an empty XIM frame).

    Parameters
    ----------
    path : Path
        The file.
    fmt : str
        ``"hnd"``, ``"hnc"`` or ``"xim"``.

    Returns
    -------
    FrameSource
        Its frame, decoded on reading, with the header's gantry angle (deg) and pixel pitch (mm).

    Raises
    ------
    ImportFormatError
        A header :mod:`cbctcal.vendor.varian` cannot read.
    """
    from .vendor import varian

    opener, reader = {"hnd": (varian.open_hnd, varian.read_hnd), "hnc": (varian.open_hnc, varian.read_hnc),
                      "xim": (varian.open_xim, varian.read_xim)}[fmt]
    info = opener(path)
    return FrameSource(path, fmt, 0 if info.empty else 1, info.shape, info.dtype, meta=info.meta,
                       decode=lambda p: iter((reader(p),)), angle_deg=info.angle_deg, pitch=info.pitch)


def open_dicom(path: Path) -> FrameSource:
    """A DICOM file (pydicom): one frame or several.

    Parameters
    ----------
    path : Path
        The file.

    Returns
    -------
    FrameSource
        Its frames, decoded on reading, with the pixel pitch (mm) where the file gives one.

    Raises
    ------
    ImportFormatError
        A file :mod:`cbctcal.vendor.dicom` cannot read as projections.
    """
    from .vendor import dicom

    info, n = dicom.open_dicom(path)
    notes = list(info.meta.pop("notes", []))
    return FrameSource(path, "dicom", n, info.shape, info.dtype, meta=info.meta, pitch=info.pitch, notes=notes,
                       decode=functools.partial(dicom.iter_dicom_frames, notes=notes))  # pydicom's warnings: notes


def open_source(path: Path, fmt: str = "auto", raw: RawSpec | None = None) -> FrameSource:
    """One input file, opened by the reader of its format (:func:`detect_format`).

    Parameters
    ----------
    path : Path
        The file.
    fmt : str
        One of :data:`FORMATS` (``"auto"``: from the suffix or the content).
    raw : RawSpec, optional
        How to read a raw file.

    Returns
    -------
    FrameSource
        The file's frames, not yet read.

    Raises
    ------
    ImportFormatError
        An unknown format, or what the format's reader refuses.
    """
    f = detect_format(path, fmt)
    if f == "tiff":
        return open_tiff(path)
    if f == "his":
        return open_his(path)
    if f == "raw":
        return open_raw(path, raw)
    if f in VENDOR_FORMATS:
        return open_varian(path, f)
    if f == "dicom":
        return open_dicom(path)
    raise ImportFormatError(f"unknown input format {fmt!r}; choose from {', '.join(FORMATS)}")


class FrameStack:
    """Frames of several files, in order, all of one shape."""

    def __init__(self, paths: Sequence[str | Path], fmt: str = "auto", raw: RawSpec | None = None, what: str = "input"):
        files = expand_inputs(paths, fmt)
        fmts = [detect_format(f, fmt) for f in files]  # each file sniffed once: open_source is given its format
        kinds: dict[str, list[Path]] = {}
        for f, k in zip(files, fmts):
            kinds.setdefault(k, []).append(f)
        if len(kinds) > 1:  # (a folder's are refused by expand_inputs; these are files given one by one)
            counts = sorted(kinds.items(), key=lambda t: -len(t[1]))
            raise ImportFormatError(f"{what} files of {len(kinds)} formats (" + ", ".join(
                f"{len(v)} {k.upper()} ({v[0].name}{', ...' if len(v) > 1 else ''})" for k, v in counts)
                + "): one scan is one format; give the files of one")
        sources = [open_source(p, k, raw) for p, k in zip(files, fmts)]
        self.skipped = [s.path for s in sources if s.n_frames == 0]  # empty XIM frames (RTK 2.7 cannot read them)
        self.sources = [s for s in sources if s.n_frames > 0]
        if not self.sources:
            raise ImportFormatError(f"{what}: every one of the {len(sources)} files is an empty frame")
        self.files = [s.path for s in self.sources]
        shapes = {s.shape for s in self.sources}
        if len(shapes) != 1:
            first = self.sources[0]
            odd = next(s for s in self.sources if s.shape != first.shape)
            raise ImportFormatError(f"{what} frames differ in size: {first.path.name} is {first.shape[0]} x "
                                    f"{first.shape[1]}, {odd.path.name} is {odd.shape[0]} x {odd.shape[1]} (rows x cols)")
        self.shape = self.sources[0].shape
        self.index = [(s, k) for s in self.sources for k in range(s.n_frames)]

    def __len__(self) -> int:
        return len(self.index)

    @property
    def saturation(self) -> float | None:
        """The largest value the files' integer pixel type holds (a saturated pixel reads it), or
        None for floating-point pixels."""
        kinds = {s.dtype for s in self.sources}
        if len(kinds) != 1 or next(iter(kinds)).kind not in "ui":
            return None
        return float(np.iinfo(next(iter(kinds))).max)

    def frames(self) -> Iterator[np.ndarray]:
        """Every frame of every file, in order (:meth:`FrameSource.frames`).

        Yields
        ------
        ndarray, (rows, cols)
            One frame, float64, as stored.
        """
        for s in self.sources:
            yield from s.frames()

    def mean(self) -> np.ndarray:
        """The mean frame (a dark or flat field from its repeated frames).

        Returns
        -------
        ndarray, (rows, cols)
            float64, in the files' units (counts).
        """
        acc = np.zeros(self.shape)
        with np.errstate(over="ignore", invalid="ignore"):  # NaN / infinity: refused by the caller
            for a in self.frames():
                acc += a
        return acc / len(self)

    def notes(self) -> list[str]:
        """What the readers noticed, one line per kind of note (a kind several files share is said
        once, for the first file, with the number of the others).

        Returns
        -------
        list of str
            The lines, for the import's warnings.
        """
        first: dict[str, str] = {}
        count: dict[str, int] = {}
        for s in self.sources:
            for kind, line in s.notes:
                first.setdefault(kind, line)
                count[kind] = count.get(kind, 0) + 1
        return [line + (f" (and {count[k] - 1} more file(s) alike)" if count[k] > 1 else "")
                for k, line in first.items()]

    def describe(self) -> dict:
        """What was read, for the scan's ``/import`` settings and the summary.

        Returns
        -------
        dict
            ``format``, ``files``, ``frames``, ``rows``, ``cols``, ``dtype``, ``first_file``,
            ``last_file``; the first file's ``header`` fields and ``skipped_empty_frames`` where
            there are any.
        """
        fmts = sorted({s.fmt for s in self.sources})
        d = {"format": fmts[0] if len(fmts) == 1 else fmts, "files": len(self.files), "frames": len(self),
             "rows": self.shape[0], "cols": self.shape[1], "dtype": str(self.sources[0].dtype),
             "first_file": str(self.files[0]), "last_file": str(self.files[-1])}
        metas = [s.meta for s in self.sources if s.meta]
        if metas:
            d["header"] = metas[0]
        if self.skipped:
            d["skipped_empty_frames"] = [str(p) for p in self.skipped][:1000]
        return d


# --------------------------------------------------------------------------------------------
# Defective pixels and lag
# --------------------------------------------------------------------------------------------

#: A pixel is **dead** when its gain (flat - dark) is <= 0, or below this fraction of the median gain
#: of its neighbourhood (:data:`DEFECT_BLOCK` px square): a pixel that collects less than half the
#: charge of its neighbours under the same beam is no pixel to measure with (healthy panels' pixel
#: gains scatter by 5-20 % about their neighbours'; the heel effect and vignetting vary over tens of
#: pixels, which the local median follows).
DEAD_GAIN_FRACTION = 0.5
#: ... or below this fraction of the whole panel's median gain (a dead cluster larger than half a
#: neighbourhood, which its own local median cannot show; no panel's bare beam falls this far).
DEAD_GAIN_GLOBAL_FRACTION = 0.2
#: A pixel is **bright** (stuck high, or a gain far off its neighbours') when its gain exceeds this
#: multiple of its neighbourhood's median gain.
BRIGHT_GAIN_FACTOR = 2.0
#: A pixel is **hot** when its dark value exceeds its neighbourhood's median by this many robust
#: sigmas (1.4826 x the median absolute deviation of the dark's departures from its local median,
#: over the panel): 6 sigma is a false alarm in 1e9 Gaussian pixels; a hot pixel's dark current is
#: high and drifts, so the dark subtracted from it is not the one under the beam.
HOT_SIGMA = 6.0
#: ... and by at least this fraction of the median gain (so that a dark of almost no spread, e.g.
#: integer counts of one value, does not make every pixel one count above the median hot).
HOT_MIN_GAIN_FRACTION = 0.01
#: A pixel is **noisy** (with at least :data:`NOISY_MIN_FLATS` flat frames) when its temporal variance
#: over the flats, per count of gain (quantum noise grows with the gain), exceeds that of its
#: neighbourhood (median) by the chi-square quantile of
#: ``n - 1`` degrees of freedom at this false-alarm probability per pixel (0.01 false alarm on a 1 Mpx
#: panel, a few times more with the scatter of the local median itself) ...
NOISY_FALSE_ALARM = 1e-8
#: ... and its standard deviation that of its neighbourhood by at least this factor (with many flats
#: the chi-square bound alone would flag pixels only marginally noisier).
NOISY_MIN_FACTOR = 2.0
#: The fewest flat frames whose temporal spread says which pixels are noisy.
NOISY_MIN_FLATS = 3
#: The neighbourhood of the local medians, px (blocks of this size; :func:`_local_median`).
DEFECT_BLOCK = 16
#: More than this fraction of the panel defective is refused: a defect is interpolated from good
#: neighbours, which such a panel does not have (and a map that large is a wrong map or field).
DEFECT_MAX_FRACTION = 0.5
#: The causes of a defect, in the order the counts are given (``file``: ``--defect-map``).
DEFECT_CAUSES = ("dead", "bright", "hot", "noisy", "file")


def _local_median(a: np.ndarray, block: int = DEFECT_BLOCK, valid: np.ndarray | None = None) -> np.ndarray:
    """The median of each ``block`` x ``block`` tile of ``a`` (edge tiles padded by repeating the edge),
    spread back over the tile: a local median that follows a panel's slow variations at a fraction of a
    median filter's cost. ``valid``: pixels the median is taken over (NaN where a tile has none)."""
    n_v, n_u = a.shape
    b_v, b_u = min(block, n_v), min(block, n_u)
    pv, pu = (-n_v) % b_v, (-n_u) % b_u
    x = np.pad(np.asarray(a, float), ((0, pv), (0, pu)), mode="edge")
    if valid is not None:
        x = np.where(np.pad(valid, ((0, pv), (0, pu)), mode="edge"), x, np.nan)
    t = x.reshape(x.shape[0] // b_v, b_v, x.shape[1] // b_u, b_u).transpose(0, 2, 1, 3).reshape(
        x.shape[0] // b_v, x.shape[1] // b_u, -1)
    with np.errstate(all="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN tiles
            med = np.nanmedian(t, axis=-1) if valid is not None else np.median(t, axis=-1)
    return np.repeat(np.repeat(med, b_v, 0), b_u, 1)[:n_v, :n_u]


def _robust_sigma(x: np.ndarray) -> float:
    """1.4826 x the median absolute deviation of ``x`` from its median (the Gaussian sigma)."""
    x = np.asarray(x, float).ravel()
    return float(1.4826 * np.median(np.abs(x - np.median(x)))) if x.size else 0.0


def defect_map(dark: np.ndarray | None, flat: np.ndarray | None, *, flat_var: np.ndarray | None = None,
               n_flats: int = 1, extra: np.ndarray | None = None,
               i0: float | None = None) -> tuple[np.ndarray, dict]:
    """The panel's defective pixels, from its dark and flat fields and a given map.

    The rules (thresholds: this module's constants): **dead** ``flat - dark <= 0``, or a gain below
    :data:`DEAD_GAIN_FRACTION` x its neighbourhood's median (or :data:`DEAD_GAIN_GLOBAL_FRACTION` x
    the panel's); **bright** a gain above :data:`BRIGHT_GAIN_FACTOR` x its neighbourhood's median;
    **hot** a dark above its neighbourhood's median by :data:`HOT_SIGMA` robust sigmas (and at
    least :data:`HOT_MIN_GAIN_FRACTION` x the median gain); **noisy** (``n_flats`` >=
    :data:`NOISY_MIN_FLATS`) a temporal variance of the flats above its neighbourhood's by the
    chi-square bound of :data:`NOISY_FALSE_ALARM` and a standard deviation at least
    :data:`NOISY_MIN_FACTOR` x theirs; **file** nonzero in ``extra``. Neighbourhoods are the
    :data:`DEFECT_BLOCK` px tiles of :func:`_local_median`, their medians over the pixels not dead.

    Parameters
    ----------
    dark : ndarray (rows, cols) or None
        The mean dark frame, counts.
    flat : ndarray (rows, cols) or None
        The mean flat frame, counts (its gain is ``flat - dark``).
    flat_var : ndarray (rows, cols), optional
        The flats' temporal variance per pixel (each frame scaled to the frames' common median
        first, so that the tube's output changing between frames is no pixel noise), counts^2.
    n_flats : int
        How many flat frames ``flat_var`` is over.
    extra : ndarray (rows, cols) of bool, optional
        A given map (``--defect-map``), True = defective.
    i0 : float, optional
        The bare-beam counts: the scale of :data:`HOT_MIN_GAIN_FRACTION` without a flat field.

    Returns
    -------
    mask : ndarray (rows, cols) of bool
        True where the pixel is defective (any cause).
    counts : dict
        ``total`` and the pixels of each cause in :data:`DEFECT_CAUSES` (a pixel may have several).

    Raises
    ------
    ImportFormatError
        A flat field nowhere brighter than the dark.
    """
    shape = next(a.shape for a in (flat, dark, extra) if a is not None) if any(
        a is not None for a in (flat, dark, extra)) else (0, 0)
    causes = {c: np.zeros(shape, bool) for c in DEFECT_CAUSES}
    med_gain = None
    if flat is not None:
        gain = flat - dark if dark is not None else np.asarray(flat, float)
        nonpos = ~(gain > 0)
        if nonpos.all():
            raise ImportFormatError("flat field is not brighter than the dark field anywhere")
        med_gain = float(np.median(gain[~nonpos]))
        local = _local_median(gain, valid=~nonpos)
        local = np.where(np.isfinite(local), local, med_gain)
        causes["dead"] = nonpos | (gain < DEAD_GAIN_FRACTION * local) | (gain < DEAD_GAIN_GLOBAL_FRACTION * med_gain)
        causes["bright"] = ~nonpos & (gain > BRIGHT_GAIN_FACTOR * local)
        if flat_var is not None and n_flats >= NOISY_MIN_FLATS:
            from scipy.stats import chi2

            ok = ~causes["dead"]
            # quantum noise: a pixel's variance grows with its gain, so variance per gain is compared
            rel = np.asarray(flat_var, float) / np.where(ok, gain, 1.0)
            lv = _local_median(rel, valid=ok)
            lv = np.where(np.isfinite(lv), lv, float(np.median(rel[ok])) if ok.any() else 0.0)
            lv = lv / (chi2.median(n_flats - 1) / (n_flats - 1))  # a sample variance's median -> its mean
            ratio = chi2.isf(NOISY_FALSE_ALARM, n_flats - 1) / (n_flats - 1)
            bound = np.maximum(ratio, NOISY_MIN_FACTOR ** 2) * lv
            causes["noisy"] = ok & (rel > bound) & (lv > 0)
    if dark is not None:
        local_d = _local_median(dark)
        resid = dark - local_d
        sig = _robust_sigma(resid)
        scale = med_gain if med_gain is not None else i0
        floor = HOT_MIN_GAIN_FRACTION * scale if scale is not None else 0.0
        causes["hot"] = resid > max(HOT_SIGMA * sig, floor, 1e-12 * max(1.0, float(np.abs(local_d).max())))
    if extra is not None:
        causes["file"] = np.asarray(extra, bool)
    mask = np.zeros(shape, bool)
    for c in DEFECT_CAUSES:
        mask |= causes[c]
    counts = {"total": int(mask.sum()), **{c: int(causes[c].sum()) for c in DEFECT_CAUSES}}
    return mask, counts


def read_defect_file(path: str | Path, shape: tuple[int, int]) -> np.ndarray:
    """A defect map given as a file (``--defect-map``): a TIFF (one page) or a ``.npy`` array, nonzero =
    defective, in the orientation of the frames as read (before ``--flip-rows`` / ``--flip-cols``).

    Parameters
    ----------
    path : str or Path
        The file.
    shape : (int, int)
        The frames' (rows, cols): the map must have it.

    Returns
    -------
    ndarray (rows, cols) of bool
        True = defective.

    Raises
    ------
    ImportFormatError
        A file that cannot be read, a map of another size, or one with NaN.
    """
    p = Path(path)
    try:
        if p.suffix.lower() == ".npy":
            a = np.load(p, allow_pickle=False)
        else:
            import tifffile

            a = tifffile.imread(p)
    except (OSError, ValueError) as e:
        raise ImportFormatError(f"--defect-map {p}: cannot read it ({one_line(e)})") from None
    except Exception as e:  # tifffile raises many kinds on damaged files
        raise ImportFormatError(f"--defect-map {p}: cannot read it as a TIFF or .npy mask ({one_line(e)})") from None
    a = np.asarray(a)
    if a.ndim == 3 and a.shape[0] == 1:
        a = a[0]
    if a.shape != tuple(shape):
        raise ImportFormatError(f"--defect-map {p} is {' x '.join(map(str, a.shape))}, the frames are {shape[0]} x "
                                f"{shape[1]} (rows x cols, as read, before any flip)")
    if a.dtype.kind not in "biuf":
        raise ImportFormatError(f"--defect-map {p} holds {a.dtype} values, not a mask of numbers")
    if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
        raise ImportFormatError(f"--defect-map {p} holds NaN or infinity")
    return a != 0


class DefectFill:
    """Replaces a frame's defective pixels by a linear interpolation from the nearest good pixels of
    their row (left and right) and column (above and below), the two directions weighted by
    1 / their gap (a dead column is filled along its rows, a dead row along its columns); a pixel
    whose row and column hold no good pixel (where a dead row crosses a dead column) then takes the
    mean of its four neighbours once they are filled (the nearest good pixel's value first)."""

    def __init__(self, mask: np.ndarray):
        self.mask = np.asarray(mask, bool)
        n_v, n_u = self.mask.shape
        good = ~self.mask
        if not good.any():
            raise ImportFormatError("every pixel is defective: nothing to interpolate from")
        self.where = np.flatnonzero(self.mask)
        r, c = np.divmod(self.where, n_u)
        idx_u = np.broadcast_to(np.arange(n_u), (n_v, n_u))
        idx_v = np.broadcast_to(np.arange(n_v)[:, None], (n_v, n_u))
        left = np.maximum.accumulate(np.where(good, idx_u, -1), axis=1)[r, c]
        right = (n_u - 1 - np.maximum.accumulate(np.where(good, n_u - 1 - idx_u, -1)[:, ::-1], axis=1)[:, ::-1])[r, c]
        up = np.maximum.accumulate(np.where(good, idx_v, -1), axis=0)[r, c]
        down = (n_v - 1 - np.maximum.accumulate(np.where(good, n_v - 1 - idx_v, -1)[::-1], axis=0)[::-1])[r, c]
        right = np.where(right >= n_u, -1, right)
        down = np.where(down >= n_v, -1, down)
        n = len(self.where)
        idx = np.zeros((n, 4), np.int64)
        w = np.zeros((n, 4))

        def direction(lo, hi, pos, flat_of, k):
            both, only_lo, only_hi = (lo >= 0) & (hi >= 0), (lo >= 0) & (hi < 0), (lo < 0) & (hi >= 0)
            gap = np.where(both, hi - lo, np.where(only_lo, 2 * (pos - lo), np.where(only_hi, 2 * (hi - pos), 0)))
            wd = np.where(gap > 0, 1.0 / np.maximum(gap, 1), 0.0)
            t = np.where(both, (pos - lo) / np.maximum(hi - lo, 1), np.where(only_hi, 1.0, 0.0))
            idx[:, k] = flat_of(np.where(lo >= 0, lo, np.maximum(hi, 0)))
            idx[:, k + 1] = flat_of(np.where(hi >= 0, hi, np.maximum(lo, 0)))
            w[:, k] = wd * (1 - t)
            w[:, k + 1] = wd * t
            return wd

        wr = direction(left, right, c, lambda u: r * n_u + u, 0)
        wc = direction(up, down, r, lambda v: v * n_u + c, 2)
        tot = wr + wc
        lone = tot == 0
        if lone.any():  # neither row nor column has a good pixel: the nearest good pixel
            from scipy.ndimage import distance_transform_edt

            _, (iv, iu) = distance_transform_edt(self.mask, return_indices=True)
            idx[lone, 0] = iv.ravel()[self.where[lone]] * n_u + iu.ravel()[self.where[lone]]
            w[lone, 0] = 1.0
            tot = np.where(lone, 1.0, tot)
        self.idx, self.w = idx, w / tot[:, None]
        self.lone = self.where[lone]
        lr, lc = np.divmod(self.lone, n_u)
        nb = np.stack([np.clip(lr - 1, 0, n_v - 1) * n_u + lc, np.clip(lr + 1, 0, n_v - 1) * n_u + lc,
                       lr * n_u + np.clip(lc - 1, 0, n_u - 1), lr * n_u + np.clip(lc + 1, 0, n_u - 1)], axis=1)
        self.lone_nb = nb

    def apply(self, a: np.ndarray) -> np.ndarray:
        """``a`` (rows, cols) with its defective pixels interpolated (in place when it is a float array).

        Parameters
        ----------
        a : ndarray (rows, cols)
            A frame.

        Returns
        -------
        ndarray (rows, cols)
            The frame filled.
        """
        if not len(self.where):
            return a
        a = np.asarray(a, float) if a.dtype.kind != "f" else a
        flat = a.reshape(-1)
        flat[self.where] = np.sum(flat[self.idx] * self.w, axis=1)
        if len(self.lone):
            flat[self.lone] = np.mean(flat[self.lone_nb], axis=1)
        return a


#: The most lag coefficients ``--lag`` takes (frames of memory).
LAG_MAX_TERMS = 64


def check_lag(coefficients: Sequence[float]) -> tuple[float, ...]:
    """The lag coefficients ``a1, a2, ...`` (``--lag``), checked: each finite and >= 0, their sum < 1,
    at most :data:`LAG_MAX_TERMS`, and a model whose inverse is stable (the recursion of
    :class:`LagCorrection` would otherwise amplify each frame's noise without bound: e.g. one
    coefficient of 0.5 or more keeps more of the last frame than the new frame gives).

    Parameters
    ----------
    coefficients : sequence of float
        ``a_k``: the fraction of frame ``n - k``'s signal read out in frame ``n``.

    Returns
    -------
    tuple of float
        The coefficients.

    Raises
    ------
    ImportFormatError
        Any of the above violated.
    """
    a = np.asarray([float(x) for x in coefficients], float)
    if a.size == 0 or a.size > LAG_MAX_TERMS:
        raise ImportFormatError(f"--lag takes 1 to {LAG_MAX_TERMS} coefficients a1,a2,..., got {a.size}")
    if not np.all(np.isfinite(a)) or np.any(a < 0):
        raise ImportFormatError(f"--lag coefficients must be finite and >= 0, got {','.join(f'{x:g}' for x in a)}")
    if a.sum() >= 1:
        raise ImportFormatError(f"--lag coefficients must sum to less than 1 (the fraction of a frame's signal read "
                                f"out later), got {a.sum():g}")
    a0 = 1.0 - a.sum()
    roots = np.roots(np.concatenate([[a0], a])) if a.any() else np.zeros(0)
    if roots.size and np.max(np.abs(roots)) >= 1 - 1e-9:
        raise ImportFormatError(f"--lag {','.join(f'{x:g}' for x in a)}: the correction would be unstable (the "
                                f"recursion's pole at |z| = {np.max(np.abs(roots)):.3g} >= 1: the lagged signal exceeds "
                                "the new one); panels' first-frame lag is a few per cent")
    return tuple(float(x) for x in a)


class LagCorrection:
    """The inverse of the panel's lag, frame by frame in acquisition order.

    The model (a linear time-invariant lag, the discrete impulse response of Hsieh et al. 2000 and
    Starman et al. 2011 given sample by sample): the signal read in frame ``n`` is
    ``y_n = (1 - sum_k a_k) x_n + sum_k a_k x_(n-k)``, ``x`` the signal the beam gave (dark
    subtracted), ``x_(n<0) = 0`` (no beam before the first frame). Its inverse is the recursion
    ``x_n = (y_n - sum_k a_k x_(n-k)) / (1 - sum_k a_k)`` over the frames already corrected.
    """

    def __init__(self, coefficients: Sequence[float]):
        self.a = check_lag(coefficients)
        self.a0 = 1.0 - sum(self.a)
        from collections import deque

        self.history: "deque[np.ndarray]" = deque(maxlen=len(self.a))  # x_(n-1), x_(n-2), ...

    def apply(self, y: np.ndarray) -> np.ndarray:
        """The next frame's signal with the lag of the earlier frames removed.

        Parameters
        ----------
        y : ndarray (rows, cols)
            The frame as read (dark subtracted), counts.

        Returns
        -------
        ndarray (rows, cols)
            ``x_n``, float64.
        """
        acc = np.array(y, dtype=float, copy=True)
        for ak, prev in zip(self.a, self.history):
            if ak:
                acc -= ak * prev
        x = acc / self.a0
        self.history.appendleft(x)
        return x


def add_lag(frames: np.ndarray, coefficients: Sequence[float]) -> np.ndarray:
    """The forward lag model of :class:`LagCorrection` applied to a sequence (for tests and simulations).

    Parameters
    ----------
    frames : ndarray (n, rows, cols)
        The signals ``x_n`` in acquisition order.
    coefficients : sequence of float
        ``a1, a2, ...``.

    Returns
    -------
    ndarray (n, rows, cols)
        ``y_n = (1 - sum a) x_n + sum_k a_k x_(n-k)``, float64.
    """
    a = check_lag(coefficients)
    x = np.asarray(frames, float)
    y = (1.0 - sum(a)) * x
    for k, ak in enumerate(a, 1):
        if ak and k < len(x):
            y[k:] += ak * x[:-k]
    return y


def _flat_stats(stack: FrameStack) -> tuple[np.ndarray, np.ndarray | None]:
    """The flat frames' mean (as :meth:`FrameStack.mean`) and, with at least :data:`NOISY_MIN_FLATS`
    frames, their temporal variance per pixel with each frame scaled to the frames' mean median first,
    in one pass over the frames: frame k scaled is ``ref * (a_k / med_k)``, so the variance is ``ref^2``
    times that of ``a_k / med_k`` (Welford); a frame whose median is not positive is kept unscaled, its
    ``a_k / ref`` taken once ``ref`` is known."""
    acc = np.zeros(stack.shape)
    want_var = len(stack) >= NOISY_MIN_FLATS
    n, mean_y, m2 = 0, None, None
    meds, unscaled = [], []

    def add(y):
        nonlocal n, mean_y, m2
        n += 1
        if mean_y is None:
            mean_y, m2 = y.copy(), np.zeros_like(y)
        else:
            d = y - mean_y
            mean_y += d / n
            m2 += d * (y - mean_y)

    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        for a in stack.frames():
            acc += a
            if want_var:
                med = float(np.median(a))
                meds.append(med)
                if med > 0:
                    add(a / med)
                else:
                    unscaled.append(a)
        mean = acc / len(stack)
        if not want_var:
            return mean, None
        ref = float(np.mean(meds))
        for a in unscaled:
            add(a / ref)
        return mean, ref * ref * m2 / (n - 1)


# --------------------------------------------------------------------------------------------
# Intensity corrections
# --------------------------------------------------------------------------------------------

@dataclass
class Correction:
    """Dark / flat correction, lag correction, defect interpolation and orientation applied to every
    frame (in acquisition order: the lag correction keeps the frames before)."""

    kind: str  # "intensity" or "line_integral"
    i0: float | None
    dark: np.ndarray | None = None
    gain: np.ndarray | None = None  # flat - dark, bad pixels set to 1
    bad: np.ndarray | None = None  # pixels whose flat - dark <= 0
    flip_rows: bool = False
    flip_cols: bool = False
    clipped: int = 0
    defects: np.ndarray | None = None  # (rows, cols) bool, frames as read; None: no map was made
    defect_counts: dict = field(default_factory=dict)
    fill: "DefectFill | None" = None
    lag: "LagCorrection | None" = None

    @property
    def stored_defects(self) -> np.ndarray | None:
        """The defect map in the orientation of the stored projections (flipped as they are), or None."""
        m = self.defects
        if m is None:
            return None
        if self.flip_rows:
            m = m[::-1, :]
        if self.flip_cols:
            m = m[:, ::-1]
        return np.ascontiguousarray(m)

    def apply(self, a: np.ndarray) -> np.ndarray:
        """One frame corrected: for intensities dark subtracted, the lag of the frames before removed
        (:class:`LagCorrection`), ``* i0 / (flat - dark)``; then the defective pixels interpolated
        (:class:`DefectFill`), negative intensities set to 0 and counted in ``clipped``, and the frame
        flipped as asked.

        Parameters
        ----------
        a : ndarray, (rows, cols)
            A raw frame, counts (or line integrals, which are only filled and flipped).

        Returns
        -------
        ndarray, (rows, cols)
            The corrected frame, float32, C-contiguous.
        """
        if self.kind == "intensity":
            if self.dark is not None:
                a = a - self.dark
            if self.lag is not None:
                a = self.lag.apply(a)
            if self.gain is not None:
                a = a / self.gain * self.i0
            if self.fill is not None:
                a = self.fill.apply(np.array(a, dtype=float, copy=True))
            neg = a < 0
            if neg.any():
                self.clipped += int(neg.sum())
                a = np.where(neg, 0.0, a)
        elif self.fill is not None:
            a = self.fill.apply(np.array(a, dtype=float, copy=True))
        if self.flip_rows:
            a = a[::-1, :]
        if self.flip_cols:
            a = a[:, ::-1]
        return np.ascontiguousarray(a, dtype=np.float32)


def make_correction(kind: str, shape: tuple[int, int], *, i0: float | None, dark: FrameStack | None,
                    flat: FrameStack | None, flip_rows: bool, flip_cols: bool,
                    defect_file: str | Path | None = None, lag: Sequence[float] | None = None
                    ) -> tuple[Correction, dict]:
    """The dark/flat correction of the projections (module docstring: ``I0 = median(flat - dark)``
    unless ``i0`` is given), their defect map (:func:`defect_map`) and lag correction.

    Parameters
    ----------
    kind : str
        ``"intensity"`` or ``"line_integral"`` (no dark or flat field, no lag then).
    shape : (int, int)
        The projections' (rows, cols); the fields must match it.
    i0 : float or None
        Bare-beam counts per pixel; None: from the flat field.
    dark, flat : FrameStack or None
        The dark and flat fields (their mean frames are used; the flats' temporal spread too).
    flip_rows, flip_cols : bool
        Reverse the rows (columns) of every frame after the correction.
    defect_file : str or Path, optional
        A defect map (``--defect-map``, :func:`read_defect_file`), OR-ed with the measured one.
    lag : sequence of float, optional
        The lag coefficients ``a1, a2, ...`` (``--lag``, :class:`LagCorrection`).

    Returns
    -------
    correction : Correction
        What :meth:`Correction.apply` does to each frame.
    notes : dict
        What was measured: the flat field's median and saturated fraction, bad pixels (flat <=
        dark), the dark field's mean (counts), ``defects`` (the counts of :func:`defect_map`) and
        ``lag`` (the coefficients).

    Raises
    ------
    ImportFormatError
        An unknown kind, fields or lag given for line integrals, fields or a defect map of another
        shape, a field with NaN or infinity, a flat field nowhere brighter than the dark, more than
        :data:`DEFECT_MAX_FRACTION` of the pixels defective, lag coefficients refused by
        :func:`check_lag`, intensities without ``i0`` or a flat field, or ``i0`` outside (0,
        :data:`cbctcal.validate.I0_MAX`] (what a scan file may hold).
    """
    from .validate import I0_MAX, ValidationError, check_number

    notes: dict = {}
    if kind not in ("intensity", "line_integral"):
        raise ImportFormatError(f"unknown projection kind {kind!r}")
    extra = read_defect_file(defect_file, shape) if defect_file is not None else None
    if kind == "line_integral":
        if dark is not None or flat is not None:
            raise ImportFormatError("dark and flat fields apply to intensities, not to line integrals (--kind line-integral)")
        if lag:
            raise ImportFormatError("--lag corrects detector counts (the charge a pixel keeps), not line integrals "
                                    "(--kind line-integral)")
        corr = Correction(kind, None, flip_rows=flip_rows, flip_cols=flip_cols)
        if extra is not None:
            _set_defects(corr, *defect_map(None, None, extra=extra), notes)
        return corr, notes
    lag_corr = LagCorrection(lag) if lag else None
    for name, st in (("dark", dark), ("flat", flat)):
        if st is not None and st.shape != shape:
            raise ImportFormatError(f"{name} field is {st.shape[0]} x {st.shape[1]}, projections are "
                                    f"{shape[0]} x {shape[1]} (rows x cols)")
    d = dark.mean() if dark is not None else None
    if d is not None and not np.all(np.isfinite(d)):
        raise ImportFormatError(f"dark field holds NaN or infinity ({int(np.sum(~np.isfinite(d)))} pixels)")
    gain = bad = None
    f = f_var = None
    if flat is not None:
        f, f_var = _flat_stats(flat)
        if not np.all(np.isfinite(f)):
            raise ImportFormatError(f"flat field holds NaN or infinity ({int(np.sum(~np.isfinite(f)))} pixels)")
        if flat.saturation is not None:
            notes["flat_saturated_fraction"] = float(np.mean(f >= flat.saturation))
        gain = f - d if d is not None else f
        bad = ~(gain > 0)
        if bad.all():
            raise ImportFormatError("flat field is not brighter than the dark field anywhere")
        med = float(np.median(gain[~bad]))
        notes["flat_median_counts"] = med
        notes["bad_pixels"] = int(bad.sum())
        gain = np.where(bad, 1.0, gain)
        if i0 is None:
            i0 = med
    if i0 is None:
        raise ImportFormatError("intensity projections need the bare-beam counts: give --i0 or a --flat field")
    try:
        i0 = check_number(float(i0), "--i0" if flat is None else "I0 (the flat field's median counts, or --i0)", 0,
                          I0_MAX, lo_open=True)
    except ValidationError as e:
        raise ImportFormatError(str(e)) from None
    if d is not None:
        notes["dark_mean_counts"] = float(d.mean())
    corr = Correction(kind, float(i0), d, gain, bad, flip_rows, flip_cols, lag=lag_corr)
    if lag_corr is not None:
        notes["lag"] = {"coefficients": list(lag_corr.a), "model": "y_n = (1 - sum a_k) x_n + sum_k a_k x_(n-k), "
                        "x_(n<0) = 0, inverted recursively in acquisition order"}
    if d is not None or f is not None or extra is not None:
        _set_defects(corr, *defect_map(d, f, flat_var=f_var, n_flats=len(flat) if flat is not None else 0,
                                       extra=extra, i0=float(i0)), notes)
    return corr, notes


def _set_defects(corr: Correction, mask: np.ndarray, counts: dict, notes: dict) -> None:
    """Give ``corr`` the defect map and its interpolation; refuses a map of (nearly) every pixel."""
    n = mask.size
    if counts["total"] == n:
        raise ImportFormatError(f"every one of the {n} pixels is defective ({_cause_text(counts)}): nothing to "
                                "interpolate from; is the dark, the flat or the --defect-map right?")
    if counts["total"] > DEFECT_MAX_FRACTION * n:
        raise ImportFormatError(f"{counts['total']} of the {n} pixels ({100 * counts['total'] / n:.3g} %) are defective "
                                f"({_cause_text(counts)}), more than {100 * DEFECT_MAX_FRACTION:g} %: too few good pixels "
                                "to interpolate from; is the dark, the flat or the --defect-map right?")
    corr.defects = mask
    corr.defect_counts = counts
    corr.fill = DefectFill(mask) if counts["total"] else None
    notes["defects"] = counts


def _cause_text(counts: dict) -> str:
    """``12 dead, 3 hot`` from :func:`defect_map`'s counts (causes with none left out)."""
    parts = [f"{counts[c]} {'from the --defect-map' if c == 'file' else c}" for c in DEFECT_CAUSES if counts.get(c)]
    return ", ".join(parts) or "none"


# --------------------------------------------------------------------------------------------
# Nominal geometry
# --------------------------------------------------------------------------------------------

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


def _xml_root(path: str | Path, what: str) -> ET.Element:
    """The root element of an XML file (``what``: the file's kind, for messages), read or refused in
    one line; size, depth and element count bounded (:func:`cbctcal.validate.load_xml`)."""
    from .validate import load_xml

    return load_xml(path, what, error=ImportFormatError)


def _xml_float(el: ET.Element, where: str) -> float:
    try:
        v = float((el.text or "").strip())
    except ValueError:
        raise ImportFormatError(f"{where}: <{el.tag}> holds {el.text!r}, not a number") from None
    if not np.isfinite(v):
        raise ImportFormatError(f"{where}: <{el.tag}> is not finite")
    return v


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
    root = _xml_root(p, "RTK geometry")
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
            state[RTK_XML_PARAMS[tag]] = _xml_float(el, where)
        elif tag == "radiuscylindricaldetector":
            if _xml_float(el, where) != 0.0:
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
    from .validate import check_orbit_values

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


# --------------------------------------------------------------------------------------------
# The import
# --------------------------------------------------------------------------------------------

@dataclass
class GeometrySpec:
    """Where the nominal geometry comes from: flags (circular orbit), an RTK XML file, or the
    machine's own metadata (``vendor``: one of :data:`cbctcal.vendor.geometry.VENDORS`, with its
    XML file; flags given then override single values: SID, SDD, panel offsets, angles, pitch)."""

    pitch_u: float | None
    pitch_v: float | None
    origin: tuple[float, float] | None = None  # RTK projection-image origin (mm); None: centred
    rtk_xml: str | None = None
    sid: float | None = None
    sdd: float | None = None
    start_deg: float = 0.0
    step_deg: float | None = None
    angles_file: str | None = None
    direction: int = 1
    detector_offset: tuple[float, float] = (0.0, 0.0)
    vendor: str | None = None
    vendor_xml: str | None = None
    override_offset: bool = False  # vendor geometry: detector_offset replaces the per-frame offsets
    dicom_increments: str = "relative"  # DICOM positioner angle increments: cbctcal.vendor.dicom.INCREMENTS

    def build(self, n_views: int, rows: int, cols: int, stack: "FrameStack | None" = None) -> tuple[Orbit, dict]:
        """The nominal orbit of ``n_views`` frames of ``rows x cols`` px, from what this spec names
        (a DICOM positioner is read when no other geometry is given: docs/INTEROP.md).

        Parameters
        ----------
        n_views : int
            The number of projections.
        rows, cols : int
            The frame size, px.
        stack : FrameStack, optional
            The frames: their headers give pitch, angles and vendor metadata.

        Returns
        -------
        orbit : Orbit
            The nominal orbit.
        notes : dict
            ``source`` (e.g. ``"flags"``, ``"rtk-xml:G.xml"``, ``"varian-obi:Scan.xml"``) and what
            the reader noted.

        Raises
        ------
        ImportFormatError
            No pitch, no SID/SDD, an orbit whose number of views differs from the frames', what
            the geometry's reader refuses, or a geometry beyond what a cbctcal file holds (the
            readers' limits, :func:`cbctcal.validate.check_orbit_values` and
            :func:`~cbctcal.validate.check_detector_values`: later commands would refuse the scan).
        """
        from .validate import check_detector_values, check_orbit_values

        orbit, notes = self._build(n_views, rows, cols, stack)
        src = notes["source"]
        where = (f"{self.vendor} geometry ({self.vendor_xml})" if self.vendor is not None else
                 f"RTK geometry {self.rtk_xml}" if self.rtk_xml is not None else f"the nominal geometry ({src})")
        names = [s.path.name for s, _ in stack.index] if stack is not None and len(stack) == len(orbit) else None
        det = orbit.detector
        headers = self.pitch_u is None and notes.get("pitch_from") != "rtk-his-convention"
        check_detector_values(det.n_u, det.n_v, det.pitch_u, det.pitch_v, det.origin_u, det.origin_v,
                              where + (" (the pitch of the frames' headers; --pitch overrides it)" if headers else ""),
                              error=ImportFormatError)
        check_orbit_values(orbit.rtk_degrees(), where, sdd_beyond_sid=True, error=ImportFormatError,
                           view=(lambda k: f"frame {k} ({names[k]})") if names else None)
        return orbit, notes

    def _build(self, n_views: int, rows: int, cols: int, stack: "FrameStack | None") -> tuple[Orbit, dict]:
        if self.vendor is not None:
            return self._build_vendor(n_views, rows, cols, stack)
        if (self.rtk_xml is None and self.step_deg is None and self.start_deg == 0.0 and stack is not None
                and all(s.fmt == "dicom" for s in stack.sources)):
            import dataclasses

            from .vendor import dicom

            if dicom.has_positioner(stack.sources[0].path):  # the frames' own positioner (docs/INTEROP.md)
                return dataclasses.replace(self, vendor="dicom", vendor_xml=str(stack.sources[0].path))._build_vendor(
                    n_views, rows, cols, stack)
        pu, pv = self.pitch_u, self.pitch_v
        if pu is None:
            pitches = {tuple(s.pitch) if s.pitch else None for s in stack.sources} if stack is not None else {None}
            if len(pitches) != 1 or None in pitches or not min(next(iter(pitches))) > 0:
                raise ImportFormatError("give the pixel pitch: --pitch MM (with --sid and --sdd, or --rtk-geometry); "
                                        "or the vendor's geometry file: --varian-xml, --scan-xml or --elekta-frames")
            pu, pv = next(iter(pitches))  # the headers' (Varian, DICOM), all alike
        o = self.origin or (None, None)
        try:
            det = Detector(cols, rows, pu, pv, o[0], o[1])
        except GeometryError as e:
            raise ImportFormatError(str(e)) from None
        if self.rtk_xml is not None:
            orbit, notes = orbit_from_rtk_xml(self.rtk_xml, det)
            if len(orbit) != n_views:
                raise ImportFormatError(f"RTK geometry {self.rtk_xml} has {len(orbit)} projections, "
                                        f"the input has {n_views} frames")
            return orbit, {"source": f"rtk-xml:{self.rtk_xml}", **notes}
        if self.sid is None or self.sdd is None:
            raise ImportFormatError("give the nominal geometry: --sid and --sdd (or --rtk-geometry G.xml)")
        angles = read_angles_file(self.angles_file) if self.angles_file else None
        orbit = orbit_from_flags(n_views, det, sid=self.sid, sdd=self.sdd, start_deg=self.start_deg,
                                 step_deg=self.step_deg, angles_deg=angles, direction=self.direction,
                                 detector_offset=self.detector_offset)
        src = "flags" + (f" + angles file {self.angles_file}" if self.angles_file else "")
        return orbit, {"source": src}

    def _build_vendor(self, n_views: int, rows: int, cols: int, stack: "FrameStack | None") -> tuple[Orbit, dict]:
        from .vendor import geometry as vg

        if self.vendor not in vg.VENDORS:
            raise ImportFormatError(f"unknown vendor geometry {self.vendor!r}; choose from {', '.join(vg.VENDORS)}")
        if stack is None:
            raise ImportFormatError("vendor geometry needs the frames it describes")
        fmts = {s.fmt for s in stack.sources}
        want = {"varian-obi": {"hnd", "hnc"}, "varian-probeam": {"xim"}, "elekta-xvi": {"his"},
                "dicom": {"dicom"}}[self.vendor]
        if not fmts <= want:
            raise ImportFormatError(f"{self.vendor} geometry describes {' or '.join(sorted(want)).upper()} frames, "
                                    f"the input is {', '.join(sorted(fmts)).upper()}")
        files = [str(p) for s in stack.sources for p in [s.path] * s.n_frames]
        if self.vendor == "varian-obi":
            table, notes = vg.obi_geometry(self.vendor_xml, [s.angle_deg for s in stack.sources])
        elif self.vendor == "varian-probeam":
            table, notes = vg.probeam_geometry(self.vendor_xml, [s.meta.get("properties", {}) for s in stack.sources],
                                               files, n_files=len(stack.sources) + len(stack.skipped))
        elif self.vendor == "dicom":
            from .vendor import dicom

            table, notes = dicom.positioner_geometry([s.path for s in stack.sources],
                                                     [s.n_frames for s in stack.sources], files, self.dicom_increments)
        else:
            table, notes = vg.elekta_geometry(self.vendor_xml)
            if len(table["gantry"]) != n_views:
                raise ImportFormatError(f"Elekta _Frames.xml {self.vendor_xml} has {len(table['gantry'])} frames, the "
                                        f"input has {n_views} projections")
        if self.vendor != "dicom":  # (DICOM's positioner carries no correction of the panel)
            notes["vendor_offsets_mm"] = {"u": table["proj_offset_x"].tolist(), "v": table["proj_offset_y"].tolist()}
        overridden = []
        for key, val in (("sid", self.sid), ("sdd", self.sdd)):
            if val is not None:
                table[key] = np.full(n_views, float(val))
                overridden.append(key)
        if self.override_offset:
            table["proj_offset_x"] = np.full(n_views, float(self.detector_offset[0]))
            table["proj_offset_y"] = np.full(n_views, float(self.detector_offset[1]))
            overridden.append("detector_offset")
        if self.angles_file:
            g = read_angles_file(self.angles_file)
            if g.size != n_views:
                raise ImportFormatError(f"the angles file gives {g.size} angles for {n_views} projections")
            table["gantry"] = g
            overridden.append("angles")
        what = f"{self.vendor} geometry ({self.vendor_xml})"
        for key, flag in (("sid", "--sid"), ("sdd", "--sdd")):
            if not np.all(np.isfinite(table[key])):
                k = int(np.flatnonzero(~np.isfinite(table[key]))[0])
                raise ImportFormatError(f"{files[k]}: the {self.vendor} frame {k} gives no {key.upper()} (DICOM: "
                                        "DistanceSourceToPatient / DistanceSourceToDetector): give " + flag)
        from .validate import check_orbit_values

        check_orbit_values(table, what, view=lambda k: f"frame {k} ({Path(files[k]).name})", sdd_beyond_sid=True,
                           error=ImportFormatError)  # before the angle checks: an infinite angle is named here
        check_angles_advance(table["gantry"], what)
        vg.check_monotonic(table["gantry"], files, what)
        pu, pv = self.pitch_u, self.pitch_v
        if pu is None:
            if self.vendor == "elekta-xvi":
                pu, pv = vg.ELEKTA_PANEL_MM / cols, vg.ELEKTA_PANEL_MM / rows
            else:
                pitches = {tuple(s.pitch or (0.0, 0.0)) for s in stack.sources}
                if len(pitches) != 1:
                    raise ImportFormatError(f"the {', '.join(sorted(fmts)).upper()} headers disagree on the pixel pitch "
                                            f"({sorted(pitches)[:2]} mm): give --pitch")
                pu, pv = next(iter(pitches))
                if not (pu > 0 and pv > 0):
                    raise ImportFormatError(f"the {', '.join(sorted(fmts)).upper()} headers give no pixel pitch "
                                            f"({pu:g} x {pv:g} mm): give --pitch")
            notes["pitch_from"] = "rtk-his-convention" if self.vendor == "elekta-xvi" else "headers"
        else:
            pv = pu if pv is None else pv
            overridden.append("pitch")
        o = self.origin or (None, None)
        try:
            det = Detector(cols, rows, pu, pv, o[0], o[1])
            orbit = Orbit.from_rtk_degrees(table, det)
        except GeometryError as e:
            raise ImportFormatError(f"{what}: {e}") from None
        notes["overridden_by_flags"] = overridden
        return orbit, {"source": f"{self.vendor}:{self.vendor_xml}", **notes}


def _check_line_integrals(block: np.ndarray, start: int, stack: "FrameStack") -> None:
    """Refuse projections (``--kind line-integral``) whose median is no line integral: above
    :data:`cbctcal.validate.LINE_INTEGRAL_MAX` (detector counts, not -ln(I/I0)) or below
    :data:`~cbctcal.validate.LINE_INTEGRAL_MIN` (brighter than the bare beam: ln(I/I0), or
    I0 wrong)."""
    from .validate import I0_MAX, LINE_INTEGRAL_MAX, LINE_INTEGRAL_MIN

    med = np.median(block.reshape(len(block), -1), axis=1)
    for j in np.flatnonzero((med > LINE_INTEGRAL_MAX) | (med < LINE_INTEGRAL_MIN)):
        k = start + int(j)
        name = stack.index[k][0].path.name
        if med[j] > LINE_INTEGRAL_MAX:
            raise ImportFormatError(
                f"projection {k} ({name}): its median value {med[j]:.6g} is no line integral (-ln(I/I0) stays below "
                f"ln({I0_MAX:g}) = {LINE_INTEGRAL_MAX:.3g} for any beam cbctcal takes that left a count): these look "
                "like detector counts: import them with --kind intensity (and --i0 or --flat)")
        raise ImportFormatError(
            f"projection {k} ({name}): its median value {med[j]:.6g} is no line integral -ln(I/I0) (below "
            f"{LINE_INTEGRAL_MIN:g}: most of the panel brighter than e x the bare beam): is the sign or I0 wrong?")


def import_scan(inputs: Sequence[str | Path], output: str | Path, phantom, geometry: GeometrySpec, *,
                fmt: str = "auto", raw: RawSpec | None = None, kind: str = "intensity", i0: float | None = None,
                dark: Sequence[str | Path] | None = None, flat: Sequence[str | Path] | None = None,
                flip_rows: bool = False, flip_cols: bool = False, force: bool = False,
                command: str | None = None, chunk: int = 8,
                progress: Callable[..., None] | None = None, defect_file: str | Path | None = None,
                lag: Sequence[float] | None = None) -> dict:
    """Read projections (and dark/flat fields), build the nominal orbit, write a ``cbctcal-scan``.

    Frames are streamed: at most ``chunk`` projections are held at a time. ``progress(n, total=None)``
    is called with ``total`` (the number of projections) once the inputs are opened, then with the
    number written after each chunk. Returns a summary.

    Parameters
    ----------
    inputs : sequence of str or Path
        Projection files and folders (:func:`expand_inputs`).
    output : str or Path
        The scan file written (docs/FORMAT.md).
    phantom : Phantom
        The phantom scanned, with its pose.
    geometry : GeometrySpec
        Where the nominal geometry comes from.
    fmt : str
        One of :data:`FORMATS`.
    raw : RawSpec, optional
        How to read raw files.
    kind : str
        ``"intensity"`` (counts) or ``"line_integral"``.
    i0 : float, optional
        Bare-beam counts per pixel; default the flat field's median.
    dark, flat : sequence of str or Path, optional
        Dark and flat field files.
    flip_rows, flip_cols : bool
        Reverse every frame's rows (columns).
    force : bool
        Whether an existing output may be replaced.
    command : str, optional
        The provenance (root attribute ``command``).
    chunk : int
        Projections held at a time.
    progress : callable, optional
        ``progress(n, total=None)``, as above.
    defect_file : str or Path, optional
        A defect map (``--defect-map``: TIFF or ``.npy``, nonzero = defective, frames as read),
        OR-ed with the one measured from the dark and flat fields (:func:`defect_map`).
    lag : sequence of float, optional
        Lag coefficients ``a1, a2, ...`` (``--lag``): the lag of the frames before is removed from
        each frame, in the order the frames are given (:class:`LagCorrection`).

    Returns
    -------
    dict
        ``output``, ``views``, ``files``, ``format``, ``detector`` (cols, rows, pitch_mm,
        origin_mm), ``kind``, ``i0``, ``gantry_deg`` (first, last), ``geometry``, ``phantom``,
        ``value_range``, ``defect_pixels`` and ``defects`` (the counts per cause; only where a
        defect map was made), ``lag`` (only with ``lag``) and ``warnings`` (saturation, clipped or
        defective pixels, empty frames, ...).

    Raises
    ------
    ImportFormatError
        Inputs that cannot be read as claimed, a geometry that cannot be built, NaN or infinity
        in a corrected projection, intensities that are all zero, or line integrals whose median
        in a projection is no line integral (outside :data:`cbctcal.validate.LINE_INTEGRAL_MIN` ..
        :data:`~cbctcal.validate.LINE_INTEGRAL_MAX`: detector counts imported as line integrals).
    FormatError
        An output refused (:func:`cbctcal.io.check_output`).
    """
    from .io import check_output, write_scan
    from .validate import LINE_INTEGRAL_MAX, LINE_INTEGRAL_MIN

    check_output(output, force)
    stack = FrameStack(inputs, fmt, raw, "projection")
    rows, cols = stack.shape
    dark_st = FrameStack(dark, fmt, raw, "dark") if dark else None
    flat_st = FrameStack(flat, fmt, raw, "flat") if flat else None
    corr, notes = make_correction(kind, stack.shape, i0=i0, dark=dark_st, flat=flat_st,
                                  flip_rows=flip_rows, flip_cols=flip_cols, defect_file=defect_file, lag=lag)
    orbit, gnotes = geometry.build(len(stack), rows, cols, stack=stack)
    settings = {"input": stack.describe(), "kind": kind, "i0": corr.i0,
                "dark": dark_st.describe() if dark_st else None, "flat": flat_st.describe() if flat_st else None,
                "flip_rows": flip_rows, "flip_cols": flip_cols, "geometry": gnotes, "corrections": notes,
                "files": [str(p) for p in stack.files][:10000]}
    if defect_file is not None:
        settings["defect_map_file"] = str(defect_file)
    lo, hi = np.inf, -np.inf
    above = outside = 0
    sat_value = stack.saturation
    saturated, zero_frames = 0, []
    if progress is not None:
        progress(0, total=len(stack))
    with write_scan(output, orbit, kind, corr.i0, force=force, command=command) as w:
        w.phantom(phantom)
        if corr.defects is not None:
            w.defects(corr.stored_defects, corr.defect_counts)
        frames = stack.frames()
        for s in range(0, len(stack), chunk):
            e = min(len(stack), s + chunk)
            rows_ = []
            with np.errstate(over="ignore", invalid="ignore", divide="ignore"):  # NaN / infinity: refused below
                for k in range(s, e):
                    a = next(frames)
                    if not np.any(a):
                        zero_frames.append(k)
                    if sat_value is not None:
                        saturated += int(np.count_nonzero(a >= sat_value))
                    rows_.append(corr.apply(a))
            block = np.stack(rows_)
            if not np.all(np.isfinite(block)):
                bad = s + int(np.argwhere(~np.isfinite(block))[0][0])
                raise ImportFormatError(f"projection {bad} ({stack.index[bad][0].path.name}) contains NaN or infinity")
            if kind == "line_integral":
                _check_line_integrals(block, s, stack)
                outside += int(np.count_nonzero((block < LINE_INTEGRAL_MIN) | (block > LINE_INTEGRAL_MAX)))
            w.write(s, block)
            lo, hi = min(lo, float(block.min())), max(hi, float(block.max()))
            if kind == "intensity":
                above += int((block > 1.5 * corr.i0).sum())
            if progress is not None:
                progress(e - s)
        if kind == "intensity" and len(zero_frames) == len(stack):  # (zero line integrals: an empty beam)
            raise ImportFormatError(f"every one of the {len(stack)} projections is all zero: nothing was recorded")
        settings["pixels_clipped_negative"] = corr.clipped
        settings["pixels_saturated"] = saturated
        settings["frames_all_zero"] = zero_frames
        w.import_settings(settings)
    warnings = list(gnotes.get("warnings", []))
    for st in (stack, dark_st, flat_st):
        if st is not None:
            warnings.extend(st.notes())
    if stack.skipped:
        warnings.append(f"{len(stack.skipped)} empty frames (0 x 0 XIM) skipped: {stack.skipped[0].name}"
                        + (", ..." if len(stack.skipped) > 1 else "") + "; RTK 2.7 cannot read such a file at all "
                        "(its XimImageIO refuses a 0 x 0 image, and its ProBeam geometry reader then fails on the whole "
                        "list): leave them out of the file list to read the scan with RTK")
    if outside > 0.001 * len(stack) * rows * cols:
        warnings.append(f"{outside} line-integral pixels ({100 * outside / (len(stack) * rows * cols):.2g} %) lie outside "
                        f"[{LINE_INTEGRAL_MIN:g}, {LINE_INTEGRAL_MAX:.3g}], values no -ln(I/I0) takes: dead or hot "
                        "pixels, or are these line integrals?")
    if kind == "intensity" and above > 0.01 * len(stack) * rows * cols:
        warnings.append(f"{above} pixels exceed 1.5 x I0 ({corr.i0:g}): is I0 (or the flat field) right?")
    if corr.clipped:
        warnings.append(f"{corr.clipped} pixels were negative after dark subtraction and were set to 0")
    if corr.defect_counts.get("total"):
        warnings.append(f"{corr.defect_counts['total']} pixels are defective ({_cause_text(corr.defect_counts)}): "
                        "interpolated from their neighbours in the stored projections and left out of the BB fits "
                        "(the scan's /defects)")
    if saturated > 0.001 * len(stack) * rows * cols:
        warnings.append(f"{saturated} projection pixels ({100 * saturated / (len(stack) * rows * cols):.2g} %) are at "
                        f"the {stack.sources[0].dtype} maximum {sat_value:g}: the panel saturated, those rays read as "
                        "less attenuation than they had")
    if zero_frames:
        shown = ", ".join(f"{k} ({stack.index[k][0].path.name})" for k in zero_frames[:5])
        what = "" if kind == "intensity" else " line integrals (nothing attenuates)"
        warnings.append(f"{len(zero_frames)} projections are all zero{what} (dropped frames?): {shown}"
                        + (", ..." if len(zero_frames) > 5 else ""))
    if notes.get("flat_saturated_fraction", 0) > 0.01:
        warnings.append(f"the flat field is saturated: {100 * notes['flat_saturated_fraction']:.2g} % of its pixels "
                        f"are at the {flat_st.sources[0].dtype} maximum {flat_st.saturation:g}, so I0 and the gain are "
                        "too low there: take a flat field below saturation")
    det = orbit.detector
    g = orbit.rtk_degrees()["gantry"]
    return {"output": str(output), "views": len(stack), "files": len(stack.files), "format": settings["input"]["format"],
            "detector": {"cols": det.n_u, "rows": det.n_v, "pitch_mm": [det.pitch_u, det.pitch_v],
                         "origin_mm": [det.origin_u, det.origin_v]},
            "kind": kind, "i0": corr.i0, "gantry_deg": [float(g[0]), float(g[-1])],
            "geometry": gnotes["source"], "phantom": phantom.name, "value_range": [lo, hi],
            **({"defect_pixels": corr.defect_counts["total"], "defects": corr.defect_counts}
               if corr.defects is not None else {}),
            **({"lag": list(corr.lag.a)} if corr.lag is not None else {}),
            "warnings": warnings}

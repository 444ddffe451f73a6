"""The projection files ``cbctcal import`` reads: each format's reader (:func:`open_source`), and the
frames of several files in order (:class:`FrameStack`).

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
* **HND / HNC / XIM** (Varian) and **DICOM**: decoded by :mod:`cbctcal.importers.varian` and
  :mod:`cbctcal.importers.dicom`, imported on first use (numba, pydicom).
"""

from __future__ import annotations

import functools
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator, Sequence

import numpy as np

from ..errors import one_line
from .common import ImportFormatError

TIFF_SUFFIXES = (".tif", ".tiff")
HIS_SUFFIXES = (".his",)
FORMATS = ("auto", "tiff", "raw", "his", "hnd", "hnc", "xim", "dicom")
DICOM_SUFFIXES = (".dcm", ".dicom")
VENDOR_FORMATS = ("hnd", "hnc", "xim")
#: Each format's file suffixes, in the order ``auto`` tries them (a raw file has none).
SUFFIXES = {"tiff": TIFF_SUFFIXES, "his": HIS_SUFFIXES, **{f: (f".{f}",) for f in VENDOR_FORMATS},
            "dicom": DICOM_SUFFIXES}
DTYPES = ("uint8", "uint16", "int16", "uint32", "int32", "float32", "float64")
#: A raw file's byte orders (:attr:`RawSpec.endian`).
ENDIANS = ("little", "big")

HIS_FILE_ID = 0x7000
HIS_HEADER_INFO_SIZE = 68
HIS_TYPE_UINT16 = 4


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
        if self.endian not in ENDIANS:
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
        A header :mod:`cbctcal.importers.varian` cannot read.
    """
    from . import varian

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
        A file :mod:`cbctcal.importers.dicom` cannot read as projections.
    """
    from . import dicom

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

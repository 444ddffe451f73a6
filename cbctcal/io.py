"""HDF5 files: the only module that knows the file layout (documented in ``docs/FORMAT.md``).

Every file carries, in its root attributes, ``schema`` (the kind of file, e.g. ``cbctcal-scan``),
``schema_version``, ``cbctcal_version``, ``command`` (the command line that made it), ``created``
(ISO 8601, UTC) and ``creator``. Every dataset has a ``units`` attribute. Readers check the schema
name and refuse newer versions with a clear message.

Writes go to a temporary file beside the target and are renamed into place only when complete,
so a crash never leaves a half-written file; an existing output is refused unless ``force``.
Every file a command writes, HDF5 or not, goes through :func:`atomic_outputs` after
:func:`check_outputs` (symbolic links, devices, outputs that are inputs: docs/FORMAT.md).
"""

from __future__ import annotations

import datetime as _dt
import errno
import json
import os
import shlex
import signal
import stat
import tempfile
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Iterator

import h5py
import numpy as np

from . import __version__
from .errors import CbctcalError, one_line
from .geometry import ANGLE_PARAMS, PARAM_NAMES, Detector, Orbit
from .phantom import Phantom, phantom_from_json

if TYPE_CHECKING:
    from .calibrate import MeasuredPhantom
    from .detect import BBDetections

SCAN_SCHEMA = "cbctcal-scan"
BBS_SCHEMA = "cbctcal-bbs"
#: Newest version of each schema this cbctcal writes and reads.
SCHEMA_VERSIONS = {SCAN_SCHEMA: 1, BBS_SCHEMA: 1, "cbctcal-flexmap": 1, "cbctcal-volume": 1}


class FormatError(CbctcalError):
    """A file that is missing, not HDF5, of the wrong kind or of an unsupported version."""


#: The ``command`` a file records when its writer is given none (a call from Python).
LIBRARY_COMMAND = "(library)"


def command_line(argv: list[str]) -> str:
    """A command line as files record it (root attribute ``command``, docs/FORMAT.md): the program
    shown as ``cbctcal``, every argument shell-quoted. The CLI passes it as provenance (``command=``)
    to the library calls that write files; a writer given none records :data:`LIBRARY_COMMAND`.

    Parameters
    ----------
    argv : list of str
        The program and its arguments (``sys.argv``).

    Returns
    -------
    str
        The command line, shell-quoted, non-UTF-8 bytes shown as ``\\xNN``.
    """
    argv = list(argv)
    if argv and argv[0].endswith(("cbctcal", "__main__.py")):
        argv[0] = "cbctcal"
    return " ".join(shlex.quote(display_name(a)) for a in argv)  # text even if an argument is not UTF-8


# --------------------------------------------------------------------------------------------
# Outputs: the checks every command makes, and atomic writes
# --------------------------------------------------------------------------------------------

#: errno values that mean "the file system is full" (or the file would be too large for it).
_NO_SPACE = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG})
#: Characters mkstemp adds to a temporary name (``.NAME.`` + 8 random + ``.tmp``).
_TMP_EXTRA = 8 + len(".tmp")


@dataclass(frozen=True)
class _Target:
    """Where an output goes. ``path``: as the user named it; ``real``: the file written (a symbolic
    link's final target, absolute); ``stream``: a character device (``/dev/null``) or FIFO, which
    is written through and never replaced."""

    path: Path
    real: Path
    stream: bool


def display_name(p: str | Path) -> str:
    """A path as printable text: bytes that are not UTF-8 shown as ``\\xNN``.

    Parameters
    ----------
    p : str or Path
        A file name (from the command line, possibly with undecodable bytes).

    Returns
    -------
    str
        Text that prints and encodes as UTF-8.
    """
    return os.fsencode(str(p)).decode("utf-8", "backslashreplace")


def _name_max(folder: Path) -> int:
    try:
        return int(os.pathconf(folder if str(folder) else ".", "PC_NAME_MAX"))
    except (OSError, ValueError, AttributeError):
        return 255


def _kind_of(mode: int) -> str:
    for test, word in ((stat.S_ISBLK, "block device"), (stat.S_ISSOCK, "socket"), (stat.S_ISDIR, "directory")):
        if test(mode):
            return word
    return "special file"


def _target(path: str | Path, force: bool) -> _Target:
    p = Path(path)
    try:
        str(p).encode("utf-8")
    except UnicodeEncodeError:
        raise FormatError(f"output name '{display_name(p)}' is not valid UTF-8 (cbctcal records file names "
                          "as text); choose another name") from None
    if not p.name:
        raise FormatError(f"{p} is a directory")
    try:
        st = os.stat(p)  # follows symbolic links
    except FileNotFoundError:
        st = None
    except OSError as e:  # a loop of links, a component that is not a folder, no permission
        raise FormatError(f"{p}: {e.strerror}") from None
    if st is not None and (stat.S_ISCHR(st.st_mode) or stat.S_ISFIFO(st.st_mode)):
        return _Target(p, p, True)
    real = Path(os.path.realpath(p))
    if st is None:
        if os.path.islink(p) and not force:
            raise FormatError(f"{p} exists (a symbolic link to {display_name(os.readlink(p))}, which is missing); "
                              "use --force to write its target")
        if not real.parent.is_dir():
            raise FormatError(f"output directory {real.parent} does not exist")
    elif stat.S_ISDIR(st.st_mode):
        raise FormatError(f"{p} is a directory")
    elif not stat.S_ISREG(st.st_mode):
        raise FormatError(f"{p} is a {_kind_of(st.st_mode)}; outputs are regular files, character devices "
                          "(such as /dev/null) or FIFOs")
    elif not force:
        raise FormatError(f"{p} exists; use --force to overwrite it")
    limit = _name_max(real.parent)
    if len(os.fsencode(real.name)) > limit:
        raise FormatError(f"output name {real.name} is longer than the file system allows ({limit} bytes)")
    return _Target(p, real, False)


def _same_file(a, b) -> bool:
    try:
        return os.path.samefile(a, b)
    except (OSError, ValueError):
        return False


def _targets(outputs, force: bool) -> list[_Target]:
    targets = [_target(o, force) for o in outputs if o is not None]
    files = [t for t in targets if not t.stream]
    for i, a in enumerate(files):
        for b in files[:i]:
            if a.real == b.real or _same_file(a.real, b.real):
                raise FormatError(f"outputs {b.path} and {a.path} are the same file")
    return targets


def check_outputs(outputs, inputs=(), force: bool = False) -> list[Path]:
    """The one check of a command's outputs, made before any work: every command calls it.

    Each output (None entries skipped) must be writable as :func:`atomic_outputs` writes it: a new
    file in an existing folder, an existing regular file only with ``force``, a character device
    or FIFO (written through), a symbolic link (its target is written; a dangling link needs
    ``force``) - never a directory, block device or socket, nor a name that is not UTF-8 or is
    too long. No two outputs may be the same file, and no output may be the same file as one of
    ``inputs`` (symbolic and hard links included: ``--force`` would destroy the input). Inputs
    that do not exist are skipped (their reader reports them). Returns the outputs as paths.

    Parameters
    ----------
    outputs : iterable of str, Path or None
        The command's outputs.
    inputs : iterable of str, Path or None
        The files it reads.
    force : bool
        Whether existing outputs may be replaced (``--force``).

    Returns
    -------
    list of Path
        The outputs that are not None.

    Raises
    ------
    FormatError
        An output that exists (without ``force``), is a directory or another kind of file that is
        not written, has a name that is not UTF-8 or is too long, is in a missing folder, is the
        same file as another output or as an input.
    """
    targets = _targets(outputs, force)
    for t in targets:
        if t.stream:
            continue
        for src in inputs:
            if src is not None and _same_file(src, t.real):
                raise FormatError(f"output {t.path} is the input {src}; write the output to another file")
    return [t.path for t in targets]


def check_output(path: str | Path, force: bool) -> Path:
    """:func:`check_outputs` of one output and no inputs.

    Parameters
    ----------
    path : str or Path
        The output.
    force : bool
        Whether an existing file may be replaced.

    Returns
    -------
    Path
        ``path``.

    Raises
    ------
    FormatError
        As :func:`check_outputs`.
    """
    return check_outputs([path], (), force)[0]


@contextmanager
def _signals_held():
    """Hold SIGINT, SIGTERM and SIGHUP while temporary files are made, renamed or removed, so that a
    signal cannot come between a temporary file and its bookkeeping; they arrive just after."""
    sigs = {signal.SIGINT, signal.SIGTERM} | ({signal.SIGHUP} if hasattr(signal, "SIGHUP") else set())
    if not hasattr(signal, "pthread_sigmask"):
        yield
        return
    old = signal.pthread_sigmask(signal.SIG_BLOCK, sigs)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def _mkstemp_beside(t: _Target) -> Path:
    """A new empty temporary file: ``.NAME.XXXXXXXX.tmp`` beside a regular target (NAME shortened
    so that the temporary name fits the file system's limit), in the temporary folder for a
    device or FIFO."""
    try:
        if t.stream:
            fd, tmp = tempfile.mkstemp(prefix=".cbctcal.", suffix=".tmp")
        else:
            budget = _name_max(t.real.parent) - _TMP_EXTRA - 2
            name = os.fsencode(t.real.name)[:max(budget, 1)].decode("utf-8", "ignore")
            fd, tmp = tempfile.mkstemp(prefix=f".{name}.", suffix=".tmp", dir=t.real.parent)
    except OSError as e:  # a read-only folder, a full disk: name the output, not the temporary
        if e.errno in _NO_SPACE:
            raise FormatError(f"{_named(t.path)}: no space left on device") from None
        where = tempfile.gettempdir() if t.stream else t.real.parent
        raise FormatError(f"{_named(t.path)}: cannot create a file in {where}: {e.strerror or e}") from None
    os.close(fd)
    return Path(tmp)


def _copy_to_stream(src: Path, dst: Path) -> None:
    """Write a finished temporary file through to a character device or FIFO (never created,
    truncated or replaced)."""
    fd = os.open(dst, os.O_WRONLY | getattr(os, "O_NOCTTY", 0))
    try:
        st = os.fstat(fd)
        if not (stat.S_ISCHR(st.st_mode) or stat.S_ISFIFO(st.st_mode)):
            raise FormatError(f"{dst} is no longer a device or FIFO; not written")
        with open(src, "rb") as f:
            while block := f.read(1 << 20):
                view = memoryview(block)
                while view:
                    try:
                        n = os.write(fd, view)
                    except OSError as e:
                        raise OSError(e.errno, e.strerror, str(dst)) from None
                    view = view[n:]
    finally:
        os.close(fd)


#: Temporary file -> the output it becomes, while :func:`atomic_outputs` holds it (so that a
#: writer given a temporary, as reconstruct's volume and TIFF written together, names the output).
_PENDING: dict[str, str] = {}


def _named(p) -> str:
    s = str(p)
    while s in _PENDING:
        s = _PENDING[s]
    return s


def _where(e: OSError, tmps: list[Path], targets: list[_Target]) -> str:
    """The output an OSError (raised on a temporary file or a device) is about."""
    for tmp, t in zip(tmps, targets):
        if e.filename is not None and str(e.filename) in (str(tmp), str(t.path)):
            return _named(t.path)
    return ", ".join(_named(t.path) for t in targets)


@contextmanager
def atomic_outputs(paths: list[str | Path], force: bool) -> Iterator[list[Path]]:
    """Temporary paths, one per target; all put in place only if the block succeeds.

    Every target is checked first (:func:`check_outputs`). A regular file's temporary file lies
    beside it (beside a symbolic link's target, which it replaces, leaving the link) and is
    renamed onto it; a character device or FIFO is written through once the block has finished.
    On any exception (a signal the CLI turns into one included) the temporary files are removed
    and the targets are left as they were; a full file system is reported as one line naming the
    output. Finished files get the usual mode (umask).

    Parameters
    ----------
    paths : list of str or Path
        The outputs (None entries skipped).
    force : bool
        Whether existing outputs may be replaced.

    Yields
    ------
    list of Path
        One temporary path per output, in order, for the block to write.

    Raises
    ------
    FormatError
        As :func:`check_outputs`; also a full file system, a folder where no file can be made, or
        an output that appeared during the block (without ``force``).
    """
    targets = _targets(paths, force)
    tmps: list[Path] = []
    try:
        for t in targets:
            with _signals_held():
                tmps.append(_mkstemp_beside(t))
                _PENDING[str(tmps[-1])] = str(t.path)
        yield tmps
        umask = os.umask(0)
        os.umask(umask)
        for tmp, t in zip(tmps, targets):
            if t.stream:
                _copy_to_stream(tmp, t.path)
        with _signals_held():
            for tmp, t in zip(tmps, targets):
                if not t.stream:
                    if os.path.lexists(t.real) and not force:  # appeared while we were writing
                        raise FormatError(f"{t.path} appeared while writing; use --force to overwrite it")
                    os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600
            for tmp, t in zip(tmps, targets):
                if t.stream:
                    tmp.unlink()
                else:
                    os.replace(tmp, t.real)
    except BaseException as e:
        with _signals_held():
            for tmp in tmps:
                try:
                    tmp.unlink()
                except FileNotFoundError:
                    pass
        if isinstance(e, OSError) and e.errno in _NO_SPACE:
            raise FormatError(f"{_where(e, tmps, targets)}: no space left on device") from None
        if isinstance(e, OSError) and e.filename is not None and str(e.filename) in map(str, tmps):
            raise FormatError(f"{_where(e, tmps, targets)}: {e.strerror or e}") from None  # not the temporary's name
        raise
    finally:
        for tmp in tmps:
            _PENDING.pop(str(tmp), None)


@contextmanager
def atomic_path(path: str | Path, force: bool) -> Iterator[Path]:
    """One output: a temporary path that becomes ``path`` if the block succeeds (:func:`atomic_outputs`).

    Parameters
    ----------
    path : str or Path
        The output.
    force : bool
        Whether an existing file may be replaced.

    Yields
    ------
    Path
        The temporary path to write.
    """
    with atomic_outputs([path], force) as (tmp,):
        yield tmp


def write_text(path: str | Path, text: str, *, force: bool = False) -> Path:
    """A text file (UTF-8) written atomically; an existing file needs ``force``.

    Parameters
    ----------
    path : str or Path
        The output.
    text : str
        Its content.
    force : bool
        Whether an existing file may be replaced.

    Returns
    -------
    Path
        ``path``.

    Raises
    ------
    FormatError
        As :func:`atomic_outputs`.
    """
    with atomic_path(path, force) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(path)


def write_json(path: str | Path, data, *, force: bool = False) -> Path:
    """JSON (indented, newline-terminated) written atomically; an existing file needs ``force``.

    Parameters
    ----------
    path : str or Path
        The output.
    data : object
        JSON data; numpy scalars and arrays and paths are converted.
    force : bool
        Whether an existing file may be replaced.

    Returns
    -------
    Path
        ``path``.

    Raises
    ------
    FormatError
        As :func:`atomic_outputs`.
    """
    return write_text(path, json.dumps(data, indent=2, default=_json_default) + "\n", force=force)


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"{type(o).__name__} is not JSON serialisable")


class _H5Sink:
    """The file object h5py's ``fileobj`` driver writes a new HDF5 file through.

    A write the file system refuses (a full disk) is not passed to HDF5 as a failure: h5py cannot
    close a file whose own close failed, and its objects then crash the interpreter when freed (a
    segfault). The error is recorded, the bytes are kept in memory so that HDF5 reads back what it
    wrote and closes cleanly, and :func:`atomic_h5` raises the error once the file is closed.
    Writers that stream (:class:`ScanWriter`) check :attr:`error` and stop early.
    """

    def __init__(self, path: Path):
        self.path = path
        self.fd = os.open(path, os.O_RDWR | os.O_TRUNC)
        self.pos = 0
        self.error: OSError | None = None
        self._kept: list[tuple[int, bytes]] = []  # (offset, bytes) not written, in order
        self._end = 0

    def seek(self, offset: int, whence: int = 0) -> int:
        if whence == 0:
            self.pos = offset
        elif whence == 1:
            self.pos += offset
        else:
            self.pos = max(os.fstat(self.fd).st_size, self._end) + offset
        return self.pos

    def tell(self) -> int:
        return self.pos

    def write(self, b) -> int:
        view = memoryview(b).cast("B")
        n = len(view)
        done = 0
        if self.error is None:
            try:
                while done < n:
                    done += os.pwrite(self.fd, view[done:], self.pos + done)
            except OSError as e:
                self.error = e
        if done < n:
            self._kept.append((self.pos + done, bytes(view[done:])))
            self._end = max(self._end, self.pos + n)
        self.pos += n
        return n

    def readinto(self, b) -> int:
        view = memoryview(b).cast("B")
        data = os.pread(self.fd, len(view), self.pos)
        n = len(data)
        view[:n] = data
        for off, kept in self._kept:  # bytes HDF5 wrote that the disk did not take
            lo, hi = max(off, self.pos), min(off + len(kept), self.pos + len(view))
            if lo < hi:
                view[lo - self.pos:hi - self.pos] = kept[lo - off:hi - off]
                n = max(n, hi - self.pos)
        self.pos += n
        return n

    def read(self, size: int = -1) -> bytes:
        if size is None or size < 0:
            size = max(os.fstat(self.fd).st_size, self._end) - self.pos
        buf = bytearray(max(size, 0))
        n = self.readinto(buf)
        return bytes(buf[:n])

    def truncate(self, size: int | None = None) -> int:
        size = self.pos if size is None else size
        if self.error is None:
            try:
                os.ftruncate(self.fd, size)
            except OSError as e:
                self.error = e
        return size

    def flush(self) -> None:
        pass

    def close(self) -> None:
        os.close(self.fd)


#: The sink of each HDF5 file being written, keyed by the file's HDF5 id.
_SINKS: dict[int, _H5Sink] = {}


def raise_if_write_failed(f: h5py.File) -> None:
    """Raise the error a file being written by :func:`atomic_h5` met (a full disk), if any.

    Parameters
    ----------
    f : h5py.File
        A file :func:`atomic_h5` opened (any other file: nothing to raise).

    Raises
    ------
    OSError
        The write error, naming the temporary file (:func:`atomic_outputs` turns it into a
        :class:`FormatError` naming the output).
    """
    sink = _SINKS.get(id(f.id))
    if sink is not None and sink.error is not None:
        raise OSError(sink.error.errno, sink.error.strerror, str(sink.path))


@contextmanager
def atomic_h5(path: str | Path, schema: str, *, force: bool = False, command: str | None = None) -> Iterator[h5py.File]:
    """Open a new HDF5 file for writing at a temporary name; rename it onto ``path`` on success.

    The root attributes (schema, versions, command, time) are written first: ``command`` is the
    provenance the caller passes (the CLI: its :func:`command_line`), else :data:`LIBRARY_COMMAND`.
    On any exception the temporary file is removed and ``path`` is left as it was; a full disk is one
    error line, never a crash (:class:`_H5Sink`).

    Parameters
    ----------
    path : str or Path
        The output.
    schema : str
        The file's kind, a key of :data:`SCHEMA_VERSIONS` (e.g. ``"cbctcal-scan"``).
    force : bool
        Whether an existing file may be replaced.
    command : str, optional
        The root attribute ``command``; default :data:`LIBRARY_COMMAND`.

    Yields
    ------
    h5py.File
        The new file, its root attributes written, open for writing.

    Raises
    ------
    FormatError
        As :func:`atomic_outputs` (an output refused, a full disk).
    """
    with atomic_path(path, force) as tmp:
        sink = _H5Sink(tmp)
        try:
            with h5py.File(sink, "w") as f:
                _SINKS[id(f.id)] = sink
                try:
                    f.attrs["schema"] = schema
                    f.attrs["schema_version"] = SCHEMA_VERSIONS[schema]
                    f.attrs["cbctcal_version"] = __version__
                    f.attrs["command"] = command if command is not None else LIBRARY_COMMAND
                    f.attrs["created"] = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
                    f.attrs["creator"] = f"cbctcal {__version__}"
                    yield f
                finally:
                    _SINKS.pop(id(f.id), None)
        finally:
            sink.close()
        if sink.error is not None:
            raise OSError(sink.error.errno, sink.error.strerror, str(tmp))


def open_failed(path: str | Path, e: BaseException) -> FormatError:
    """The one line for a file h5py could not open: held by a writer (HDF5's file lock), not
    readable, or not HDF5 at all.

    Parameters
    ----------
    path : str or Path
        The file.
    e : BaseException
        What h5py raised.

    Returns
    -------
    FormatError
        The error to raise (not raised here).
    """
    text = str(e)
    if getattr(e, "errno", None) in (errno.EAGAIN, errno.EWOULDBLOCK) or "unable to lock file" in text:
        return FormatError(f"{path} is open for writing in another process (HDF5 file lock); "
                           "try again when it has finished")
    if isinstance(e, PermissionError) or getattr(e, "errno", None) == errno.EACCES:
        return FormatError(f"{path}: permission denied")
    return FormatError(f"{path} is not an HDF5 file (or it is damaged)")


#: A JSON file larger than this is not a cbctcal file (the largest, a phantom, is a few MB).
_JSON_MAX_BYTES = 64 << 20


def file_schema(path: str | Path) -> str:
    """What kind of cbctcal file ``path`` is: the ``schema`` of an HDF5 file's root attributes
    (``cbctcal-scan``, ...) or of a JSON file (``cbctcal-phantom``); '' when it names none.

    Parameters
    ----------
    path : str or Path
        The file.

    Returns
    -------
    str
        The schema name, or ``""``.

    Raises
    ------
    FormatError
        A missing file, a directory or other non-regular file, an unreadable one, one that is
        neither HDF5 nor valid JSON, or one held by a writer.
    """
    p = Path(path)
    if not p.exists():
        raise FormatError(f"{p}: no such file")
    if p.is_dir():
        raise FormatError(f"{p} is a directory, not a cbctcal file")
    if not p.is_file():
        raise FormatError(f"{p} is not a regular file")
    try:
        with open(p, "rb") as fh:
            head = fh.read(8)
    except OSError as e:
        raise FormatError(f"{p}: {e.strerror or e}") from None
    if head.lstrip()[:1] in (b"{", b"["):
        try:
            if p.stat().st_size > _JSON_MAX_BYTES:
                raise ValueError("too large")
            d = json.loads(p.read_bytes())
        except (ValueError, RecursionError):
            raise FormatError(f"{p} is neither HDF5 nor valid JSON") from None
        got = d.get("schema", "") if isinstance(d, dict) else ""
        return got if isinstance(got, str) else ""
    try:
        with h5py.File(p, "r") as f:
            got = f.attrs.get("schema", "")
    except (OSError, RuntimeError, ValueError) as e:
        raise open_failed(p, e) from None
    if isinstance(got, bytes):
        got = got.decode("utf-8", "replace")
    return got if isinstance(got, str) else ""


def open_h5(path: str | Path, schema: str) -> h5py.File:
    """Open a cbctcal file for reading, checking that it is the expected kind and version.

    Parameters
    ----------
    path : str or Path
        The file.
    schema : str
        The kind expected (a key of :data:`SCHEMA_VERSIONS`).

    Returns
    -------
    h5py.File
        The file, open read-only; the caller closes it.

    Raises
    ------
    FormatError
        A missing file, a directory, not HDF5 or held by a writer, not a cbctcal file, another
        kind of file, or a schema version missing, invalid or newer than this cbctcal reads.
    """
    p = Path(path)
    if not p.exists():
        raise FormatError(f"{p}: no such file")
    if p.is_dir():
        raise FormatError(f"{p} is a directory, not a {schema} file")
    try:
        f = h5py.File(p, "r")
    except (OSError, RuntimeError, ValueError) as e:
        raise open_failed(p, e) from None
    try:
        try:
            got = f.attrs.get("schema")
            ver = f.attrs.get("schema_version", None)
        except (OSError, RuntimeError, KeyError, ValueError, TypeError) as e:
            raise FormatError(f"{p}: cannot read the root attributes (damaged: {one_line(e)})") from None
        if isinstance(got, bytes):
            got = got.decode("utf-8", "replace")
        if got is None:
            raise FormatError(f"{p} is an HDF5 file but not a cbctcal file (no 'schema' attribute)")
        if not isinstance(got, str):
            raise FormatError(f"{p}: the 'schema' attribute is not text ({type(got).__name__})")
        if got != schema:
            raise FormatError(f"{p} is a {got} file; this step needs a {schema} file")
        if isinstance(ver, np.ndarray) and ver.shape in ((), (1,)):
            ver = ver.reshape(-1)[0]
        if ver is None:
            raise FormatError(f"{p}: no 'schema_version' attribute")
        if isinstance(ver, (bool, np.bool_)) or not isinstance(ver, (int, np.integer)):
            raise FormatError(f"{p}: the 'schema_version' attribute must be an integer, got {ver!r}")
        ver = int(ver)
        if ver > SCHEMA_VERSIONS[schema]:
            raise FormatError(f"{p} has {schema} version {ver}, newer than this cbctcal ({__version__}) reads "
                              f"(<= {SCHEMA_VERSIONS[schema]}); upgrade cbctcal")
        if ver < 1:
            raise FormatError(f"{p} has an invalid schema version {ver}")
    except BaseException:
        f.close()
        raise
    return f


def _reader(fn):
    """A reader's last line of defence: anything a damaged or hand-edited file makes h5py, numpy or
    json raise below it becomes one :class:`FormatError` line naming the file (the specific checks
    of :func:`_get` and friends name the dataset too)."""
    import functools

    @functools.wraps(fn)
    def wrapper(path, *a, **kw):
        try:
            return fn(path, *a, **kw)
        except CbctcalError:
            raise
        except MemoryError:
            raise FormatError(f"{path}: a dataset is too large to read into memory") from None
        except (KeyError, ValueError, TypeError, IndexError, AttributeError, OSError, RuntimeError, OverflowError,
                RecursionError, UnicodeError) as e:
            raise FormatError(f"{path}: damaged or not laid out as docs/FORMAT.md says ({type(e).__name__}: "
                              f"{one_line(e)})") from None

    return wrapper


def provenance(f: h5py.File) -> dict:
    """The root attributes of a cbctcal file as plain Python values.

    Parameters
    ----------
    f : h5py.File
        An open cbctcal file.

    Returns
    -------
    dict
        Attribute name -> value (text decoded, one-element arrays as scalars).
    """
    out = {}
    for k, v in f.attrs.items():
        out[k] = v.decode("utf-8", "replace") if isinstance(v, bytes) else (v.item() if hasattr(v, "item") and np.size(v) == 1 else v)
    return out


# --------------------------------------------------------------------------------------------
# Datasets with units
# --------------------------------------------------------------------------------------------

def put(group: h5py.Group, name: str, data, units: str, **attrs) -> h5py.Dataset:
    """Write a dataset with its ``units`` attribute (and any other attributes).

    Parameters
    ----------
    group : h5py.Group
        Where the dataset goes.
    name : str
        Its name.
    data : array_like
        Its content.
    units : str
        The ``units`` attribute (``"mm"``, ``"deg"``, ``"px"``, ``"1"`` for dimensionless, ...).
    **attrs
        Further attributes (``description``, ``frame``, ``columns``, ...).

    Returns
    -------
    h5py.Dataset
        The new dataset.
    """
    ds = group.create_dataset(name, data=data)
    ds.attrs["units"] = units
    for k, v in attrs.items():
        ds.attrs[k] = v
    return ds


def _dsname(group: h5py.Group, name: str) -> str:
    return f"{group.name.rstrip('/')}/{name}"


def _group(parent: h5py.Group, name: str, path: str, *, what: str = "") -> h5py.Group:
    """A required group (``/geometry``, ``/phantom``, ...), or one line naming the file and it."""
    where = _dsname(parent, name)
    if name not in parent:
        raise FormatError(f"{path}: missing group {where}" + (f" ({what})" if what else ""))
    g = parent[name]
    if not isinstance(g, h5py.Group):
        raise FormatError(f"{path}: {where} is a dataset, not a group")
    return g


def _opt_group(parent: h5py.Group, name: str, path: str) -> h5py.Group | None:
    return _group(parent, name, path) if name in parent else None


#: dtype kinds a dataset may have: numbers (bool counts as 0/1), integers, flags.
_KINDS = {"number": "fiub", "integer": "iub", "flag": "biu"}


def _get(group: h5py.Group, name: str, path: str, *, shape: tuple | None = None, kind: str | None = "number",
         finite: bool = False) -> np.ndarray:
    """A dataset's content, checked: present, a dataset, of ``kind`` (``"number"``, ``"integer"``,
    ``"flag"``), of ``shape`` (ints, None for any length) and, with ``finite``, free of NaN and
    infinity. Any failure is one :class:`FormatError` line naming the file and the dataset."""
    where = _dsname(group, name)
    if name not in group:
        raise FormatError(f"{path}: missing dataset {where}")
    ds = group[name]
    if not isinstance(ds, h5py.Dataset):
        raise FormatError(f"{path}: {where} is a group, not a dataset")
    if kind is not None and ds.dtype.kind not in _KINDS[kind]:
        raise FormatError(f"{path}: {where} holds {ds.dtype} values, expected {'integers' if kind == 'integer' else 'numbers'}")
    if shape is not None:
        if len(ds.shape) != len(shape) or any(s is not None and s != d for s, d in zip(shape, ds.shape)):
            want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"
            raise FormatError(f"{path}: {where} has shape {ds.shape}, expected {want}")
    if ds.size * ds.dtype.itemsize > (1 << 26):
        from .validate import available_memory

        if ds.size * ds.dtype.itemsize * 2 > available_memory():
            raise FormatError(f"{path}: {where} ({ds.size * ds.dtype.itemsize / 2 ** 30:.3g} GiB) does not fit in memory")
    try:
        a = ds[()]
    except (OSError, RuntimeError, ValueError, TypeError, KeyError) as e:
        raise FormatError(f"{path}: cannot read {where} (file truncated or damaged: {one_line(e)})") from None
    if finite and ds.dtype.kind == "f" and not np.all(np.isfinite(a)):
        raise FormatError(f"{path}: {where} holds NaN or infinity")
    return a


def _scalar(group: h5py.Group, name: str, path: str, lo=None, hi=None, *, lo_open: bool = False,
            integer: bool = False):
    """A one-value dataset (shape () or (1,)), finite and in range."""
    from .validate import ValidationError, check_number

    a = _get(group, name, path, kind="integer" if integer else "number")
    if np.size(a) != 1:
        raise FormatError(f"{path}: {_dsname(group, name)} must hold one value, got shape {np.shape(a)}")
    v = np.asarray(a).reshape(-1)[0]
    try:
        return check_number(v.item(), f"{path}: {_dsname(group, name)}", lo, hi, lo_open=lo_open, integer=integer)
    except ValidationError as e:
        raise FormatError(str(e)) from None


def _attr_str(obj, key: str, path: str, default: str = "") -> str:
    """A text attribute (bytes decoded); another type is one line naming it."""
    if key not in obj.attrs:
        return default
    v = obj.attrs[key]
    if isinstance(v, bytes):
        return v.decode("utf-8", "replace")
    if isinstance(v, str):
        return v
    raise FormatError(f"{path}: attribute {key!r} of {obj.name} must be text, got {type(v).__name__}")


def _attr_json(obj, key: str, path: str, default=None, *, want: type = dict):
    """A JSON attribute (``notes``, ``summary``, ``settings``, ...) parsed, of type ``want``."""
    if key not in obj.attrs:
        return {} if default is None else default
    text = _attr_str(obj, key, path)
    try:
        v = json.loads(text)
    except (ValueError, RecursionError) as e:
        raise FormatError(f"{path}: attribute {key!r} of {obj.name} is not valid JSON ({one_line(e)})") from None
    if not isinstance(v, want):
        raise FormatError(f"{path}: attribute {key!r} of {obj.name} must be a JSON "
                          f"{'object' if want is dict else want.__name__}, got {type(v).__name__}")
    return v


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
        unequal number or none, or values out of range (SID/SDD not positive, beyond
        :data:`~cbctcal.validate.LENGTH_MAX_MM`).
    """
    from .validate import LENGTH_MAX_MM

    d = group.get("detector")
    if d is None:
        raise FormatError(f"{path}: {group.name} has no detector")
    if not isinstance(d, h5py.Group):
        raise FormatError(f"{path}: {group.name}/detector is a dataset, not a group")
    det = Detector(_scalar(d, "n_u", path, 1, 1 << 20, integer=True), _scalar(d, "n_v", path, 1, 1 << 20, integer=True),
                   _scalar(d, "pitch_u", path, 0, 1e3, lo_open=True), _scalar(d, "pitch_v", path, 0, 1e3, lo_open=True),
                   _scalar(d, "origin_u", path, -LENGTH_MAX_MM, LENGTH_MAX_MM),
                   _scalar(d, "origin_v", path, -LENGTH_MAX_MM, LENGTH_MAX_MM))
    table = {}
    for n in PARAM_NAMES:
        a = _get(group, n, path, finite=True)
        if a.ndim > 1:
            raise FormatError(f"{path}: {_dsname(group, n)} has shape {a.shape}, expected (N,)")
        table[n] = np.atleast_1d(a).astype(float)
    lengths = {len(v) for v in table.values()}
    if len(lengths) != 1:
        raise FormatError(f"{path}: the datasets of {group.name} list different numbers of views "
                          f"({', '.join(f'{k} {len(v)}' for k, v in table.items())})")
    if lengths == {0}:
        raise FormatError(f"{path}: {group.name} has no views")
    for n in ("sid", "sdd"):
        if not np.all((table[n] > 0) & (table[n] <= LENGTH_MAX_MM)):
            raise FormatError(f"{path}: {_dsname(group, n)} must be positive distances up to {LENGTH_MAX_MM:g} mm")
    for n, v in table.items():
        if np.max(np.abs(v)) > LENGTH_MAX_MM:
            raise FormatError(f"{path}: {_dsname(group, n)} holds {np.max(np.abs(v)):g}, beyond {LENGTH_MAX_MM:g}")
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
    from .geometry import wrap_angle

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
    text = _attr_str(group, "phantom_json", path)
    try:
        return phantom_from_json(text)
    except CbctcalError as e:
        raise FormatError(f"{path}: {group.name}: {e}") from None


# --------------------------------------------------------------------------------------------
# Scan files
# --------------------------------------------------------------------------------------------

@dataclass
class Truth:
    """What a simulated scan really was: the true orbit and every BB's projected centre."""

    orbit: Orbit
    bb_uv: np.ndarray  # (N, M, 2) px
    flexmap: dict = field(default_factory=dict)  # channel -> (N,) values, mm / deg
    flex_model: dict = field(default_factory=dict)


@dataclass
class ScanInfo:
    """A scan file's metadata, without its projections."""

    path: Path
    kind: str  # "intensity" or "line_integral"
    i0: float | None
    nominal: Orbit
    phantom: Phantom | None
    truth: Truth | None
    simulation: dict
    provenance: dict

    @property
    def n_views(self) -> int:
        return len(self.nominal)


#: gzip level of the scan file's projections (level 1: most of the gain at a fraction of the time)
_SCAN_GZIP_LEVEL = 1


def _shuffle_deflate(view: np.ndarray, level: int) -> bytes | None:
    """One chunk through HDF5's shuffle and deflate filters, in their order (the bytes HDF5 would
    store); None when deflate does not make it smaller (h5py's deflate is optional: HDF5 skips it then)."""
    import zlib

    raw = np.ascontiguousarray(view, dtype=np.float32)
    shuffled = raw.view(np.uint8).reshape(-1, raw.dtype.itemsize).T.tobytes()
    out = zlib.compress(shuffled, level)
    return out if len(out) < raw.nbytes else None


class ScanWriter:
    """Writes a scan file view-chunk by view-chunk (projections are never held whole)."""

    def __init__(self, f: h5py.File, nominal: Orbit, kind: str, i0: float | None):
        if kind not in ("intensity", "line_integral"):
            raise ValueError(f"unknown projection kind {kind!r}")
        self.f = f
        det = nominal.detector
        self.ds = f.create_dataset(
            "projections", shape=(len(nominal), det.n_v, det.n_u), dtype="float32",
            chunks=(1, det.n_v, det.n_u), compression="gzip", compression_opts=_SCAN_GZIP_LEVEL, shuffle=True)
        self._level = _SCAN_GZIP_LEVEL
        self._workers = min(4, os.cpu_count() or 1)
        self.ds.attrs["units"] = "counts" if kind == "intensity" else "1"
        self.ds.attrs["kind"] = kind
        self.ds.attrs["axes"] = "view, row (v), column (u)"
        if i0 is not None:
            self.ds.attrs["i0"] = float(i0)
            self.ds.attrs["i0_units"] = "counts per pixel (bare beam)"
        write_orbit(f.create_group("geometry"), nominal)

    def write(self, start: int, block: np.ndarray) -> None:
        """Projections of views ``start`` onwards.

        Parameters
        ----------
        start : int
            The first view of the block.
        block : ndarray, (n, rows, cols)
            The projections (counts or line integrals, as the file's ``kind``).

        Raises
        ------
        FormatError
            NaN or infinity in ``block``.
        OSError
            The disk filled while writing (:func:`raise_if_write_failed`).
        """
        raise_if_write_failed(self.f)  # the disk is full: stop before rendering or reading the rest
        if not np.all(np.isfinite(block)):
            raise FormatError("projections contain NaN or infinity")
        block = np.asarray(block, dtype=np.float32)
        if block.shape[0] < 2 or self._workers < 2:
            self.ds[start:start + block.shape[0]] = block
            return
        # HDF5 runs its filters on one thread; the views' chunks are filtered here on a few
        # (zlib releases the GIL) with the dataset's own pipeline, then written as they are
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(min(self._workers, block.shape[0])) as pool:
            for k, chunk in enumerate(pool.map(_shuffle_deflate, block, [self._level] * block.shape[0])):
                if chunk is None:  # deflate would not shrink it: HDF5's own write decides how it is stored
                    self.ds[start + k] = block[k]
                else:
                    self.ds.id.write_direct_chunk((start + k, 0, 0), chunk)

    def phantom(self, phantom: Phantom) -> None:
        """The ``/phantom`` group (:func:`write_phantom`).

        Parameters
        ----------
        phantom : Phantom
            The phantom scanned, with its pose.
        """
        write_phantom(self.f.create_group("phantom"), phantom)

    def truth(self, truth: Truth) -> None:
        """The ``/truth`` group of a simulated scan.

        Parameters
        ----------
        truth : Truth
            The true orbit, the BBs' true centres and the flex.
        """
        _write_truth(self.f.create_group("truth"), truth)

    def simulation(self, settings: dict) -> None:
        """The ``/simulation`` group: the simulator's settings as a JSON attribute.

        Parameters
        ----------
        settings : dict
            JSON-ready settings.
        """
        g = self.f.create_group("simulation")
        g.attrs["settings"] = json.dumps(settings)

    def import_settings(self, settings: dict) -> None:
        """The ``/import`` group of a scan made by ``cbctcal import`` (docs/FORMAT.md, docs/INTEROP.md).

        Parameters
        ----------
        settings : dict
            The import's settings and what it read (values JSON cannot hold are written as text).
        """
        g = self.f.create_group("import")
        g.attrs["settings"] = json.dumps(settings, default=str)


@contextmanager
def write_scan(path: str | Path, nominal: Orbit, kind: str, i0: float | None, *, force: bool = False,
               command: str | None = None) -> Iterator[ScanWriter]:
    """A new ``cbctcal-scan`` file, written through a :class:`ScanWriter` view-chunk by view-chunk
    (atomically, as :func:`atomic_h5`: the file appears at ``path`` only if the block succeeds).

    Parameters
    ----------
    path : str or Path
        The output.
    nominal : Orbit
        The nominal geometry (``/geometry``); it sets the projections' shape.
    kind : str
        ``"intensity"`` (counts) or ``"line_integral"``.
    i0 : float or None
        Counts per pixel of the bare beam (needed for ``intensity``).
    force : bool
        Whether an existing file may be replaced.
    command : str, optional
        The provenance (root attribute ``command``).

    Yields
    ------
    ScanWriter
        The writer of the open file.

    Raises
    ------
    FormatError
        As :func:`atomic_h5`.
    """
    with atomic_h5(path, SCAN_SCHEMA, force=force, command=command) as f:
        yield ScanWriter(f, nominal, kind, i0)


@_reader
def read_scan_info(path: str | Path) -> ScanInfo:
    """A ``cbctcal-scan`` file's metadata, checked, without its projections (docs/FORMAT.md).

    Parameters
    ----------
    path : str or Path
        The scan file.

    Returns
    -------
    ScanInfo
        Kind, I0, nominal orbit, phantom, and the truth of a simulated scan (None otherwise);
        :func:`iter_projections` reads the projections.
    """
    from .validate import I0_MAX, ValidationError, check_number

    with open_h5(path, SCAN_SCHEMA) as f:
        p = str(path)
        ds = _projections(f, p)
        kind = _attr_str(ds, "kind", p, "intensity")
        if kind not in ("intensity", "line_integral"):
            raise FormatError(f"{p}: /projections attribute 'kind' must be 'intensity' or 'line_integral', got {kind!r}")
        i0 = None
        if "i0" in ds.attrs:
            v = ds.attrs["i0"]
            v = v.reshape(-1)[0] if isinstance(v, np.ndarray) and v.size == 1 else v
            try:
                i0 = check_number(v.item() if hasattr(v, "item") else v, f"{p}: /projections attribute 'i0'", 0, I0_MAX,
                                  lo_open=True)
            except ValidationError as e:
                raise FormatError(str(e)) from None
        if kind == "intensity" and i0 is None:
            raise FormatError(f"{p}: intensity projections without an i0 attribute")
        nominal = read_orbit(_group(f, "geometry", p, what="the nominal orbit"), p)
        if ds.shape != (len(nominal), nominal.detector.n_v, nominal.detector.n_u):
            raise FormatError(f"{p}: projections {ds.shape} do not match the geometry "
                              f"({len(nominal)} views of {nominal.detector.n_v} x {nominal.detector.n_u})")
        g = _opt_group(f, "phantom", p)
        phantom = read_phantom(g, p) if g is not None else None
        g = _opt_group(f, "truth", p)
        truth = _read_truth(g, p) if g is not None else None
        g = _opt_group(f, "simulation", p)
        sim = _attr_json(g, "settings", p) if g is not None else {}
        return ScanInfo(Path(path), kind, i0, nominal, phantom, truth, sim, provenance(f))


def _projections(f: h5py.File, p: str) -> h5py.Dataset:
    if "projections" not in f:
        raise FormatError(f"{p}: no /projections dataset")
    ds = f["projections"]
    if not isinstance(ds, h5py.Dataset):
        raise FormatError(f"{p}: /projections is a group, not a dataset")
    if ds.ndim != 3:
        raise FormatError(f"{p}: /projections must be views x rows x cols, got shape {ds.shape}")
    if ds.dtype.kind not in "fiu":
        raise FormatError(f"{p}: /projections holds {ds.dtype} values, expected numbers")
    return ds


def iter_projections(path: str | Path, chunk: int = 16, start: int = 0, stop: int | None = None, *,
                     allow_nonfinite: bool = False) -> Iterator[tuple[int, np.ndarray]]:
    """Yield ``(first_view, float32 block)`` chunks of a scan's projections, checking for NaNs.

    With ``allow_nonfinite`` a block holding NaN or infinity is passed on (the caller flags the
    view) instead of raising. A block that cannot be read (a truncated or damaged file) raises
    :class:`FormatError`.

    Parameters
    ----------
    path : str or Path
        A ``cbctcal-scan`` file.
    chunk : int
        Views per block.
    start : int
        The first view read.
    stop : int or None
        The view after the last read (None: to the last).
    allow_nonfinite : bool
        Pass blocks with NaN or infinity on instead of raising.

    Yields
    ------
    (int, ndarray)
        The block's first view and its projections, float32 (n, rows, cols).

    Raises
    ------
    FormatError
        The file is not a scan, a block cannot be read, or (without ``allow_nonfinite``) holds
        NaN or infinity.
    """
    with open_h5(path, SCAN_SCHEMA) as f:
        ds = _projections(f, str(path))
        stop = ds.shape[0] if stop is None else min(stop, ds.shape[0])
        for s in range(start, stop, chunk):
            e = min(stop, s + chunk)
            try:
                block = ds[s:e]
            except (OSError, RuntimeError, ValueError, TypeError, KeyError) as err:
                raise FormatError(f"{path}: cannot read projections {s}..{e - 1} (file truncated or damaged: "
                                  f"{one_line(err)})") from None
            if block.dtype != np.float32:
                block = block.astype(np.float32)
            if not allow_nonfinite and not np.all(np.isfinite(block)):
                bad = int(s + np.argwhere(~np.isfinite(block))[0][0])
                raise FormatError(f"{path}: projection {bad} contains NaN or infinity")
            yield s, block


def _write_truth(g: h5py.Group, truth: Truth) -> None:
    write_orbit(g.create_group("geometry"), truth.orbit)
    put(g, "bb_uv", truth.bb_uv, "px", description="exact projection of each BB centre (u, v), view x BB x 2")
    fm = g.create_group("flexmap")
    fm.attrs["model"] = json.dumps(truth.flex_model)
    for k, v in truth.flexmap.items():
        put(fm, k, v, "deg" if k in ("eta", "theta", "phi") else "mm")


def _read_truth(t: h5py.Group, p: str) -> Truth:
    orbit = read_orbit(_group(t, "geometry", p, what="the true orbit"), p)
    bb_uv = _get(t, "bb_uv", p, shape=(len(orbit), None, 2))
    fm = _opt_group(t, "flexmap", p)
    flex = {k: _get(fm, k, p, shape=(len(orbit),)) for k in fm} if fm is not None else {}
    return Truth(orbit, bb_uv, flex, _attr_json(fm, "model", p) if fm is not None else {})


# --------------------------------------------------------------------------------------------
# BB detection files (detect -> calibrate)
# --------------------------------------------------------------------------------------------

@dataclass
class BBFile:
    """A BB file's content: the detections and what they were measured on."""

    detections: BBDetections  # cbctcal.detect.BBDetections
    nominal: Orbit
    phantom: Phantom
    truth: Truth | None
    provenance: dict
    scan_file: str


def write_bbs(path: str | Path, det: BBDetections, scan: ScanInfo, *, force: bool = False,
              command: str | None = None) -> None:
    """Write a ``cbctcal-bbs`` file: detections (a :class:`cbctcal.detect.BBDetections`) plus the
    scan's nominal orbit, phantom and truth.

    Parameters
    ----------
    path : str or Path
        The output.
    det : BBDetections
        The detections: centres and sigmas (px), status codes, labels, usable views, and where
        present the per-view matrices and the phantom's pose (mm, deg).
    scan : ScanInfo
        The scan they were measured on (its orbit, phantom and truth are copied).
    force : bool
        Whether an existing file may be replaced.
    command : str, optional
        The provenance (root attribute ``command``).

    Raises
    ------
    FormatError
        A scan that names no phantom, or an output refused (:func:`atomic_h5`).
    """
    from .detect import BB_STATUS  # detect owns the codes; io stores them (no import at module level)

    if scan.phantom is None:
        raise FormatError(f"{scan.path}: the scan names no phantom")
    with atomic_h5(path, BBS_SCHEMA, force=force, command=command) as f:
        f.attrs["scan_file"] = str(scan.path)
        f.attrs["scan_created"] = str(scan.provenance.get("created", ""))
        write_orbit(f.create_group("geometry"), scan.nominal)
        write_phantom(f.create_group("phantom"), scan.phantom)
        if scan.truth is not None:
            _write_truth(f.create_group("truth"), scan.truth)
        g = f.create_group("bbs")
        g.attrs["labelling"] = det.labelling
        g.attrs["notes"] = json.dumps(det.notes, default=float)
        g.attrs["status_codes"] = json.dumps(BB_STATUS)
        put(g, "uv", det.uv, "px", description="BB centre (u = column, v = row), NaN where not found")
        put(g, "sigma", det.sigma, "px", description="one-sigma uncertainty per coordinate")
        put(g, "status", det.status.astype(np.int8), "1", description="see attribute status_codes")
        put(g, "labels", det.labels, "1", columns="ring, index; ring -1 = marker")
        put(g, "view_ok", det.view_ok.astype(bool), "1", description="enough BBs for calibration")
        if det.view_matrix is not None:
            put(g, "view_matrix", det.view_matrix, "px/mm",
                description="3x4 projection fitted to each view's BBs (world mm of the phantom file -> pixel), NaN: none")
        if det.pose is not None:
            pg = g.create_group("phantom_pose")
            pg.attrs["convention"] = str(det.pose.get("convention", ""))
            put(pg, "offset", np.asarray(det.pose["offset_mm"], float), "mm", description="phantom centre, fixed frame")
            put(pg, "offset_std", np.asarray(det.pose["offset_std_mm"], float), "mm")
            put(pg, "tilt", np.array([det.pose["tilt_x_deg"], det.pose["turn_deg"], det.pose["tilt_z_deg"]]), "deg",
                columns="about x, about the phantom axis (turn), about z: R = Ry(turn) Rx(tilt_x) Rz(tilt_z)")
            put(pg, "tilt_std", np.array([det.pose["tilt_x_std_deg"], det.pose["turn_std_deg"],
                                          det.pose["tilt_z_std_deg"]]), "deg")


@_reader
def read_bbs(path: str | Path) -> BBFile:
    """A ``cbctcal-bbs`` file: its detections as a :class:`cbctcal.detect.BBDetections`.

    Parameters
    ----------
    path : str or Path
        The BB file (``cbctcal detect``'s output).

    Returns
    -------
    BBFile
        The detections, the nominal orbit, the phantom, the truth of a simulated scan (or None),
        the provenance and the scan file's name.

    Raises
    ------
    FormatError
        Not a BB file, or damaged / not laid out as docs/FORMAT.md says (shapes that disagree
        with the orbit and the phantom included).
    """
    from .detect import BBDetections

    p = str(path)
    with open_h5(path, BBS_SCHEMA) as f:
        if "bbs" not in f:
            raise FormatError(f"{p}: no /bbs group")
        g = _group(f, "bbs", p)
        nominal = read_orbit(_group(f, "geometry", p, what="the nominal orbit"), p)
        phantom = read_phantom(_group(f, "phantom", p, what="the phantom"), p)
        n, m = len(nominal), phantom.n_bbs
        uv = _get(g, "uv", p, shape=(n, None, 2))
        if uv.shape[1] != m:
            raise FormatError(f"{p}: /bbs/uv shape {uv.shape} does not match {n} views x {m} BBs of the phantom")
        det = BBDetections(uv, _get(g, "sigma", p, shape=(n, m)), _get(g, "status", p, shape=(n, m), kind="integer").astype(int),
                           _get(g, "labels", p, shape=(m, 2), kind="integer"),
                           _get(g, "view_ok", p, shape=(n,), kind="flag").astype(bool),
                           _attr_str(g, "labelling", p), _attr_json(g, "notes", p))
        if "view_matrix" in g:
            det.view_matrix = _get(g, "view_matrix", p, shape=(n, 3, 4))
        pg = _opt_group(g, "phantom_pose", p)
        if pg is not None:
            off, osd = _get(pg, "offset", p, shape=(3,)), _get(pg, "offset_std", p, shape=(3,))
            tl, tsd = _get(pg, "tilt", p, shape=(3,)), _get(pg, "tilt_std", p, shape=(3,))
            det.pose = {"offset_mm": off.tolist(), "offset_std_mm": osd.tolist(), "tilt_x_deg": float(tl[0]),
                        "turn_deg": float(tl[1]), "tilt_z_deg": float(tl[2]), "tilt_x_std_deg": float(tsd[0]),
                        "turn_std_deg": float(tsd[1]), "tilt_z_std_deg": float(tsd[2]),
                        "convention": _attr_str(pg, "convention", p)}
        t = _opt_group(f, "truth", p)
        truth = _read_truth(t, p) if t is not None else None
        return BBFile(det, nominal, phantom, truth, provenance(f), _attr_str(f, "scan_file", p))


# --------------------------------------------------------------------------------------------
# Flexmap files (calibrate -> reconstruct / export / QA)
# --------------------------------------------------------------------------------------------

FLEXMAP_SCHEMA = "cbctcal-flexmap"


@dataclass(kw_only=True)
class FlexmapFile:
    """A calibration result: the calibrated orbit and how well each view is known (built with keywords).

    orbit : calibrated orbit (/geometry, readable by :func:`read_orbit` like any orbit).
    nominal : the nominal orbit it was calibrated against (/nominal).
    method : calibration method; std : (N, 9) standard errors (mm, deg for angles in the file,
    radians in memory like the orbit); corr : (N, 9, 9); rms_px, max_px, chi2 : (N,);
    n_bbs, flags : (N,) int; flag_names : bit -> meaning; summary : orbit summary (JSON);
    per_view : extra per-view arrays (name -> (N,) array, units in ``per_view_units``);
    accuracy : errors vs truth (JSON) or None.
    """

    orbit: Orbit
    nominal: Orbit
    method: str
    std: np.ndarray
    corr: np.ndarray
    rms_px: np.ndarray
    max_px: np.ndarray
    chi2: np.ndarray
    n_bbs: np.ndarray
    flags: np.ndarray
    flag_names: dict
    summary: dict
    per_view: dict = field(default_factory=dict)
    per_view_units: dict = field(default_factory=dict)
    accuracy: dict | None = None
    details: dict = field(default_factory=dict)
    phantom: Phantom | None = None
    truth: Truth | None = None
    bbs_file: str = ""
    provenance: dict = field(default_factory=dict)
    #: ``calibrate --refine-phantom``: the measured BBs (a :class:`cbctcal.calibrate.MeasuredPhantom`);
    #: None otherwise.
    measured_phantom: MeasuredPhantom | None = None


def write_flexmap(path: str | Path, fm: FlexmapFile, *, force: bool = False, command: str | None = None) -> None:
    """Write a ``cbctcal-flexmap`` file (layout in docs/FORMAT.md).

    Parameters
    ----------
    path : str or Path
        The output.
    fm : FlexmapFile
        The calibration result (standard errors of angles in radians: written in degrees).
    force : bool
        Whether an existing file may be replaced.
    command : str, optional
        The provenance (root attribute ``command``).

    Raises
    ------
    FormatError
        An output refused (:func:`atomic_h5`).
    """
    with atomic_h5(path, FLEXMAP_SCHEMA, force=force, command=command) as f:
        f.attrs["method"] = fm.method
        f.attrs["bbs_file"] = fm.bbs_file
        write_orbit(f.create_group("geometry"), fm.orbit)
        write_orbit(f.create_group("nominal"), fm.nominal)
        if fm.phantom is not None:
            write_phantom(f.create_group("phantom"), fm.phantom)
        if fm.truth is not None:
            _write_truth(f.create_group("truth"), fm.truth)
        c = f.create_group("calibration")
        c.attrs["flag_names"] = json.dumps({str(k): v for k, v in fm.flag_names.items()})
        c.attrs["summary"] = json.dumps(fm.summary, default=float)
        c.attrs["details"] = json.dumps(fm.details, default=float)
        if fm.accuracy is not None:
            c.attrs["accuracy"] = json.dumps(fm.accuracy, default=float)
        std = fm.std.copy()
        for i, n in enumerate(PARAM_NAMES):
            if n in ANGLE_PARAMS:
                std[:, i] = np.degrees(std[:, i])
        put(c, "std", std, "mm or deg", columns=",".join(PARAM_NAMES),
            description="one-sigma standard error of each RTK parameter (angles in deg)")
        put(c, "corr", fm.corr, "1", description="parameter correlation matrix per view")
        put(c, "residual_rms", fm.rms_px, "px", description="RMS BB reprojection residual")
        put(c, "residual_max", fm.max_px, "px", description="largest BB reprojection residual")
        put(c, "chi2", fm.chi2, "1", description="sum of squared sigma-normalised residuals")
        put(c, "n_bbs", fm.n_bbs.astype(np.int32), "1", description="BBs used")
        put(c, "flags", fm.flags.astype(np.int32), "1", description="bit mask, see attribute flag_names")
        phys = fm.orbit.physical()
        pg = c.create_group("physical")
        for k, v in phys.items():
            ang = k in ("eta", "theta", "phi", "gantry_angle")
            put(pg, k, np.degrees(v) if ang else v,
                "deg" if ang else ("px" if k.startswith("piercing") else "mm"))
        vg = c.create_group("per_view")
        for k, v in fm.per_view.items():
            put(vg, k, np.asarray(v), fm.per_view_units.get(k, "mm"))
        if fm.measured_phantom is not None:
            _write_measured_phantom(f.create_group("phantom_measured"), fm.measured_phantom)


def _write_measured_phantom(g: h5py.Group, mp: MeasuredPhantom) -> None:
    g.attrs["gauge"] = str(mp.gauge)
    g.attrs["report"] = json.dumps(mp.report, default=float)
    put(g, "bb_positions", np.asarray(mp.points, float), "mm",
        description="measured BB centres, calibration frame (the input phantom as placed)")
    put(g, "bb_positions_nominal", np.asarray(mp.nominal_points, float), "mm",
        description="the input phantom's BB centres, same frame")
    put(g, "bb_std", np.asarray(mp.std, float), "mm", description="one-sigma per coordinate")
    put(g, "bb_cov", np.asarray(mp.cov, float), "mm^2", description="3x3 covariance per BB")
    if mp.cov_full is not None:
        put(g, "bb_cov_full", np.asarray(mp.cov_full, float), "mm^2",
            description="joint covariance of all BB coordinates (3M x 3M: x, y, z of BB 0, then BB 1, ...)")
    put(g, "bb_labels", np.asarray(mp.labels, np.int32), "1")
    put(g, "residual", np.asarray(mp.residual_px, float), "px",
        description="2-D reprojection residual of every observation (views x BBs), NaN where not observed")
    put(g, "excluded", np.asarray(mp.excluded, np.int8), "1",
        description="1 where an observation did not fit and was excluded")


def _read_measured_phantom(g: h5py.Group, p: str, n_views: int) -> MeasuredPhantom:
    from .calibrate import MeasuredPhantom  # calibrate owns the type; io stores it (no import at module level)

    pts = _get(g, "bb_positions", p, shape=(None, 3), finite=True)
    m = pts.shape[0]
    return MeasuredPhantom(
        points=pts, nominal_points=_get(g, "bb_positions_nominal", p, shape=(m, 3), finite=True),
        std=_get(g, "bb_std", p, shape=(m, 3)), cov=_get(g, "bb_cov", p, shape=(m, 3, 3)),
        cov_full=_get(g, "bb_cov_full", p, shape=(3 * m, 3 * m)) if "bb_cov_full" in g else None,
        labels=_get(g, "bb_labels", p, shape=(m, 2), kind="integer").astype(int),
        residual_px=_get(g, "residual", p), excluded=_get(g, "excluded", p, shape=(n_views, m), kind="flag").astype(bool),
        gauge=_attr_str(g, "gauge", p), report=_attr_json(g, "report", p))


@_reader
def read_flexmap(path: str | Path) -> FlexmapFile:
    """A ``cbctcal-flexmap`` file, checked (docs/FORMAT.md).

    Parameters
    ----------
    path : str or Path
        The flexmap file (``cbctcal calibrate``'s output).

    Returns
    -------
    FlexmapFile
        The calibrated and nominal orbits, per-view standard errors, residuals and flags.
    """
    p = str(path)
    with open_h5(path, FLEXMAP_SCHEMA) as f:
        if "calibration" not in f or "geometry" not in f:
            raise FormatError(f"{p}: missing /calibration or /geometry")
        c = _group(f, "calibration", p)
        orbit = read_orbit(_group(f, "geometry", p, what="the calibrated orbit"), p)
        nominal = read_orbit(_group(f, "nominal", p, what="the nominal orbit"), p)
        n = len(orbit)
        if len(nominal) != n:
            raise FormatError(f"{p}: /geometry has {n} views but /nominal {len(nominal)}")
        std = _get(c, "std", p, shape=(n, 9)).astype(float)
        for i, name in enumerate(PARAM_NAMES):
            if name in ANGLE_PARAMS:
                std[:, i] = np.radians(std[:, i])
        vg = _opt_group(c, "per_view", p)
        per_view = {k: _get(vg, k, p) for k in vg} if vg is not None else {}
        units = {k: str(vg[k].attrs.get("units", "")) for k in vg} if vg is not None else {}
        acc = _attr_json(c, "accuracy", p) if "accuracy" in c.attrs else None
        flag_names = {}
        for k, v in _attr_json(c, "flag_names", p).items():
            try:
                flag_names[int(k)] = v
            except ValueError:
                raise FormatError(f"{p}: /calibration attribute 'flag_names' has a key {k!r} that is not a bit number") from None
        ph, tr, mp = (_opt_group(f, k, p) for k in ("phantom", "truth", "phantom_measured"))
        return FlexmapFile(
            orbit=orbit, nominal=nominal, method=_attr_str(f, "method", p), std=std,
            corr=_get(c, "corr", p, shape=(n, 9, 9)), rms_px=_get(c, "residual_rms", p, shape=(n,)),
            max_px=_get(c, "residual_max", p, shape=(n,)), chi2=_get(c, "chi2", p, shape=(n,)),
            n_bbs=_get(c, "n_bbs", p, shape=(n,), kind="integer").astype(int),
            flags=_get(c, "flags", p, shape=(n,), kind="integer").astype(int), flag_names=flag_names,
            summary=_attr_json(c, "summary", p), per_view=per_view, per_view_units=units, accuracy=acc,
            details=_attr_json(c, "details", p), phantom=read_phantom(ph, p) if ph is not None else None,
            truth=_read_truth(tr, p) if tr is not None else None, bbs_file=_attr_str(f, "bbs_file", p),
            provenance=provenance(f), measured_phantom=_read_measured_phantom(mp, p, n) if mp is not None else None)


# --------------------------------------------------------------------------------------------
# Volume files (reconstruct -> qa)
# --------------------------------------------------------------------------------------------

VOLUME_SCHEMA = "cbctcal-volume"
VOLUME_AXES = ("array [k, j, i] = world (x, y, z) = origin + (i, j, k) * spacing, mm (ITK/RTK order); "
               "rotation axis y, so an axial slice is volume[:, j, :]")


@dataclass
class VolumeFile:
    """A reconstructed volume: ``data`` (nz, ny, nx) in 1/mm, ``spacing`` and ``origin`` (x, y, z) mm."""

    data: np.ndarray
    spacing: np.ndarray
    origin: np.ndarray
    orbit: Orbit
    geometry_source: str
    settings: dict
    phantom: Phantom | None = None
    truth: Truth | None = None
    scan_file: str = ""
    provenance: dict = field(default_factory=dict)


def write_volume(path: str | Path, vf: VolumeFile, *, force: bool = False, command: str | None = None) -> None:
    """Write a ``cbctcal-volume`` file (layout in docs/FORMAT.md, :func:`volume_layout`), atomically.

    Parameters
    ----------
    path : str or Path
        The output.
    vf : VolumeFile
        The volume (1/mm, written as float32), its grid (mm) and orbit.
    force : bool
        Whether an existing file may be replaced.
    command : str, optional
        The provenance (root attribute ``command``).

    Raises
    ------
    FormatError
        An output refused (:func:`atomic_h5`).
    """
    with atomic_h5(path, VOLUME_SCHEMA, force=force, command=command) as f:
        volume_layout(f, vf, data=vf.data)


def volume_layout(f: h5py.File, vf: VolumeFile, *, data=None, shape=None, chunks=True) -> h5py.Dataset:
    """The groups and attributes of a ``cbctcal-volume`` file and its ``/volume`` dataset: ``data``
    written at once, or (``shape``, ``chunks``) an empty one that a caller fills slab by slab.

    Parameters
    ----------
    f : h5py.File
        A new ``cbctcal-volume`` file (:func:`atomic_h5`).
    vf : VolumeFile
        Its grid, orbit, settings and provenance (``vf.data`` is not read here).
    data : array_like, optional
        The volume (nz, ny, nx), 1/mm; written at once.
    shape : tuple of 3 int, optional
        Without ``data``: the shape of the empty dataset.
    chunks : bool or tuple
        Without ``data``: its HDF5 chunks (True: h5py chooses).

    Returns
    -------
    h5py.Dataset
        ``/volume``, float32, gzip-compressed.
    """
    f.attrs["scan_file"] = vf.scan_file
    f.attrs["geometry_source"] = vf.geometry_source
    f.attrs["settings"] = json.dumps(vf.settings, default=float)
    if data is not None:
        ds = f.create_dataset("volume", data=np.asarray(data, np.float32), chunks=True, compression="gzip",
                              compression_opts=1, shuffle=True)
    else:
        ds = f.create_dataset("volume", shape=shape, dtype=np.float32, chunks=chunks, compression="gzip",
                              compression_opts=1, shuffle=True)
    ds.attrs["units"] = "1/mm"
    ds.attrs["axes"] = VOLUME_AXES
    put(f, "spacing", np.asarray(vf.spacing, float), "mm", axes="x, y, z")
    put(f, "origin", np.asarray(vf.origin, float), "mm", axes="x, y, z",
        description="world position of the centre of voxel [0, 0, 0]")
    write_orbit(f.create_group("geometry"), vf.orbit)
    if vf.phantom is not None:
        write_phantom(f.create_group("phantom"), vf.phantom)
    if vf.truth is not None:
        _write_truth(f.create_group("truth"), vf.truth)
    return ds


@_reader
def read_volume(path: str | Path) -> VolumeFile:
    """A ``cbctcal-volume`` file, checked, its data read into memory (docs/FORMAT.md).

    Parameters
    ----------
    path : str or Path
        The volume file (``cbctcal reconstruct``'s output).

    Returns
    -------
    VolumeFile
        The volume (nz, ny, nx) in 1/mm on its grid, and the orbit it was reconstructed with.
    """
    p = str(path)
    with open_h5(path, VOLUME_SCHEMA) as f:
        if "volume" not in f:
            raise FormatError(f"{p}: no /volume dataset")
        data = _get(f, "volume", p, shape=(None, None, None))
        if data.dtype.kind != "f":
            data = data.astype(np.float32)
        spacing = _get(f, "spacing", p, shape=(3,), finite=True).astype(float)
        origin = _get(f, "origin", p, shape=(3,), finite=True).astype(float)
        if not np.all((spacing > 0) & (spacing <= 1e3)):
            raise FormatError(f"{p}: /spacing must be 3 positive voxel sizes up to 1000 mm, got {spacing.tolist()}")
        ph, tr = _opt_group(f, "phantom", p), _opt_group(f, "truth", p)
        return VolumeFile(data, spacing, origin, read_orbit(_group(f, "geometry", p, what="the orbit"), p),
                          _attr_str(f, "geometry_source", p), _attr_json(f, "settings", p),
                          read_phantom(ph, p) if ph is not None else None,
                          _read_truth(tr, p) if tr is not None else None,
                          _attr_str(f, "scan_file", p), provenance(f))


def write_tiff_stack(path: str | Path, data: np.ndarray, spacing, *, force: bool = False) -> None:
    """Axial slices (constant y) as a float32 multi-page TIFF with ImageJ spacing metadata, atomically.

    Page j is ``data[:, j, :]`` (rows z, columns x); resolution in pixels per mm.

    Parameters
    ----------
    path : str or Path
        The output.
    data : ndarray, (nz, ny, nx)
        The volume, 1/mm.
    spacing : sequence of 3 float
        Voxel size (x, y, z), mm.
    force : bool
        Whether an existing file may be replaced.

    Raises
    ------
    FormatError
        An output refused (:func:`atomic_path`).
    """
    import tifffile

    with atomic_path(path, force) as tmp:
        stack = np.ascontiguousarray(np.transpose(np.asarray(data, np.float32), (1, 0, 2)))
        sx, sy, sz = (float(x) for x in spacing)
        tifffile.imwrite(tmp, stack, imagej=True, resolution=(1.0 / sx, 1.0 / sz),
                         metadata={"spacing": sy, "unit": "mm", "axes": "ZYX"})

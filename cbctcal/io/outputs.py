"""Outputs: the checks every command makes before it writes (:func:`check_outputs`: symbolic links,
devices, outputs that are inputs) and atomic writes (:func:`atomic_outputs`, :func:`atomic_path`,
:func:`write_text`, :func:`write_json`): a temporary file beside the target, renamed into place only
when complete (``docs/FORMAT.md``)."""

from __future__ import annotations

import errno
import json
import os
import signal
import stat
import tempfile
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from .common import FormatError, display_name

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

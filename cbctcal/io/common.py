"""What every cbctcal file shares: the schemas and their versions, :class:`FormatError`, the
provenance a file records (:func:`command_line`, :func:`provenance`) and opening a file for reading
(:func:`file_schema`, :func:`open_h5`, :func:`file_reader`). Layout: ``docs/FORMAT.md``."""

from __future__ import annotations

import errno
import hashlib
import json
import os
import shlex
from pathlib import Path

import h5py
import numpy as np

from .. import __version__
from ..errors import CbctcalError, one_line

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


def file_reader(fn):
    """A reader's last line of defence: anything a damaged or hand-edited file makes h5py, numpy or
    json raise below it becomes one :class:`FormatError` line naming the file (the specific checks
    of :func:`read_dataset` and friends name the dataset too).

    Parameters
    ----------
    fn : callable
        A reader whose first argument is the file's path.

    Returns
    -------
    callable
        ``fn`` wrapped: the same arguments and result, its unexpected errors one :class:`FormatError`.
    """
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


def sha256_file(path: str | Path) -> str:
    """The SHA-256 of a file's bytes.

    Parameters
    ----------
    path : str or Path
        The file.

    Returns
    -------
    str
        Hex digest.
    """
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()

"""New HDF5 files written atomically (:func:`atomic_h5`, with the root attributes of ``docs/FORMAT.md``)
through a sink that turns a full disk into one error line (:class:`_H5Sink`,
:func:`raise_if_write_failed`)."""

from __future__ import annotations

import datetime as _dt
import os
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import h5py

from .. import __version__
from .common import LIBRARY_COMMAND, SCHEMA_VERSIONS
from .outputs import atomic_path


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

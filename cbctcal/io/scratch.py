"""The slab path's scratch file (``reconstruct --slab``, ``--scratch``; docs/RECONSTRUCT.md): the
filtered projections, written once by the filtering pass and read, a slab's detector rows at a
time, by every backprojection task. A temporary HDF5 file of one dataset, ``filtered`` (views x
rows x cols, float32, contiguous), made beside the output or in the ``--scratch`` folder:
:func:`scratch_file`, :func:`check_scratch_space`, :func:`create_filtered`, :func:`open_filtered`.
"""

from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import h5py
import numpy as np

from ..geometry import Orbit
from ..grid import ReconstructionError


def scratch_file(output: str | Path, scratch: str | Path | None) -> Path:
    """A new empty temporary file for the filtered projections: in ``scratch`` if given, else beside
    ``output`` (the temporary folder for a device or FIFO).

    Parameters
    ----------
    output : str or Path
        The volume the reconstruction writes (names the file, and its folder is the default).
    scratch : str or Path, optional
        The folder to make it in (``--scratch``).

    Returns
    -------
    Path
        The file, ``.OUTPUT.filtered.XXXXXXXX.h5``, created empty; the caller removes it.

    Raises
    ------
    ReconstructionError
        ``scratch`` not a folder, or no file can be created there.
    """
    import os
    import stat
    import tempfile

    out = Path(output)
    if scratch is not None:
        folder = Path(scratch)
        if not folder.is_dir():
            raise ReconstructionError(f"--scratch {scratch}: not a folder")
    else:
        try:
            regular = not stat.S_ISCHR(os.stat(out).st_mode) and not stat.S_ISFIFO(os.stat(out).st_mode)
        except OSError:
            regular = True
        folder = out.resolve().parent if regular else Path(tempfile.gettempdir())
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{out.name[:100]}.filtered.", suffix=".h5", dir=folder)
    except OSError as e:
        raise ReconstructionError(f"cannot create the filtered projections' temporary file in {folder}: "
                                  f"{e.strerror or e} (choose another --scratch)") from None
    os.close(fd)
    return Path(tmp)


def check_scratch_space(path: Path, orbit: Orbit) -> None:
    """Refuse a scratch folder without the disk space the filtered projections of ``orbit`` need
    (views x rows x cols x 4 bytes, 2 % more for the file's own structures).

    Parameters
    ----------
    path : Path
        The scratch file (:func:`scratch_file`); its folder is checked.
    orbit : Orbit
        The views and the panel whose projections it will hold.

    Raises
    ------
    ReconstructionError
        Less free space than that.
    """
    import shutil

    det = orbit.detector
    need = float(len(orbit)) * det.n_u * det.n_v * 4 * 1.02
    free = shutil.disk_usage(path.parent).free
    if need > free:
        raise ReconstructionError(f"the filtered projections need {need / 1e9:.3g} GB in {path.parent}, "
                                  f"only {free / 1e9:.3g} GB free (choose another --scratch)")


@contextmanager
def create_filtered(path: str | Path, shape: tuple[int, int, int]) -> Iterator[h5py.Dataset]:
    """The scratch file made anew (created or truncated) with an empty ``filtered`` dataset to fill
    view by view: float32, contiguous (a slab's rows of a view are one run of the file, read with
    no chunk index, chunk cache or B-tree to hold).

    Parameters
    ----------
    path : str or Path
        The scratch file (:func:`scratch_file`).
    shape : tuple of 3 int
        (views, rows, cols).

    Yields
    ------
    h5py.Dataset
        ``filtered``, in mm (the file is closed when the block ends).
    """
    with h5py.File(path, "w") as f:
        ds = f.create_dataset("filtered", shape=shape, dtype=np.float32)
        ds.attrs["units"] = "mm"
        ds.attrs["description"] = ("cosine-, redundancy-weighted, ramp-filtered projections times dbeta SID SDD "
                                   "(backprojected with 1/U^2 they give 1/mm); temporary")
        yield ds


@contextmanager
def open_filtered(path: str | Path) -> Iterator[h5py.Dataset]:
    """The scratch file's ``filtered`` dataset, for reading (on whichever machine runs a slab).

    Parameters
    ----------
    path : str or Path
        The scratch file (:func:`create_filtered`).

    Yields
    ------
    h5py.Dataset
        ``filtered`` (views x rows x cols); the file is closed when the block ends.

    Raises
    ------
    ReconstructionError
        A file this machine cannot read (the message names the host).
    """
    try:
        f = h5py.File(path, "r")
    except OSError as e:  # FileNotFoundError among them
        import socket

        raise ReconstructionError(f"{socket.gethostname()} cannot read the filtered projections {path} "
                                  f"({e.__class__.__name__}): every worker needs a path it can read "
                                  "(--scratch on a shared file system)") from None
    with f:
        yield f["filtered"]

"""Volume files (``cbctcal-volume``, reconstruct -> qa; ``docs/FORMAT.md``): :class:`VolumeFile`,
:func:`write_volume`, :func:`volume_layout` (and :func:`empty_volume` for the slab path),
:func:`read_volume`, and the ImageJ TIFF stack (:func:`write_tiff_stack`)."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from ..geometry import Orbit
from ..phantom import Phantom
from .common import FormatError, file_reader, open_h5, provenance
from .datasets import attr_json, attr_str, optional_group, put, read_dataset, require_group
from .groups import read_orbit, read_phantom, write_orbit, write_phantom
from .outputs import atomic_path
from .scan import Truth, read_truth, write_truth
from .sink import atomic_h5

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
        write_truth(f.create_group("truth"), vf.truth)
    return ds


def empty_volume(f: h5py.File, vf: VolumeFile, shape: tuple[int, int, int],
                 chunks: tuple[int, int, int]) -> h5py.Dataset:
    """An empty ``/volume`` of a new ``cbctcal-volume`` file, with the file's groups and attributes
    (:func:`volume_layout`), to fill slab by slab (``reconstruct --slab``). Reopened without a chunk
    cache: a slab covers whole chunks, each compressed and written once, and HDF5's cache would only
    hold (and fragment) some 10 MB the slab path's peak does not need.

    Parameters
    ----------
    f : h5py.File
        A new ``cbctcal-volume`` file (:func:`atomic_h5`).
    vf : VolumeFile
        Its grid, orbit, settings and provenance (``vf.data`` is not read here).
    shape : tuple of 3 int
        The volume's (nz, ny, nx).
    chunks : tuple of 3 int
        Its HDF5 chunks (chunks that never straddle two slabs).

    Returns
    -------
    h5py.Dataset
        ``/volume``, float32, gzip-compressed, without a chunk cache.
    """
    name = volume_layout(f, vf, shape=shape, chunks=chunks).name
    dapl = h5py.h5p.create(h5py.h5p.DATASET_ACCESS)
    dapl.set_chunk_cache(0, 0, 1.0)
    return h5py.Dataset(h5py.h5d.open(f.id, name.encode(), dapl))


@file_reader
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
        data = read_dataset(f, "volume", p, shape=(None, None, None))
        if data.dtype.kind != "f":
            data = data.astype(np.float32)
        spacing = read_dataset(f, "spacing", p, shape=(3,), finite=True).astype(float)
        origin = read_dataset(f, "origin", p, shape=(3,), finite=True).astype(float)
        if not np.all((spacing > 0) & (spacing <= 1e3)):
            raise FormatError(f"{p}: /spacing must be 3 positive voxel sizes up to 1000 mm, got {spacing.tolist()}")
        ph, tr = optional_group(f, "phantom", p), optional_group(f, "truth", p)
        return VolumeFile(data, spacing, origin, read_orbit(require_group(f, "geometry", p, what="the orbit"), p),
                          attr_str(f, "geometry_source", p), attr_json(f, "settings", p),
                          read_phantom(ph, p) if ph is not None else None,
                          read_truth(tr, p) if tr is not None else None,
                          attr_str(f, "scan_file", p), provenance(f))


def write_tiff_stack(path: str | Path, data, spacing, *, force: bool = False,
                     slabs: list[tuple[int, int]] | None = None) -> None:
    """Axial slices (constant y) as a float32 multi-page TIFF with ImageJ spacing metadata, atomically:
    the package's one TIFF writer (``reconstruct --tiff``, in memory or slab by slab).

    Page j is ``data[:, j, :]`` (rows z, columns x); resolution in pixels per mm. The pages are
    written one at a time, read from ``data`` one slab of y at a time.

    Parameters
    ----------
    path : str or Path
        The output.
    data : ndarray or h5py.Dataset, (nz, ny, nx)
        The volume, 1/mm (an array, or a volume file's ``/volume`` being written slab by slab).
    spacing : sequence of 3 float
        Voxel size (x, y, z), mm.
    force : bool
        Whether an existing file may be replaced.
    slabs : list of (int, int), optional
        The ranges ``j0 <= j < j1`` of y read at a time (default: all of it at once).

    Raises
    ------
    FormatError
        An output refused (:func:`atomic_path`).
    """
    import tifffile

    if not isinstance(data, h5py.Dataset):
        data = np.asarray(data, np.float32)
    nz, ny, nx = data.shape
    sx, sy, sz = (float(x) for x in spacing)
    with atomic_path(path, force) as tmp:
        tifffile.imwrite(tmp, _tiff_pages(data, [(0, ny)] if slabs is None else slabs), shape=(ny, nz, nx),
                         dtype=np.float32, imagej=True, resolution=(1.0 / sx, 1.0 / sz),
                         metadata={"spacing": sy, "unit": "mm", "axes": "ZYX"})


def _tiff_pages(data, slabs):
    """The axial slices ``data[:, j, :]`` as float32, read one slab at a time."""
    for j0, j1 in slabs:
        block = data[:, j0:j1, :]
        for j in range(j1 - j0):
            yield np.ascontiguousarray(block[:, j, :], dtype=np.float32)

"""Scan files (``cbctcal-scan``, ``docs/FORMAT.md``): :class:`ScanWriter` and :func:`write_scan`,
:func:`read_scan_info` (:class:`ScanInfo`, with a simulation's :class:`Truth`) and
:func:`iter_projections`."""

from __future__ import annotations

import json
import os
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import h5py
import numpy as np

from ..errors import one_line
from ..geometry import Orbit
from ..phantom import Phantom
from .common import SCAN_SCHEMA, FormatError, file_reader, open_h5, provenance
from .datasets import attr_json, attr_str, optional_group, put, read_dataset, require_group
from .groups import read_orbit, read_phantom, write_orbit, write_phantom
from .sink import atomic_h5, raise_if_write_failed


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
    #: The panel's defective pixels (rows, cols), True = defective (``/defects``, made by ``cbctcal
    #: import``); None: the file has no map (no pixel known defective).
    defects: np.ndarray | None = None
    #: The pixels of each cause of ``defects`` (``total``, ``dead``, ``bright``, ``hot``, ``noisy``,
    #: ``file``: cbctcal.importers.defect_map); empty without a map.
    defect_counts: dict = field(default_factory=dict)
    #: What ``cbctcal import`` did (the ``/import`` group's settings: input, corrections, geometry;
    #: docs/FORMAT.md); empty for a scan cbctcal simulated (or one whose settings cannot be read).
    import_settings: dict = field(default_factory=dict)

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

    def defects(self, mask: np.ndarray, counts: dict) -> None:
        """The ``/defects`` dataset: the panel's defective pixels (docs/FORMAT.md).

        Parameters
        ----------
        mask : ndarray (rows, cols) of bool
            True where a pixel is defective, in the stored projections' orientation.
        counts : dict
            The pixels of each cause (``total``, ``dead``, ...), kept as the JSON attribute ``counts``.
        """
        det_shape = self.ds.shape[1:]
        mask = np.asarray(mask, bool)
        if mask.shape != det_shape:
            raise ValueError(f"defect map {mask.shape} does not match the projections' {det_shape}")
        ds = self.f.create_dataset("defects", data=mask.astype(np.uint8), compression="gzip",
                                   compression_opts=_SCAN_GZIP_LEVEL, shuffle=True)
        ds.attrs["units"] = "1"
        ds.attrs["axes"] = "row (v), column (u)"
        ds.attrs["description"] = ("1 = defective pixel: interpolated from its neighbours in /projections, "
                                   "given zero weight in the BB fits")
        ds.attrs["counts"] = json.dumps({k: int(v) for k, v in counts.items()})

    def truth(self, truth: Truth) -> None:
        """The ``/truth`` group of a simulated scan.

        Parameters
        ----------
        truth : Truth
            The true orbit, the BBs' true centres and the flex.
        """
        write_truth(self.f.create_group("truth"), truth)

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


@file_reader
def read_scan_info(path: str | Path) -> ScanInfo:
    """A ``cbctcal-scan`` file's metadata, checked, without its projections (docs/FORMAT.md).

    Parameters
    ----------
    path : str or Path
        The scan file.

    Returns
    -------
    ScanInfo
        Kind, I0, nominal orbit, phantom, the truth of a simulated scan (None otherwise) and the
        defect map (``defects``, None without one); :func:`iter_projections` reads the projections.
    """
    from ..validate import I0_MAX, ValidationError, check_number

    with open_h5(path, SCAN_SCHEMA) as f:
        p = str(path)
        ds = _projections(f, p)
        kind = attr_str(ds, "kind", p, "intensity")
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
        nominal = read_orbit(require_group(f, "geometry", p, what="the nominal orbit"), p)
        if ds.shape != (len(nominal), nominal.detector.n_v, nominal.detector.n_u):
            raise FormatError(f"{p}: projections {ds.shape} do not match the geometry "
                              f"({len(nominal)} views of {nominal.detector.n_v} x {nominal.detector.n_u})")
        g = optional_group(f, "phantom", p)
        phantom = read_phantom(g, p) if g is not None else None
        g = optional_group(f, "truth", p)
        truth = read_truth(g, p) if g is not None else None
        g = optional_group(f, "simulation", p)
        sim = attr_json(g, "settings", p) if g is not None else {}
        defects, counts = None, {}
        if "defects" in f:
            m = read_dataset(f, "defects", p, shape=(nominal.detector.n_v, nominal.detector.n_u), kind="flag")
            defects = np.asarray(m) != 0
            counts = attr_json(f["defects"], "counts", p) if "counts" in f["defects"].attrs else {}
            if not isinstance(counts, dict):
                raise FormatError(f"{p}: /defects attribute 'counts' must be a JSON object")
            counts.setdefault("total", int(defects.sum()))
        return ScanInfo(Path(path), kind, i0, nominal, phantom, truth, sim, provenance(f), defects, counts,
                        _import_settings(f))


def _import_settings(f: h5py.File) -> dict:
    """The ``/import`` group's settings, parsed; empty when absent or not a JSON object (they only
    describe what the import did: a scan without them is read all the same)."""
    raw = f["import"].attrs.get("settings") if "import" in f else None
    try:
        st = json.loads(raw) if raw is not None else {}
    except (TypeError, ValueError):
        return {}
    return st if isinstance(st, dict) else {}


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


def write_truth(g: h5py.Group, truth: Truth) -> None:
    """Write a simulation's truth (true orbit, exact BB projections, flex map) into a group.

    Parameters
    ----------
    g : h5py.Group
        The (new, empty) ``/truth`` group.
    truth : Truth
        What to write.
    """
    write_orbit(g.create_group("geometry"), truth.orbit)
    put(g, "bb_uv", truth.bb_uv, "px", description="exact projection of each BB centre (u, v), view x BB x 2")
    fm = g.create_group("flexmap")
    fm.attrs["model"] = json.dumps(truth.flex_model)
    for k, v in truth.flexmap.items():
        put(fm, k, v, "deg" if k in ("eta", "theta", "phi") else "mm")


def read_truth(t: h5py.Group, p: str) -> Truth:
    """Read a simulation's truth written by :func:`write_truth`.

    Parameters
    ----------
    t : h5py.Group
        The ``/truth`` group.
    p : str
        The file, as messages name it.

    Returns
    -------
    Truth
        The true orbit, the exact BB projections and the flex map.
    """
    orbit = read_orbit(require_group(t, "geometry", p, what="the true orbit"), p)
    bb_uv = read_dataset(t, "bb_uv", p, shape=(len(orbit), None, 2))
    fm = optional_group(t, "flexmap", p)
    flex = {k: read_dataset(fm, k, p, shape=(len(orbit),)) for k in fm} if fm is not None else {}
    return Truth(orbit, bb_uv, flex, attr_json(fm, "model", p) if fm is not None else {})

"""qa on whole volumes: several regions of one reconstruction (:func:`qa_regions`) or
``cbctcal-volume`` files (:func:`qa_volume`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import CbctcalError
from ..grid import Volume
from ..phantom import Phantom
from .bbs import measure_bbs
from .settings import QAError, QASettings
from .verdicts import QAReport, Tolerances, evaluate
from .wire import measure_wire, moved_wire, world_wire


def qa_regions(regions, phantom: Phantom, tolerances: Tolerances | None = None, *, settings: QASettings | None = None,
               wire_index: int = 0, input: str = "", info: dict | None = None, names=None) -> QAReport:
    """Wire and BB measurements on one or more volumes of the same reconstruction, with verdicts.

    ``regions``: list of ``(data, grid)``. Each BB, and the wire, is measured in the region of the
    finest voxel that holds it. The wire is looked for where the BBs' rigid fit puts it (the model
    position if there is no fit).

    Parameters
    ----------
    regions : list of (numpy.ndarray, Volume)
        The volumes (nz, ny, nx), 1/mm, with their grids.
    phantom : Phantom
        The phantom imaged (its BBs and wires, in its pose).
    tolerances : Tolerances or None
        The limits (None: nothing checked).
    settings : QASettings or None
        How the measurements are made (default: :class:`QASettings`).
    wire_index : int
        Which of the phantom's wires to measure.
    input : str
        What was measured, as the report names it.
    info : dict or None
        More keys for the report's top level.
    names : list of str or None
        A name for each region (default ``"region i"``), for the notes.

    Returns
    -------
    QAReport

    Raises
    ------
    QAError
        Neither the wire nor any BB found, or the wire is not along the rotation axis.
    """
    s = settings or QASettings()
    order = sorted(range(len(regions)), key=lambda i: min(regions[i][1].spacing))
    regs = [regions[i] for i in order]
    names = [names[i] for i in order] if names is not None else [f"region {i}" for i in order]
    bbs = measure_bbs(None, None, phantom, rois=regs, search_radius=s.bb_search_radius, min_snr=s.bb_min_snr,
                      min_contrast=s.bb_min_contrast)
    wire, wire_from, wire_grid = None, None, None
    if phantom.wires:
        w = moved_wire(world_wire(phantom, wire_index), bbs.rotation_matrix, bbs.translation_mm)
        centres = phantom.world_bbs() @ bbs.rotation_matrix.T + bbs.translation_mm
        for (data, grid), nm in zip(regs, names):  # finest first: the first that holds the wire
            r = measure_wire(data, grid, w, bb_centres=centres, bb_radii=phantom.bb_diameters / 2, settings=s)
            if wire is None or (wire.n_ok == 0 and r.n_ok > 0):
                wire, wire_from, wire_grid = r, nm, grid
            if wire.n_ok:
                break
    if (wire is None or wire.n_ok == 0) and bbs.n_found == 0:
        what = "the wire nor any BB" if phantom.wires else "any BB (and the phantom has no wire)"
        why = "; ".join(f"{k} ({v})" for k, v in ({**(wire.reasons if wire else {}), **bbs.reasons}).items())
        raise QAError(f"{input or 'the volume'}: found neither {what} of phantom '{phantom.name}' "
                      f"(is it a reconstruction of this phantom that covers it? {why})")
    if wire is not None and wire.n_ok:
        vox = min(wire_grid.spacing[0], wire_grid.spacing[2])
        if wire.stats("fwhm")["mean"] < 2 * vox:
            wire.notes.append(f"the FWHM is less than 2 voxels ({vox:g} mm): reconstruct the wire on a finer grid "
                              "for a reliable FWHM and MTF")
        if len(regs) > 1:
            wire.notes.append(f"wire measured in {wire_from}")
    return evaluate(wire, bbs, tolerances, input=input, info=info, min_slice_fraction=s.min_slice_fraction,
                    min_bb_fraction=s.min_bb_fraction)


def check_volume(vf, path) -> Volume:
    """The checks :func:`qa_volume` makes of a volume before measuring it: finite values and a grid
    of positive finite voxels (``cbctcal report --volume`` applies the same).

    Parameters
    ----------
    vf : VolumeFile
        The volume, read (:func:`cbctcal.io.read_volume`).
    path : str or Path
        Its file, for messages.

    Returns
    -------
    Volume
        Its grid.

    Raises
    ------
    QAError
        NaN or infinity in the volume, or a bad grid.
    """
    if not np.all(np.isfinite(vf.data)):
        raise QAError(f"{path}: the volume contains NaN or infinity")
    try:
        return Volume(tuple(int(x) for x in vf.data.shape), tuple(float(x) for x in vf.spacing),
                      tuple(float(x) for x in vf.origin))
    except CbctcalError as e:
        raise QAError(f"{path}: {e}") from None


def qa_volume(paths, tolerances: Tolerances | None = None, *, phantom: Phantom | None = None,
              settings: QASettings | None = None, wire_index: int = 0) -> QAReport:
    """QA of one or more ``cbctcal-volume`` files of one reconstruction (e.g. a fine region about the
    wire and a coarser one holding the BBs); the phantom stored in the first, unless given.

    Parameters
    ----------
    paths : str, Path or list of them
        The ``cbctcal-volume`` files.
    tolerances : Tolerances or None
        The limits (None: nothing checked).
    phantom : Phantom or None
        The phantom, instead of the one the volumes store.
    settings : QASettings or None
        How the measurements are made (default: :class:`QASettings`).
    wire_index : int
        Which of the phantom's wires to measure.

    Returns
    -------
    QAReport
        As :func:`qa_regions`, with the volumes' provenance in its ``info``.

    Raises
    ------
    QAError
        No volume, a volume with NaN or infinity or a bad grid, no phantom, volumes of different
        geometries, or nothing found (:func:`qa_regions`).
    FormatError
        A file that is not a readable ``cbctcal-volume`` file (:func:`cbctcal.io.read_volume`).
    """
    from ..io import read_volume

    paths = [paths] if isinstance(paths, (str, Path)) else list(paths)
    if not paths:
        raise QAError("no volume given")
    regions, vols = [], []
    for path in paths:
        vf = read_volume(path)
        regions.append((vf.data, check_volume(vf, path)))
        vols.append(vf)
    ph = phantom or next((v.phantom for v in vols if v.phantom is not None), None)
    if ph is None:
        raise QAError(f"{paths[0]}: the volume names no phantom; give one with --phantom")
    geos = {v.geometry_source for v in vols}
    if len(geos) > 1:
        raise QAError(f"the volumes were reconstructed with different geometries ({', '.join(sorted(geos))})")
    one = len(paths) == 1
    info = {"input_created": vols[0].provenance.get("created") if one else [v.provenance.get("created") for v in vols],
            "input_command": vols[0].provenance.get("command") if one else [v.provenance.get("command") for v in vols],
            "geometry": vols[0].geometry_source, "phantom": ph.name,
            "voxel_mm": list(regions[0][1].spacing) if one else [list(g.spacing) for _, g in regions],
            "volume_xyz": ([regions[0][1].shape[2], regions[0][1].shape[1], regions[0][1].shape[0]] if one else
                           [[g.shape[2], g.shape[1], g.shape[0]] for _, g in regions])}
    label = str(paths[0]) if one else ", ".join(str(p) for p in paths)
    rep = qa_regions(regions, ph, tolerances, settings=settings, wire_index=wire_index, input=label, info=info,
                     names=[str(p) for p in paths])
    if not one:
        rep.info["inputs"] = [str(p) for p in paths]
    return rep

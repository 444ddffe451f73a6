"""``cbctcal reconstruct``: FDK reconstruction of a scan with the geometry of every view
(:mod:`cbctcal.reconstruct`)."""

from __future__ import annotations

from pathlib import Path

import click

from .common import (LibraryHelp, LibraryChoice, command_provenance, common_options, library_option, progress_bar,
                     report, warn)
from .types import Finite


@click.command()
@click.argument("scan", type=click.Path(path_type=Path))
@library_option("--geometry", default=".reconstruct:reconstruct_to_file(geometry)", show_default=True,
                help="'nominal' (the scan's own orbit), 'true' (a simulated scan's truth) or a FLEXMAP.h5 from calibrate.")
@click.option("--size", nargs=3, type=Finite(1, 4096, integer=True), default=None, metavar="NX NY NZ",
              help="Volume size in voxels along x, y (rotation axis), z. Default: the field of view.")
@click.option("--voxel", type=Finite(1e-3, 1000), default=None,
              help="Voxel size, mm. Default: detector pitch at the isocentre.")
@library_option("--center", nargs=3, type=Finite(-1e10, 1e10), default=".reconstruct:reconstruct_to_file(center)",
                show_default=True, metavar="X Y Z", help="Volume centre, mm.")
@library_option("--window", type=LibraryChoice(".reconstruct:WINDOWS"),
                default=".reconstruct:reconstruct_to_file(window)", show_default=True,
                help="Apodisation window of the ramp filter.")
@library_option("--chunk", type=Finite(1, 1024, integer=True), default=".reconstruct:reconstruct_to_file(chunk)",
                show_default=True, help="Views read from the file and backprojected at a time.")
@click.option("--tiff", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Also write the axial slices as a float32 TIFF stack.")
@click.option("--slab", type=Finite(1, 4096, integer=True), default=None, metavar="N",
              help="Build the volume N voxels of y (the rotation axis) at a time, each slab written straight into "
                   "the output: memory of one slab, not the volume (projections filtered once into a temporary "
                   "file, see --scratch).")
@click.option("--scheduler", default=None, metavar="local:N|tcp://HOST:PORT",
              cls=LibraryHelp, help_values={"slab": ".reconstruct:DEFAULT_SLAB"},
              help="Backproject the slabs as Dask tasks: N local worker processes, or a running Dask scheduler "
                   "(its workers must read --scratch). Needs pip install 'cbctcal[dask]'. Slabs of {slab} unless --slab.")
@click.option("--scratch", type=click.Path(file_okay=False, path_type=Path), default=None,
              cls=LibraryHelp, help_values={"slab": ".reconstruct:DEFAULT_SLAB"},
              help="Folder for the slab path's filtered projections (views x rows x cols float32, removed at "
                   "the end). Default: beside the output. Implies slabs (of {slab} unless --slab).")
@common_options
def reconstruct(scan, geometry, size, voxel, center, window, chunk, tiff, slab, scheduler, scratch, output, force,
                quiet, as_json):
    """FDK reconstruction of a scan with the geometry of every view as given.

    The result is attenuation per mm in a cbctcal-volume file (array z, y, x; rotation axis y, so
    an axial slice is volume[:, j, :]). Projections are streamed from the scan in chunks of views.

    \b
    Example:
      cbctcal reconstruct scan.h5 --geometry nominal -o vol_nominal.h5
      cbctcal reconstruct scan.h5 --geometry flexmap.h5 --size 256 256 256 --voxel 0.5 -o vol.h5
      cbctcal reconstruct scan.h5 --size 1024 1024 1024 --slab 32 --scheduler local:2 -o vol.h5
    """
    from ..io import check_outputs, read_scan_info
    from ..reconstruct import reconstruct_to_file

    check_outputs([output, tiff], [scan, geometry], force)
    slabs = slab is not None or scheduler is not None or scratch is not None
    total = None if slabs else read_scan_info(scan).n_views  # slabs: the library gives their number
    with progress_bar(total, "reconstruct (slabs)" if slabs else "reconstruct", quiet or as_json) as adv:
        summary = reconstruct_to_file(scan, output, geometry=geometry, size=size, voxel=voxel, center=center,
                                      window=window, chunk=chunk, tiff=tiff, force=force, progress=adv,
                                      slab=slab, scheduler=scheduler, scratch=scratch, command=command_provenance())
    report(summary, as_json=as_json, quiet=quiet, title=f"cbctcal reconstruct -> {output}")
    warn(summary.warnings, as_json=as_json)

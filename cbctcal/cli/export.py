"""``cbctcal export``: a calibrated geometry for other software: RTK, ASTRA, TIGRE, matrices, CSV
(:mod:`cbctcal.export`)."""

from __future__ import annotations

from pathlib import Path

import click

from .common import LibraryChoice, common_options, library_option, report


@click.command(name="export")
@click.argument("flexmap", type=click.Path(path_type=Path))
@click.option("--format", "fmt", type=LibraryChoice(".export:FORMATS"), required=True,
              help="rtk: RTK geometry XML v3; astra: cone_vec vectors (.npy + .txt); tigre: per-angle arrays (.npz); "
                   "matrices: 3x4 per view (.npy + .txt); csv: the 9 parameters and physical quantities per view.")
@library_option("--matrix-units", type=LibraryChoice(".export:MATRIX_UNITS"), default=".export:export(matrix_units)",
                show_default=True, help="matrices: to pixel indices (as in cbctcal files) or to detector mm (RTK's GetMatrix).")
@click.option("--allow-filled", is_flag=True,
              help="Export a flexmap with views filled from their neighbours (estimates, not measurements); "
                   "CSV, matrices and ASTRA text, the RTK comment and TIGRE's meta then name them.")
@common_options
def export_(flexmap, fmt, matrix_units, allow_filled, output, force, quiet, as_json):
    """Write a calibrated geometry (a flexmap file, or a scan's nominal one) for other software.

    Two-file formats write OUT's stem with both suffixes (-o geo gives geo.npy and geo.txt).
    Conventions (axes, units, image orientation) for each format: docs/INTEROP.md.

    \b
    Example:
      cbctcal export flexmap.h5 --format rtk -o geometry.xml
      rtkfdk -p . -r 'proj.*mha' -g geometry.xml -o vol.mha     # images' origin/spacing: see the XML comment
      cbctcal export flexmap.h5 --format astra -o astra_vectors
      cbctcal export flexmap.h5 --format csv -o flexmap.csv
    """
    from ..export import export, output_paths
    from ..io import check_outputs

    check_outputs(output_paths(fmt, output), [flexmap], force)
    summary = export(flexmap, fmt, output, force=force, matrix_units=matrix_units, allow_filled=allow_filled)
    report(summary, as_json=as_json, quiet=quiet, title=f"cbctcal export ({fmt})")
    if summary.views_filled and not as_json:
        click.echo(f"cbctcal: warning: {summary.views_filled} views filled from neighbours exported "
                   f"(views {summary.filled_views}): estimates, not measurements", err=True)

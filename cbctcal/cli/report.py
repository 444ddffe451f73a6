"""``cbctcal report``: a self-contained HTML report of a calibration (:mod:`cbctcal.report`)."""

from __future__ import annotations

from pathlib import Path

import click

from .common import common_options, library_option, report
from .types import Finite


@click.command(name="report")
@click.argument("flexmap", type=click.Path(path_type=Path), required=False)
@click.option("--bbs", type=click.Path(path_type=Path), default=None,
              help="A BB file (cbctcal-bbs from detect): what detection found, drawn over the best, the worst and "
                   "the flagged views' projections, and its summary. Without FLEXMAP: a detection-only report.")
@click.option("--baseline", type=click.Path(path_type=Path), default=None,
              help="Baseline flexmap: adds the drift check (as cbctcal compare) and its plot.")
@click.option("--scan", type=click.Path(path_type=Path), default=None,
              help="The scan calibrated (provenance); with --bbs, the projections to draw [default: the scan the "
                   "BB file names].")
@click.option("--volume", type=click.Path(path_type=Path), default=None,
              help="A reconstruction (cbctcal-volume): slices through the wire and the BB rings.")
@click.option("--qa", "qa_json", type=click.Path(path_type=Path), default=None,
              help="The JSON written by cbctcal qa: its measurements and MTF.")
@click.option("--png-dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Folder for the PNG figures [default: <output stem>_figures beside the HTML].")
@library_option("--tol-mm", default=".compare:DEFAULT_TOL_MM", show_default=True, type=Finite(0, 1e4, lo_open=True),
                help="Drift tolerance for positions, mm (with --baseline).")
@library_option("--tol-deg", default=".compare:DEFAULT_TOL_DEG", show_default=True, type=Finite(0, 360, lo_open=True),
                help="Drift tolerance for angles, degrees (with --baseline).")
@common_options
def report_(flexmap, bbs, baseline, scan, volume, qa_json, png_dir, tol_mm, tol_deg, output, force, quiet, as_json):
    """Write a self-contained HTML report (figures embedded) and its PNG figures.

    The flexmap against gantry angle, per-view residuals and flags, and, when given, the drift
    against a baseline, slices of a reconstruction, the qa measurements; a pass/fail table of every
    check and the provenance (path, SHA-256, command, time) of every input.

    With --bbs: what detection found. For the best and the worst usable view and every flagged
    view (a dozen at most), the projection with each BB marked by status (found, merged, rejected,
    missing, off the panel) and labelled (ring, index), the fitted projection of the phantom over
    it and why a flagged view is not usable; a table of usable views, BB status counts and
    rejection reasons. FLEXMAP may then be left out (a detection-only report, e.g. before
    calibrating). The BB file, the flexmap and the scan must describe one scan (same views,
    panel, angles), or the report is refused.

    \b
    Example:
      cbctcal report flexmap.h5 -o report.html
      cbctcal report --bbs bbs.h5 -o detect.html
      cbctcal report tonight.h5 --bbs bbs.h5 --baseline baseline.h5 --volume vol.h5 --qa qa.json -o qa.html
    """
    from ..io import check_outputs
    from ..report import write_report

    check_outputs([output], [flexmap, bbs, baseline, scan, volume, qa_json], force)
    summary = write_report(flexmap, output, baseline=baseline, scan=scan, volume=volume, qa=qa_json, bbs=bbs,
                           png_dir=png_dir, force=force, compare_kw={"tol_mm": tol_mm, "tol_deg": tol_deg})
    report(summary, as_json=as_json, quiet=quiet, title=f"cbctcal report -> {output}")

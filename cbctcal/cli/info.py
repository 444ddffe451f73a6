"""``cbctcal info``: what a cbctcal file holds and where it came from (:mod:`cbctcal.summary`)."""

from __future__ import annotations

from pathlib import Path

import click

from .common import common_options, report


@click.command()
@click.argument("file", type=click.Path(path_type=Path))
@common_options(output=None, quiet_help="Check the file only; print nothing.")
def info(file, as_json, quiet):
    """Check a cbctcal file and summarise it: kind, provenance, orbit, phantom, true flexmap.

    Any cbctcal file: a scan, a BB file, a flexmap, a volume (HDF5) or a phantom (JSON).

    \b
    Example:
      cbctcal info sample_data/scan_small.h5
      cbctcal info scan.h5 --json | jq .flexmap_peak
      cbctcal info flexmap.h5 --json | jq .views_filled
    """
    from ..summary import ScanSummary, file_summary, flexmap_table

    summary = file_summary(file)
    report(summary, as_json=as_json, quiet=quiet, title=f"{file}")
    if not as_json and not quiet and isinstance(summary, ScanSummary) and summary.flexmap_peak is not None:
        flexmap_table(summary.flexmap_peak, title="true flexmap (peak |deviation| over the orbit)")

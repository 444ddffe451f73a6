"""``cbctcal info``: what a cbctcal file holds and where it came from (:mod:`cbctcal.summary`)."""

from __future__ import annotations

from pathlib import Path

import click

from .common import common_options, report


def _defect_summary(path) -> dict:
    """A scan's defect map for `info`: ``defect_pixels`` (total), ``defects_by_cause`` (a line) and
    ``defects`` (the counts per cause); nothing when the scan has no map."""
    from ..io import read_scan_info

    info = read_scan_info(path)
    if info.defects is None:
        return {}
    counts = {"total": int(info.defects.sum()), **{k: int(v) for k, v in info.defect_counts.items() if k != "total"}}
    causes = ", ".join(f"{v} {k}" for k, v in counts.items() if k != "total" and v) or "none"
    return {"defect_pixels": counts["total"],
            "defect_fraction": counts["total"] / info.defects.size,
            "defects_by_cause": causes, "defects": counts}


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
    from ..summary import file_summary, flexmap_table

    summary = file_summary(file)
    if summary.get("schema") == "cbctcal-scan":
        summary = {**summary, **_defect_summary(file)}
    report(summary, as_json=as_json, quiet=quiet, title=f"{file}")
    if not as_json and not quiet and "flexmap_peak" in summary:
        flexmap_table(summary["flexmap_peak"], title="true flexmap (peak |deviation| over the orbit)")

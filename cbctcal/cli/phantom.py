"""``cbctcal phantom measure`` and ``cbctcal phantom diff``: a phantom measured by
``calibrate --refine-phantom``, written as a phantom file, and two compared
(:mod:`cbctcal.phantom_measure`)."""

from __future__ import annotations

import sys
from pathlib import Path

import click

from .common import common_options, emit_json, library_option, report
from .types import Finite


@click.group(name="phantom")
def phantom_group():
    """A phantom measured by `calibrate --refine-phantom`: write it as a phantom file, compare two.

    \b
    Example:
      cbctcal calibrate bbs.h5 --refine-phantom -o flexmap.h5
      cbctcal phantom measure flexmap.h5 -o my-phantom.json
      cbctcal phantom diff my-phantom.json my-phantom-after-knock.json
    """


@phantom_group.command(name="measure")
@click.argument("flexmaps", nargs=-1, required=True, type=click.Path(path_type=Path), metavar="FLEXMAP...")
@library_option("--tol", "tol_mm", default=".phantom_measure:write_measured_phantom(tol_mm)", show_default=True,
                type=Finite(0, 1000, lo_open=True),
                help="With several FLEXMAPs: refuse if a BB of one scan is further than this (mm, and 4 sigma) "
                   "from the pooled position (the phantom changed between the scans).")
@common_options
def phantom_measure(flexmaps, tol_mm, output, force, quiet, as_json):
    """Write the BBs measured in FLEXMAP (from `calibrate --refine-phantom`) as a phantom file.

    The file (schema cbctcal-phantom, kind bb-list, in the phantom's own frame) keeps the tube,
    wires, materials and pose of the phantom it was measured from, adds each BB's one-sigma
    uncertainty (std_mm), and can be given as --phantom to detect and calibrate later scans.

    Several FLEXMAPs (scans of the same phantom, each calibrated with --refine-phantom against the
    same phantom file and gauge) are pooled with their joint covariances. One scan's measurement
    costs a later calibration's along-beam and tilt parameters about 1.7x their perfect-phantom
    error (the Cramer-Rao bound). K scans bring the bound to sqrt(1 + 2/K); in the simulated bench,
    with detected centres, the measured ratio stayed at 1.3-1.45 (docs/CALIBRATE.md).

    \b
    Example:
      cbctcal phantom measure flexmap.h5 -o my-phantom.json
      cbctcal calibrate bbs_next_week.h5 --phantom my-phantom.json -o flexmap2.h5
      cbctcal phantom measure night-*.h5 -o my-phantom.json   # pooled over the nightly scans
    """
    from ..io import check_outputs
    from ..phantom_measure import write_measured_phantom

    check_outputs([output], flexmaps, force)
    summary = write_measured_phantom(list(flexmaps), output, force=force, tol_mm=tol_mm)
    report(summary, as_json=as_json, quiet=quiet, title=f"cbctcal phantom measure -> {output}")


@phantom_group.command(name="diff")
@click.argument("a")
@click.argument("b")
@library_option("--tol", "tol_mm", default=".phantom_measure:phantom_diff(tol_mm)", show_default=True,
                type=Finite(0, 1000, lo_open=True),
                help="A BB moved if its displacement exceeds this (mm) and 3 sigma of the files' uncertainties.")
@common_options(output=None, quiet_help="Print nothing; the exit status says (1 if a BB moved).")
def phantom_diff(a, b, tol_mm, as_json, quiet):
    """Show which BBs moved between phantom files A and B (after a robust rigid alignment).

    Exit status 0 when no BB moved, 1 when some did, 2 on bad input.

    \b
    Example:
      cbctcal phantom diff my-phantom.json my-phantom-after-knock.json
      cbctcal phantom diff cho24 my-phantom.json --tol 0.1 --json | jq .moved
    """
    from ..phantom import load_phantom
    from ..phantom_measure import phantom_diff as diff

    d = diff(load_phantom(a), load_phantom(b), tol_mm=tol_mm)
    if as_json:
        emit_json(d.to_dict())
    elif not quiet:
        click.echo(f"{d.a} -> {d.b}: aligned on {d.alignment.reference_bbs} BBs "
                   f"(rotation {d.alignment.rotation_deg:.4f} deg); RMS of the others "
                   f"{d.rms_distance_mm:.4f} mm; tolerance {tol_mm:g} mm and 3 sigma")
        click.echo(f"{'BB':>3} {'label':>7} {'dx':>8} {'dy':>8} {'dz':>8} {'|d| mm':>8} {'sigma':>7} {'moved':>6}")
        for r in d.bbs:
            dx, dy, dz = r.displacement_mm
            click.echo(f"{r.bb:>3} {str(tuple(r.label)):>7} {dx:>8.4f} {dy:>8.4f} {dz:>8.4f} "
                       f"{r.distance_mm:>8.4f} {r.sigma_mm:>7.4f} {'MOVED' if r.moved else '':>6}")
        click.echo(f"moved: {', '.join(map(str, d.moved)) or 'none'}")
    sys.exit(1 if d.moved else 0)

"""``cbctcal calibrate``: labelled BB positions to the 9-DOF geometry of every view
(:mod:`cbctcal.calibrate`)."""

from __future__ import annotations

from pathlib import Path

import click

from ..validate import LENGTH_MAX_MM
from .common import (LibraryDefault, LibraryHelp, phantom_file, LibraryChoice, add_to_history, command_provenance,
                     common_options, history_options, library_default, library_option, progress_bar, report)
from .types import Finite, FiniteOr


class _MethodOption(LibraryDefault):
    """``--method``: its help is each method's line of the registry (:data:`cbctcal.calib.methods.METHODS_HELP`),
    read when the help is shown."""

    def get_help_record(self, ctx):
        self.help = library_default(".calib.methods:METHODS_HELP")
        return super().get_help_record(ctx)


@click.command()
@click.argument("bbs", type=click.Path(path_type=Path))
@click.option("--method", type=LibraryChoice(".calibrate:METHODS"), cls=_MethodOption,
              library_default=".calibrate:calibrate_file(method)", show_default=True)
@click.option("--bb", type=Finite(0, 100000, integer=True), default=None, help="BB index for single-bb (default: nearest the isocentre).")
@library_option("--max-rms", default=".calibrate:calibrate(max_rms_px)", show_default=True, type=Finite(0, 1e6),
                help="Flag a view whose BB residual RMS exceeds this, px.")
@library_option("--max-chi2", default=".calibrate:calibrate(max_chi2_dof)", show_default=True, type=Finite(0, 1e12),
                help="Flag a view whose reduced chi-square (residual/sigma) exceeds this.")
@click.option("--no-robust", is_flag=True, help="Plain least squares (no Huber down-weighting of outlier BBs).")
@click.option("--no-subpixel-bias", is_flag=True,
              help="refine/smooth: do not measure and remove the BB centres' sub-pixel phase bias from the fit's "
                   "residuals (see docs/CALIBRATE.md).")
@click.option("--phantom", default=None,
              help="Phantom by name or .json path instead of the one in the BB file (e.g. one measured by "
                   "`cbctcal phantom measure`); same BBs and labels.")
@click.option("--refine-phantom", type=LibraryChoice(".calibrate:PHANTOM_REFINEMENTS"), is_flag=False, flag_value="always",
              default=None, metavar="[auto]",
              help="Also measure the phantom: joint bundle adjustment of every view and the 3-D BB positions "
                   "(gauge: the phantom's centroid and orientation, scale from the best similarity of all BBs to "
                   "the drawing or --known-distance), the drawing a prior of its fabrication tolerance, narrowed to the "
                   "BBs' scatter about the drawing that the data show. '--refine-phantom auto': "
                   "test the drawing against the data first (chi-square, p-value) and keep it when they agree. "
                   "For home-made or knocked phantoms. See docs/CALIBRATE.md.")
@click.option("--fabrication-tolerance", type=FiniteOr(("inf",), Finite(0, 1000)), default=None, metavar="MM",
              cls=LibraryHelp, help_values={"fab": ".phantom:DEFAULT_FABRICATION_TOLERANCE_MM"},
              help="With --refine-phantom: how far a BB may be from the drawing, one sigma per coordinate, mm "
                   "(default: the phantom file's fabrication_tolerance_mm, else {fab:g}; inf: no prior).")
@click.option("--known-distance", nargs=3, default=None, metavar="I J MM",
              type=(Finite(0, 100000, integer=True), Finite(0, 100000, integer=True),
                    Finite(0, LENGTH_MAX_MM, lo_open=True)),
              help="With --refine-phantom: the scale from the distance between BBs I and J, mm (e.g. measured "
                   "with calipers) instead of the drawing's scale.")
@library_option("--max-filled-fraction", default=".calibrate:DEFAULT_MAX_FILLED_FRACTION", show_default=True,
                type=Finite(0, 1),
                help="The calibration is incomplete (exit 1) if more than this fraction of the views had to be "
                     "filled from their neighbours.")
@library_option("--max-gap", "max_gap_deg", default=".calibrate:DEFAULT_MAX_GAP_DEG", show_default=True,
                type=Finite(0, 360), help="... or if a gantry arc wider than this (deg) has no measured view.")
@common_options
@history_options
@click.pass_context
def calibrate(ctx, bbs, method, bb, max_rms, max_chi2, no_robust, no_subpixel_bias, phantom, refine_phantom,
              fabrication_tolerance, known_distance, max_filled_fraction, max_gap_deg, output, force, quiet, as_json):
    """Turn labelled BB positions (from `cbctcal detect`) into the 9-DOF geometry of every view.

    Writes a cbctcal-flexmap file: the calibrated orbit (RTK parameters, physical form, 3x4
    matrices) with per-view standard errors, residuals and flags, the orbit summary (rotation
    axis, isocentre, SID/SDD, trajectories, piercing points, phantom pose), the nominal orbit,
    and, for simulated input, the errors against the truth. Views that cannot be calibrated are
    flagged and filled from their neighbours in gantry angle: an estimate, not a measurement.

    Exit status: 0 calibrated; 1 incomplete (more than --max-filled-fraction of the views, or an
    arc wider than --max-gap, filled from neighbours: the flexmap is written, marked incomplete,
    and `export` refuses it without --allow-filled) or a measured orbit that disagrees with the
    nominal one beyond what a flexing gantry does (its turns between views by more than 10 deg, its
    distances by more than 50 mm or 5 %: the flexmap is written, the disagreement in its details);
    2 an error. See docs/CALIBRATE.md.

    \b
    Example:
      cbctcal calibrate bbs.h5 -o flexmap.h5
      cbctcal calibrate bbs.h5 --method smooth -o flexmap_smooth.h5 --json | jq .vs_truth
      cbctcal calibrate bbs.h5 --refine-phantom -o flexmap.h5 && cbctcal phantom measure flexmap.h5 -o mine.json
    """
    from ..calibrate import calibrate_file, phantom_refinement
    from ..io import check_outputs, read_bbs
    from ..phantom import load_phantom

    check_outputs([output], [bbs, phantom_file(phantom)], force)
    extra = {}
    if phantom:
        extra["phantom"] = load_phantom(phantom)
    extra.update(phantom_refinement(refine_phantom, known_distance, fabrication_tolerance))
    bf = read_bbs(bbs)
    with progress_bar(bf.detections.uv.shape[0], f"calibrate ({method})", quiet or as_json) as adv:
        written = calibrate_file(bbs, output, bbfile=bf, method=method, force=force, bb=bb,
                                   max_rms_px=max_rms, max_chi2_dof=max_chi2, robust=not no_robust,
                                   subpixel_bias=not no_subpixel_bias, progress=adv,
                                   max_filled_fraction=max_filled_fraction, max_gap_deg=max_gap_deg,
                                   command=command_provenance(), **extra)
    res = written.calibration
    report(written, as_json=as_json, quiet=quiet, title=f"cbctcal calibrate ({method}) -> {output}")
    pr = res.details.phantom_refinement
    if not as_json and not quiet:
        _calibration_table(res)
        if pr is not None:  # which it did and why (the drawing test, the prior's width)
            click.echo(f"phantom: {pr.decision}: {pr.why}")
    for w in (pr.warnings or []) if pr is not None else []:  # one line each (a BB never seen)
        click.echo(f"cbctcal: warning: {w}", err=True)
    add_to_history(path=output, quiet=quiet)
    cov = res.details.coverage
    if not cov.complete:
        click.echo(f"cbctcal: warning: calibration incomplete: {cov.why_incomplete}; {output} is written, "
                   "marked incomplete (export needs --allow-filled)", err=True)
    oc = res.details.orbit_check
    disagrees = oc is not None and oc.agrees is False
    if disagrees:
        click.echo(f"cbctcal: warning: {oc.why}; {output} is written: check the scan's views and its nominal "
                   "geometry (angles, SID, SDD)", err=True)
    if not cov.complete or disagrees:
        ctx.exit(1)


def _calibration_table(res) -> None:
    """Per-parameter range over views of the calibrated flexmap (deviation from nominal)."""
    from rich.console import Console
    from rich.table import Table

    from ..summary import calibration_ranges

    t = Table(title="flexmap: calibrated - nominal over views (and median standard error)")
    for c in ("parameter", "min", "max", "median std err", "units"):
        t.add_column(c)
    for r in calibration_ranges(res.orbit, res.nominal, res.fits.std):
        t.add_row(r.parameter, f"{r.min:.4g}", f"{r.max:.4g}", f"{r.median_std_err:.3g}", r.units)
    Console().print(t)
    if res.accuracy is not None:
        t2 = Table(title="against the simulated truth (after 6-DOF alignment)")
        for c in ("quantity", "RMS", "max", "units"):
            t2.add_column(c)
        for k in res.accuracy.rms():
            v = res.accuracy.error(k)
            t2.add_row(k, f"{v.rms:.4g}", f"{v.max:.4g}" if v.max is not None else "-", v.units or "")
        Console().print(t2)

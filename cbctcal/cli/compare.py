"""``cbctcal compare``: has the machine drifted? Tonight's flexmap against a baseline
(:mod:`cbctcal.compare`)."""

from __future__ import annotations

from pathlib import Path

import click

from .common import add_to_history, common_options, emit_json, history_options, library_option
from .types import Finite


@click.command(name="compare")
@click.argument("baseline", type=click.Path(path_type=Path))
@click.argument("tonight", type=click.Path(path_type=Path))
@library_option("--tol-mm", default=".compare:DEFAULT_TOL_MM", show_default=True, type=Finite(0, 1e4, lo_open=True),
                help="Tolerance for positions and the reprojection shift at the isocentre, mm.")
@library_option("--tol-deg", default=".compare:DEFAULT_TOL_DEG", show_default=True, type=Finite(0, 360, lo_open=True),
                help="Tolerance for angles, degrees.")
@library_option("--smooth", "smooth_deg", default=".compare:DEFAULT_SMOOTH_DEG", show_default=True,
                type=Finite(0, 360),
                help="Moving-average window over gantry angle for the per-quantity drift, degrees (0: none).")
@click.option("--no-align", is_flag=True,
              help="Do not align tonight's orbit rigidly to the baseline (only if the phantom sits in a fixed mount).")
@click.option("--strict", is_flag=True,
              help="Let every quantity decide the verdict, the poorly determined along-beam ones and RTK parameters too.")
@library_option("--max-filled-fraction", default=".calibrate:DEFAULT_MAX_FILLED_FRACTION", show_default=True,
                type=Finite(0, 1),
                help="Fail if more than this fraction of either flexmap's views was filled from neighbours "
                     "(not measured: never compared).")
@library_option("--max-gap", "max_gap_deg", default=".calibrate:DEFAULT_MAX_GAP_DEG", show_default=True,
                type=Finite(0, 360),
                help="Fail if either flexmap has a gantry arc wider than this (deg) without a measured view.")
@click.option("--vendor", is_flag=True,
              help="BASELINE is the vendor's own correction (2 DOF: panel offsets per view): a scan file imported "
                   "with --varian-xml, --scan-xml or --elekta-frames, or a flexmap (its /nominal); TONIGHT is the "
                   "cbctcal flexmap calibrated from that scan.")
@common_options(output=("--table",), required=False, output_help="Also write the per-view drift (raw and smoothed) as CSV.",
                force_help="Overwrite an existing --table file.", quiet_help="Print nothing; the exit code says it.",
                json_help="Print the verdict and every check as JSON on stdout.")
@history_options
@click.pass_context
def compare_(ctx, baseline, tonight, tol_mm, tol_deg, smooth_deg, no_align, strict, max_filled_fraction, max_gap_deg,
             table, force, quiet, as_json, vendor=False):
    """Has the machine drifted? Compare tonight's flexmap with a baseline flexmap.

    The baseline is interpolated at tonight's gantry angles, tonight's orbit is aligned rigidly
    to it (phantom placement), then held-out points are reprojected with both (shift in mm at the
    isocentre) and every quantity's drift is checked per gantry angle against the tolerances,
    with its standard error from both flexmaps' covariances (and the data's own scatter): DRIFT
    only when over the tolerance with 99 % confidence (corrected for the quantities and gantry
    positions looked at), PASS when within it with that confidence, otherwise INCONCLUSIVE (the
    calibrations are too noisy to judge the tolerance). Views filled from neighbours are not
    measured: never compared, and their share and largest gap are checks of their own. Flexmaps from different panels (pitch, size) are compared in mm.

    Exit status: 0 within tolerance, 1 drift, inconclusive (or too few views measured), 2 error
    (unreadable or incomparable input).

    \b
    Example:
      cbctcal compare baseline.h5 tonight.h5 || echo "machine drifted"
      cbctcal compare baseline.h5 tonight.h5 --json --table drift.csv > verdict.json
      cbctcal compare scan.h5 flexmap.h5 --vendor     # the vendor's own correction against cbctcal's
    """
    from ..compare import DriftDetails, compare_flexmaps, write_drift_table
    from ..io import check_outputs

    check_outputs([table], [baseline, tonight], force)
    kw = dict(tol_mm=tol_mm, tol_deg=tol_deg, smooth_deg=smooth_deg, align=not no_align, strict=strict,
              max_filled_fraction=max_filled_fraction, max_gap_deg=max_gap_deg)
    if vendor:
        from ..compare_vendor import compare_with_vendor

        c = compare_with_vendor(tonight, baseline, **kw)
    else:
        c = compare_flexmaps(baseline, tonight, **kw)
    if table is not None:
        write_drift_table(table, c, force=force)
    s = c.summary
    if as_json:
        emit_json(s.to_dict())
    elif not quiet:
        from rich.console import Console
        from rich.table import Table

        t = Table(title=f"cbctcal compare: {baseline} -> {tonight} ({s.views_compared} views)")
        for col in ("check", "value +/- error", "tolerance", "at gantry", "verdict"):
            t.add_column(col)
        words = {"pass": ("PASS", "ok"), "drift": ("DRIFT", "over (info)"), "inconclusive": ("INCONCLUSIVE", "? (info)")}
        for ch in s.checks:
            d = ch.details
            drift = d if isinstance(d, DriftDetails) else None  # else a coverage check: no verdict of its own
            state = drift.verdict if drift else None
            if state in words:
                decides = ch.decides_verdict or (drift.judged_for_drift and state == "drift")
                verdict = words[state][0 if decides else 1] + (" (mean)" if drift.decided_by == "orbit mean"
                                                               and state == "drift" else "")
            else:
                verdict = (("PASS" if ch.passed else "FAIL") if ch.decides_verdict
                           else ("ok" if ch.passed else "over (info)"))
            at = d.at_gantry_deg
            err = drift.error if drift else None
            t.add_row(ch.name, f"{ch.value:.3g}" + (f" +/- {err:.2g}" if err is not None else "") + f" {ch.units}",
                      f"{ch.tolerance:g} {ch.units}", f"{at:.1f} deg" if at is not None and at == at else "-",
                      verdict)
        Console().print(t)
        for ch in s.checks:
            d = ch.details
            if isinstance(d, DriftDetails) and d.decided_by == "orbit mean" and d.verdict == "drift":
                click.echo(f"  {ch.name}: its orbit mean {d.orbit_mean:+.3g} +/- {d.orbit_mean_error:.2g} "
                           f"{ch.units} is over the tolerance with confidence (a constant offset)")
        al = s.alignment
        if al.applied:
            click.echo(f"  phantom placement (rigid alignment): {al.rotation_deg:.3f} deg, translation "
                       + ", ".join(f"{x:.2f}" for x in al.translation_mm) + " mm")
        if vendor:
            from ..compare_vendor import vendor_lines

            for line in vendor_lines(s):
                click.echo(line)
        named = s.failed or (s.inconclusive if s.verdict == "inconclusive" else [])
        click.echo(f"  verdict: {s.verdict.upper()}" + (f" ({', '.join(named)})" if named else ""))
        if s.inconclusive_reason:
            click.echo(f"  {s.inconclusive_reason}")
    add_to_history(to_doc=c.summary.to_dict, kind="compare", quiet=quiet)
    ctx.exit(0 if c.passed else 1)

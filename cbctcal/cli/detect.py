"""``cbctcal detect``: find, label and centre the phantom's BBs in every projection
(:mod:`cbctcal.detect`)."""

from __future__ import annotations

from pathlib import Path

import click

from .common import (phantom_file, LibraryChoice, command_provenance, common_options, library_option, progress_bar,
                     report, warn)
from .types import Finite


@click.command()
@click.argument("scan", type=click.Path(path_type=Path))
@click.option("--phantom", default=None,
              help="Phantom by name or .json path, overriding the one stored in the scan (e.g. for a real scan).")
@library_option("--min-found", default=".detect:DetectSettings.min_found", type=Finite(0, 100000, integer=True),
                help="A view needs this many BBs to be usable for calibration (view_ok) "
                     "[default: from the phantom's layout, the rule calibrate applies].")
@library_option("--min-per-ring", default=".detect:DetectSettings.min_per_ring", type=Finite(0, 100000, integer=True),
                help="... and at least this many in every ring [default: from the layout].")
@library_option("--max-tilt", default=".detect:DetectSettings.max_tilt", show_default=True, type=Finite(0, 45),
                help="Largest tilt of the phantom axis out of the panel plane searched by the pose-free start, deg.")
@library_option("--max-offset", default=".detect:DetectSettings.max_offset", show_default=True,
                type=Finite(0, 1e5, lo_open=True),
                help="Reject a centre farther than this from a projection fitted to the other BBs, px. Raise it "
                     "(e.g. 2.5) with --max-moved for a phantom whose BBs are off its file (before --refine-phantom).")
@library_option("--max-moved", default=".detect:DetectSettings.max_moved", show_default=True,
                type=Finite(0, 1e5, lo_open=True),
                help="Reject a centre that moved farther than this from the matched model's prediction, px.")
@library_option("--centres", default=".detect:DetectSettings.centres", show_default=True,
                type=LibraryChoice(".detect.settings:CENTRE_MODES"),
                help="How BB centres are measured: 'centroid' (windowed centroid) or 'model' (the panel's "
                     "blur estimated from the scan, each shadow fitted with the sphere's blurred projection; "
                     "docs/DETECT.md).")
@library_option("--lag", "lag", default=".detect:DetectSettings.lag", show_default=True,
                type=LibraryChoice(".detect.settings:LAG_MODES"),
                help="The panel's lag left in the projections: 'auto' measures it from the ghosts of the previous "
                     "view's shadows (views in acquisition order) and, when significant, corrects the projections "
                     "and measures the centres again; 'off' leaves it (docs/DETECT.md).")
@library_option("--scatter", "scatter", default=".detect:DetectSettings.scatter", show_default=True,
                type=LibraryChoice(".detect.settings:SCATTER_MODES"),
                help="Scatter's slope along the phantom's axis: 'auto' measures it from the background of the tube's "
                     "image about each ring and, when significant, removes it from the projections and measures "
                     "the centres again; 'off' leaves it (docs/DETECT.md).")
@common_options
def detect(scan, phantom, min_found, min_per_ring, max_tilt, max_offset, max_moved, centres, lag, scatter, output,
           force, quiet, as_json):
    """Find, label and localise every BB of the phantom in every projection.

    Detection is told only the phantom's layout (its file) and the scan's rough nominal
    geometry: not the phantom's pose, not the panel's rotation. A few views spread over the scan
    are aligned pose-free (any panel rotation, phantom offset, tilt, turn and magnification);
    tracking starts from the best of them and runs both ways. For each view the tube's and the
    wire's background is removed (opening along the phantom axis), shadows are segmented,
    matched and labelled (ring, index) as the phantom file defines them; the phantom's symmetry
    is resolved by the marker BB if it has one, else by the neighbouring views and the phantom
    file's pose (the summary says which). Centres are intensity-weighted centroids of the line
    integrals with a local background, with a one-sigma uncertainty. BBs that are merged with
    another shadow, off the panel, missing or rejected are NaN with a status code; views with
    too few BBs are flagged (view_ok = false) with the reason. The phantom's pose as measured
    (offset, tilts, turn about its axis, with uncertainties) is printed and stored. A panel read
    out mirrored is refused (re-import with --flip-cols or --flip-rows). The output
    (cbctcal-bbs) carries the nominal geometry and the phantom, so `cbctcal calibrate` needs only
    it. See docs/DETECT.md.

    \b
    Example:
      cbctcal detect scan.h5 -o bbs.h5
      cbctcal detect scan.h5 --phantom cho24 -o bbs.h5 --json | jq .phantom_pose
    """
    from ..detect import DetectSettings, detect_file
    from ..io import check_outputs, read_scan_info
    from ..phantom import load_phantom

    check_outputs([output], [scan, phantom_file(phantom)], force)
    info = read_scan_info(scan)
    ph = load_phantom(phantom) if phantom else None
    settings = DetectSettings(min_found=min_found, min_per_ring=min_per_ring, max_tilt=max_tilt,
                              max_offset=max_offset, max_moved=max_moved, centres=centres,
                              lag=lag, scatter=scatter)
    with progress_bar(info.n_views, "detect", quiet or as_json) as adv:
        summary = detect_file(info, output, phantom=ph, settings=settings, force=force, progress=adv,
                              command=command_provenance())
    report(summary, as_json=as_json, quiet=quiet, title=f"cbctcal detect -> {output}")
    s = summary.summary
    if not as_json and not quiet:
        for k, v in s.status_counts.items():
            click.echo(f"  {k}: {v}")
        for k, v in s.rejections.items():
            click.echo(f"  rejected/fallback - {k}: {v}")
        pose = s.phantom_pose
        if pose:
            o, so = pose.offset_mm, pose.offset_std_mm
            click.echo("  phantom pose: offset " + ", ".join(f"{a:.2f}" for a in o) + " mm (+/- " +
                       ", ".join(f"{a:.2f}" for a in so) + f"), tilt about x {pose.tilt_x_deg:.2f} "
                       f"+/- {pose.tilt_x_std_deg:.2f} deg, about z {pose.tilt_z_deg:.2f} +/- "
                       f"{pose.tilt_z_std_deg:.2f} deg, turned {pose.turn_deg:.2f} +/- {pose.turn_std_deg:.2f} deg "
                       "about its axis" + (f" (not decided by the marker: only modulo "
                                           f"{pose.turn_undecided_modulo_deg:g} deg)"
                                           if pose.turn_undecided_modulo_deg is not None else ""))
        if s.labels.ambiguity:
            click.echo(f"  labels: {s.labels.ambiguity} "
                       f"({s.labels.reported_as or 'no pose measured'})")
        if s.lag_estimated is not None:
            click.echo("  " + s.lag_estimated.line())
        if s.scatter_estimated is not None:
            click.echo("  " + s.scatter_estimated.line())
        if s.centres_model is not None:
            click.echo("  " + s.centres_model.line())
        bad = s.views_not_ok_reasons
        if bad:
            click.echo(f"  {s.views_not_ok} views not usable, e.g. " +
                       "; ".join(f"view {k}: {v}" for k, v in list(bad.items())[:3]), err=True)
    warn(s.warnings, as_json=as_json)

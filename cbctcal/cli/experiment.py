"""``cbctcal experiment``: the paper's comparison in simulation, full 9-DOF calibration against a
single-BB correction (:mod:`cbctcal.experiment`; docs/QA.md)."""

from __future__ import annotations

from pathlib import Path

import click

from .. import __version__
from ..validate import I0_MAX
from .common import common_options, emit_json, library_option
from .types import Finite


@click.command(name="experiment")
@library_option("--views", default=".experiment:Scenario.views", show_default=True, type=Finite(8, 100000, integer=True),
                help="Number of projections.")
@library_option("--cols", default=".experiment:Scenario.cols", show_default=True, type=Finite(8, 8192, integer=True),
                help="Detector columns.")
@library_option("--rows", default=".experiment:Scenario.rows", show_default=True, type=Finite(8, 8192, integer=True),
                help="Detector rows.")
@library_option("--pitch", default=".experiment:Scenario.pitch", show_default=True, type=Finite(1e-3, 100),
                help="Pixel pitch, mm.")
@library_option("--flexmap", default=".experiment:Scenario.flexmap", show_default=True,
                help="How source and detector are perturbed during the rotation: a preset ('linac', 'carm') or a "
                     "JSON file of channel terms.")
@library_option("--flex-scale", default=".experiment:Scenario.flex_scale", show_default=True,
                type=Finite(0, 100, lo_open=True), help="Scale every flexmap amplitude.")
@library_option("--i0", default=".experiment:Scenario.i0", show_default=True, type=Finite(1.0, I0_MAX),
                help="Bare-beam photons per pixel.")
@library_option("--blur", default=".experiment:Scenario.blur_px", show_default=True, type=Finite(0),
                help="Detector blur, px (sigma).")
@library_option("--seed", default=".experiment:Scenario.seed", show_default=True,
                type=Finite(0, 2 ** 63 - 1, integer=True), help="Seed of the scan (noise and flexmap jitter).")
@library_option("--wire-voxel", default=".experiment:Scenario.wire_voxel", show_default=True, type=Finite(0.01, 100),
                help="Voxel (x, z) of the wire's region, mm.")
@click.option("--workdir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Keep the scan, BB file, flexmaps and wire volumes here (default: a temporary folder).")
@common_options(required=False, output_help="Also write the results as JSON to this file (atomically).",
                force_help="Overwrite an existing output file (and the work directory's files).",
                quiet_help="No progress and no table; the exit status says.",
                json_help="Print the results as JSON on stdout.")
@click.pass_context
def experiment(ctx, views, cols, rows, pitch, flexmap, flex_scale, i0, blur, seed, wire_voxel, workdir, output, force,
               quiet, as_json):
    """The paper's comparison in simulation: full 9-DOF calibration against a single-BB correction.

    One seeded scan of the cho24 phantom with source and detector perturbed during the rotation,
    reconstructed five ways (nominal geometry, single-BB correction, full calibration by `refine`
    and by `smooth`, true geometry) and measured as `cbctcal qa` does: wire FWHM, contrast, CNR,
    BB position error; then the improvement of the full calibration over single-BB beside Cho et
    al.'s 27.5 % (FWHM) and 52.8 % (contrast). Exit status 0 if the full calibration is within 3 %
    of the true geometry in FWHM and contrast and true <= full < single-BB < nominal in FWHM, else 1.

    \b
    Example:
      cbctcal experiment                       # the default scan (360 views, 512 x 512 at 0.8 mm)
      cbctcal experiment --flexmap carm --json > experiment.json
    """
    import time

    from ..experiment import Scenario, format_table, run_experiment
    from ..io import check_outputs, write_json

    check_outputs([output], [flexmap], force)
    sc = Scenario(views=views, cols=cols, rows=rows, pitch=pitch, flexmap=flexmap, flex_scale=flex_scale, i0=i0,
                  blur_px=blur, seed=seed, wire_voxel=wire_voxel)
    t0 = time.perf_counter()
    log = None if quiet or as_json else (lambda s: click.echo(f"[{time.perf_counter() - t0:6.1f} s] {s}", err=True))
    res = run_experiment(sc, workdir=workdir, log=log, force=force)
    d = {"cbctcal_version": __version__, **res.to_dict()}
    if output is not None:
        write_json(output, d, force=force)
    if as_json:
        emit_json(d, versioned=False)
    elif not quiet:
        click.echo(format_table(res))
        click.echo(f"\ncontrast relative to {res.reports['true'].wire.contrast_reference_kind}; "
                   f"{res.timings['total']:.0f} s in all")
        for c in res.check_list():
            click.echo(f"  {'ok  ' if c.passed else 'FAIL'} {c.name}")
    ctx.exit(0 if res.passed else 1)

"""``cbctcal simulate``: a phantom scan rendered with exact line integrals and known truth
(:mod:`cbctcal.simulate`)."""

from __future__ import annotations

import click

from ..validate import ANGLE_MAX_DEG, I0_MAX, LENGTH_MAX_MM
from .common import (phantom_file, LibraryChoice, command_provenance, common_options, library_option,
                     phantom_pose_options, progress_bar, report, warn)
from .types import Finite


@click.command()
@library_option("--phantom", default=".simulate:ScanDefaults.phantom", show_default=True,
                help="Phantom by name (a file in phantoms/) or path to a phantom .json file.")
@library_option("--views", default=".simulate:ScanDefaults.views", show_default=True,
                type=Finite(1, 100000, integer=True), help="Number of projections.")
@library_option("--arc", default=".geometry:circular_orbit(arc_deg)", show_default=True,
                type=Finite(0, 720, lo_open=True), help="Scan arc, degrees.")
@library_option("--start", "start_deg", default=".geometry:circular_orbit(start_deg)", show_default=True,
                type=Finite(-ANGLE_MAX_DEG, ANGLE_MAX_DEG), help="First gantry angle, degrees.")
@click.option("--direction", type=LibraryChoice(".simulate:DIRECTIONS"), default="ccw", show_default=True,
              help="ccw: gantry angle increasing (RTK sense); cw: decreasing.")
@library_option("--sid", default=".geometry:circular_orbit(sid)", show_default=True, type=Finite(1, LENGTH_MAX_MM),
                help="Source to isocentre, mm.")
@library_option("--sdd", default=".geometry:circular_orbit(sdd)", show_default=True, type=Finite(1, LENGTH_MAX_MM),
                help="Source to detector, mm.")
@library_option("--cols", default=".simulate:ScanDefaults.cols", show_default=True, type=Finite(8, 8192, integer=True),
                help="Detector columns (u).")
@library_option("--rows", default=".simulate:ScanDefaults.rows", show_default=True, type=Finite(8, 8192, integer=True),
                help="Detector rows (v).")
@library_option("--pitch", default=".simulate:ScanDefaults.pitch", show_default=True, type=Finite(1e-3, 100),
                help="Pixel pitch, mm.")
@library_option("--lateral-offset", default=".geometry:circular_orbit(lateral_offset)", show_default=True,
                type=Finite(-1e4, 1e4), help="Panel shift along u for a half-fan scan, mm (RTK ProjectionOffsetX).")
@library_option("--flexmap", default=".simulate:ScanDefaults.flexmap", show_default=True,
                help="Flexmap preset ('linac', 'carm', 'none') or a JSON file of channel terms (docs/GEOMETRY.md).")
@library_option("--flex-scale", default=".simulate:ScanDefaults.flex_scale", show_default=True, type=Finite(0, 100),
                help="Scale every flexmap amplitude.")
@phantom_pose_options
@library_option("--i0", default=".simulate:SimulationSettings.i0", show_default=True, type=Finite(1.0, I0_MAX),
                help="Bare-beam photons per pixel: intensity scale and dose.")
@click.option("--no-noise", is_flag=True, help="Write expected values (no Poisson noise).")
@click.option("--kind", type=LibraryChoice(".projections:KINDS", dashes=True), default="intensity", show_default=True,
              help="Write intensities (counts) or line integrals -ln(I/I0).")
@library_option("--blur", default=".simulate:SimulationSettings.blur_sigma_px", show_default=True, type=Finite(0),
                help="Gaussian detector blur, standard deviation in pixels.")
@library_option("--supersample", default=".simulate:SimulationSettings.ss_sphere", show_default=True,
                type=Finite(1, 32, integer=True), help="Rays per pixel side over BB shadows.")
@library_option("--seed", default=".simulate:SimulationSettings.seed", show_default=True,
                type=Finite(0, 2 ** 63 - 1, integer=True), help="Seed for noise and jitter.")
@common_options
def simulate(phantom, views, arc, start_deg, direction, sid, sdd, cols, rows, pitch, lateral_offset, flexmap,
             flex_scale, phantom_offset, phantom_tilt, i0, no_noise, kind, blur, supersample, seed,
             output, force, quiet, as_json):
    """Render projections of a phantom with exact analytic line integrals and known truth.

    The scan file holds the projections, the nominal (ideal) orbit and, under /truth, the true
    orbit (nominal + flexmap) with every BB's exact projected centre. Same command, same file.

    \b
    Example:
      cbctcal simulate --views 360 --flexmap linac --i0 1e5 -o scan.h5
      cbctcal simulate --views 90 --cols 256 --rows 256 --pitch 1.6 --flexmap carm -o small.h5
    """
    from ..geometry import Detector, circular_orbit
    from ..phantom import load_phantom
    from ..io import check_outputs
    from ..simulate import SimulationSettings, simulate_scan

    check_outputs([output], [phantom_file(phantom), flexmap], force)
    ph = load_phantom(phantom).posed(phantom_offset, phantom_tilt)
    det = Detector(cols, rows, pitch, pitch)
    nominal = circular_orbit(views, det, sid=sid, sdd=sdd, arc_deg=arc, start_deg=start_deg,
                             lateral_offset=lateral_offset, direction=1 if direction == "ccw" else -1)
    flex = _load_flex(flexmap)
    if flex_scale != 1.0:
        flex = flex.scaled(flex_scale)
    settings = SimulationSettings(i0=i0, noise=not no_noise, kind=kind.replace("-", "_"), blur_sigma_px=blur,
                                  seed=seed, ss_sphere=supersample)
    with progress_bar(views, "simulate", quiet or as_json) as adv:
        summary = simulate_scan(output, ph, nominal, flex, settings, force=force, progress=adv,
                                command=command_provenance())
    report(summary, as_json=as_json, quiet=quiet, title=f"cbctcal simulate -> {output}")
    warn(summary.warnings, as_json=as_json)
    if not as_json and not quiet:
        from ..summary import flexmap_table

        flexmap_table(summary.flexmap_peak, title=f"true flexmap '{summary.flexmap}' (peak |deviation|)")


def _load_flex(spec: str):
    from ..flex import FlexModel

    return FlexModel.from_spec(spec)

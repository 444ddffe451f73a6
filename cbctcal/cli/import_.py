"""``cbctcal import``: a scan file from a real imager's projections and geometry files
(:mod:`cbctcal.importers`; docs/INTEROP.md). The options' rules are the library's
(:meth:`cbctcal.importers.ImportOptions.from_options`); the command parses them and runs the import."""

from __future__ import annotations

from pathlib import Path

import click

from ..validate import ANGLE_MAX_DEG, I0_MAX, LENGTH_MAX_MM
from .common import (LibraryChoice, command_provenance, common_options, library_option, phantom_pose_options,
                     progress_bar, report, warn)
from .types import Finite


@click.command(name="import")
@click.argument("files", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--phantom", required=True, help="The phantom scanned: a name (file in phantoms/) or a .json path.")
@phantom_pose_options
@library_option("--format", "fmt", type=LibraryChoice(".importers:FORMATS"),
                default=".importers:import_scan(fmt)", show_default=True,
                help="Input format; auto: by extension (.tif/.tiff, .his, .hnd, .hnc, .xim, .dcm), else by content "
                   "(TIFF, HIS, XIM and DICOM magic numbers), else raw. DICOM needs pydicom (cbctcal[dicom]).")
@click.option("--raw-shape", nargs=2, type=Finite(1, 1 << 20, integer=True), default=None, metavar="ROWS COLS",
              help="Raw files: frame size (rows x columns).")
@library_option("--raw-dtype", type=LibraryChoice(".importers:DTYPES"),
                default=".importers:RawSpec.dtype", show_default=True, help="Raw files: pixel type.")
@library_option("--raw-endian", type=LibraryChoice(".importers:ENDIANS"), default=".importers:RawSpec.endian",
                show_default=True, help="Raw files: byte order.")
@library_option("--raw-header", type=Finite(0, 1 << 62, integer=True), default=".importers:RawSpec.header",
                show_default=True, help="Raw files: bytes to skip at the start of each file.")
@library_option("--raw-frame-header", type=Finite(0, 1 << 62, integer=True), default=".importers:RawSpec.frame_header",
                show_default=True, help="Raw files: bytes to skip before every frame (a per-frame header).")
@click.option("--kind", type=LibraryChoice(".projections:KINDS", dashes=True), default="intensity", show_default=True,
              help="What the files hold: detector counts, or line integrals -ln(I/I0).")
@click.option("--i0", type=Finite(0, I0_MAX, lo_open=True), default=None,
              help="Bare-beam counts per pixel (intensity). Default with --flat: median(flat - dark).")
@click.option("--dark", multiple=True, type=click.Path(path_type=Path),
              help="Dark field file(s) or folder, same format; frames are averaged. Repeatable.")
@click.option("--flat", multiple=True, type=click.Path(path_type=Path),
              help="Flat (bare-beam) field file(s) or folder, same format; frames are averaged. Repeatable.")
@click.option("--defect-map", "defect_map", type=click.Path(path_type=Path), default=None, metavar="FILE",
              help="Defective pixels: a TIFF or .npy mask the size of a frame as read (before --flip-rows/--flip-cols), "
                   "nonzero = defective; OR-ed with the map measured from --dark/--flat (dead, bright, hot, noisy). "
                   "Defects are interpolated in the stored projections and left out of the BB fits.")
@click.option("--lag", "lag", default=None, metavar="A1[,A2...]",
              help="Panel lag: frame n reads a_k of frame n-k's signal (y_n = (1 - sum a) x_n + sum a_k x_(n-k)); "
                   "removed recursively in the order the frames are given, after the dark and before the gain. "
                   "Each a_k >= 0, sum < 1. See docs/INTEROP.md.")
@click.option("--flip-rows", is_flag=True, help="Reverse the row order (so that row 0 is at the top, world +y down).")
@click.option("--flip-cols", is_flag=True, help="Reverse the column order.")
@click.option("--pitch", type=Finite(1e-4, 100), default=None,
              help="Pixel pitch (RTK projection spacing), mm. Default: the frames' headers (Varian, DICOM), or "
                   "409.6 mm / size with --elekta-frames (as RTK reads HIS); required for the others.")
@click.option("--pitch-v", type=Finite(1e-4, 100), default=None, help="Row pitch if it differs, mm.")
@click.option("--origin", nargs=2, type=Finite(-LENGTH_MAX_MM, LENGTH_MAX_MM), default=None, metavar="U V",
              help="RTK projection origin: detector coordinate of pixel (0, 0), mm. Default: panel centred on (0, 0).")
@click.option("--rtk-geometry", type=click.Path(path_type=Path), default=None,
              help="Nominal geometry from an RTK ThreeDCircularProjectionGeometry XML file (instead of the flags below).")
@click.option("--varian-xml", type=click.Path(path_type=Path), default=None,
              help="Varian OBI (.hnd/.hnc): the acquisition's XML information file; the geometry comes from it and the "
                   "frames' headers (RTK's VarianObiGeometryReader).")
@click.option("--scan-xml", type=click.Path(path_type=Path), default=None,
              help="Varian TrueBeam/ProBeam (.xim): Scan.xml; the geometry comes from it and the frames' properties "
                   "(RTK's VarianProBeamGeometryReader).")
@click.option("--elekta-frames", type=click.Path(path_type=Path), default=None,
              help="Elekta XVI (.his): _Frames.xml; per-frame gantry angle and U/V centre "
                   "(RTK's ElektaXVI5GeometryXMLFileReader). Flags given with a vendor file override single values.")
@library_option("--dicom-increments", type=LibraryChoice(".importers.dicom:INCREMENTS"),
                default=".importers:GeometrySpec.dicom_increments", show_default=True,
              help="DICOM frames whose positioner gives the angles (used when no --rtk-geometry/--start/--step): "
                   "PositionerPrimary/SecondaryAngleIncrement holds each frame's angle from the first (relative) or "
                   "the change from frame to frame (steps). See docs/INTEROP.md.")
@click.option("--sid", type=Finite(1, LENGTH_MAX_MM), default=None, help="Source to isocentre, mm.")
@click.option("--sdd", type=Finite(1, LENGTH_MAX_MM), default=None, help="Source to detector, mm.")
@library_option("--start", "start_deg", type=Finite(-ANGLE_MAX_DEG, ANGLE_MAX_DEG),
                default=".importers:GeometrySpec.start_deg", show_default=True, help="First gantry angle, degrees.")
@click.option("--step", "step_deg", type=Finite(-360, 360), default=None, help="Gantry step per projection, degrees [default: 360/N].")
@click.option("--angles", "angles_file", type=click.Path(path_type=Path), default=None,
              help="Text file of gantry angles, degrees, one per projection (overrides --start/--step).")
@click.option("--direction", type=LibraryChoice(".importers:DIRECTIONS"), default="ccw", show_default=True,
              help="ccw: gantry angle increasing (RTK sense); cw: decreasing.")
@library_option("--detector-offset", nargs=2, type=Finite(-1e4, 1e4), default=".importers:GeometrySpec.detector_offset",
                show_default=True, metavar="DX DY",
                help="Panel offset, mm (RTK ProjectionOffsetX/Y; DX for a half-fan scan).")
@common_options
def import_(quiet, as_json, **options):
    """Make a scan file from a real imager's projections: TIFF, raw, HIS, Varian HND/HNC/XIM, DICOM.

    FILES are files or folders (a folder's files of its one format, TIFF, HIS, HND, HNC, XIM or DICOM,
    are taken in natural order; a folder of several formats needs --format). The nominal geometry
    comes from flags (a circular orbit), from an RTK geometry
    XML file, or from the machine's own files (--varian-xml, --scan-xml, --elekta-frames). The
    scan file works with detect, calibrate and reconstruct like a simulated one. See docs/INTEROP.md.

    \b
    Example:
      cbctcal import proj/ --phantom cho24 --pitch 0.8 --sid 1000 --sdd 1536 -o scan.h5
      cbctcal import scan.raw --raw-shape 512 512 --raw-dtype float32 --kind line-integral \\
          --pitch 0.8 --rtk-geometry geometry.xml --phantom cho24 -o scan.h5
      cbctcal import frames/*.his --dark dark.his --flat flat.his --pitch 0.8 --sid 1000 --sdd 1536 \\
          --angles angles.txt --phantom cho24 -o scan.h5
      cbctcal import Acquisitions/ --scan-xml Scan.xml --flat Calibrations/Air/Filter.xim \\
          --phantom cho24 -o scan.h5
    """
    from ..importers import ImportOptions

    if click.get_current_context().get_parameter_source("detector_offset") != click.core.ParameterSource.COMMANDLINE:
        options["detector_offset"] = None  # not given: a vendor's per-frame offsets are kept
    opts = ImportOptions.from_options(**options)
    with progress_bar(None, "import", quiet or as_json) as adv:
        result = opts.run(progress=adv, command=command_provenance())
    report(result, as_json=as_json, quiet=quiet, title=f"cbctcal import -> {opts.output}")
    warn(result.warnings, as_json=as_json)

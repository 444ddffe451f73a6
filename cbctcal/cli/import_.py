"""``cbctcal import``: a scan file from a real imager's projections and geometry files
(:mod:`cbctcal.importers`; docs/INTEROP.md)."""

from __future__ import annotations

from pathlib import Path

import click

from ..errors import CbctcalError
from ..validate import ANGLE_MAX_DEG, I0_MAX, LENGTH_MAX_MM
from .common import (_phantom_file, _posed, LibraryChoice, command_provenance, common_options, library_option,
                     phantom_pose_options, progress_bar, report, warn)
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
def import_(files, phantom, phantom_offset, phantom_tilt, fmt, raw_shape, raw_dtype, raw_endian, raw_header,
            raw_frame_header, kind,
            i0, dark, flat, flip_rows, flip_cols, pitch, pitch_v, origin, rtk_geometry, sid, sdd, start_deg, step_deg,
            angles_file, direction, detector_offset, varian_xml, scan_xml, elekta_frames, output, force, quiet,
            as_json, dicom_increments, defect_map, lag):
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
    from ..importers import GeometrySpec, RawSpec, import_scan
    from ..phantom import load_phantom

    if rtk_geometry is not None and (sid is not None or sdd is not None or angles_file is not None
                                     or step_deg is not None or start_deg != 0.0 or any(detector_offset)):
        raise CbctcalError("--rtk-geometry gives the whole orbit; drop --sid/--sdd/--start/--step/--angles/--detector-offset")
    vendor = [(name, path) for name, opt, path in (("varian-obi", "--varian-xml", varian_xml),
                                                    ("varian-probeam", "--scan-xml", scan_xml),
                                                    ("elekta-xvi", "--elekta-frames", elekta_frames)) if path is not None]
    if len(vendor) > 1 or (vendor and rtk_geometry is not None):
        raise CbctcalError("give one geometry file: --rtk-geometry, --varian-xml, --scan-xml or --elekta-frames")
    if vendor and (step_deg is not None or start_deg != 0.0):
        raise CbctcalError("--start/--step: the vendor's files give each frame's angle; override them with --angles FILE")
    offset_given = click.get_current_context().get_parameter_source("detector_offset") == \
        click.core.ParameterSource.COMMANDLINE
    from ..io import check_outputs

    lag_coefficients = _parse_lag(lag)
    inputs = _import_inputs(files, fmt)
    check_outputs([output], [*inputs, *_import_inputs(dark, fmt), *_import_inputs(flat, fmt),
                             rtk_geometry, angles_file, varian_xml, scan_xml, elekta_frames, _phantom_file(phantom),
                             defect_map],
                  force)
    _check_raw_options(inputs, fmt, {"--raw-shape": raw_shape, "--raw-header": raw_header,
                                     "--raw-frame-header": raw_frame_header})
    ph = _posed(load_phantom(phantom), phantom_offset, phantom_tilt)
    geo = GeometrySpec(pitch, pitch_v or pitch, tuple(origin) if origin else None,
                       str(rtk_geometry) if rtk_geometry else None, sid, sdd, start_deg, step_deg,
                       str(angles_file) if angles_file else None, 1 if direction == "ccw" else -1, tuple(detector_offset),
                       vendor[0][0] if vendor else None, str(vendor[0][1]) if vendor else None, offset_given,
                       dicom_increments=dicom_increments)
    raw = (RawSpec(raw_shape[0], raw_shape[1], raw_dtype, raw_endian, raw_header, raw_frame_header)
           if raw_shape else None)
    with progress_bar(None, "import", quiet or as_json) as adv:
        summary = import_scan(files, output, ph, geo, fmt=fmt, raw=raw, kind=kind.replace("-", "_"), i0=i0,
                              dark=list(dark) or None, flat=list(flat) or None, flip_rows=flip_rows,
                              flip_cols=flip_cols, force=force, progress=adv, command=command_provenance(),
                              defect_file=defect_map, lag=lag_coefficients)
    report(summary, as_json=as_json, quiet=quiet, title=f"cbctcal import -> {output}")
    warn(summary["warnings"], as_json=as_json)


def _import_inputs(paths, fmt: str) -> list:
    """The files `import` will read from FILES (folders expanded), for the output check; as given
    when they cannot be expanded (the importer then says why)."""
    from ..importers import expand_inputs

    try:
        return expand_inputs(list(paths), fmt) if paths else []
    except CbctcalError:
        return list(paths)


def _check_raw_options(inputs, fmt: str, given: dict) -> None:
    """Options of raw files given for files that are not raw (a TIFF or HIS file knows its own frame
    size and header) are an error, not ignored."""
    from ..importers import detect_format

    given = [k for k, v in given.items() if v]
    if not given:
        return
    for p in inputs:
        if Path(p).is_file():
            kind = detect_format(Path(p), fmt)
            if kind != "raw":
                raise CbctcalError(f"{', '.join(given)}: for raw files only, and {p} is {kind.upper()} (its frame "
                                   "size and header come from the file; drop the option, or give --format raw)")


def _parse_lag(text):
    """``--lag a1[,a2...]``: the coefficients (checked by :func:`cbctcal.importers.check_lag`), None
    when not given."""
    if text is None:
        return None
    from ..importers import ImportFormatError, check_lag

    try:
        vals = [float(t) for t in str(text).replace(" ", "").split(",")]
    except ValueError:
        raise ImportFormatError(f"--lag {text!r}: give the coefficients as numbers a1[,a2...], e.g. 0.03,0.01") from None
    return check_lag(vals)

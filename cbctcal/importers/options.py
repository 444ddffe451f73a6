"""The options of ``cbctcal import`` and their rules: what may be given together, and what each needs.

:meth:`ImportOptions.from_options` takes the options as the command line names them (``--rtk-geometry``
is ``rtk_geometry``, ``--start`` is ``start_deg``, ...) and refuses, in one line each
(:class:`cbctcal.errors.CbctcalError`, :class:`~cbctcal.importers.ImportFormatError` for ``--lag``),
what the command refuses before any work:

* ``--rtk-geometry`` with any of ``--sid/--sdd/--start/--step/--angles/--detector-offset`` (the RTK
  file gives the whole orbit);
* more than one geometry file (``--rtk-geometry``, ``--varian-xml``, ``--scan-xml``, ``--elekta-frames``);
* ``--start/--step`` with a vendor's geometry file (it gives each frame's angle; ``--angles`` overrides);
* ``--lag`` that is not a list of numbers, or whose coefficients :func:`~cbctcal.importers.check_lag`
  refuses;
* an output that is one of the inputs, or that exists without ``force`` (:func:`cbctcal.io.check_outputs`);
* the raw files' options (``--raw-shape``, ``--raw-header``, ``--raw-frame-header``) for inputs that
  are not raw files.

What it builds says where each part of the import comes from: the frames (``inputs``, ``fmt``, a
:class:`~cbctcal.importers.RawSpec`), the nominal geometry (a :class:`~cbctcal.importers.GeometrySpec`),
the corrections (:class:`CorrectionSpec`: dark, flat, I0, defect map, lag, flips) and the phantom with
its pose (:class:`PhantomSpec`). :meth:`ImportOptions.run` then imports (:func:`~cbctcal.importers.import_scan`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

from ..errors import CbctcalError
from .common import ImportFormatError
from .corrections import check_lag
from .frames import RawSpec, detect_format, expand_inputs
from .pipeline import GeometrySpec, ImportResult, import_scan


@dataclass(frozen=True, kw_only=True)
class PhantomSpec:
    """The phantom scanned: a bundled phantom's name or a phantom JSON file, and the pose that replaces
    its file's (``offset``, mm, and ``tilt_deg``, degrees: ``--phantom-offset``, ``--phantom-tilt``;
    each alone keeps the file's other half)."""

    name: str
    offset: tuple[float, float, float] | None = None
    tilt_deg: tuple[float, float, float] | None = None

    def path(self) -> Path:
        """The file the phantom is read from (a name is a file in ``phantoms/``).

        Returns
        -------
        Path
            :func:`cbctcal.phantom.phantom_path` of the name.
        """
        from ..phantom import phantom_path

        return phantom_path(self.name)

    def load(self):
        """The phantom, read and placed.

        Returns
        -------
        Phantom
            The file's phantom, with ``offset`` and ``tilt_deg`` in place of its pose's where given.

        Raises
        ------
        PhantomError
            No such phantom, or a file that is not one.
        """
        from ..phantom import load_phantom

        return load_phantom(self.name).posed(self.offset, self.tilt_deg)


@dataclass(frozen=True, kw_only=True)
class CorrectionSpec:
    """How the frames are corrected (:func:`cbctcal.importers.make_correction`): what they hold
    (``kind``: ``"intensity"`` or ``"line_integral"``), the bare-beam counts ``i0`` (None: the flat
    field's median), the dark and flat field files, a defect map file, the lag coefficients (checked,
    :func:`~cbctcal.importers.check_lag`) and the flips of the rows and columns."""

    kind: str = "intensity"
    i0: float | None = None
    dark: tuple[Path, ...] = ()
    flat: tuple[Path, ...] = ()
    defect_file: Path | None = None
    lag: tuple[float, ...] | None = None
    flip_rows: bool = False
    flip_cols: bool = False


@dataclass(frozen=True, kw_only=True)
class ImportOptions:
    """One import, checked: the projection files and folders (``inputs``, as given), the scan file
    written (``output``, replaced only with ``force``), the phantom, the nominal geometry, the input
    format and how raw files are read, and the corrections. :meth:`from_options` builds it from the
    command's options; :meth:`run` imports."""

    inputs: tuple[Path, ...]
    output: Path
    phantom: PhantomSpec
    geometry: GeometrySpec
    fmt: str = "auto"
    raw: RawSpec | None = None
    corrections: CorrectionSpec = field(default_factory=CorrectionSpec)
    force: bool = False

    @classmethod
    def from_options(cls, *, files: Sequence[str | Path], output: str | Path, phantom: str,
                     phantom_offset: Sequence[float] | None = None, phantom_tilt: Sequence[float] | None = None,
                     fmt: str = "auto", raw_shape: Sequence[int] | None = None, raw_dtype: str = RawSpec.dtype,
                     raw_endian: str = RawSpec.endian, raw_header: int = RawSpec.header,
                     raw_frame_header: int = RawSpec.frame_header, kind: str = "intensity", i0: float | None = None,
                     dark: Sequence[str | Path] = (), flat: Sequence[str | Path] = (),
                     defect_map: str | Path | None = None, lag: str | Sequence[float] | None = None,
                     flip_rows: bool = False, flip_cols: bool = False, pitch: float | None = None,
                     pitch_v: float | None = None, origin: Sequence[float] | None = None,
                     rtk_geometry: str | Path | None = None, varian_xml: str | Path | None = None,
                     scan_xml: str | Path | None = None, elekta_frames: str | Path | None = None,
                     dicom_increments: str = GeometrySpec.dicom_increments, sid: float | None = None,
                     sdd: float | None = None, start_deg: float = GeometrySpec.start_deg,
                     step_deg: float | None = None, angles_file: str | Path | None = None, direction: str = "ccw",
                     detector_offset: Sequence[float] | None = None, force: bool = False) -> "ImportOptions":
        """The import the options ask for, with the rules of the module's docstring checked, in that
        order; nothing is read but the folders' listings and the first bytes of the inputs (for their
        format).

        Parameters
        ----------
        files : sequence of str or Path
            Projection files and folders (FILES).
        output : str or Path
            The scan file (``-o``).
        phantom : str
            The phantom's name or JSON file (``--phantom``).
        phantom_offset, phantom_tilt : sequence of 3 float, optional
            The phantom's pose, in place of its file's (``--phantom-offset`` mm, ``--phantom-tilt`` degrees).
        fmt : str
            One of :data:`cbctcal.importers.FORMATS` (``--format``).
        raw_shape : (int, int), optional
            Raw frames' rows and columns (``--raw-shape``); None: the input is not raw.
        raw_dtype, raw_endian : str
            Raw pixels' type and byte order (``--raw-dtype``, ``--raw-endian``).
        raw_header, raw_frame_header : int
            Bytes skipped at the start of each raw file and before each frame.
        kind : str
            ``"intensity"`` or ``"line-integral"`` (``"line_integral"`` too).
        i0 : float, optional
            Bare-beam counts per pixel (``--i0``).
        dark, flat : sequence of str or Path
            Dark and flat field files or folders (``--dark``, ``--flat``).
        defect_map : str or Path, optional
            A defect map file (``--defect-map``).
        lag : str or sequence of float, optional
            Lag coefficients, ``"a1[,a2...]"`` as ``--lag`` takes them, or the numbers.
        flip_rows, flip_cols : bool
            Reverse every frame's rows (columns).
        pitch, pitch_v : float, optional
            Pixel pitch, and the row pitch if it differs, mm.
        origin : (float, float), optional
            Detector coordinate of pixel (0, 0), mm (``--origin``).
        rtk_geometry, varian_xml, scan_xml, elekta_frames : str or Path, optional
            The geometry file: RTK's, Varian OBI's, Varian TrueBeam/ProBeam's Scan.xml, Elekta XVI's _Frames.xml.
        dicom_increments : str
            How a DICOM positioner's angle increments read (``--dicom-increments``).
        sid, sdd : float, optional
            Source to isocentre and to detector, mm.
        start_deg : float
            First gantry angle, degrees (``--start``).
        step_deg : float, optional
            Gantry step per projection, degrees (``--step``; None: 360 / N).
        angles_file : str or Path, optional
            A text file of gantry angles (``--angles``).
        direction : str
            ``"ccw"`` (gantry angle increasing) or ``"cw"``.
        detector_offset : (float, float), optional
            Panel offset, mm (``--detector-offset``); None when not given (with a vendor's file, a given
            offset replaces the per-frame offsets).
        force : bool
            Whether an existing output may be replaced.

        Returns
        -------
        ImportOptions
            The import, ready to :meth:`run`.

        Raises
        ------
        CbctcalError
            Geometry options that do not go together, or raw files' options for inputs that are not raw.
        ImportFormatError
            ``lag`` that is not a list of numbers or is refused by :func:`~cbctcal.importers.check_lag`.
        FormatError
            The output refused (:func:`cbctcal.io.check_outputs`).
        """
        from ..io import check_outputs
        from ..phantom import phantom_path

        if rtk_geometry is not None and (sid is not None or sdd is not None or angles_file is not None
                                         or step_deg is not None or start_deg != 0.0 or any(detector_offset or ())):
            raise CbctcalError("--rtk-geometry gives the whole orbit; drop --sid/--sdd/--start/--step/--angles/"
                               "--detector-offset")
        vendor = [(name, path) for name, path in (("varian-obi", varian_xml), ("varian-probeam", scan_xml),
                                                  ("elekta-xvi", elekta_frames)) if path is not None]
        if len(vendor) > 1 or (vendor and rtk_geometry is not None):
            raise CbctcalError("give one geometry file: --rtk-geometry, --varian-xml, --scan-xml or --elekta-frames")
        if vendor and (step_deg is not None or start_deg != 0.0):
            raise CbctcalError("--start/--step: the vendor's files give each frame's angle; override them with "
                               "--angles FILE")
        lag_coefficients = _parse_lag(lag)
        inputs = _expanded(files, fmt)
        check_outputs([output], [*inputs, *_expanded(dark, fmt), *_expanded(flat, fmt), rtk_geometry, angles_file,
                                 varian_xml, scan_xml, elekta_frames, phantom_path(phantom), defect_map],
                      force)
        _check_raw_options(inputs, fmt, {"--raw-shape": raw_shape, "--raw-header": raw_header,
                                         "--raw-frame-header": raw_frame_header})
        geometry = GeometrySpec(
            pitch_u=pitch, pitch_v=pitch_v or pitch, origin=tuple(origin) if origin else None,
            rtk_xml=str(rtk_geometry) if rtk_geometry else None, sid=sid, sdd=sdd, start_deg=start_deg,
            step_deg=step_deg, angles_file=str(angles_file) if angles_file else None,
            direction=1 if direction == "ccw" else -1,
            detector_offset=tuple(detector_offset) if detector_offset is not None else GeometrySpec.detector_offset,
            vendor=vendor[0][0] if vendor else None, vendor_xml=str(vendor[0][1]) if vendor else None,
            override_offset=detector_offset is not None, dicom_increments=dicom_increments)
        raw = (RawSpec(raw_shape[0], raw_shape[1], raw_dtype, raw_endian, raw_header, raw_frame_header)
               if raw_shape else None)
        corrections = CorrectionSpec(kind=kind.replace("-", "_"), i0=i0, dark=tuple(dark), flat=tuple(flat),
                                     defect_file=defect_map, lag=lag_coefficients, flip_rows=flip_rows,
                                     flip_cols=flip_cols)
        return cls(inputs=tuple(files), output=output, phantom=PhantomSpec(
            name=phantom, offset=tuple(phantom_offset) if phantom_offset is not None else None,
            tilt_deg=tuple(phantom_tilt) if phantom_tilt is not None else None), geometry=geometry, fmt=fmt,
            raw=raw, corrections=corrections, force=force)

    def run(self, *, command: str | None = None, progress: Callable[..., None] | None = None) -> ImportResult:
        """Import: the phantom read (:meth:`PhantomSpec.load`), then :func:`~cbctcal.importers.import_scan`.

        Parameters
        ----------
        command : str, optional
            The provenance the scan file records.
        progress : callable, optional
            ``progress(n, total=None)``, as :func:`~cbctcal.importers.import_scan` calls it.

        Returns
        -------
        ImportResult
            What was written.
        """
        c = self.corrections
        return import_scan(self.inputs, self.output, self.phantom.load(), self.geometry, fmt=self.fmt, raw=self.raw,
                           kind=c.kind, i0=c.i0, dark=list(c.dark) or None, flat=list(c.flat) or None,
                           flip_rows=c.flip_rows, flip_cols=c.flip_cols, force=self.force, progress=progress,
                           command=command, defect_file=c.defect_file, lag=c.lag)


def _expanded(paths, fmt: str) -> list:
    """The files the import will read from ``paths`` (folders expanded), for the output check; as given
    when they cannot be expanded (the importer then says why)."""
    try:
        return expand_inputs(list(paths), fmt) if paths else []
    except CbctcalError:
        return list(paths)


def _check_raw_options(inputs, fmt: str, given: dict) -> None:
    """Options of raw files given for files that are not raw (a TIFF or HIS file knows its own frame
    size and header) are an error, not ignored."""
    given = [k for k, v in given.items() if v]
    if not given:
        return
    for p in inputs:
        if Path(p).is_file():
            kind = detect_format(Path(p), fmt)
            if kind != "raw":
                raise CbctcalError(f"{', '.join(given)}: for raw files only, and {p} is {kind.upper()} (its frame "
                                   "size and header come from the file; drop the option, or give --format raw)")


def _parse_lag(text) -> tuple[float, ...] | None:
    """``--lag a1[,a2...]`` (or the numbers): the coefficients checked by
    :func:`~cbctcal.importers.check_lag`; None when not given."""
    if text is None:
        return None
    if not isinstance(text, str):
        return check_lag(list(text))
    try:
        vals = [float(t) for t in str(text).replace(" ", "").split(",")]
    except ValueError:
        raise ImportFormatError(f"--lag {text!r}: give the coefficients as numbers a1[,a2...], e.g. 0.03,0.01") from None
    return check_lag(vals)

"""``cbctcal import`` itself: where the nominal geometry comes from (:class:`GeometrySpec`: flags, an
RTK XML file, the machine's own files or the frames' DICOM positioner) and the import
(:func:`import_scan`): the frames read (:mod:`cbctcal.importers.frames`), corrected
(:mod:`cbctcal.importers.corrections`) and streamed into a ``cbctcal-scan`` file with the orbit; what
it wrote is its :class:`ImportResult`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from ..geometry import Detector, GeometryError, Orbit
from ..results import Result, rfield
from .common import ImportFormatError
from .corrections import cause_text, make_correction
from .frames import FrameStack, RawSpec
from .nominal import check_angles_advance, orbit_from_flags, read_angles_file
from .rtk import orbit_from_rtk_xml


@dataclass(kw_only=True)
class GeometrySpec:
    """Where the nominal geometry comes from: flags (circular orbit), an RTK XML file, or the
    machine's own metadata (``vendor``: one of :data:`cbctcal.importers.vendor_geometry.VENDORS`, with its
    XML file; flags given then override single values: SID, SDD, panel offsets, angles, pitch).
    Built with keywords only; :meth:`cbctcal.importers.ImportOptions.from_options` builds it from the
    command's options, with their rules."""

    pitch_u: float | None
    pitch_v: float | None
    origin: tuple[float, float] | None = None  # RTK projection-image origin (mm); None: centred
    rtk_xml: str | None = None
    sid: float | None = None
    sdd: float | None = None
    start_deg: float = 0.0
    step_deg: float | None = None
    angles_file: str | None = None
    direction: int = 1
    detector_offset: tuple[float, float] = (0.0, 0.0)
    vendor: str | None = None
    vendor_xml: str | None = None
    override_offset: bool = False  # vendor geometry: detector_offset replaces the per-frame offsets
    dicom_increments: str = "relative"  # DICOM positioner angle increments: cbctcal.importers.dicom.INCREMENTS

    def build(self, n_views: int, rows: int, cols: int, stack: "FrameStack | None" = None) -> tuple[Orbit, dict]:
        """The nominal orbit of ``n_views`` frames of ``rows x cols`` px, from what this spec names
        (a DICOM positioner is read when no other geometry is given: docs/INTEROP.md).

        Parameters
        ----------
        n_views : int
            The number of projections.
        rows, cols : int
            The frame size, px.
        stack : FrameStack, optional
            The frames: their headers give pitch, angles and vendor metadata.

        Returns
        -------
        orbit : Orbit
            The nominal orbit.
        notes : dict
            ``source`` (e.g. ``"flags"``, ``"rtk-xml:G.xml"``, ``"varian-obi:Scan.xml"``) and what
            the reader noted.

        Raises
        ------
        ImportFormatError
            No pitch, no SID/SDD, an orbit whose number of views differs from the frames', what
            the geometry's reader refuses, or a geometry beyond what a cbctcal file holds (the
            readers' limits, :func:`cbctcal.validate.check_orbit_values` and
            :func:`~cbctcal.validate.check_detector_values`: later commands would refuse the scan).
        """
        from ..validate import check_detector_values, check_orbit_values

        orbit, notes = self._build(n_views, rows, cols, stack)
        src = notes["source"]
        where = (f"{self.vendor} geometry ({self.vendor_xml})" if self.vendor is not None else
                 f"RTK geometry {self.rtk_xml}" if self.rtk_xml is not None else f"the nominal geometry ({src})")
        names = [s.path.name for s, _ in stack.index] if stack is not None and len(stack) == len(orbit) else None
        det = orbit.detector
        headers = self.pitch_u is None and notes.get("pitch_from") != "rtk-his-convention"
        check_detector_values(det.n_u, det.n_v, det.pitch_u, det.pitch_v, det.origin_u, det.origin_v,
                              where + (" (the pitch of the frames' headers; --pitch overrides it)" if headers else ""),
                              error=ImportFormatError)
        check_orbit_values(orbit.rtk_degrees(), where, sdd_beyond_sid=True, error=ImportFormatError,
                           view=(lambda k: f"frame {k} ({names[k]})") if names else None)
        return orbit, notes

    def _build(self, n_views: int, rows: int, cols: int, stack: "FrameStack | None") -> tuple[Orbit, dict]:
        if self.vendor is not None:
            return self._build_vendor(n_views, rows, cols, stack)
        if (self.rtk_xml is None and self.step_deg is None and self.start_deg == 0.0 and stack is not None
                and all(s.fmt == "dicom" for s in stack.sources)):
            import dataclasses

            from . import dicom

            if dicom.has_positioner(stack.sources[0].path):  # the frames' own positioner (docs/INTEROP.md)
                return dataclasses.replace(self, vendor="dicom", vendor_xml=str(stack.sources[0].path))._build_vendor(
                    n_views, rows, cols, stack)
        pu, pv = self.pitch_u, self.pitch_v
        if pu is None:
            pitches = {tuple(s.pitch) if s.pitch else None for s in stack.sources} if stack is not None else {None}
            if len(pitches) != 1 or None in pitches or not min(next(iter(pitches))) > 0:
                raise ImportFormatError("give the pixel pitch: --pitch MM (with --sid and --sdd, or --rtk-geometry); "
                                        "or the vendor's geometry file: --varian-xml, --scan-xml or --elekta-frames")
            pu, pv = next(iter(pitches))  # the headers' (Varian, DICOM), all alike
        o = self.origin or (None, None)
        try:
            det = Detector(cols, rows, pu, pv, o[0], o[1])
        except GeometryError as e:
            raise ImportFormatError(str(e)) from None
        if self.rtk_xml is not None:
            orbit, notes = orbit_from_rtk_xml(self.rtk_xml, det)
            if len(orbit) != n_views:
                raise ImportFormatError(f"RTK geometry {self.rtk_xml} has {len(orbit)} projections, "
                                        f"the input has {n_views} frames")
            return orbit, {"source": f"rtk-xml:{self.rtk_xml}", **notes}
        if self.sid is None or self.sdd is None:
            raise ImportFormatError("give the nominal geometry: --sid and --sdd (or --rtk-geometry G.xml)")
        angles = read_angles_file(self.angles_file) if self.angles_file else None
        orbit = orbit_from_flags(n_views, det, sid=self.sid, sdd=self.sdd, start_deg=self.start_deg,
                                 step_deg=self.step_deg, angles_deg=angles, direction=self.direction,
                                 detector_offset=self.detector_offset)
        src = "flags" + (f" + angles file {self.angles_file}" if self.angles_file else "")
        return orbit, {"source": src}

    def _build_vendor(self, n_views: int, rows: int, cols: int, stack: "FrameStack | None") -> tuple[Orbit, dict]:
        from . import vendor_geometry as vg

        if self.vendor not in vg.VENDORS:
            raise ImportFormatError(f"unknown vendor geometry {self.vendor!r}; choose from {', '.join(vg.VENDORS)}")
        if stack is None:
            raise ImportFormatError("vendor geometry needs the frames it describes")
        fmts = {s.fmt for s in stack.sources}
        want = {"varian-obi": {"hnd", "hnc"}, "varian-probeam": {"xim"}, "elekta-xvi": {"his"},
                "dicom": {"dicom"}}[self.vendor]
        if not fmts <= want:
            raise ImportFormatError(f"{self.vendor} geometry describes {' or '.join(sorted(want)).upper()} frames, "
                                    f"the input is {', '.join(sorted(fmts)).upper()}")
        files = [str(p) for s in stack.sources for p in [s.path] * s.n_frames]
        if self.vendor == "varian-obi":
            table, notes = vg.obi_geometry(self.vendor_xml, [s.angle_deg for s in stack.sources])
        elif self.vendor == "varian-probeam":
            table, notes = vg.probeam_geometry(self.vendor_xml, [s.meta.get("properties", {}) for s in stack.sources],
                                               files, n_files=len(stack.sources) + len(stack.skipped))
        elif self.vendor == "dicom":
            from . import dicom

            table, notes = dicom.positioner_geometry([s.path for s in stack.sources],
                                                     [s.n_frames for s in stack.sources], files, self.dicom_increments)
        else:
            table, notes = vg.elekta_geometry(self.vendor_xml)
            if len(table["gantry"]) != n_views:
                raise ImportFormatError(f"Elekta _Frames.xml {self.vendor_xml} has {len(table['gantry'])} frames, the "
                                        f"input has {n_views} projections")
        if self.vendor != "dicom":  # (DICOM's positioner carries no correction of the panel)
            notes["vendor_offsets_mm"] = {"u": table["proj_offset_x"].tolist(), "v": table["proj_offset_y"].tolist()}
        overridden = []
        for key, val in (("sid", self.sid), ("sdd", self.sdd)):
            if val is not None:
                table[key] = np.full(n_views, float(val))
                overridden.append(key)
        if self.override_offset:
            table["proj_offset_x"] = np.full(n_views, float(self.detector_offset[0]))
            table["proj_offset_y"] = np.full(n_views, float(self.detector_offset[1]))
            overridden.append("detector_offset")
        if self.angles_file:
            g = read_angles_file(self.angles_file)
            if g.size != n_views:
                raise ImportFormatError(f"the angles file gives {g.size} angles for {n_views} projections")
            table["gantry"] = g
            overridden.append("angles")
        what = f"{self.vendor} geometry ({self.vendor_xml})"
        for key, flag in (("sid", "--sid"), ("sdd", "--sdd")):
            if not np.all(np.isfinite(table[key])):
                k = int(np.flatnonzero(~np.isfinite(table[key]))[0])
                raise ImportFormatError(f"{files[k]}: the {self.vendor} frame {k} gives no {key.upper()} (DICOM: "
                                        "DistanceSourceToPatient / DistanceSourceToDetector): give " + flag)
        from ..validate import check_orbit_values

        check_orbit_values(table, what, view=lambda k: f"frame {k} ({Path(files[k]).name})", sdd_beyond_sid=True,
                           error=ImportFormatError)  # before the angle checks: an infinite angle is named here
        check_angles_advance(table["gantry"], what)
        vg.check_monotonic(table["gantry"], files, what)
        pu, pv = self.pitch_u, self.pitch_v
        if pu is None:
            if self.vendor == "elekta-xvi":
                pu, pv = vg.ELEKTA_PANEL_MM / cols, vg.ELEKTA_PANEL_MM / rows
            else:
                pitches = {tuple(s.pitch or (0.0, 0.0)) for s in stack.sources}
                if len(pitches) != 1:
                    raise ImportFormatError(f"the {', '.join(sorted(fmts)).upper()} headers disagree on the pixel pitch "
                                            f"({sorted(pitches)[:2]} mm): give --pitch")
                pu, pv = next(iter(pitches))
                if not (pu > 0 and pv > 0):
                    raise ImportFormatError(f"the {', '.join(sorted(fmts)).upper()} headers give no pixel pitch "
                                            f"({pu:g} x {pv:g} mm): give --pitch")
            notes["pitch_from"] = "rtk-his-convention" if self.vendor == "elekta-xvi" else "headers"
        else:
            pv = pu if pv is None else pv
            overridden.append("pitch")
        o = self.origin or (None, None)
        try:
            det = Detector(cols, rows, pu, pv, o[0], o[1])
            orbit = Orbit.from_rtk_degrees(table, det)
        except GeometryError as e:
            raise ImportFormatError(f"{what}: {e}") from None
        notes["overridden_by_flags"] = overridden
        return orbit, {"source": f"{self.vendor}:{self.vendor_xml}", **notes}


@dataclass(kw_only=True)
class ImportedDetector(Result):
    """The panel of an imported scan, as its summary gives it.

    Attributes
    ----------
    cols, rows : int
        The frame size, px.
    pitch_mm : (float, float)
        The pixel pitch along u and v, mm.
    origin_mm : (float, float)
        The detector coordinate (u, v) of pixel (0, 0), mm.
    """

    cols: int
    rows: int
    pitch_mm: tuple[float, float]
    origin_mm: tuple[float, float]


@dataclass(kw_only=True)
class ImportResult(Result):
    """What :func:`import_scan` wrote (``to_dict()``: what ``cbctcal import --json`` prints).

    Attributes
    ----------
    output : str
        The ``cbctcal-scan`` file.
    views : int
        Projections stored.
    files : int
        Input files read.
    format : str
        The input format (:data:`cbctcal.importers.FORMATS`, ``auto`` resolved).
    detector : ImportedDetector
        The panel.
    kind : str
        ``"intensity"`` or ``"line_integral"``.
    i0 : float or None
        Bare-beam counts per pixel (None: line integrals).
    gantry_deg : (float, float)
        The first and last gantry angle, degrees (RTK's).
    geometry : str
        Where the nominal geometry came from (``"flags"``, ``"rtk-xml:G.xml"``, ``"varian-obi:Scan.xml"``, ...).
    phantom : str
        The phantom's name.
    value_range : (float, float)
        The smallest and largest value stored.
    defect_pixels : int or None
        Defective pixels interpolated (None, and not written: no defect map was made).
    defects : dict or None
        Their counts per cause (:data:`cbctcal.importers.DEFECT_CAUSES`) and ``total``; written with
        ``defect_pixels``.
    lag : tuple of float or None
        The lag coefficients removed (None, and not written: no ``lag``).
    warnings : list of str
        Lines for ``cbctcal: warning:`` (saturation, clipped or defective pixels, empty frames, ...).
    """

    output: str
    views: int
    files: int
    format: str
    detector: ImportedDetector
    kind: str
    i0: float | None
    gantry_deg: tuple[float, float]
    geometry: str
    phantom: str
    value_range: tuple[float, float]
    defect_pixels: int | None = rfield(None, omit="none")
    defects: dict | None = rfield(None, omit="none")
    lag: tuple[float, ...] | None = rfield(None, omit="none")
    warnings: list[str] = rfield(default_factory=list)


def _check_line_integrals(block: np.ndarray, start: int, stack: "FrameStack") -> None:
    """Refuse projections (``--kind line-integral``) whose median is no line integral: above
    :data:`cbctcal.validate.LINE_INTEGRAL_MAX` (detector counts, not -ln(I/I0)) or below
    :data:`~cbctcal.validate.LINE_INTEGRAL_MIN` (brighter than the bare beam: ln(I/I0), or
    I0 wrong)."""
    from ..validate import I0_MAX, LINE_INTEGRAL_MAX, LINE_INTEGRAL_MIN

    med = np.median(block.reshape(len(block), -1), axis=1)
    for j in np.flatnonzero((med > LINE_INTEGRAL_MAX) | (med < LINE_INTEGRAL_MIN)):
        k = start + int(j)
        name = stack.index[k][0].path.name
        if med[j] > LINE_INTEGRAL_MAX:
            raise ImportFormatError(
                f"projection {k} ({name}): its median value {med[j]:.6g} is no line integral (-ln(I/I0) stays below "
                f"ln({I0_MAX:g}) = {LINE_INTEGRAL_MAX:.3g} for any beam cbctcal takes that left a count): these look "
                "like detector counts: import them with --kind intensity (and --i0 or --flat)")
        raise ImportFormatError(
            f"projection {k} ({name}): its median value {med[j]:.6g} is no line integral -ln(I/I0) (below "
            f"{LINE_INTEGRAL_MIN:g}: most of the panel brighter than e x the bare beam): is the sign or I0 wrong?")


def import_scan(inputs: Sequence[str | Path], output: str | Path, phantom, geometry: GeometrySpec, *,
                fmt: str = "auto", raw: RawSpec | None = None, kind: str = "intensity", i0: float | None = None,
                dark: Sequence[str | Path] | None = None, flat: Sequence[str | Path] | None = None,
                flip_rows: bool = False, flip_cols: bool = False, force: bool = False,
                command: str | None = None, chunk: int = 8,
                progress: Callable[..., None] | None = None, defect_file: str | Path | None = None,
                lag: Sequence[float] | None = None) -> ImportResult:
    """Read projections (and dark/flat fields), build the nominal orbit, write a ``cbctcal-scan``.

    Frames are streamed: at most ``chunk`` projections are held at a time. ``progress(n, total=None)``
    is called with ``total`` (the number of projections) once the inputs are opened, then with the
    number written after each chunk. Returns what was written.

    Parameters
    ----------
    inputs : sequence of str or Path
        Projection files and folders (:func:`expand_inputs`).
    output : str or Path
        The scan file written (docs/FORMAT.md).
    phantom : Phantom
        The phantom scanned, with its pose.
    geometry : GeometrySpec
        Where the nominal geometry comes from.
    fmt : str
        One of :data:`FORMATS`.
    raw : RawSpec, optional
        How to read raw files.
    kind : str
        ``"intensity"`` (counts) or ``"line_integral"``.
    i0 : float, optional
        Bare-beam counts per pixel; default the flat field's median.
    dark, flat : sequence of str or Path, optional
        Dark and flat field files.
    flip_rows, flip_cols : bool
        Reverse every frame's rows (columns).
    force : bool
        Whether an existing output may be replaced.
    command : str, optional
        The provenance (root attribute ``command``).
    chunk : int
        Projections held at a time.
    progress : callable, optional
        ``progress(n, total=None)``, as above.
    defect_file : str or Path, optional
        A defect map (``--defect-map``: TIFF or ``.npy``, nonzero = defective, frames as read),
        OR-ed with the one measured from the dark and flat fields (:func:`defect_map`).
    lag : sequence of float, optional
        Lag coefficients ``a1, a2, ...`` (``--lag``): the lag of the frames before is removed from
        each frame, in the order the frames are given (:class:`LagCorrection`).

    Returns
    -------
    ImportResult
        ``output``, ``views``, ``files``, ``format``, ``detector`` (cols, rows, pitch_mm,
        origin_mm), ``kind``, ``i0``, ``gantry_deg`` (first, last), ``geometry``, ``phantom``,
        ``value_range``, ``defect_pixels`` and ``defects`` (the counts per cause; only where a
        defect map was made), ``lag`` (only with ``lag``) and ``warnings`` (saturation, clipped or
        defective pixels, empty frames, ...).

    Raises
    ------
    ImportFormatError
        Inputs that cannot be read as claimed, a geometry that cannot be built, NaN or infinity
        in a corrected projection, intensities that are all zero, or line integrals whose median
        in a projection is no line integral (outside :data:`cbctcal.validate.LINE_INTEGRAL_MIN` ..
        :data:`~cbctcal.validate.LINE_INTEGRAL_MAX`: detector counts imported as line integrals).
    FormatError
        An output refused (:func:`cbctcal.io.check_output`).
    """
    from ..io import check_output, write_scan

    check_output(output, force)
    stack = FrameStack(inputs, fmt, raw, "projection")
    rows, cols = stack.shape
    dark_st = FrameStack(dark, fmt, raw, "dark") if dark else None
    flat_st = FrameStack(flat, fmt, raw, "flat") if flat else None
    corr, notes = make_correction(kind, stack.shape, i0=i0, dark=dark_st, flat=flat_st,
                                  flip_rows=flip_rows, flip_cols=flip_cols, defect_file=defect_file, lag=lag)
    orbit, gnotes = geometry.build(len(stack), rows, cols, stack=stack)
    settings = {"input": stack.describe(), "kind": kind, "i0": corr.i0,
                "dark": dark_st.describe() if dark_st else None, "flat": flat_st.describe() if flat_st else None,
                "flip_rows": flip_rows, "flip_cols": flip_cols, "geometry": gnotes, "corrections": notes,
                "files": [str(p) for p in stack.files][:10000]}
    if defect_file is not None:
        settings["defect_map_file"] = str(defect_file)
    if progress is not None:
        progress(0, total=len(stack))
    with write_scan(output, orbit, kind, corr.i0, force=force, command=command) as w:
        w.phantom(phantom)
        if corr.defects is not None:
            w.defects(corr.stored_defects, corr.defect_counts)
        st = _write_frames(w, stack, corr, kind, chunk, progress)
        settings["pixels_clipped_negative"] = corr.clipped
        settings["pixels_saturated"] = st.saturated
        settings["frames_all_zero"] = st.zero_frames
        w.import_settings(settings)
    warnings = _import_warnings(stack, dark_st, flat_st, gnotes, notes, corr, kind, st)
    det = orbit.detector
    g = orbit.rtk_degrees()["gantry"]
    defects = corr.defects is not None
    return ImportResult(output=str(output), views=len(stack), files=len(stack.files),
                        format=settings["input"]["format"],
                        detector=ImportedDetector(cols=det.n_u, rows=det.n_v, pitch_mm=(det.pitch_u, det.pitch_v),
                                                  origin_mm=(det.origin_u, det.origin_v)),
                        kind=kind, i0=corr.i0, gantry_deg=(float(g[0]), float(g[-1])),
                        geometry=gnotes["source"], phantom=phantom.name, value_range=(st.lo, st.hi),
                        defect_pixels=corr.defect_counts["total"] if defects else None,
                        defects=corr.defect_counts if defects else None,
                        lag=tuple(corr.lag.a) if corr.lag is not None else None,
                        warnings=warnings)


@dataclass
class _FrameStats:
    """What :func:`_write_frames` saw of the corrected frames: their range, the pixels above 1.5 I0
    and outside the line integrals' range, the saturated pixels of the raw frames, the all-zero frames."""

    lo: float = np.inf
    hi: float = -np.inf
    above: int = 0
    outside: int = 0
    saturated: int = 0
    zero_frames: list = field(default_factory=list)


def _write_frames(w, stack: "FrameStack", corr, kind: str, chunk: int, progress) -> _FrameStats:
    """Correct and write the projections, ``chunk`` at a time; refuse NaN, infinity, an all-zero scan
    of intensities and counts imported as line integrals."""
    from ..validate import LINE_INTEGRAL_MAX, LINE_INTEGRAL_MIN

    st = _FrameStats()
    sat_value = stack.saturation
    frames = stack.frames()
    for s in range(0, len(stack), chunk):
        e = min(len(stack), s + chunk)
        rows_ = []
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):  # NaN / infinity: refused below
            for k in range(s, e):
                a = next(frames)
                if not np.any(a):
                    st.zero_frames.append(k)
                if sat_value is not None:
                    st.saturated += int(np.count_nonzero(a >= sat_value))
                rows_.append(corr.apply(a))
        block = np.stack(rows_)
        if not np.all(np.isfinite(block)):
            bad = s + int(np.argwhere(~np.isfinite(block))[0][0])
            raise ImportFormatError(f"projection {bad} ({stack.index[bad][0].path.name}) contains NaN or infinity")
        if kind == "line_integral":
            _check_line_integrals(block, s, stack)
            st.outside += int(np.count_nonzero((block < LINE_INTEGRAL_MIN) | (block > LINE_INTEGRAL_MAX)))
        w.write(s, block)
        st.lo, st.hi = min(st.lo, float(block.min())), max(st.hi, float(block.max()))
        if kind == "intensity":
            st.above += int((block > 1.5 * corr.i0).sum())
        if progress is not None:
            progress(e - s)
    if kind == "intensity" and len(st.zero_frames) == len(stack):  # (zero line integrals: an empty beam)
        raise ImportFormatError(f"every one of the {len(stack)} projections is all zero: nothing was recorded")
    return st


def _import_warnings(stack, dark_st, flat_st, gnotes: dict, notes: dict, corr, kind: str, st: _FrameStats) -> list:
    """The import's warnings: the geometry's and the readers' notes, then what the frames showed."""
    from ..validate import LINE_INTEGRAL_MAX, LINE_INTEGRAL_MIN

    rows, cols = stack.shape
    n_pix = len(stack) * rows * cols
    warnings = list(gnotes.get("warnings", []))
    for fs in (stack, dark_st, flat_st):
        if fs is not None:
            warnings.extend(fs.notes())
    if stack.skipped:
        warnings.append(f"{len(stack.skipped)} empty frames (0 x 0 XIM) skipped: {stack.skipped[0].name}"
                        + (", ..." if len(stack.skipped) > 1 else "") + "; RTK 2.7 cannot read such a file at all "
                        "(its XimImageIO refuses a 0 x 0 image, and its ProBeam geometry reader then fails on the whole "
                        "list): leave them out of the file list to read the scan with RTK")
    if st.outside > 0.001 * n_pix:
        warnings.append(f"{st.outside} line-integral pixels ({100 * st.outside / n_pix:.2g} %) lie outside "
                        f"[{LINE_INTEGRAL_MIN:g}, {LINE_INTEGRAL_MAX:.3g}], values no -ln(I/I0) takes: dead or hot "
                        "pixels, or are these line integrals?")
    if kind == "intensity" and st.above > 0.01 * n_pix:
        warnings.append(f"{st.above} pixels exceed 1.5 x I0 ({corr.i0:g}): is I0 (or the flat field) right?")
    if corr.clipped:
        warnings.append(f"{corr.clipped} pixels were negative after dark subtraction and were set to 0")
    if corr.defect_counts.get("total"):
        warnings.append(f"{corr.defect_counts['total']} pixels are defective ({cause_text(corr.defect_counts)}): "
                        "interpolated from their neighbours in the stored projections and left out of the BB fits "
                        "(the scan's /defects)")
    if st.saturated > 0.001 * n_pix:
        warnings.append(f"{st.saturated} projection pixels ({100 * st.saturated / n_pix:.2g} %) are at "
                        f"the {stack.sources[0].dtype} maximum {stack.saturation:g}: the panel saturated, those rays "
                        "read as less attenuation than they had")
    if st.zero_frames:
        shown = ", ".join(f"{k} ({stack.index[k][0].path.name})" for k in st.zero_frames[:5])
        what = "" if kind == "intensity" else " line integrals (nothing attenuates)"
        warnings.append(f"{len(st.zero_frames)} projections are all zero{what} (dropped frames?): {shown}"
                        + (", ..." if len(st.zero_frames) > 5 else ""))
    if notes.get("flat_saturated_fraction", 0) > 0.01:
        warnings.append(f"the flat field is saturated: {100 * notes['flat_saturated_fraction']:.2g} % of its pixels "
                        f"are at the {flat_st.sources[0].dtype} maximum {flat_st.saturation:g}, so I0 and the gain are "
                        "too low there: take a flat field below saturation")
    return warnings

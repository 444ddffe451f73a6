"""``cbctcal export``: a calibrated orbit (or a scan's nominal one) in other tools' conventions.

Formats (each convention is written out in ``docs/INTEROP.md``):

* ``rtk``: RTK ``ThreeDCircularProjectionGeometry`` XML, version 3, as RTK's own writer lays it
  out (a parameter constant over projections written once at the top and omitted when 0, the
  gantry angle and the informative ``<Matrix>`` per projection). The projection image's origin
  and spacing, which RTK keeps in the image and not in the XML, are in a comment at the top.
* ``astra``: ASTRA ``cone_vec`` vectors, one 12-vector per view (``.npy`` and ``.txt``).
* ``tigre``: TIGRE's per-angle geometry arrays in Python TIGRE's order (``.npz``).
* ``matrices``: the 3x4 projection matrix of every view (``.npy`` and ``.txt``).
* ``csv``: the 9 RTK parameters and the physical quantities per view.

A flexmap with views filled from their neighbours (``FLAG_FILLED``: an estimate, not a
measurement) is refused unless ``allow_filled``; then every format that has room for it says which
views were filled: a ``filled`` column in CSV, a ``FILLED`` mark per view in the matrices' and
ASTRA's text files, the list in the RTK XML comment and in TIGRE's ``meta``.

Every output is written to a temporary name beside the target and renamed into place; an existing
output is refused unless ``force``. All geometry comes from :mod:`cbctcal.geometry`.
"""

from __future__ import annotations

import csv
import io as _io
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import __version__
from .errors import CbctcalError
from .geometry import ANGLE_PARAMS, PARAM_NAMES, Orbit, wrap_angle
from .io import atomic_outputs, check_outputs
from .results import Result

FORMATS = ("rtk", "astra", "tigre", "matrices", "csv")
#: The units the ``matrices`` format maps to: pixel indices, or detector mm (RTK's GetMatrix).
MATRIX_UNITS = ("px", "mm")

#: ASTRA world axes in terms of ours: (X, Y, Z)_astra = (x, -z, y). Rotation axis y -> Z; at gantry
#: 0 the source (our +z) is at ASTRA -Y, as in ASTRA's own ``cone`` geometry at angle 0.
ASTRA_FROM_OURS = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
#: TIGRE world axes in terms of ours: (x, y, z)_tigre = (z, x, y). Rotation axis y -> z; at gantry 0
#: the source (our +z) is at TIGRE +x, as in TIGRE at angle 0. TIGRE's detector rows run the other
#: way (its v index goes to -z), so TIGRE projections are ours with the rows reversed.
TIGRE_FROM_OURS = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


class ExportError(CbctcalError):
    """A geometry that cannot be exported as asked, or an output that cannot be written."""


# --------------------------------------------------------------------------------------------
# What to export
# --------------------------------------------------------------------------------------------

@dataclass
class ExportSource:
    """An orbit to export, with what describes it (a flexmap's per-view extras where present)."""

    orbit: Orbit
    what: str  # e.g. "flexmap (refine)" or "scan nominal geometry"
    path: str
    provenance: dict
    nominal: Orbit | None = None
    per_view: dict = field(default_factory=dict)  # name -> (N,) arrays with units in per_view_units
    per_view_units: dict = field(default_factory=dict)
    filled: np.ndarray | None = None  # (N,) bool: views filled from neighbours (None: a scan's nominal orbit)

    @property
    def filled_views(self) -> list[int]:
        return [] if self.filled is None else [int(i) for i in np.flatnonzero(self.filled)]


def load_source(path: str | Path) -> ExportSource:
    """A ``cbctcal-flexmap`` file (its calibrated orbit) or a ``cbctcal-scan`` (its nominal orbit).

    Parameters
    ----------
    path : str or Path
        The file (docs/FORMAT.md).

    Returns
    -------
    ExportSource
        The orbit, what it is, the file's provenance, the nominal orbit and, for a flexmap, the
        per-view residuals, BB counts, flags and filled views.

    Raises
    ------
    FormatError
        A missing or unreadable file, or one that is neither a flexmap nor a scan.
    """
    from .io import FLEXMAP_SCHEMA, SCAN_SCHEMA, FormatError, file_schema, read_flexmap, read_scan_info

    p = Path(path)
    schema = file_schema(p)  # a missing, locked or foreign file: one line
    if schema == FLEXMAP_SCHEMA:
        fm = read_flexmap(p)
        from .calib.common import FLAG_FILLED

        filled = (np.asarray(fm.flags, int) & FLAG_FILLED) != 0
        extra = {"residual_rms_px": fm.rms_px, "residual_max_px": fm.max_px, "n_bbs": fm.n_bbs, "flags": fm.flags,
                 "filled": filled.astype(int)}
        units = {"residual_rms_px": "px", "residual_max_px": "px", "n_bbs": "1", "flags": "1", "filled": "1"}
        return ExportSource(fm.orbit, f"flexmap ({fm.method})", str(p), fm.provenance, fm.nominal, extra, units,
                            filled)
    if schema == SCAN_SCHEMA:
        info = read_scan_info(p)
        return ExportSource(info.nominal, "scan nominal geometry", str(p), info.provenance, info.nominal)
    raise FormatError(f"{p} is a {schema or 'non-cbctcal'} file; export needs a cbctcal-flexmap (or a cbctcal-scan)")


# --------------------------------------------------------------------------------------------
# RTK
# --------------------------------------------------------------------------------------------

def _num(v: float) -> str:
    return repr(float(v))


def rtk_xml(orbit: Orbit, comment: str = "") -> str:
    """RTK ThreeDCircularProjectionGeometry XML v3 text, laid out as RTK's writer does.

    Parameters
    ----------
    orbit : Orbit
        The geometry; angles are written in degrees (gantry in [0, 360)), distances in mm.
    comment : str
        Text of an XML comment after the header (``--`` escaped); none when empty.

    Returns
    -------
    str
        The XML document, ending in a newline.
    """
    table = orbit.rtk_degrees()
    table["gantry"] = np.mod(table["gantry"], 360.0)  # RTK keeps gantry angles in [0, 360)
    mats = orbit.matrices_mm()
    glob = [("SourceToIsocenterDistance", "sid"), ("SourceToDetectorDistance", "sdd"),
            ("SourceOffsetX", "source_offset_x"), ("SourceOffsetY", "source_offset_y"),
            ("ProjectionOffsetX", "proj_offset_x"), ("ProjectionOffsetY", "proj_offset_y"),
            ("InPlaneAngle", "in_plane"), ("OutOfPlaneAngle", "out_of_plane")]
    out = ['<?xml version="1.0"?>', "<!DOCTYPE RTKGEOMETRY>"]
    if comment:
        out.append("<!-- " + comment.replace("--", "- -") + " -->")
    out.append('<RTKThreeDCircularGeometry version="3">')
    local = []
    for tag, name in glob:
        v = table[name]
        if np.all(v == v[0]):
            if v[0] != 0.0:
                out.append(f"  <{tag}>{_num(v[0])}</{tag}>")
        else:
            local.append((tag, name))
    for i in range(len(orbit)):
        out.append("  <Projection>")
        out.append(f"    <GantryAngle>{_num(table['gantry'][i])}</GantryAngle>")
        for tag, name in local:
            out.append(f"    <{tag}>{_num(table[name][i])}</{tag}>")
        out.append("    <Matrix>")
        for r in range(3):
            out.append("      " + " ".join(f"{mats[i, r, c]:.17g}" for c in range(4)))
        out.append("    </Matrix>")
        out.append("  </Projection>")
    out.append("</RTKThreeDCircularGeometry>")
    return "\n".join(out) + "\n"


def _detector_comment(orbit: Orbit, src: ExportSource | None) -> str:
    d = orbit.detector
    s = (f"cbctcal {__version__}: projection image {d.n_u} x {d.n_v} px, spacing {d.pitch_u!r} {d.pitch_v!r} mm, "
         f"origin {d.origin_u!r} {d.origin_v!r} mm (RTK image origin = detector coordinate of pixel 0,0)")
    if src is not None:
        s += f"; from {src.what} {src.path}"
        if src.filled_views:
            s += f"; views filled from neighbours (estimated, not measured): {_ranges(src.filled_views)}"
    return s


def _ranges(views) -> str:
    from .views import view_ranges

    return view_ranges(views)


# --------------------------------------------------------------------------------------------
# ASTRA
# --------------------------------------------------------------------------------------------

def astra_vectors(orbit: Orbit) -> np.ndarray:
    """ASTRA ``cone_vec`` vectors, (N, 12): source, detector centre, u, v (mm, ASTRA's axes).

    ``u`` is the step from detector pixel (0, 0) to (0, 1) (one column: our u), ``v`` from (0, 0)
    to (1, 0) (one row: our v); the detector centre is the panel's physical centre. ASTRA's
    projection array is (rows, views, cols): ``np.transpose(our_projections, (1, 0, 2))``.

    Parameters
    ----------
    orbit : Orbit
        The geometry.

    Returns
    -------
    ndarray, (N, 12)
        ``srcX srcY srcZ dX dY dZ uX uY uZ vX vY vZ`` per view, mm, in ASTRA's axes
        (:data:`ASTRA_FROM_OURS`).
    """
    a = ASTRA_FROM_OURS
    u, v, _ = orbit.detector_axes()
    d = orbit.detector
    return np.concatenate([orbit.source_positions() @ a.T, orbit.detector_centers() @ a.T,
                           (u * d.pitch_u) @ a.T, (v * d.pitch_v) @ a.T], axis=1)


# --------------------------------------------------------------------------------------------
# TIGRE
# --------------------------------------------------------------------------------------------

def euler_zyz(r: np.ndarray) -> np.ndarray:
    """(N, 3) angles (alpha, theta, psi) with ``R = Rz(alpha) Ry(theta) Rz(psi)``, radians.

    Parameters
    ----------
    r : array_like, (N, 3, 3) or (3, 3)
        Rotation matrices.

    Returns
    -------
    ndarray, (N, 3)
        (alpha, theta, psi), rad; theta in [0, pi]; at theta = 0 (gimbal lock) psi is 0 and
        alpha carries the whole rotation about z.
    """
    r = np.asarray(r, float).reshape(-1, 3, 3)
    theta = np.arccos(np.clip(r[:, 2, 2], -1.0, 1.0))
    st = np.sin(theta)
    alpha = np.where(st > 1e-12, np.arctan2(r[:, 1, 2], r[:, 0, 2]), np.arctan2(r[:, 1, 0], r[:, 0, 0]))
    psi = np.where(st > 1e-12, np.arctan2(r[:, 2, 1], -r[:, 2, 0]), 0.0)
    return np.stack([alpha, theta, psi], -1)


def tigre_geometry(orbit: Orbit) -> dict:
    """TIGRE per-angle geometry (Python TIGRE's field names, shapes and axis order), mm and radians.

    Per view, TIGRE places the source at (DSO, 0, 0) and the detector plane at x = -(DSD - DSO)
    in its system frame, offsets the detector by ``offDetector``, rotates the system by
    ``Rz(alpha) Ry(theta) Rz(psi)`` (``angles``) and moves the image by ``offOrigin``. Each of our
    views maps exactly: DSO = SID, DSD = SDD, ``rotDetector`` = 0 (RTK's rotated frame is the
    detector's own), the source offset goes into ``offOrigin`` and the panel centre's offset
    from the source's foot into ``offDetector``. Python TIGRE orders the vectors (z, y, x) for
    ``offOrigin``, (v, u) for ``offDetector`` and the detector sizes, (yaw, pitch, roll) for
    ``rotDetector``; these arrays follow it.

    Parameters
    ----------
    orbit : Orbit
        The geometry.

    Returns
    -------
    dict
        ``DSO``, ``DSD``, ``angles``, ``offOrigin``, ``offDetector``, ``rotDetector``, ``COR``
        (per view), ``nDetector``, ``dDetector``, ``sDetector``; units in :data:`TIGRE_UNITS`.
    """
    p = orbit.params
    n = len(orbit)
    t = TIGRE_FROM_OURS
    rz = np.einsum("ij,njk,lk->nil", t, np.transpose(orbit.rotations(), (0, 2, 1)), t)  # T R^T T^T
    ang = euler_zyz(rz)
    s_off = np.stack([np.zeros(n), p[:, 7], p[:, 8]], -1)  # (x, y, z)_tigre-system of the source's shift
    off_origin = -np.einsum("nij,nj->ni", rz, s_off)  # TIGRE x, y, z
    c = orbit.detector.center_mm
    off_u = p[:, 3] + c[0] - p[:, 7]
    off_v = p[:, 4] + c[1] - p[:, 8]
    d = orbit.detector
    return {
        "DSO": p[:, 0].copy(),
        "DSD": p[:, 1].copy(),
        "angles": ang,
        "offOrigin": off_origin[:, ::-1].copy(),  # (z, y, x) as Python TIGRE orders it
        "offDetector": np.stack([off_v, off_u], -1),  # (v, u)
        "rotDetector": np.zeros((n, 3)),
        "COR": np.zeros(n),
        "nDetector": np.array([d.n_v, d.n_u]),
        "dDetector": np.array([d.pitch_v, d.pitch_u]),
        "sDetector": np.array([d.n_v * d.pitch_v, d.n_u * d.pitch_u]),
    }


TIGRE_UNITS = {"DSO": "mm", "DSD": "mm", "angles": "rad (alpha, theta, psi: ZYZ Euler)",
               "offOrigin": "mm (z, y, x)", "offDetector": "mm (v, u)", "rotDetector": "rad (yaw, pitch, roll)",
               "COR": "mm", "nDetector": "px (v, u)", "dDetector": "mm (v, u)", "sDetector": "mm (v, u)"}


# --------------------------------------------------------------------------------------------
# CSV
# --------------------------------------------------------------------------------------------

def csv_table(src: ExportSource) -> tuple[list[str], np.ndarray]:
    """Columns (name_unit) and rows: view, nominal gantry, the 9 RTK parameters, physical quantities.

    Parameters
    ----------
    src : ExportSource
        The orbit and its per-view extras (appended as columns, their units in the names).

    Returns
    -------
    columns : list of str
        Column names, each ending in its unit (``_mm``, ``_deg``, ``_px``) where it has one.
    rows : ndarray, (N, len(columns))
        One row per view.
    """
    o = src.orbit
    cols, data = ["view"], [np.arange(len(o))]
    if src.nominal is not None:
        cols.append("nominal_gantry_deg")
        data.append(np.degrees(src.nominal.param("gantry")))
    deg = o.rtk_degrees()
    for n in PARAM_NAMES:
        cols.append(f"{n}_{'deg' if n in ANGLE_PARAMS else 'mm'}")
        data.append(deg[n])
    ph = o.physical()
    for k, lab in (("source_position", "source"), ("detector_center", "detector_center")):
        for j, ax in enumerate("xyz"):
            cols.append(f"{lab}_{ax}_mm")
            data.append(ph[k][:, j])
    for k in ("eta", "theta", "phi", "gantry_angle"):
        cols.append(f"{k}_deg")
        data.append(np.degrees(wrap_angle(ph[k])) if k != "gantry_angle" else np.degrees(ph[k]))
    d = o.detector
    cols += ["piercing_u_px", "piercing_v_px", "piercing_u_mm", "piercing_v_mm"]
    data += [ph["piercing_u"], ph["piercing_v"], d.origin_u + ph["piercing_u"] * d.pitch_u,
             d.origin_v + ph["piercing_v"] * d.pitch_v]
    cols += ["source_isocentre_distance_mm", "magnification"]
    data += [ph["source_isocentre_distance"], o.param("sdd") / o.param("sid")]
    for k, v in src.per_view.items():
        u = src.per_view_units.get(k, "")
        cols.append(k if k.endswith(f"_{u}") or u in ("", "1") else f"{k}_{u}")
        data.append(np.asarray(v, float))
    return cols, np.stack(data, 1)


# --------------------------------------------------------------------------------------------
# Export driver
# --------------------------------------------------------------------------------------------

_SUFFIXES = {"rtk": [".xml"], "astra": [".npy", ".txt"], "tigre": [".npz"], "matrices": [".npy", ".txt"],
             "csv": [".csv"]}


def output_paths(fmt: str, out: str | Path) -> list[Path]:
    """The files a format writes for ``-o OUT``: OUT itself for one-file formats (a default suffix
    added if it has none); for two-file formats OUT's stem with each suffix.

    Parameters
    ----------
    fmt : str
        One of :data:`FORMATS`.
    out : str or Path
        The ``-o`` path.

    Returns
    -------
    list of Path
        The files the format writes, in the order it writes them.

    Raises
    ------
    ExportError
        An unknown format.
    """
    if fmt not in _SUFFIXES:
        raise ExportError(f"unknown export format {fmt!r}; choose from {', '.join(FORMATS)}")
    p = Path(out)
    sfx = _SUFFIXES[fmt]
    if len(sfx) == 1:
        return [p if p.suffix else p.with_suffix(sfx[0])]
    stem = p.with_suffix("") if p.suffix.lower() in sfx else p
    return [stem.with_name(stem.name + s) for s in sfx]


def _text_header(src: ExportSource, lines: list[str]) -> str:
    prov = src.provenance
    head = [f"cbctcal {__version__} export of {src.what}: {src.path}",
            f"source file made {prov.get('created', '?')} by: {prov.get('command', '?')}"] + lines
    return "\n".join(head)


@dataclass
class ExportResult(Result):
    """What :func:`export` wrote (``to_dict()``: what ``cbctcal export --json`` prints).

    Attributes
    ----------
    input : str
        The flexmap (or scan) file exported.
    what : str
        Its orbit's description (e.g. ``"flexmap (refine)"``, ``"scan nominal geometry"``).
    format : str
        One of :data:`FORMATS`.
    outputs : list of str
        The files written (:func:`output_paths`).
    views : int
        Views exported.
    detector : dict
        ``cols``, ``rows``, ``pitch_mm`` and ``origin_mm`` (u, v) of the panel.
    views_filled : int
        Views filled from their neighbours that were exported (with ``allow_filled``).
    filled_views : str
        Those views as ranges (``"3-5, 9"``; "" when none).
    """

    input: str
    what: str
    format: str
    outputs: list
    views: int
    detector: dict
    views_filled: int
    filled_views: str


def export(path: str | Path, fmt: str, out: str | Path, *, force: bool = False, matrix_units: str = "px",
           allow_filled: bool = False) -> ExportResult:
    """Export the orbit of a flexmap (or scan) file in format ``fmt``; returns its summary.

    A flexmap with views filled from neighbours is refused unless ``allow_filled`` (then the
    formats that can say so mark them).

    Parameters
    ----------
    path : str or Path
        A ``cbctcal-flexmap`` or ``cbctcal-scan`` file.
    fmt : str
        One of :data:`FORMATS` (``rtk``, ``astra``, ``tigre``, ``matrices``, ``csv``).
    out : str or Path
        The output path (:func:`output_paths` gives the files written).
    force : bool
        Replace existing outputs.
    matrix_units : str
        For ``matrices``: ``"px"`` (world mm to pixel indices, the default) or ``"mm"`` (to
        detector mm, RTK's GetMatrix).
    allow_filled : bool
        Export a flexmap with views filled from their neighbours (they are marked).

    Returns
    -------
    ExportResult
        What ``cbctcal export`` prints.

    Raises
    ------
    ExportError
        Filled views without ``allow_filled``, an unknown format or matrix unit.
    FormatError
        An input that is not a flexmap or scan; an output that exists (without ``force``), is the
        input, or cannot be written there.
    """
    src = load_source(path)
    if src.filled_views and not allow_filled:
        n = len(src.filled_views)
        raise ExportError(f"{path}: {n} of {len(src.orbit)} views were filled from their neighbours, not measured "
                          f"(views {_ranges(src.filled_views)}); export them as calibrated geometry only with "
                          "--allow-filled")
    o = src.orbit
    d = o.detector
    targets = output_paths(fmt, out)
    detector = {"cols": d.n_u, "rows": d.n_v, "pitch_mm": [d.pitch_u, d.pitch_v], "origin_mm": [d.origin_u, d.origin_v]}
    check_outputs(targets, [path], force)
    with atomic_outputs(targets, force) as tmps:
        if fmt == "rtk":
            tmps[0].write_text(rtk_xml(o, _detector_comment(o, src)), encoding="utf-8")
        elif fmt == "astra":
            vec = astra_vectors(o)
            _save_npy(tmps[0], vec)
            hdr = _text_header(src, [
                "ASTRA cone_vec: one row per view: srcX srcY srcZ dX dY dZ uX uY uZ vX vY vZ (mm)",
                "(X, Y, Z)_astra = (x, -z, y)_cbctcal; rotation axis Z; d = detector centre; u = pixel (0,0)->(0,1) "
                "(one column), v = (0,0)->(1,0) (one row)",
                f"DetectorRowCount {d.n_v}  DetectorColCount {d.n_u}; projection data (rows, views, cols) = "
                "transpose(cbctcal projections, (1, 0, 2))"])
            if src.filled_views:
                hdr += ("\nviews filled from neighbours (estimated, not measured), rows: "
                        + _ranges(src.filled_views))
            np.savetxt(tmps[1], vec, fmt="%.12g", header=hdr)
        elif fmt == "tigre":
            g = tigre_geometry(o)
            meta = {"units": TIGRE_UNITS, "mode": "cone", "cbctcal_version": __version__, "source": src.path,
                    "what": src.what, "projections": "TIGRE projections (views, rows, cols) = cbctcal projections "
                    "with the rows reversed: proj[:, ::-1, :]",
                    "volume": "TIGRE image [z, y, x]_tigre = cbctcal volume [k=z, j=y, i=x] transposed (1, 2, 0)",
                    "axes": "(x, y, z)_tigre = (z, x, y)_cbctcal; rotation axis z",
                    "filled_views": src.filled_views}
            with open(tmps[0], "wb") as f:
                np.savez(f, **g, mode=np.array("cone"), units=np.array(json.dumps(TIGRE_UNITS)),
                         meta=np.array(json.dumps(meta)))
        elif fmt == "matrices":
            if matrix_units not in MATRIX_UNITS:
                raise ExportError(f"matrix units must be 'px' or 'mm', got {matrix_units!r}")
            m = o.matrices() if matrix_units == "px" else o.matrices_mm()
            _save_npy(tmps[0], m)
            what = ("world (x, y, z, 1) mm -> (u, v, 1) pixel indices, u = column, v = row, (0, 0) = centre of the "
                    "first pixel" if matrix_units == "px" else
                    "world (x, y, z, 1) mm -> detector mm (RTK GetMatrix); pixel = (mm - origin) / spacing")
            g = np.degrees(o.param("gantry"))
            buf = _io.StringIO()
            buf.write("\n".join("# " + ln for ln in _text_header(src, [
                f"3x4 projection matrices, {what}", "IEC 61217 fixed frame: rotation axis y, z toward the source at "
                "gantry 0 (docs/GEOMETRY.md)", f"detector {d.n_u} x {d.n_v} px, pitch {d.pitch_u:g} x {d.pitch_v:g} mm, "
                f"origin {d.origin_u:.6g} {d.origin_v:.6g} mm", f"{len(o)} views"]
                + ([f"views filled from neighbours (estimated, not measured): {_ranges(src.filled_views)}"]
                   if src.filled_views else [])).splitlines()) + "\n")
            filled = set(src.filled_views)
            for i in range(len(o)):
                mark = " FILLED from neighbours (not measured)" if i in filled else ""
                buf.write(f"# view {i} gantry {g[i]:.6f} deg{mark}\n")
                for r in range(3):
                    buf.write(" ".join(f"{x:.15g}" for x in m[i, r]) + "\n")
            tmps[1].write_text(buf.getvalue(), encoding="utf-8")
        elif fmt == "csv":
            cols, rows = csv_table(src)
            with open(tmps[0], "w", newline="") as f:
                w = csv.writer(f)
                w.writerow(cols)
                for r in rows:
                    w.writerow([str(int(x)) if c in ("view", "n_bbs", "flags", "filled") else f"{x:.10g}"
                                for c, x in zip(cols, r)])
    return ExportResult(str(path), src.what, fmt, [str(p) for p in targets], len(o), detector,
                        len(src.filled_views), _ranges(src.filled_views))


def _save_npy(path: Path, a: np.ndarray) -> None:
    with open(path, "wb") as f:  # a file object: np.save would append '.npy' to a temporary name
        np.save(f, a, allow_pickle=False)

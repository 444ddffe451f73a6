"""The vendor's own correction against cbctcal's calibration (docs/INTEROP.md).

What a vendor calls a flexmap is 2 DOF per frame: the panel's in-plane position (Elekta's U/V
centres; Varian's per-frame detector lateral / longitudinal positions). ``cbctcal import`` puts
it into the nominal orbit (RTK ProjectionOffsetX/Y per view, also kept as
``geometry.vendor_offsets_mm`` in the scan's import settings), and ``calibrate`` keeps that orbit
as the flexmap's ``/nominal``. Comparing the flexmap's calibrated 9-DOF orbit with that nominal one
through :func:`cbctcal.compare.compare_orbits` (rigid alignment for the phantom's placement, then
reprojection shift and per-quantity drift, ``detector_u`` / ``detector_v`` being the 2 DOF the
vendor measures) says how far the vendor's correction is from the full one.
"""

from __future__ import annotations

import numpy as np

from .compare import Comparison, compare_orbits
from .importers import ImportFormatError


def vendor_offsets(nominal) -> dict:
    """The vendor's per-view panel offsets held by a nominal orbit (mm), and their spread.

    Parameters
    ----------
    nominal : Orbit
        The nominal orbit; its RTK ProjectionOffsetX/Y per view are the vendor's panel offsets.

    Returns
    -------
    dict
        ``u_mm``, ``v_mm`` (lists, one value per view, mm) and their ranges ``u_range_mm``,
        ``v_range_mm`` (max - min, mm).
    """
    t = nominal.rtk_degrees()
    u, v = t["proj_offset_x"], t["proj_offset_y"]
    return {"u_mm": u.tolist(), "v_mm": v.tolist(), "u_range_mm": float(np.ptp(u)), "v_range_mm": float(np.ptp(v))}


def read_vendor_correction(path) -> tuple:
    """The vendor's correction a file holds: ``(nominal orbit, offsets, what)``. A ``cbctcal-scan``
    file made by ``cbctcal import`` with the vendor's geometry gives its nominal orbit (the panel
    offsets are ``geometry.vendor_offsets_mm`` in its ``/import`` settings); a ``cbctcal-flexmap``
    gives its ``/nominal`` orbit (the scan's, kept by ``calibrate``).

    Parameters
    ----------
    path : str or pathlib.Path
        A ``cbctcal-scan`` or ``cbctcal-flexmap`` HDF5 file (docs/FORMAT.md).

    Returns
    -------
    nominal : Orbit
        The orbit that holds the vendor's correction.
    offsets : dict
        Its panel offsets, as :func:`vendor_offsets` gives them.
    what : str
        A line that says where the correction came from.

    Raises
    ------
    ImportFormatError
        A scan not imported with the vendor's geometry, a file of another kind, or a flexmap whose
        nominal orbit holds no panel offsets.
    """
    from .io import FLEXMAP_SCHEMA, SCAN_SCHEMA, file_schema, read_flexmap, read_scan_info

    schema = file_schema(path)
    if schema == SCAN_SCHEMA:
        info = read_scan_info(path)
        geo = info.import_settings.get("geometry")
        if not isinstance(geo, dict) or "vendor_offsets_mm" not in geo:
            raise ImportFormatError(f"{path}: this scan was not imported with the vendor's geometry (--varian-xml, "
                                    "--scan-xml, --elekta-frames): it holds no vendor correction to compare with")
        nominal = info.nominal
        what = f"the vendor's correction ({geo.get('source', 'vendor geometry')}, kept in the scan file)"
    elif schema == FLEXMAP_SCHEMA:
        nominal = read_flexmap(path).nominal
        what = "the vendor's correction (the flexmap's /nominal orbit)"
    else:
        raise ImportFormatError(f"{path} is {'a ' + schema if schema else 'not a cbctcal'} file; the vendor's "
                                "correction comes from a scan file imported with the vendor's geometry (or a flexmap)")
    off = vendor_offsets(nominal)
    if schema != SCAN_SCHEMA and not (np.any(off["u_mm"]) or np.any(off["v_mm"])):  # (a scan says it: all 0 is a value)
        raise ImportFormatError(f"{path}: its nominal orbit holds no panel offsets: was the scan imported with the "
                                "vendor's geometry (--varian-xml, --scan-xml, --elekta-frames)?")
    return nominal, off, what


def compare_with_vendor(flexmap, vendor=None, **kw) -> Comparison:
    """Compare a cbctcal flexmap (path or :class:`cbctcal.io.FlexmapFile`) with the vendor's
    correction: that of ``vendor`` (a scan file imported with the vendor's geometry, or a flexmap;
    see :func:`read_vendor_correction`), by default the flexmap's own ``/nominal`` orbit (the
    correction it was calibrated against). ``kw`` as :func:`cbctcal.compare.compare_orbits`
    (tolerances, smoothing, alignment). The vendor's geometry plays the baseline, the calibration
    tonight; the summary gains ``vendor_correction`` (the vendor's offsets per view) and names the
    files. A scan file must be the flexmap's own scan (:func:`cbctcal.io.check_same_scan`).

    Parameters
    ----------
    flexmap : str, pathlib.Path or FlexmapFile
        The calibration to compare.
    vendor : str, pathlib.Path or None
        The file that holds the vendor's correction (None: the flexmap's own ``/nominal`` orbit).
    **kw
        Keywords of :func:`cbctcal.compare.compare_orbits` (``tol_mm``, ``tol_deg``,
        ``smooth_deg``, ``align``, ...).

    Returns
    -------
    Comparison
        As :func:`cbctcal.compare.compare_orbits` gives it, the summary's ``baseline`` and
        ``tonight`` naming the files and ``vendor_correction`` holding :func:`vendor_offsets`.

    Raises
    ------
    ImportFormatError
        No panel offsets in the vendor's orbit, or ``vendor`` not a file that holds them.
    ScanMismatchError
        ``vendor`` is a scan other than the flexmap's.
    CompareError
        As :func:`cbctcal.compare.compare_orbits` raises it.
    """
    from .compare import measured_views
    from .io import check_same_scan, read_flexmap

    fm = flexmap if hasattr(flexmap, "orbit") else read_flexmap(flexmap)
    if vendor is None:
        nominal = fm.nominal
        off = vendor_offsets(nominal)
        if not (np.any(off["u_mm"]) or np.any(off["v_mm"])):
            raise ImportFormatError(f"{flexmap}: its nominal orbit holds no panel offsets: was the scan imported with "
                                    "the vendor's geometry (--varian-xml, --scan-xml, --elekta-frames)?")
        what = "the vendor's correction (the flexmap's /nominal orbit)"
    else:
        nominal, off, what = read_vendor_correction(vendor)
        check_same_scan(nominal, fm.nominal, str(vendor), str(flexmap))
    kw.setdefault("along_beam", False)  # two methods: their biases along the beam differ (compare's docstring)
    c = compare_orbits(nominal, nominal, fm.orbit, fm.nominal, base_good=None, tonight_good=measured_views(fm), **kw)
    c.summary.baseline = {"file": str(flexmap if vendor is None else vendor), "what": what}
    c.summary.tonight = {"file": str(flexmap), "what": "cbctcal's calibration (/geometry)", "method": fm.method}
    c.summary.vendor_correction = off
    return c


def vendor_lines(summary) -> list[str]:
    """What ``cbctcal compare --vendor`` prints under the checks table (the table is compare's).

    Parameters
    ----------
    summary : CompareSummary
        The comparison's summary as :func:`compare_with_vendor` makes it (its ``baseline`` and
        ``vendor_correction``).

    Returns
    -------
    list of str
        The lines, without newlines.
    """
    off = summary.vendor_correction or {}
    lines = [f"  baseline: {(summary.baseline or {}).get('what', 'the vendor correction')}"]
    if off:
        lines.append(f"  the vendor's correction: panel offsets over the views u {min(off['u_mm']):.3g} .. "
                     f"{max(off['u_mm']):.3g} mm, v {min(off['v_mm']):.3g} .. {max(off['v_mm']):.3g} mm "
                     "(2 DOF per view: detector_u / detector_v); the other checks are what it leaves out")
    return lines

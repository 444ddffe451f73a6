"""``cbctcal import``: projections from a real imager, and its nominal geometry, into a scan file.

The package's public API is here (``from cbctcal.importers import import_scan``); each idea lives
in a module of its own, and a module only imports the ones listed before it:

* :mod:`~cbctcal.importers.common`: :class:`ImportFormatError`, the bounded XML reading of the
  geometry files, the header record of the Varian and DICOM readers.
* :mod:`~cbctcal.importers.varian`: Varian OBI ``.hnd`` / ``.hnc`` and TrueBeam / ProBeam ``.xim``
  files (numba: imported on first use).
* :mod:`~cbctcal.importers.dicom`: DICOM projection images and their positioner's geometry
  (pydicom, the optional extra ``cbctcal[dicom]``).
* :mod:`~cbctcal.importers.frames`: the readers of TIFF, raw and HIS files, the dispatch by format,
  and the frames of several files in order (:class:`FrameStack`).
* :mod:`~cbctcal.importers.corrections`: dark / flat normalisation, the defect map and its
  interpolation, the panel's lag.
* :mod:`~cbctcal.importers.nominal`: the nominal orbit from flags (a circular orbit, an angles file).
* :mod:`~cbctcal.importers.rtk`: the nominal orbit from an RTK ``ThreeDCircularProjectionGeometry``
  XML file.
* :mod:`~cbctcal.importers.vendor_geometry`: the nominal geometry the machines write (Varian OBI,
  TrueBeam / ProBeam, Elekta XVI), as RTK's readers read it.
* :mod:`~cbctcal.importers.pipeline`: :class:`GeometrySpec` (where the nominal geometry comes from),
  :func:`import_scan`, the import itself, and its result (:class:`ImportResult`).
* :mod:`~cbctcal.importers.options`: the command's options and their rules (:class:`ImportOptions`,
  built by :meth:`ImportOptions.from_options`; :class:`CorrectionSpec`, :class:`PhantomSpec`).

Intensities are dark- and flat-corrected, ``I = (raw - dark) / (flat - dark) * I0`` with
``I0 = median(flat - dark)`` (bare-beam counts per pixel) unless ``--i0`` is given; without a flat
field, ``--i0`` is required. Line integrals are stored as read.

The nominal geometry (what the machine believes) comes from flags (a circular orbit: SID, SDD,
pixel pitch, detector origin and offset, start angle and step or an angles file, direction), from
an RTK ``ThreeDCircularProjectionGeometry`` XML file, with the projection image's origin and
spacing given as flags as RTK needs them, or from the machine's own files (docs/INTEROP.md). All
conventions are :mod:`cbctcal.geometry`'s.
"""

from __future__ import annotations

from .common import ImportFormatError
from .corrections import (
    DEFECT_CAUSES, LAG_MAX_TERMS, Correction, DefectFill, LagCorrection, add_lag, check_lag, defect_map,
    make_correction, read_defect_file,
)
from .frames import (
    DTYPES, ENDIANS, FORMATS, SUFFIXES, VENDOR_FORMATS, FrameSource, FrameStack, RawSpec, detect_format, expand_inputs,
    open_dicom, open_his, open_raw, open_source, open_tiff, open_varian, read_his_header,
)
from .nominal import DIRECTIONS, check_angles_advance, orbit_from_flags, read_angles_file
from .options import CorrectionSpec, ImportOptions, PhantomSpec
from .pipeline import GeometrySpec, ImportedDetector, ImportResult, import_scan
from .rtk import orbit_from_rtk_xml, read_rtk_geometry

__all__ = [
    "ImportFormatError",
    # frames
    "FORMATS", "SUFFIXES", "VENDOR_FORMATS", "DTYPES", "ENDIANS", "RawSpec", "FrameSource", "FrameStack",
    "expand_inputs", "detect_format", "open_source", "open_tiff", "open_raw", "open_his", "read_his_header",
    "open_varian", "open_dicom",
    # corrections
    "DEFECT_CAUSES", "LAG_MAX_TERMS", "defect_map", "read_defect_file", "DefectFill", "check_lag", "LagCorrection",
    "add_lag", "Correction", "make_correction",
    # nominal geometry
    "DIRECTIONS", "read_angles_file", "orbit_from_flags", "check_angles_advance", "read_rtk_geometry",
    "orbit_from_rtk_xml",
    # the import
    "GeometrySpec", "import_scan", "ImportResult", "ImportedDetector",
    # the command's options
    "ImportOptions", "CorrectionSpec", "PhantomSpec",
]

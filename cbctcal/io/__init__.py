"""HDF5 files: the only package that knows the file layout (documented in ``docs/FORMAT.md``).

Every file carries, in its root attributes, ``schema`` (the kind of file, e.g. ``cbctcal-scan``),
``schema_version``, ``cbctcal_version``, ``command`` (the command line that made it), ``created``
(ISO 8601, UTC) and ``creator``. Every dataset has a ``units`` attribute. Readers check the schema
name and refuse newer versions with a clear message.

Writes go to a temporary file beside the target and are renamed into place only when complete,
so a crash never leaves a half-written file; an existing output is refused unless ``force``.
Every file a command writes, HDF5 or not, goes through :func:`atomic_outputs` after
:func:`check_outputs` (symbolic links, devices, outputs that are inputs: docs/FORMAT.md).

The parts: :mod:`.common` (schemas, :class:`FormatError`, provenance, opening a file for reading),
:mod:`.outputs` (the output checks and atomic writes), :mod:`.sink` (new HDF5 files, atomically:
:func:`atomic_h5`), :mod:`.datasets` (datasets with units and their checked readers), :mod:`.groups`
(the orbit and phantom groups), and one module per kind of file: :mod:`.scan`, :mod:`.bbs`,
:mod:`.flexmap`, :mod:`.volume` (and its ImageJ TIFF stack), and :mod:`.scratch` (the slab path's temporary
file of filtered projections). Every public name is imported from ``cbctcal.io``.
"""

from __future__ import annotations

from .bbs import BBFile, read_bbs, write_bbs
from .common import (BBS_SCHEMA, LIBRARY_COMMAND, SCAN_SCHEMA, SCHEMA_VERSIONS, FormatError, command_line, display_name,
                     file_schema, open_failed, open_h5, provenance)
from .datasets import put
from .flexmap import FLEXMAP_SCHEMA, FlexmapFile, read_flexmap, write_flexmap
from .groups import ScanMismatchError, check_same_scan, read_orbit, read_phantom, write_orbit, write_phantom
from .outputs import atomic_outputs, atomic_path, check_output, check_outputs, write_json, write_text
from .scan import ScanInfo, ScanWriter, Truth, iter_projections, read_scan_info, write_scan
from .scratch import check_scratch_space, create_filtered, open_filtered, scratch_file
from .sink import atomic_h5, raise_if_write_failed
from .volume import (VOLUME_AXES, VOLUME_SCHEMA, VolumeFile, empty_volume, read_volume, volume_layout, write_tiff_stack,
                     write_volume)

__all__ = ["BBFile", "BBS_SCHEMA", "FLEXMAP_SCHEMA", "FlexmapFile", "FormatError", "LIBRARY_COMMAND", "SCAN_SCHEMA",
           "SCHEMA_VERSIONS", "ScanInfo", "ScanMismatchError", "ScanWriter", "Truth", "VOLUME_AXES", "VOLUME_SCHEMA",
           "VolumeFile", "atomic_h5", "atomic_outputs", "atomic_path", "check_output", "check_outputs",
           "check_same_scan", "check_scratch_space", "command_line", "create_filtered", "display_name", "empty_volume",
           "file_schema", "iter_projections", "open_failed", "open_filtered", "open_h5", "provenance", "put",
           "raise_if_write_failed", "read_bbs", "read_flexmap", "read_orbit", "read_phantom", "read_scan_info",
           "read_volume", "scratch_file", "volume_layout", "write_bbs", "write_flexmap", "write_json", "write_orbit",
           "write_phantom", "write_scan", "write_text", "write_tiff_stack", "write_volume"]

"""cbctcal: geometric calibration of cone-beam CT systems from a two-ring BB phantom.

The steps of the pipeline, the functions the command line runs (each loaded on first use, so
``import cbctcal`` stays cheap; the files are described in docs/FORMAT.md):

- ``simulate_scan``: render a scan of a phantom with known truth (a ``cbctcal-scan`` file).
- ``detect_file``: find and label every BB of the phantom in a scan file (a ``cbctcal-bbs`` file);
  ``detect_scan`` returns the detections without writing one (docs/DETECT.md).
- ``calibrate_file``: the 9-parameter geometry of every view from a BB file (a ``cbctcal-flexmap``
  file); ``calibrate_detections`` returns the result, a ``CalibrationResult``, without writing
  one (docs/CALIBRATE.md).
- ``reconstruct_to_file``: FDK reconstruction of a scan with a geometry (a ``cbctcal-volume``
  file); ``reconstruct_scan`` returns the volume (docs/RECONSTRUCT.md).
- ``qa_volume``: image-quality checks of reconstructions, wire FWHM and MTF, BB positions
  (docs/QA.md).
- The file readers: ``read_scan_info``, ``iter_projections``, ``read_bbs``, ``read_flexmap``,
  ``read_volume``; ``load_phantom`` reads a bundled phantom by name or a phantom JSON file.
- The geometry: ``Orbit``, ``Detector``, ``circular_orbit``, ``FlexModel`` (the 9 parameters of a
  view as in Cho et al., Med. Phys. 32:968, 2005; docs/GEOMETRY.md); the phantom: ``Phantom``,
  ``Pose`` (docs/PHANTOM.md). The settings: ``SimulationSettings``, ``DetectSettings``,
  ``QASettings``. ``CbctcalError``: an error in the user's input.

``cbctcal.calibrate``, ``cbctcal.reconstruct`` and ``cbctcal.qa`` are the modules of those steps,
not functions: Python sets a package attribute named like a submodule to the submodule when that
is imported, so a function exported under the same name would be a function or a module depending
on what was imported first.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

#: public name -> the submodule that defines it (None: the name is the submodule itself)
_EXPORTS: dict[str, str | None] = {
    "simulate_scan": "simulate",
    "SimulationSettings": "simulate",
    "detect_file": "detect",
    "detect_scan": "detect",
    "DetectSettings": "detect",
    "calibrate_file": "calibrate",
    "calibrate_detections": "calibrate",
    "CalibrationResult": "calibrate",
    "reconstruct_to_file": "reconstruct",
    "reconstruct_scan": "reconstruct",
    "qa_volume": "qa",
    "QASettings": "qa",
    "read_scan_info": "io",
    "iter_projections": "io",
    "read_bbs": "io",
    "read_flexmap": "io",
    "read_volume": "io",
    "load_phantom": "phantom",
    "Phantom": "phantom",
    "Pose": "phantom",
    "Orbit": "geometry",
    "Detector": "geometry",
    "circular_orbit": "geometry",
    "FlexModel": "flex",
    "CbctcalError": "errors",
    "calibrate": None,
    "reconstruct": None,
    "qa": None,
}

__all__ = ["__version__", *_EXPORTS]


def __getattr__(name: str):
    """Import a public name's submodule on first use (PEP 562)."""
    if name not in _EXPORTS:
        raise AttributeError(f"module 'cbctcal' has no attribute {name!r}")
    where = _EXPORTS[name]
    module = importlib.import_module(f".{where or name}", __name__)
    value = module if where is None else getattr(module, name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))

"""Image-quality QA on a reconstructed calibration phantom: wire FWHM, contrast, CNR, MTF, BB positions.

The figures of merit of Cho et al. (Med Phys 32:968, 2005) - the full width at half maximum and the
contrast of a thin steel wire - plus the wire's MTF and the reconstructed BB centres, each checked
against an optional tolerance with its own ``passed`` flag. Exact definitions: ``docs/QA.md``.

Library first: :func:`measure_wire` and :func:`measure_bbs` take an array and its grid
(:class:`cbctcal.grid.Volume`), :func:`evaluate` turns the results into a :class:`QAReport`
with verdicts, :func:`qa_volume` does all of it for a ``cbctcal-volume`` file. The volume layout is
the reconstruction's: ``data[k, j, i]`` at world ``origin + (i, j, k) * spacing`` (mm), rotation
axis y, so an axial slice is ``data[:, j, :]`` (rows z, columns x).

:func:`predict_wire_psf` gives what an ideal-orbit reconstruction of the wire should look like
(pixel aperture, detector blur, ramp band limit and window, interpolation, voxel sampling): the
check that the FWHM measures what it should.

The parts: :mod:`.settings` (how it measures), :mod:`.gauss` (the 2-D Gaussian fit), :mod:`.wire`
(wire, contrast, CNR, MTF), :mod:`.bbs` (BB centres and sizes), :mod:`.verdicts` (tolerances,
verdicts, the report and its JSON), :mod:`.predict` (the ideal-orbit predictions), :mod:`.volume`
(whole volumes and files).
"""

from __future__ import annotations

from ..checks import Check
from .bbs import BBResult, measure_bb, measure_bbs
from .gauss import FWHM_PER_SIGMA, GaussFit, fit_gaussian_2d, gaussian_2d
from .predict import discrete_gaussian_response, predict_wire_measurement, predict_wire_psf, predicted_transfer
from .settings import QAError, QASettings, parse_contrast_reference
from .verdicts import (QA_SCHEMA, QA_SCHEMA_VERSION, QAFile, QAReport, Tolerances, evaluate, read_report,
                       write_report)
from .volume import qa_regions, qa_volume
from .wire import (WireResult, measure_wire, moved_wire, mtf_crossing, wire_mtf, wire_slices, wire_transfer,
                   world_wire)

__all__ = ["BBResult", "Check", "FWHM_PER_SIGMA", "GaussFit", "QAError", "QAFile", "QAReport", "QASettings",
           "QA_SCHEMA", "QA_SCHEMA_VERSION", "Tolerances", "WireResult", "discrete_gaussian_response", "evaluate",
           "fit_gaussian_2d", "gaussian_2d", "measure_bb", "measure_bbs", "measure_wire", "moved_wire",
           "mtf_crossing", "parse_contrast_reference", "predict_wire_measurement", "predict_wire_psf",
           "predicted_transfer", "qa_regions", "qa_volume", "read_report", "wire_mtf", "wire_slices",
           "wire_transfer", "world_wire", "write_report"]

"""How qa measures (:class:`QASettings`, docs/QA.md) and the error it raises."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import CbctcalError
from ..phantom import DEFAULT_MU
from ..validate import describe_range


class QAError(CbctcalError, ValueError):
    """A volume or a request that QA cannot work on (nothing to measure, bad tolerances)."""


@dataclass(frozen=True)
class QASettings:
    """How the measurements are made (mm unless stated); defaults documented in docs/QA.md.

    patch_radius : the wire's 2-D Gaussian is fitted on the voxels of a disc of this radius.
    noise_inner : background noise (for the CNR) from the annulus noise_inner <= r <= patch_radius.
    search_radius : the wire is looked for within this distance of its model position.
    bb_search_radius : a BB is looked for within this distance of its model position.
    end_margin : slices closer than this to the wire's ends are not used.
    bb_exclusion : slices within (BB radius + this) of a BB centre are not used for the wire.
    contrast_reference : "auto" (the local background if it is material, else water), "local",
        or an attenuation in 1/mm used as the denominator of the contrast.
    material_background : "auto" calls a background material if it is above this, 1/mm.
    min_slice_fraction : the wire's FWHM, contrast, CNR and MTF are "not measured" (and fail a
        tolerance) when fewer than this fraction of the slices it can be measured on were fitted.
    min_bb_fraction : the BB errors and sizes are "not measured" when fewer than this fraction of
        the phantom's BBs were found.
    bb_min_snr : a BB's peak above the background must exceed this many times the background noise
        (robust standard deviation of its search ball's outer shell) ...
    bb_min_contrast : ... and this fraction of the BB material's attenuation (the phantom's
        ``bb_mu``), and of the median peak of the BBs found; else the BB is "not found".
    """

    patch_radius: float = 4.0
    noise_inner: float = 2.5
    search_radius: float = 8.0
    bb_search_radius: float = 8.0
    end_margin: float = 5.0
    bb_exclusion: float = 2.0
    contrast_reference: str | float = "auto"
    material_background: float = 0.25 * DEFAULT_MU["water"]
    min_slice_fraction: float = 0.5
    min_bb_fraction: float = 0.5
    bb_min_snr: float = 5.0
    bb_min_contrast: float = 0.1

    def __post_init__(self):
        for k in ("min_slice_fraction", "min_bb_fraction", "bb_min_contrast"):
            if not (0 <= getattr(self, k) <= 1):
                raise QAError(f"{k.replace('_', ' ')} must be between 0 and 1, got {getattr(self, k)}")
        if not (self.bb_min_snr >= 0 and np.isfinite(self.bb_min_snr)):
            raise QAError(f"bb min snr must be a finite number >= 0, got {self.bb_min_snr}")
        for k in ("patch_radius", "noise_inner", "search_radius", "bb_search_radius"):
            if not (getattr(self, k) > 0 and np.isfinite(getattr(self, k))):
                raise QAError(f"{k.replace('_', ' ')} must be a positive number of mm, got {getattr(self, k)}")
        if self.noise_inner >= self.patch_radius:
            raise QAError("the noise annulus' inner radius must be smaller than the patch radius")
        cr = self.contrast_reference
        if not (cr in ("auto", "local") or (isinstance(cr, (int, float)) and cr > 0)):
            raise QAError(f"contrast reference must be 'auto', 'local' or a positive attenuation (1/mm), got {cr!r}")


#: The words ``contrast_reference`` takes besides an attenuation, and the largest attenuation (1/mm)
#: :func:`parse_contrast_reference` takes (far above any material's: a typo, not a reference).
CONTRAST_REFERENCE_WORDS = ("auto", "local")
CONTRAST_REFERENCE_MAX = 100.0


def parse_contrast_reference(text: str | float, *, name: str = "contrast reference") -> str | float:
    """A contrast reference as given on the command line: ``"auto"``, ``"local"`` or an attenuation
    (1/mm, a number or its text), positive, finite and at most :data:`CONTRAST_REFERENCE_MAX`.
    The one parser of it: the CLI's ``--contrast-reference`` type calls it.

    Parameters
    ----------
    text : str or float
        ``"auto"``, ``"local"``, a number or its text (1/mm).
    name : str
        What the error message calls it (``"contrast reference"``).

    Returns
    -------
    str or float
        The word, or the attenuation as a float (1/mm).

    Raises
    ------
    QAError
        Neither one of the words nor a number in (0, :data:`CONTRAST_REFERENCE_MAX`].
    """
    if isinstance(text, str) and text in CONTRAST_REFERENCE_WORDS:
        return text
    v = float("nan")
    if not isinstance(text, bool):
        try:
            v = float(text.strip() if isinstance(text, str) else text)
        except (TypeError, ValueError, OverflowError):
            pass
    if not (np.isfinite(v) and 0 < v <= CONTRAST_REFERENCE_MAX):
        raise QAError(f"{name} must be {' or '.join(map(repr, CONTRAST_REFERENCE_WORDS))} or "
                      f"{describe_range(0, CONTRAST_REFERENCE_MAX, lo_open=True)}, got {text!r}")
    return v

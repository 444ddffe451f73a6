"""The registry of calibration methods: one record per ``cbctcal calibrate --method``, saying what the
method needs, how it fits (each view on its own, from a closed form or refined, or the orbit at
once) and which of calibrate's options it supports.

:func:`cbctcal.calibrate.calibrate` dispatches through these records (:data:`METHODS_BY_NAME`);
:data:`cbctcal.calibrate.METHODS` and the CLI's ``--method`` choices and help are read from them.
The methods themselves are described, with their derivations and sources, in docs/CALIBRATE.md.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["CalibrationMethod", "METHOD_RECORDS", "METHODS_BY_NAME", "METHODS_HELP", "closed_form_fit"]


@dataclass(frozen=True)
class CalibrationMethod:
    """One calibration method.

    name : the ``--method`` word.
    help : its one line in ``cbctcal calibrate --help``.
    two_ring : it needs a two-ring phantom (:func:`cbctcal.camera.rings.two_ring_layout`).
    per_view : the per-view fit it starts from: ``"refine"`` (Levenberg-Marquardt from the closed
        forms), ``"cho"`` or ``"dlt"`` (the closed form is the answer), or None: an orbit-level fit
        of its own (``single-bb``: one BB's shadow over the orbit).
    smoothing : the per-view fits are then joined as a smooth orbit (:func:`cbctcal.calib.smooth.smooth_orbit`).
    refine_phantom : ``--refine-phantom`` works with it (the joint bundle adjustment).
    subpixel_bias : the sub-pixel phase bias is measured and removed (:mod:`cbctcal.calib.phase`);
        the closed forms take the centres as given.
    """

    name: str
    help: str
    two_ring: bool = False
    per_view: str | None = "refine"
    smoothing: bool = False
    refine_phantom: bool = False
    subpixel_bias: bool = False

    @property
    def closed_form(self) -> bool:
        """Whether the per-view closed form is the answer (``cho``, ``dlt``)."""
        return self.per_view in ("cho", "dlt")


#: The calibration methods, the default first (docs/CALIBRATE.md).
METHOD_RECORDS: tuple[CalibrationMethod, ...] = (
    CalibrationMethod("refine", "per-view Levenberg-Marquardt from Cho's closed form (from the DLT for a phantom "
                                "without two rings, or if Cho fails), with standard errors",
                      per_view="refine", refine_phantom=True, subpixel_bias=True),
    CalibrationMethod("cho", "closed form only (two-ring phantoms)", two_ring=True, per_view="cho"),
    CalibrationMethod("dlt", "normalised DLT", per_view="dlt"),
    CalibrationMethod("smooth", "whole orbit as Fourier series in gantry angle (order by cross-validation; steps "
                                "and deviating views detected)",
                      per_view="refine", smoothing=True, refine_phantom=True, subpixel_bias=True),
    CalibrationMethod("single-bb", "detector shifts from one BB (Fahrig & Holdsworth 2000), for comparison",
                      per_view=None),
)
#: The records by name.
METHODS_BY_NAME: dict[str, CalibrationMethod] = {m.name: m for m in METHOD_RECORDS}
#: ``cbctcal calibrate --method``'s help: each method's line.
METHODS_HELP = "; ".join(f"{m.name}: {m.help}" for m in METHOD_RECORDS) + "."


def closed_form_fit(name: str, obs, progress=None):
    """The per-view closed form ``name`` on every usable view.

    Parameters
    ----------
    name : {"cho", "dlt"}
        Cho's two-ring closed form (:func:`cbctcal.calib.cho.cho_fit`) or the normalised DLT
        (:func:`cbctcal.calib.dlt.dlt_fit`).
    obs : Observations
        The checked observations.
    progress : callable or None
        ``progress(n)`` as views are done.

    Returns
    -------
    params : numpy.ndarray
        (N, 9) RTK parameters, NaN where the closed form failed.
    failures : dict
        Why, by view.
    """
    import importlib

    module, _, func = _CLOSED_FORMS[name].partition(":")
    return getattr(importlib.import_module(module, __package__), func)(obs, progress)


#: The closed forms' functions, ``module:function`` (imported when used).
_CLOSED_FORMS = {"cho": ".cho:cho_fit", "dlt": ".dlt:dlt_fit"}

"""One check type for every verdict: qa's measurements, compare's drift checks, the report's table,
the experiment's requirements.

A :class:`Check` is a value held against a tolerance (``value <= tolerance`` for a ``"max"`` bound,
``>=`` for ``"min"``), its verdict (``passed`` None: not checked) and whether it decides the step's
verdict (compare's informational quantities do not). ``to_dict`` writes the layout of the JSON of
the step that made it (``source``), as docs/QA.md and docs/FORMAT.md describe it; the report reads
qa's back with :meth:`Check.from_qa_dict`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from .results import Result

__all__ = ["Check", "LAYOUTS"]


def finite_or_none(v):
    """A float that is not finite becomes None (JSON has no NaN); anything else is kept.

    Parameters
    ----------
    v : object
        The value.

    Returns
    -------
    object
        ``v``, or None for a NaN or infinite float.
    """
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


@dataclass
class Check(Result):
    """One checked (or reported) quantity.

    source : the step that made it ("qa", "compare", "calibrate", "detect", "experiment").
    name, value, units : what was measured (``value`` NaN or None: not measured).
    tolerance : the limit (in ``units``), None when not checked; ``bound`` "max" or "min" says which
        side passes.
    passed : the verdict, None when not checked.
    decides_verdict : whether a failure fails the step (else it is reported for information).
    description, note : what it is; why it is not measured or what it is based on.
    details : what the step reports beside it, in its JSON's order: a dict (qa: spread, worst, n;
        the other steps' own), or a :class:`~cbctcal.results.Result` written in place (compare's
        :class:`~cbctcal.compare.DriftDetails` and :class:`~cbctcal.compare.CoverageDetails`).
    """

    source: str
    name: str
    value: float | None
    units: str
    tolerance: float | None = None
    passed: bool | None = None
    decides_verdict: bool = True
    bound: str = "max"
    description: str = ""
    note: str = ""
    details: dict | Result = field(default_factory=dict)

    def __post_init__(self):
        if self.bound not in ("max", "min"):
            raise ValueError(f"a check's bound is 'max' or 'min', got {self.bound!r}")

    @property
    def limit_text(self) -> str:
        """``"<= 0.5 mm"``, ``">= 1 views"`` (no units for a ratio, ``"1"``); empty when not checked."""
        if self.tolerance is None:
            return ""
        units = "" if self.units == "1" else self.units
        return f"{'<=' if self.bound == 'max' else '>='} {self.tolerance:g} {units}".rstrip()

    def to_dict(self) -> dict:
        """The JSON layout of the step that made the check (docs/QA.md; docs/FORMAT.md): the writer
        :data:`LAYOUTS` holds for its ``source``, else the generic one.

        Returns
        -------
        dict
            qa: name, value, units, description, spread, worst, n, tolerance ``{bound: limit}``, passed,
            note; compare: name, value, tolerance, units, passed, gating and its details; any other
            source: the fields by name, then the details.
        """
        return LAYOUTS.get(self.source, _generic_layout)(self)

    @classmethod
    def from_qa_dict(cls, m: dict) -> "Check":
        """A measurement of a ``cbctcal qa`` JSON file (:meth:`to_dict`'s qa layout) read back; a
        tolerance is ``{"max": x}`` or ``{"min": x}``. A malformed entry raises ValueError.

        Parameters
        ----------
        m : dict
            One entry of the qa JSON's ``measurements``.

        Returns
        -------
        Check
            ``source`` "qa".

        Raises
        ------
        ValueError
            ``m`` is not a mapping, or its tolerance is not ``{"max" or "min": number}``.
        """
        if not isinstance(m, dict):
            raise ValueError("a measurement is not a mapping")
        tol = m.get("tolerance")
        bound, limit = "max", None
        if isinstance(tol, dict) and len(tol) == 1:
            bound, limit = next(iter(tol.items()))
            if bound not in ("max", "min"):
                raise ValueError(f"measurement {m.get('name')!r}: tolerance {tol!r} is not {{'max' or 'min': number}}")
        elif tol not in (None, {}):
            raise ValueError(f"measurement {m.get('name')!r}: tolerance {tol!r} is not {{'max' or 'min': number}}")
        value = m.get("value")
        return cls("qa", str(m.get("name")), value, str(m.get("units", "")), limit, m.get("passed"),
                   decides_verdict=True, bound=bound, description=str(m.get("description", "")),
                   note=str(m.get("note", "") or ""),
                   details={k: m.get(k) for k in ("spread", "worst", "n")})


def _qa_layout(c: Check) -> dict:
    """qa's layout (docs/QA.md): the spread, worst and count of its details, the tolerance as ``{bound: limit}``."""
    d = c.details
    return {"name": c.name, "value": finite_or_none(c.value), "units": c.units,
            "description": c.description, "spread": finite_or_none(d.get("spread")),
            "worst": finite_or_none(d.get("worst")), "n": d.get("n"),
            "tolerance": None if c.tolerance is None else {c.bound: c.tolerance},
            "passed": c.passed, "note": c.note}


def _details(c: Check) -> dict:
    """A check's details as its JSON writes them in place: a result's ``to_dict()``, or the dict."""
    return c.details.to_dict() if isinstance(c.details, Result) else c.details


def _compare_layout(c: Check) -> dict:
    """compare's layout (docs/FORMAT.md): ``gating`` for whether it decides, then its details."""
    return {"name": c.name, "value": c.value, "tolerance": c.tolerance, "units": c.units,
            "passed": c.passed, "gating": c.decides_verdict, **_details(c)}


def _generic_layout(c: Check) -> dict:
    """Any other step's layout: the fields by name (the note only when set), then the details."""
    return {"source": c.source, "name": c.name, "value": finite_or_none(c.value), "units": c.units,
            "tolerance": c.tolerance, "bound": c.bound, "passed": c.passed,
            "decides_verdict": c.decides_verdict, **({"note": c.note} if c.note else {}), **_details(c)}


#: The JSON layout of each step that writes its checks in its own form, by ``source``; the other
#: sources are written by the generic layout (the fields by name, then the details).
LAYOUTS = {"qa": _qa_layout, "compare": _compare_layout}

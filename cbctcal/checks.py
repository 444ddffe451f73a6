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

__all__ = ["Check"]


def _finite_or_none(v):
    """A float that is not finite becomes None (JSON has no NaN); anything else is kept."""
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


@dataclass
class Check:
    """One checked (or reported) quantity.

    source : the step that made it ("qa", "compare", "calibrate", "detect", "experiment").
    name, value, units : what was measured (``value`` NaN or None: not measured).
    tolerance : the limit (in ``units``), None when not checked; ``bound`` "max" or "min" says which
        side passes.
    passed : the verdict, None when not checked.
    decides_verdict : whether a failure fails the step (else it is reported for information).
    description, note : what it is; why it is not measured or what it is based on.
    details : what the step reports beside it, in its JSON's order (qa: spread, worst, n;
        compare: at_gantry_deg, statistic, raw_max, mean, views).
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
    details: dict = field(default_factory=dict)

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
        """The JSON layout of the step that made the check (docs/QA.md; docs/FORMAT.md).

        Returns
        -------
        dict
            qa: name, value, units, description, spread, worst, n, tolerance ``{bound: limit}``, passed,
            note; compare: name, value, tolerance, units, passed, gating and its details; any other
            source: the fields by name, then the details.
        """
        if self.source == "qa":
            d = self.details
            return {"name": self.name, "value": _finite_or_none(self.value), "units": self.units,
                    "description": self.description, "spread": _finite_or_none(d.get("spread")),
                    "worst": _finite_or_none(d.get("worst")), "n": d.get("n"),
                    "tolerance": None if self.tolerance is None else {self.bound: self.tolerance},
                    "passed": self.passed, "note": self.note}
        if self.source == "compare":
            return {"name": self.name, "value": self.value, "tolerance": self.tolerance, "units": self.units,
                    "passed": self.passed, "gating": self.decides_verdict, **self.details}
        return {"source": self.source, "name": self.name, "value": _finite_or_none(self.value), "units": self.units,
                "tolerance": self.tolerance, "bound": self.bound, "passed": self.passed,
                "decides_verdict": self.decides_verdict, **({"note": self.note} if self.note else {}), **self.details}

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

"""Simulated nights for the history: per-night flexmap summary records with the night-to-night
noise that real calibrations show, and an optional drift: test and bench data for the trend (not part of the
library; bench/bench_history.py imports it from here).

The noise levels (one sigma per night, :data:`NIGHT_NOISE`) are those of refine calibrations of a
linac kV imager at clinical dose: detector offsets 0.03 mm, source offsets 0.1 mm, SID / SDD
0.3 mm, the orbit's first harmonics the same, angles 0.005 to 0.02 deg, the isocentre 0.05 mm.
"""

from __future__ import annotations

import datetime as _dt
import hashlib

import numpy as np

from cbctcal.history.db import format_time
from cbctcal.history.records import PARAM_QUANTITIES, Measurement, Record

#: Quantity family -> (units, typical value, night-to-night sigma).
NIGHT_NOISE = {"sid": ("mm", 1000.0, 0.3), "sdd": ("mm", 1536.0, 0.3), "gantry": ("deg", 0.0, 0.01),
               "detector_u": ("mm", 0.5, 0.03), "detector_v": ("mm", -0.3, 0.03),
               "out_of_plane": ("deg", 0.05, 0.02), "in_plane": ("deg", 0.1, 0.005),
               "source_u": ("mm", 0.2, 0.1), "source_v": ("mm", 0.1, 0.1)}
FINGERPRINT = "panel 512x512 px at 0.8x0.8 mm, nominal SID 1000 SDD 1536 mm"


def night_records(nights: int, *, seed: int = 0, start: str = "2026-01-01T02:00:00Z", drift: dict | None = None,
                  drift_from: int = 0, noise_scale: float = 1.0, machine_tag: str = "",
                  method: str = "refine") -> list[Record]:
    """Simulated nightly flexmap records, one a night at the same hour.

    Parameters
    ----------
    nights : int
        How many.
    seed : int
        The noise's seed.
    start : str
        The first night (ISO 8601).
    drift : dict, optional
        Quantity (e.g. ``"detector_u.mean"``) -> drift per night, added from night ``drift_from``
        on (``drift * (night - drift_from + 1)``).
    drift_from : int
        The first night drifted (0-based).
    noise_scale : float
        Scales every sigma of :data:`NIGHT_NOISE`.
    machine_tag : str
        Mixed into the records' hashes (records of several machines stay distinct).
    method : str
        The records' calibration method (mixed into the hashes too).

    Returns
    -------
    list of Record
        kind "flexmap", each with the 27 harmonic quantities and the isocentre.
    """
    from cbctcal.history.db import parse_time

    rng = np.random.default_rng(seed)
    t0 = parse_time(start)
    drift = drift or {}
    out = []
    for i in range(nights):
        ms = []
        for fam in PARAM_QUANTITIES.values():
            units, typical, sd = NIGHT_NOISE[fam]
            for h in ("mean", "cos1", "sin1"):
                q = f"{fam}.{h}"
                v = (typical if h == "mean" else 0.5 * sd) + rng.normal(0, sd * noise_scale)
                if i >= drift_from and q in drift:
                    v += drift[q] * (i - drift_from + 1)
                ms.append(Measurement(q, float(v), units, 0.5 * sd * noise_scale))
        for a in "xyz":
            ms.append(Measurement(f"isocentre_{a}", float(rng.normal(0, 0.05 * noise_scale)), "mm"))
        when = format_time(t0 + _dt.timedelta(days=i))
        tag = f"{machine_tag}/{seed}/{i}/{when}" + ("" if method == "refine" else f"/{method}")
        sha = hashlib.sha256(tag.encode()).hexdigest()
        out.append(Record("flexmap", sha, None, when, fingerprint=FINGERPRINT, method=method, verdict="complete",
                          passed=True, command="(simulated)", details={"night": i}, measurements=ms))
    return out


def records_series(records: list[Record]) -> dict:
    """The series of records, as :func:`cbctcal.history.store.series` reads them from a history.

    Parameters
    ----------
    records : list of Record
        Oldest first.

    Returns
    -------
    dict
        series name (``quantity@method`` for a flexmap's) -> :class:`cbctcal.history.store.Series`.
    """
    from cbctcal.history.store import Series, series_name

    out: dict = {}
    for j, r in enumerate(records):
        method = r.method if r.kind == "flexmap" and r.method else None
        for m in r.measurements:
            if m.value is None:
                continue
            s = out.setdefault(series_name(m.quantity, method), Series(m.quantity, method, m.units))
            s.taken_at.append(r.taken_at)
            s.value.append(m.value)
            s.error.append(m.error)
            s.record.append(j)
    return out

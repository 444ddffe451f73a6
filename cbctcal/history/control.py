"""``cbctcal trend``: control charts of a machine's history (docs/HISTORY.md, "The charts").

For every quantity of the machine's records (a flexmap's per-orbit means and harmonics, qa's
measurements, compare's checks):

* **limits from a baseline** (the first ``baseline`` records, or those between two dates): the
  centre line is the baseline's mean, sigma its average moving range / 1.128 (individuals chart);
* **Shewhart individuals chart**: a point beyond centre +/- k sigma is out of control;
* **EWMA** (lambda 0.2): ``z_i = lambda x_i + (1 - lambda) z_(i-1)`` from the centre line, out of
  control beyond centre +/- L sigma sqrt(lambda / (2 - lambda) (1 - (1 - lambda)^(2i))); it finds
  slow drifts that no single night shows.

k and L are 3 and 2.86 for one quantity (a false alarm once in about 370 points each); with many
quantities they widen so that the whole machine's false-alarm rate per night stays at
:data:`DEFAULT_FALSE_ALARM` (split between the two rules and the quantities, Bonferroni), and for
the uncertainty of limits estimated from a short baseline (Student's t with the moving range's
0.62 (n - 1) degrees of freedom). The verdict: out of control (exit 1) when a quantity's latest
point breaks either rule, naming it and since when.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .db import HistoryDB, HistoryError, format_time, parse_time

#: EWMA weight of the newest point.
EWMA_LAMBDA = 0.2
#: The textbook limits for one quantity: Shewhart k sigma, EWMA L sigma (about 370 points between
#: false alarms each).
SHEWHART_K = 3.0
EWMA_L = 2.86
#: The machine's false-alarm probability per night (each record), all quantities and both rules.
DEFAULT_FALSE_ALARM = 0.001
#: Records of the baseline by default, and the fewest a chart's limits are computed from.
DEFAULT_BASELINE = 20
MIN_BASELINE = 8
#: A chart with more points than this draws them without error bars.
MAX_ERROR_BARS = 200
#: d2 of a moving range of two: E[|x_i - x_(i-1)|] = 1.128 sigma.
D2 = 1.128


@dataclass
class Chart:
    """One quantity's control chart.

    quantity, units; taken_at (ISO text per point), value, error (arrays; error NaN: unknown),
    record (ids); baseline (bool mask); centre, sigma (None: not judged, ``note`` says why);
    k, L (the limits' multipliers); ewma, ewma_lo, ewma_hi (arrays); out_shewhart, out_ewma (bool
    masks); alarm (None, or what the latest point broke and since when).
    """

    quantity: str
    units: str
    taken_at: list
    value: np.ndarray
    error: np.ndarray
    record: list
    baseline: np.ndarray
    centre: float | None = None
    sigma: float | None = None
    k: float | None = None
    L: float | None = None
    ewma: np.ndarray | None = None
    ewma_lo: np.ndarray | None = None
    ewma_hi: np.ndarray | None = None
    out_shewhart: np.ndarray | None = None
    out_ewma: np.ndarray | None = None
    note: str = ""
    alarm: dict | None = None

    @property
    def judged(self) -> bool:
        """Whether the chart has limits (a baseline with spread)."""
        return self.sigma is not None

    def to_dict(self, points: bool = True) -> dict:
        """The JSON form (``cbctcal trend --json``).

        Parameters
        ----------
        points : bool
            Include every point (dates, values, EWMA, flags).

        Returns
        -------
        dict
            quantity, units, records, judged, centre, sigma, limits, the alarm and (``points``) the series.
        """
        d = {"quantity": self.quantity, "units": self.units, "records": len(self.value), "judged": self.judged,
             "baseline_records": int(self.baseline.sum()), "note": self.note or None, "alarm": self.alarm}
        if self.judged:
            d.update(centre=self.centre, sigma=self.sigma, k=self.k, L=self.L,
                     shewhart_limits=[self.centre - self.k * self.sigma, self.centre + self.k * self.sigma],
                     out_of_control_points=int((self.out_shewhart | self.out_ewma).sum()))
        if points:
            d["points"] = [{"taken_at": t, "value": _f(v), "error": _f(e), "record": r,
                            **({"ewma": _f(z), "shewhart_out": bool(s), "ewma_out": bool(o)} if self.judged else {})}
                           for t, v, e, r, z, s, o in zip(self.taken_at, self.value, self.error, self.record,
                                                         self.ewma if self.judged else self.value,
                                                         self.out_shewhart if self.judged else self.value,
                                                         self.out_ewma if self.judged else self.value)]
        return d


def _f(v):
    return float(v) if v is not None and np.isfinite(v) else None


@dataclass
class Trend:
    """The charts of one machine and the verdict: ``alarms`` (one dict per quantity whose latest
    point is out of control), ``passed`` (no alarm), ``charts`` (:class:`Chart`), ``settings``."""

    machine: str
    charts: list
    alarms: list
    settings: dict
    records: int
    first: str | None
    last: str | None
    notes: list = field(default_factory=list)

    @property
    def passed(self) -> bool:
        """No quantity out of control at its latest point."""
        return not self.alarms

    def to_dict(self, points: bool = True) -> dict:
        """The JSON form (``cbctcal trend --json``).

        Parameters
        ----------
        points : bool
            Include every chart's points.

        Returns
        -------
        dict
            machine, verdict, passed, alarms, settings, the span of the records, notes and the charts.
        """
        return {"machine": self.machine, "verdict": "in control" if self.passed else "out of control",
                "passed": self.passed, "alarms": self.alarms, "records": self.records, "first": self.first,
                "last": self.last, "settings": self.settings, "quantities": len(self.charts),
                "quantities_judged": sum(c.judged for c in self.charts), "notes": self.notes,
                "charts": [c.to_dict(points) for c in self.charts]}


def limit_multipliers(n_baseline: int, n_quantities: int, false_alarm: float = DEFAULT_FALSE_ALARM) -> tuple[float, float]:
    """The Shewhart k and EWMA L for a baseline of ``n_baseline`` records and ``n_quantities``
    charts judged together: at least the textbook 3 and 2.86; wider so that the chance of a false
    alarm on a new record, over every chart and both rules, is ``false_alarm`` (Bonferroni: each
    rule and chart gets ``false_alarm / (2 n_quantities)``, two-sided), with Student's t for
    limits estimated from the baseline (0.62 (n - 1) degrees of freedom of the moving range, and
    the centre's own error).

    Parameters
    ----------
    n_baseline : int
        Records in the baseline (>= 2).
    n_quantities : int
        Charts judged.
    false_alarm : float
        The machine's false-alarm probability per record.

    Returns
    -------
    tuple of float
        (k, L).
    """
    from scipy.special import stdtrit  # Student's t quantile (lighter to import than scipy.stats)

    p = false_alarm / (4.0 * max(n_quantities, 1))
    nu = max(0.62 * (n_baseline - 1), 1.0)
    t = -float(stdtrit(nu, p))
    k = max(SHEWHART_K, t * math.sqrt(1.0 + 1.0 / n_baseline))
    # the EWMA's error is mostly sigma's (it averages about (2 - lambda) / lambda points): same t
    L = max(EWMA_L, t * math.sqrt(1.0 + (2.0 - EWMA_LAMBDA) / EWMA_LAMBDA / n_baseline) * EWMA_L / SHEWHART_K)
    return k, L


def ewma(values: np.ndarray, centre: float, lam: float = EWMA_LAMBDA) -> np.ndarray:
    """The EWMA of a series started at ``centre``.

    Parameters
    ----------
    values : array
        The series.
    centre : float
        The starting value (the baseline's mean).
    lam : float
        The weight of the newest point.

    Returns
    -------
    array
        ``z_i = lam x_i + (1 - lam) z_(i-1)``, ``z_0 = lam x_0 + (1 - lam) centre``.
    """
    x = np.asarray(values, float)
    z = np.empty_like(x)
    prev = float(centre)
    for i, v in enumerate(x.tolist()):
        prev = lam * v + (1.0 - lam) * prev
        z[i] = prev
    return z


def _baseline_mask(taken: list, n: int | None, start: str | None, end: str | None) -> np.ndarray:
    m = np.zeros(len(taken), bool)
    if start is not None or end is not None:
        lo = format_time(parse_time(start, what="--baseline-from")) if start else ""
        hi = format_time(parse_time(end, what="--baseline-to")) if end else "9999"
        if end and len(end.strip()) == 10:  # a date alone: through that whole day
            hi = hi[:10] + "T23:59:59Z"
        m[:] = [lo <= t <= hi for t in taken]
    else:
        m[:n] = True
    return m


def chart(quantity: str, s: dict, *, baseline: int | None = DEFAULT_BASELINE, baseline_from: str | None = None,
          baseline_to: str | None = None) -> Chart:
    """One quantity's chart without limits yet: its series and baseline, its centre and sigma
    (None, with a note, when the baseline is too short or has no spread).

    Parameters
    ----------
    quantity : str
        Its name.
    s : dict
        Its series (an entry of :func:`cbctcal.history.store.series`).
    baseline, baseline_from, baseline_to
        The baseline: its first ``baseline`` records, or those between the two dates.

    Returns
    -------
    Chart
        ``k``, ``L`` and the out-of-control masks still unset (:func:`judge`).
    """
    v = np.asarray(s["value"], float)
    e = np.asarray([np.nan if x is None else x for x in s["error"]], float)
    c = Chart(quantity, s["units"], list(s["taken_at"]), v, e, list(s["record"]),
              _baseline_mask(s["taken_at"], baseline, baseline_from, baseline_to))
    b = v[c.baseline]
    b = b[np.isfinite(b)]
    if b.size < MIN_BASELINE:
        c.note = f"not judged: {b.size} records in the baseline, {MIN_BASELINE} needed"
        return c
    mr = np.abs(np.diff(b))
    sigma = float(np.mean(mr) / D2)
    scale = max(abs(float(np.mean(b))), 1.0)
    if not np.isfinite(sigma) or sigma <= 1e-12 * scale:
        c.note = "not judged: no spread in the baseline"
        return c
    c.centre, c.sigma = float(np.mean(b)), sigma
    return c


def judge(c: Chart, k: float, L: float) -> None:
    """Set a chart's limits and out-of-control points, and its alarm when its latest point is out.

    Parameters
    ----------
    c : Chart
        A chart with a centre and sigma (:func:`chart`).
    k, L : float
        The Shewhart and EWMA multipliers (:func:`limit_multipliers`).
    """
    c.k, c.L = k, L
    x = c.value
    c.ewma = ewma(x, c.centre)
    i = np.arange(1, x.size + 1)
    half = L * c.sigma * np.sqrt(EWMA_LAMBDA / (2 - EWMA_LAMBDA) * (1 - (1 - EWMA_LAMBDA) ** (2 * i)))
    c.ewma_lo, c.ewma_hi = c.centre - half, c.centre + half
    c.out_shewhart = np.abs(x - c.centre) > k * c.sigma
    c.out_ewma = (c.ewma < c.ewma_lo) | (c.ewma > c.ewma_hi)
    out = c.out_shewhart | c.out_ewma
    if x.size and out[-1]:
        j = x.size - 1
        while j > 0 and out[j - 1]:
            j -= 1
        rules = [r for r, o in (("beyond the Shewhart limits", c.out_shewhart[-1]),
                                ("EWMA beyond its limits: a sustained shift", c.out_ewma[-1])) if o]
        c.alarm = {"quantity": c.quantity, "since": c.taken_at[j], "latest": c.taken_at[-1],
                   "value": float(x[-1]), "ewma": float(c.ewma[-1]), "centre": c.centre, "sigma": c.sigma,
                   "units": c.units, "rules": rules, "points_out": int(x.size - j)}


def trend(db: HistoryDB, machine: str, *, since: str | None = None, baseline: int | None = DEFAULT_BASELINE,
          baseline_from: str | None = None, baseline_to: str | None = None,
          false_alarm: float = DEFAULT_FALSE_ALARM, quantities: list | None = None) -> Trend:
    """The control charts of one machine's history and the verdict.

    Parameters
    ----------
    db : HistoryDB
        The open history.
    machine : str
        The machine.
    since : str, optional
        Only the records taken since this ISO 8601 date or time.
    baseline : int, optional
        The baseline is the first this many records (of each quantity, after ``since``)...
    baseline_from, baseline_to : str, optional
        ... or those taken between these dates (either may be left open).
    false_alarm : float
        The machine's false-alarm probability per record (:func:`limit_multipliers`).
    quantities : list of str, optional
        Only these quantities (default: all).

    Returns
    -------
    Trend
        Charts, alarms, the settings they were made with.

    Raises
    ------
    HistoryError
        No such machine, no records, a bad date or baseline.
    """
    from .store import series

    return trend_of(machine, series(db, machine, since=since), since=since, baseline=baseline,
                    baseline_from=baseline_from, baseline_to=baseline_to, false_alarm=false_alarm,
                    quantities=quantities)


def trend_of(machine: str, data: dict, *, since: str | None = None, baseline: int | None = DEFAULT_BASELINE,
             baseline_from: str | None = None, baseline_to: str | None = None,
             false_alarm: float = DEFAULT_FALSE_ALARM, quantities: list | None = None) -> Trend:
    """:func:`trend` of series already read (:func:`cbctcal.history.store.series`' form).

    Parameters
    ----------
    machine : str
        The machine's name (for the messages).
    data : dict
        quantity -> series.
    since, baseline, baseline_from, baseline_to, false_alarm, quantities
        As :func:`trend`.

    Returns
    -------
    Trend
        Charts, alarms, the settings they were made with.

    Raises
    ------
    HistoryError
        No records, a bad date or baseline.
    """
    if baseline_from is None and baseline_to is None and (baseline is None or baseline < 2):
        raise HistoryError(f"--baseline {baseline}: give 2 or more records")
    if not 0 < false_alarm < 1:
        raise HistoryError(f"false-alarm rate {false_alarm}: give a probability between 0 and 1")
    if quantities:
        missing = [q for q in quantities if q not in data]
        if missing:
            raise HistoryError(f"machine {machine!r} has no quantity {missing[0]!r}")
        data = {q: data[q] for q in quantities}
    if not data:
        raise HistoryError(f"machine {machine!r} has no records" + (f" since {since}" if since else ""))
    charts = [chart(q, s, baseline=baseline, baseline_from=baseline_from, baseline_to=baseline_to)
              for q, s in sorted(data.items(), key=lambda kv: _order(kv[0]))]
    judged = [c for c in charts if c.judged]
    nbs = [int(np.isfinite(c.value[c.baseline]).sum()) for c in judged]
    for c, nb in zip(judged, nbs):
        judge(c, *limit_multipliers(nb, len(judged), false_alarm))
    k, L = limit_multipliers(min(nbs), len(judged), false_alarm) if judged else (None, None)  # the widest
    alarms = [c.alarm for c in judged if c.alarm is not None]
    alarms.sort(key=lambda a: a["since"])
    times = sorted({t for c in charts for t in c.taken_at})
    records = len({r for c in charts for r in c.record})
    notes = []
    if not judged:
        notes.append(f"no quantity judged yet: each needs {MIN_BASELINE} baseline records with spread")
    settings = {"since": since, "baseline": None if (baseline_from or baseline_to) else baseline,
                "baseline_from": baseline_from, "baseline_to": baseline_to, "false_alarm_per_record": false_alarm,
                "ewma_lambda": EWMA_LAMBDA, "k_shewhart": k, "L_ewma": L}
    return Trend(machine, charts, alarms, settings, records, times[0] if times else None,
                 times[-1] if times else None, notes)


def alarm_line(a: dict) -> str:
    """One line for an alarm (what ``cbctcal trend`` prints).

    Parameters
    ----------
    a : dict
        An entry of :attr:`Trend.alarms`.

    Returns
    -------
    str
        E.g. ``detector_u.mean out of control since 2026-02-10 (latest 2026-02-14: 0.31 mm, ...)``.
    """
    u = "" if a["units"] == "1" else f" {a['units']}"
    return (f"{a['quantity']} out of control since {a['since'][:10]} (latest {a['latest'][:10]}: "
            f"{a['value']:.4g}{u}, EWMA {a['ewma']:.4g}, centre {a['centre']:.4g} +/- sigma {a['sigma']:.3g}; "
            + "; ".join(a["rules"]) + ")")


# --------------------------------------------------------------------------------------------
# The page
# --------------------------------------------------------------------------------------------

def _family(q: str) -> str:
    """Charts drawn together: a parameter's mean and harmonics, else one per quantity."""
    base, _, h = q.rpartition(".")
    if q.startswith("isocentre_"):
        return "isocentre"
    return base if h in ("mean", "cos1", "sin1") else q


def _order(q: str) -> tuple:
    """Charts in order: by family, then mean, cos1, sin1."""
    return (_family(q), {"mean": 0, "cos1": 1, "sin1": 2}.get(q.rpartition(".")[2], 3), q)


def _date_nums(taken: list) -> np.ndarray:
    """matplotlib's date numbers of the history's times (``YYYY-MM-DDTHH:MM:SSZ``)."""
    import matplotlib.dates as mdates

    return mdates.date2num(np.array([t[:19] for t in taken], dtype="datetime64[s]"))


def trend_figures(t: Trend) -> list:
    """The charts as PNG figures (:class:`cbctcal.report.Figure`): per parameter its mean and
    harmonics, one chart each: the points with the individuals limits (dashed), the EWMA (line)
    with its limits (thin), the baseline shaded, out-of-control points red.

    Parameters
    ----------
    t : Trend
        The charts.

    Returns
    -------
    list of Figure
        One per family of quantities.
    """
    import matplotlib.dates as mdates
    from matplotlib.ticker import MaxNLocator

    from ..report import Figure, _png, _subplots

    fams: dict = {}
    for c in t.charts:
        fams.setdefault(_family(c.quantity), []).append(c)
    figs = []
    for fam, cs in fams.items():
        height = 1.9 * len(cs) + 0.6
        fig, axes = _subplots(len(cs), 1, figsize=(10, height), squeeze=False, sharex=True)
        fig.subplots_adjust(left=0.1, right=0.99, bottom=0.4 / height, top=1 - 0.3 / height, hspace=0.15)
        for (a,), c in zip(axes, cs):
            d = _date_nums(c.taken_at)
            u = "" if c.units == "1" else f" ({c.units})"
            if d.size <= MAX_ERROR_BARS:
                err = np.where(np.isfinite(c.error), c.error, 0.0)
                a.errorbar(d, c.value, yerr=err, fmt="o", ms=2.5, lw=0.6, color="#246", ecolor="#9ab")
            else:  # error bars of so many points are a grey smear: the points alone
                a.plot(d, c.value, "o", ms=1.5, color="#246")
            a.set_ylabel((c.quantity if _family(c.quantity) == c.quantity else
                          c.quantity.rpartition(".")[2] if "." in c.quantity else c.quantity[-1]) + u, fontsize=8)
            a.tick_params(labelsize=7)
            a.yaxis.set_major_locator(MaxNLocator(4))
            if not c.judged:
                a.text(0.5, 0.9, c.note, ha="center", va="top", transform=a.transAxes, fontsize=8, color="#777")
                continue
            a.axhline(c.centre, color="#333", lw=0.8)
            for sgn in (-1, 1):
                a.axhline(c.centre + sgn * c.k * c.sigma, color="#b00", lw=0.8, ls="--")
            a.plot(d, c.ewma, "-", color="#e80", lw=1.2)
            a.plot(d, c.ewma_hi, "-", color="#e80", lw=0.7, alpha=0.8)
            a.plot(d, c.ewma_lo, "-", color="#e80", lw=0.7, alpha=0.8)
            o = c.out_shewhart
            a.plot(d[o], c.value[o], "o", color="#d00", ms=6, mfc="none", mew=1.2)
            o = c.out_ewma
            a.plot(d[o], c.ewma[o], "s", color="#d00", ms=2.5)
            bl = np.flatnonzero(c.baseline)
            if bl.size:
                a.axvspan(d[bl[0]], d[bl[-1]], color="#ccc", alpha=0.4, lw=0)
        axes[-1][0].xaxis.set_major_locator(mdates.AutoDateLocator(maxticks=7))
        axes[-1][0].xaxis.set_major_formatter(mdates.DateFormatter("%Y-%m-%d"))
        axes[0][0].set_title(f"{fam}: points and +/- k sigma (dashed); EWMA (lambda {EWMA_LAMBDA:g}, orange) "
                             "and its limits (thin); baseline shaded", fontsize=8)
        bad = [c.quantity for c in cs if c.alarm]
        caption = (f"{fam}: " + ("OUT OF CONTROL: " + ", ".join(bad) if bad else "in control")
                   + ". Red circles: points beyond the individuals limits; red squares: EWMA beyond its limits.")
        figs.append(Figure(name=fam.replace(".", "_"), title=fam, caption=caption, png=_png(fig)))
    return figs


def trend_report(t: Trend):
    """The report's content (:class:`cbctcal.report.ReportData`): one check per judged quantity
    (its latest point against its limits, as the ratio of the larger deviation to its limit),
    the alarms table, the facts and the figures.

    Parameters
    ----------
    t : Trend
        The charts.

    Returns
    -------
    ReportData
        For :func:`cbctcal.report.render_html`.
    """
    from ..checks import Check
    from ..report import ReportData

    rd = ReportData()
    for c in t.charts:
        if not c.judged:
            rd.checks.append(Check("trend", c.quantity, None, "of limit", note=c.note))
            continue
        r = max(abs(c.value[-1] - c.centre) / (c.k * c.sigma),
                abs(c.ewma[-1] - c.centre) / (c.ewma_hi[-1] - c.centre))
        rd.checks.append(Check("trend", c.quantity, float(r), "of limit", tolerance=1.0, passed=c.alarm is None,
                               description="latest point's deviation / its limit (individuals or EWMA)"))
    rd.facts += [("machine", t.machine), ("verdict", "in control" if t.passed else "OUT OF CONTROL"),
                 ("records", t.records), ("first", t.first), ("last", t.last),
                 ("quantities (judged)", f"{len(t.charts)} ({sum(c.judged for c in t.charts)})"),
                 ("baseline", t.settings["baseline"] if t.settings["baseline"] is not None else
                  f"{t.settings['baseline_from'] or '...'} to {t.settings['baseline_to'] or '...'}"),
                 ("limits", f"individuals up to +/- {t.settings['k_shewhart']:.2f} sigma, EWMA lambda "
                            f"{EWMA_LAMBDA:g} up to +/- {t.settings['L_ewma']:.2f} sigma (sigma = mean moving "
                            f"range / {D2})" if t.settings["k_shewhart"] is not None else "none: nothing judged yet"),
                 ("false-alarm rate per record (all quantities)", t.settings["false_alarm_per_record"])]
    rd.facts += [("note", n) for n in t.notes]
    if t.alarms:
        rd.tables.append({"title": "Out of control", "header": ["quantity", "since", "latest", "value", "EWMA",
                                                               "centre", "sigma", "units", "rules"],
                          "rows": [[a["quantity"], a["since"], a["latest"], a["value"], a["ewma"], a["centre"],
                                    a["sigma"], a["units"], "; ".join(a["rules"])] for a in t.alarms],
                          "caption": "Each quantity whose latest point breaks a rule, since the first of its run "
                                     "of out-of-control points."})
    rd.figures = trend_figures(t)
    return rd


def write_trend(t: Trend, output, *, force: bool = False) -> dict:
    """Write the trend page: self-contained HTML, the charts embedded as PNG (atomically).

    Parameters
    ----------
    t : Trend
        The charts.
    output : str or Path
        The HTML file.
    force : bool
        Whether an existing file may be replaced.

    Returns
    -------
    dict
        ``output``, ``figures`` (their number).

    Raises
    ------
    FormatError
        An output refused (exists without ``force``, cannot be written).
    """
    from ..io import write_text
    from ..report import render_html

    rd = trend_report(t)
    write_text(output, render_html(rd, f"cbctcal trend: {t.machine}"), force=force)
    return {"output": str(output), "figures": len(rd.figures)}

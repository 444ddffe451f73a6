"""``cbctcal trend``: control charts of a machine's history (docs/HISTORY.md, "The charts").

For every quantity of the machine's records (a flexmap's per-orbit means and harmonics, qa's
measurements, compare's checks):

* **limits from a baseline** (the first ``baseline`` records, or those between two dates): the
  centre line is the baseline's mean, sigma its average moving range / 1.128 (individuals chart);
* **Shewhart individuals chart**: a point beyond centre +/- k sigma is out of control;
* **EWMA** (lambda 0.2): ``z_i = lambda x_i + (1 - lambda) z_(i-1)`` from the centre line, out of
  control beyond centre +/- L sigma sqrt(lambda / (2 - lambda) (1 - (1 - lambda)^(2i))); it finds
  slow drifts that no single night shows;
* **CUSUM** (Page's two-sided tabular CUSUM on the standardised values ``u_i = (x_i - centre) /
  sigma``, reference value k = 0.5): ``C+_i = max(0, C+_(i-1) + u_i - k)``, ``C-_i = max(0,
  C-_(i-1) - u_i - k)``, from zero; out of control when either exceeds the decision interval h
  (:func:`cusum_interval`). It accumulates a sustained shift of 2k = 1 sigma or more, and the date
  it last left zero estimates when the shift began.

k and L are 3 and 2.86 for one quantity (a false alarm once in about 370 points each); with many
quantities they widen so that the whole machine's false-alarm rate per night stays at
:data:`DEFAULT_FALSE_ALARM` (split between the rules and the quantities, Bonferroni), and for
the uncertainty of limits estimated from a short baseline (Student's t with the moving range's
0.62 (n - 1) degrees of freedom). h is chosen from the same share of the budget, with Siegmund's
approximation of the CUSUM's in-control run length averaged over the baseline's sigma error. The
verdict: out of control (exit 1) when a quantity's latest point breaks a rule, naming it, the rules
and since when.

A flexmap quantity is charted per calibration method (``detector_u.mean@refine``,
``detector_u.mean@smooth``): each method has its own noise, so its own baseline and limits.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np

from ..results import Result
from .db import HistoryDB, HistoryError, format_time, parse_time
from .store import Series, series_name

#: EWMA weight of the newest point.
EWMA_LAMBDA = 0.2
#: The textbook limits for one quantity: Shewhart k sigma, EWMA L sigma (about 370 points between
#: false alarms each).
SHEWHART_K = 3.0
EWMA_L = 2.86
#: CUSUM reference value, in sigma: half the smallest sustained shift worth finding fast (1 sigma),
#: the textbook choice (Page 1954; Montgomery, Introduction to Statistical Quality Control, 9.1).
CUSUM_K = 0.5
#: Siegmund's correction of the decision interval for the overshoot of a normal random walk
#: (b = h + 1.166 = h + 2 * 0.583).
SIEGMUND_OVERSHOOT = 1.166
#: The rules, in the order of their shares of the false-alarm budget.
RULES = ("shewhart", "ewma", "cusum")
#: The machine's false-alarm probability per night (each record), all quantities and all rules.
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
    masks); method (the flexmaps' calibration method of this series, None for qa / compare);
    h, cusum_k (the CUSUM's decision interval and reference value, sigma; h None: no CUSUM);
    cusum_pos, cusum_neg (C+ and C-, arrays, sigma), out_cusum (bool mask); alarm (None, or what
    the latest point broke and since when).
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
    method: str | None = None
    h: float | None = None
    cusum_k: float | None = None
    cusum_pos: np.ndarray | None = None
    cusum_neg: np.ndarray | None = None
    out_cusum: np.ndarray | None = None

    @property
    def judged(self) -> bool:
        """Whether the chart has limits (a baseline with spread)."""
        return self.sigma is not None

    @property
    def name(self) -> str:
        """The series' name: the quantity, with ``@method`` for a flexmap quantity of one method."""
        return series_name(self.quantity, self.method)

    @property
    def out(self) -> np.ndarray:
        """Points out of control by any rule (judged charts)."""
        o = self.out_shewhart | self.out_ewma
        return o | self.out_cusum if self.out_cusum is not None else o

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
        d = {"quantity": self.quantity, "method": self.method, "series": self.name, "units": self.units,
             "records": len(self.value), "judged": self.judged,
             "baseline_records": int(self.baseline.sum()), "note": self.note or None, "alarm": self.alarm}
        cus = self.judged and self.h is not None
        if self.judged:
            d.update(centre=self.centre, sigma=self.sigma, k=self.k, L=self.L, h=self.h, cusum_k=self.cusum_k,
                     shewhart_limits=[self.centre - self.k * self.sigma, self.centre + self.k * self.sigma],
                     out_of_control_points=int(self.out.sum()))
        if points:
            n = len(self.value)
            j = self.judged
            nan = np.full(n, np.nan)
            no = np.zeros(n, bool)
            d["points"] = [{"taken_at": t, "value": _f(v), "error": _f(e), "record": r,
                            **({"ewma": _f(z), "shewhart_out": bool(s), "ewma_out": bool(o)} if j else {}),
                            **({"cusum_pos": _f(cp), "cusum_neg": _f(cm), "cusum_out": bool(co)} if cus else {})}
                           for t, v, e, r, z, s, o, cp, cm, co in zip(
                               self.taken_at, self.value, self.error, self.record,
                               self.ewma if j else nan, self.out_shewhart if j else no, self.out_ewma if j else no,
                               self.cusum_pos if cus else nan, self.cusum_neg if cus else nan,
                               self.out_cusum if cus else no)]
        return d


def _f(v):
    return float(v) if v is not None and np.isfinite(v) else None


@dataclass
class TrendSettings(Result):
    """What a :class:`Trend` was made with: the records' start (``since``), the baseline (its
    record count, or its dates), the false-alarm budget, the EWMA weight, the widest limits'
    multipliers (``k_shewhart``, ``L_ewma``; None: nothing judged), the CUSUM (whether, its k and
    widest h; None without it) and the flexmaps' calibration methods charted."""

    since: str | None
    baseline: int | None
    baseline_from: str | None
    baseline_to: str | None
    false_alarm_per_record: float
    ewma_lambda: float
    k_shewhart: float | None
    L_ewma: float | None
    cusum: bool
    cusum_k: float | None
    h_cusum: float | None
    methods: list


@dataclass
class TrendPage(Result):
    """What :func:`write_trend` wrote: the HTML file and its number of figures."""

    output: str
    figures: int


@dataclass
class Trend:
    """The charts of one machine and the verdict: ``alarms`` (one dict per quantity whose latest
    point is out of control), ``passed`` (no alarm), ``charts`` (:class:`Chart`), ``settings``
    (:class:`TrendSettings`)."""

    machine: str
    charts: list
    alarms: list
    settings: TrendSettings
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
                "last": self.last, "settings": self.settings.to_dict(), "quantities": len(self.charts),
                "quantities_judged": sum(c.judged for c in self.charts), "notes": self.notes,
                "charts": [c.to_dict(points) for c in self.charts]}


def limit_multipliers(n_baseline: int, n_quantities: int, false_alarm: float = DEFAULT_FALSE_ALARM,
                      n_rules: int = 2) -> tuple[float, float]:
    """The Shewhart k and EWMA L for a baseline of ``n_baseline`` records and ``n_quantities``
    charts judged together: at least the textbook 3 and 2.86; wider so that the chance of a false
    alarm on a new record, over every chart and every rule, is ``false_alarm`` (Bonferroni: each
    rule and chart gets ``false_alarm / (n_rules n_quantities)``, two-sided), with Student's t for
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
    n_rules : int
        The rules sharing the budget: 2 (Shewhart and EWMA), 3 with the CUSUM.

    Returns
    -------
    tuple of float
        (k, L).
    """
    from scipy.special import stdtrit  # Student's t quantile (lighter to import than scipy.stats)

    p = false_alarm / (2.0 * max(n_rules, 1) * max(n_quantities, 1))
    nu = max(0.62 * (n_baseline - 1), 1.0)
    t = -float(stdtrit(nu, p))
    k = max(SHEWHART_K, t * math.sqrt(1.0 + 1.0 / n_baseline))
    # the EWMA's error is mostly sigma's (it averages about (2 - lambda) / lambda points): same t
    L = max(EWMA_L, t * math.sqrt(1.0 + (2.0 - EWMA_LAMBDA) / EWMA_LAMBDA / n_baseline) * EWMA_L / SHEWHART_K)
    return k, L


def cusum_arl(h, k: float = CUSUM_K, shift=0.0):
    """Siegmund's approximation of the average run length of a two-sided tabular CUSUM of unit-
    variance normal values (Siegmund 1985; Montgomery, 9.1.5).

    One side with reference k, decision interval h and a mean shift ``shift``: with
    ``D = shift - k`` and ``b = h + 1.166``, ``ARL = (exp(-2 D b) + 2 D b - 1) / (2 D^2)`` (``b^2``
    at D = 0); the two sides together ``1 / ARL = 1 / ARL+ + 1 / ARL-``. In control (shift 0)
    at k = 0.5: h = 4 gives 169, h = 5 gives 469 (the exact values: 168 and 465).

    Parameters
    ----------
    h : float or array
        Decision interval (sigma).
    k : float or array
        Reference value (sigma).
    shift : float or array
        The mean's shift (sigma).

    Returns
    -------
    float or array
        The two-sided ARL (at least 1).
    """
    h, k, shift = np.asarray(h, float), np.asarray(k, float), np.asarray(shift, float)
    b = h + SIEGMUND_OVERSHOOT

    def one(d):
        x = -2.0 * d * b
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            r = (np.expm1(np.minimum(x, 700.0)) - x) / (2.0 * d * d)
        return np.maximum(np.where(np.abs(d * b) < 1e-4, b * b, r), 1.0)

    out = 1.0 / (1.0 / one(shift - k) + 1.0 / one(-shift - k))
    return float(out) if out.ndim == 0 else out


def cusum_false_alarm(h: float, n_baseline: int | None, k: float = CUSUM_K) -> float:
    """The CUSUM's in-control false-alarm probability per record: ``1 / ARL`` (:func:`cusum_arl`;
    a CUSUM is a run length, and a false alarm is its first signal), averaged over the error of a
    sigma estimated from ``n_baseline`` records.

    With sigma estimated as s sigma, the values standardised by it are the true ones divided by s:
    the CUSUM on them with (k, h) is the true CUSUM with (k s, h s). s^2 is taken as chi-squared over
    its 0.62 (n - 1) degrees of freedom (the moving range's, as :func:`limit_multipliers`), and the
    average ``E[1 / ARL(h s; k s)]`` is a quadrature over log s^2 (4000 points): no simulation.

    Parameters
    ----------
    h : float
        Decision interval (sigma).
    n_baseline : int or None
        Records the sigma was estimated from (None: sigma known).
    k : float
        Reference value (sigma).

    Returns
    -------
    float
        The expected false alarms per record.
    """
    if n_baseline is None:
        return 1.0 / cusum_arl(h, k)
    from scipy.special import gammaln

    nu = max(0.62 * (n_baseline - 1), 1.0)
    sd = math.sqrt(2.0 / nu)  # of log s^2, nearly
    lx = math.log(nu) + np.linspace(-min(14.0, 60.0 * sd), min(5.0, 30.0 * sd), 4000)
    x = np.exp(lx)
    w = np.exp(-(nu / 2) * math.log(2.0) - gammaln(nu / 2) + (nu / 2) * lx - x / 2)  # chi2 pdf * x
    s = np.sqrt(x / nu)
    return float(np.trapezoid(w / cusum_arl(h * s, k * s), lx))


@functools.lru_cache(maxsize=4096)
def cusum_interval(n_baseline: int | None, n_quantities: int, false_alarm: float = DEFAULT_FALSE_ALARM,
                   n_rules: int = 3, k: float = CUSUM_K) -> float:
    """The CUSUM's decision interval h: the CUSUM's share of the machine's false-alarm budget
    (``false_alarm / (n_rules n_quantities)``, Bonferroni as :func:`limit_multipliers`) is its
    expected false alarms per record (:func:`cusum_false_alarm`: Siegmund's ARL averaged over the
    baseline sigma's error); h solves that equation (Brent's method). Known sigma and k = 0.5:
    h = 4.77 for one chart at 1/370 a record; 10.2 at 1.1e-5 (30 charts, 3 rules, 0.001); from a
    20-record baseline 6.7 and 22.9.

    The centre's error (sigma / sqrt(n)) is not in h: it is a persistent shift of every
    standardised value, which a CUSUM is built to accumulate; averaged over it no useful h bounds
    the long-run rate (a baseline mean off by more than k sigma is a shift the CUSUM finds, sooner
    or later). A longer baseline makes it smaller (docs/HISTORY.md).

    Parameters
    ----------
    n_baseline : int or None
        Records in the baseline (None: sigma known).
    n_quantities : int
        Charts judged.
    false_alarm : float
        The machine's false-alarm probability per record.
    n_rules : int
        Rules sharing the budget.
    k : float
        Reference value (sigma).

    Returns
    -------
    float
        h, sigma.
    """
    from scipy.optimize import brentq

    p = false_alarm / (max(n_rules, 1) * max(n_quantities, 1))
    f = lambda h: math.log(cusum_false_alarm(h, n_baseline, k)) - math.log(p)  # noqa: E731
    hi = 10.0
    while f(hi) > 0 and hi < 1e4:
        hi *= 2
    return float(brentq(f, 1e-3, hi, xtol=1e-6))


def cusum(values: np.ndarray, centre: float, sigma: float, k: float = CUSUM_K) -> tuple[np.ndarray, np.ndarray]:
    """Page's two-sided tabular CUSUM of a series, on its standardised values.

    Parameters
    ----------
    values : array
        The series (NaN: skipped, the sums carried over).
    centre, sigma : float
        The baseline's mean and sigma.
    k : float
        Reference value, sigma.

    Returns
    -------
    tuple of array
        ``(C+, C-)``: ``C+_i = max(0, C+_(i-1) + u_i - k)``, ``C-_i = max(0, C-_(i-1) - u_i - k)``,
        ``u_i = (x_i - centre) / sigma``, both from 0; in sigma.
    """
    u = (np.asarray(values, float) - centre) / sigma
    cp, cm = np.empty_like(u), np.empty_like(u)
    a = b = 0.0
    for i, v in enumerate(u.tolist()):
        if v == v:  # not NaN
            a = max(0.0, a + v - k)
            b = max(0.0, b - v - k)
        cp[i], cm[i] = a, b
    return cp, cm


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


def chart(quantity: str, s: Series, *, baseline: int | None = DEFAULT_BASELINE, baseline_from: str | None = None,
          baseline_to: str | None = None) -> Chart:
    """One quantity's chart without limits yet: its series and baseline, its centre and sigma
    (None, with a note, when the baseline is too short or has no spread).

    Parameters
    ----------
    quantity : str
        Its name (the series' key; the chart is named by the series' ``quantity`` and ``method``).
    s : Series
        Its series (an entry of :func:`cbctcal.history.store.series`).
    baseline, baseline_from, baseline_to
        The baseline: its first ``baseline`` records, or those between the two dates.

    Returns
    -------
    Chart
        ``k``, ``L`` and the out-of-control masks still unset (:func:`judge`).
    """
    v = np.asarray(s.value, float)
    e = np.asarray([np.nan if x is None else x for x in s.error], float)
    c = Chart(s.quantity, s.units, list(s.taken_at), v, e, list(s.record),
              _baseline_mask(s.taken_at, baseline, baseline_from, baseline_to), method=s.method)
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


def judge(c: Chart, k: float, L: float, h: float | None = None) -> None:
    """Set a chart's limits and out-of-control points, and its alarm when its latest point is out.

    Parameters
    ----------
    c : Chart
        A chart with a centre and sigma (:func:`chart`).
    k, L : float
        The Shewhart and EWMA multipliers (:func:`limit_multipliers`).
    h : float, optional
        The CUSUM's decision interval (:func:`cusum_interval`); None: no CUSUM.
    """
    c.k, c.L = k, L
    x = c.value
    c.ewma = ewma(x, c.centre)
    i = np.arange(1, x.size + 1)
    half = L * c.sigma * np.sqrt(EWMA_LAMBDA / (2 - EWMA_LAMBDA) * (1 - (1 - EWMA_LAMBDA) ** (2 * i)))
    c.ewma_lo, c.ewma_hi = c.centre - half, c.centre + half
    c.out_shewhart = np.abs(x - c.centre) > k * c.sigma
    c.out_ewma = (c.ewma < c.ewma_lo) | (c.ewma > c.ewma_hi)
    if h is not None:
        c.h, c.cusum_k = h, CUSUM_K
        c.cusum_pos, c.cusum_neg = cusum(x, c.centre, c.sigma, CUSUM_K)
        c.out_cusum = (c.cusum_pos > h) | (c.cusum_neg > h)
    out = c.out
    if x.size and out[-1]:
        j = x.size - 1
        while j > 0 and out[j - 1]:
            j -= 1
        since = j
        broken = [r for r, o in (("shewhart", c.out_shewhart[-1]), ("ewma", c.out_ewma[-1]),
                                 ("cusum", c.out_cusum is not None and c.out_cusum[-1])) if o]
        rules = [{"shewhart": "beyond the Shewhart limits", "ewma": "EWMA beyond its limits: a sustained shift",
                  "cusum": "CUSUM beyond its decision interval: a sustained shift"}[r] for r in broken]
        cusum_since = None
        if "cusum" in broken:  # since the CUSUM (of the side out) last left zero: Page's change point
            side = c.cusum_pos if c.cusum_pos[-1] > h else c.cusum_neg
            z = np.flatnonzero(side[:-1] <= 0)
            m = int(z[-1]) + 1 if z.size else 0
            cusum_since = c.taken_at[m]
            since = min(since, m)
        c.alarm = {"quantity": c.quantity, "method": c.method, "series": c.name, "since": c.taken_at[since],
                   "latest": c.taken_at[-1], "value": float(x[-1]), "ewma": float(c.ewma[-1]),
                   "cusum": None if c.h is None else float(max(c.cusum_pos[-1], c.cusum_neg[-1])),
                   "h": c.h, "centre": c.centre, "sigma": c.sigma, "units": c.units, "rules": rules,
                   "rules_broken": broken, "out_since": c.taken_at[j], "cusum_since": cusum_since,
                   "points_out": int(x.size - j)}


def trend(db: HistoryDB, machine: str, *, since: str | None = None, baseline: int | None = DEFAULT_BASELINE,
          baseline_from: str | None = None, baseline_to: str | None = None,
          false_alarm: float = DEFAULT_FALSE_ALARM, quantities: list | None = None, cusum: bool = False) -> Trend:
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
        Only these quantities (default: all): a quantity (``detector_u.mean``: of every method) or
        one series (``detector_u.mean@smooth``).
    cusum : bool
        Judge with the CUSUM too (the budget then split over three rules, not two). Off by default:
        with a short baseline the centre's error alone makes it fire on a long in-control history
        (docs/HISTORY.md, "The CUSUM").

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
                    quantities=quantities, cusum=cusum)


def trend_of(machine: str, data: dict, *, since: str | None = None, baseline: int | None = DEFAULT_BASELINE,
             baseline_from: str | None = None, baseline_to: str | None = None,
             false_alarm: float = DEFAULT_FALSE_ALARM, quantities: list | None = None, cusum: bool = False) -> Trend:
    """:func:`trend` of series already read (:func:`cbctcal.history.store.series`' form).

    Parameters
    ----------
    machine : str
        The machine's name (for the messages).
    data : dict
        series name -> :class:`~cbctcal.history.store.Series` (a flexmap quantity per method:
        ``quantity@method``, the series naming its ``quantity`` and ``method``).
    since, baseline, baseline_from, baseline_to, false_alarm, quantities, cusum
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
        chosen = {}
        for q in quantities:
            hit = {n: s for n, s in data.items() if n == q or s.quantity == q}
            if not hit:
                raise HistoryError(f"machine {machine!r} has no quantity {q!r}")
            chosen.update(hit)
        data = chosen
    if not data:
        raise HistoryError(f"machine {machine!r} has no records" + (f" since {since}" if since else ""))
    charts = [chart(q, s, baseline=baseline, baseline_from=baseline_from, baseline_to=baseline_to)
              for q, s in data.items()]
    charts.sort(key=lambda c: (_order(c.quantity), c.method or ""))
    judged = [c for c in charts if c.judged]
    nbs = [int(np.isfinite(c.value[c.baseline]).sum()) for c in judged]
    n_rules = 3 if cusum else 2
    for c, nb in zip(judged, nbs):
        judge(c, *limit_multipliers(nb, len(judged), false_alarm, n_rules),
              cusum_interval(nb, len(judged), false_alarm, n_rules) if cusum else None)
    # the widest
    k, L = limit_multipliers(min(nbs), len(judged), false_alarm, n_rules) if judged else (None, None)
    h = cusum_interval(min(nbs), len(judged), false_alarm, n_rules) if judged and cusum else None
    alarms = [c.alarm for c in judged if c.alarm is not None]
    alarms.sort(key=lambda a: a["since"])
    times = sorted({t for c in charts for t in c.taken_at})
    records = len({r for c in charts for r in c.record})
    notes = []
    by_q: dict = {}
    for c in charts:
        if c.method is not None:
            by_q.setdefault(c.quantity, []).append(c)
    if any(len(v) > 1 for v in by_q.values()):
        ms = sorted({c.method for v in by_q.values() for c in v})
        notes.append(f"flexmaps of {len(ms)} calibration methods ({', '.join(ms)}): each charted as its own series "
                     "with its own baseline and limits (quantity@method)")
    if not judged:
        notes.append(f"no quantity judged yet: each needs {MIN_BASELINE} baseline records with spread")
    settings = TrendSettings(since=since, baseline=None if (baseline_from or baseline_to) else baseline,
                             baseline_from=baseline_from, baseline_to=baseline_to, false_alarm_per_record=false_alarm,
                             ewma_lambda=EWMA_LAMBDA, k_shewhart=k, L_ewma=L, cusum=cusum,
                             cusum_k=CUSUM_K if cusum else None, h_cusum=h,
                             methods=sorted({c.method for c in charts if c.method is not None}))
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
        E.g. ``detector_u.mean out of control since 2026-02-10 (refine flexmaps; latest 2026-02-14:
        0.31 mm, ...)``.
    """
    u = "" if a["units"] == "1" else f" {a['units']}"
    m = f"{a['method']} flexmaps; " if a.get("method") else ""
    c = f", CUSUM {a['cusum']:.3g} (h {a['h']:.3g}) sigma" if a.get("cusum") is not None else ""
    return (f"{a['quantity']} out of control since {a['since'][:10]} ({m}latest {a['latest'][:10]}: "
            f"{a['value']:.4g}{u}, EWMA {a['ewma']:.4g}{c}, centre {a['centre']:.4g} +/- sigma {a['sigma']:.3g}; "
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
    """The charts as PNG figures (:class:`cbctcal.figures.Figure`): per parameter (and calibration
    method) its mean and harmonics, one chart each: the points with the individuals limits (dashed),
    the EWMA (line) with its limits (thin), the CUSUM's C+ and -C- on the right-hand axis (sigma)
    with +/- h, the baseline shaded, out-of-control points red.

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

    from ..figures import Figure, png_bytes, subplots

    fams: dict = {}
    for c in t.charts:
        fam = _family(c.quantity)
        fams.setdefault(series_name(fam, c.method), []).append(c)
    figs = []
    for fam, cs in fams.items():
        height = 1.9 * len(cs) + 0.6
        fig, axes = subplots(len(cs), 1, figsize=(10, height), squeeze=False, sharex=True)
        cus = any(c.h is not None for c in cs)
        fig.subplots_adjust(left=0.1, right=0.92 if cus else 0.99, bottom=0.4 / height, top=1 - 0.3 / height,
                            hspace=0.15)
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
            if c.h is not None:
                b = a.twinx()
                b.plot(d, c.cusum_pos, "-", color="#393", lw=0.8)
                b.plot(d, -c.cusum_neg, "-", color="#393", lw=0.8)
                for sgn in (-1, 1):
                    b.axhline(sgn * c.h, color="#393", lw=0.6, ls=":")
                top = 1.08 * max(c.h, float(np.max(c.cusum_pos, initial=0)), float(np.max(c.cusum_neg, initial=0)))
                b.set_ylim(-top, top)
                o = c.out_cusum
                b.plot(d[o], np.where(c.cusum_pos[o] > c.h, c.cusum_pos[o], -c.cusum_neg[o]), "^", color="#d00", ms=4,
                       mfc="none")
                b.tick_params(labelsize=6, colors="#393")
                b.set_ylabel("CUSUM (sigma)", fontsize=7, color="#393")
            bl = np.flatnonzero(c.baseline)
            if bl.size:
                a.axvspan(d[bl[0]], d[bl[-1]], color="#ccc", alpha=0.4, lw=0)
        axes[-1][0].xaxis.set_major_locator(mdates.AutoDateLocator(maxticks=7))
        axes[-1][0].xaxis.set_major_formatter(mdates.DateFormatter("%Y-%m-%d"))
        axes[0][0].set_title(f"{fam}: points and +/- k sigma (dashed); EWMA (lambda {EWMA_LAMBDA:g}, orange) "
                             "and its limits (thin)" + (f"; CUSUM C+, -C- (k {CUSUM_K:g}, green, right) "
                                                        "and +/- h (dotted)" if cus else "")
                             + "; baseline shaded", fontsize=7 if cus else 8)
        bad = [c.name for c in cs if c.alarm]
        caption = (f"{fam}: " + ("OUT OF CONTROL: " + ", ".join(bad) if bad else "in control")
                   + ". Red circles: points beyond the individuals limits; red squares: EWMA beyond its limits"
                   + ("; red triangles: CUSUM beyond its decision interval." if cus else "."))
        figs.append(Figure(name=fam.replace(".", "_").replace("@", "_"), title=fam, caption=caption, png=png_bytes(fig)))
    return figs


def trend_report(t: Trend):
    """The report's content (:class:`cbctcal.report.ReportData`): one check per judged quantity
    (its latest point against its limits, as the largest ratio of a rule's statistic to its limit),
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
            rd.checks.append(Check("trend", c.name, None, "of limit", note=c.note))
            continue
        r = max(abs(c.value[-1] - c.centre) / (c.k * c.sigma),
                abs(c.ewma[-1] - c.centre) / (c.ewma_hi[-1] - c.centre))
        if c.h is not None:
            r = max(r, max(c.cusum_pos[-1], c.cusum_neg[-1]) / c.h)
        rd.checks.append(Check("trend", c.name, float(r), "of limit", tolerance=1.0, passed=c.alarm is None,
                               description="latest point's statistic / its limit (individuals, EWMA"
                                           + (" or CUSUM)" if c.h is not None else ")")))
    rd.facts += [("machine", t.machine), ("verdict", "in control" if t.passed else "OUT OF CONTROL"),
                 ("records", t.records), ("first", t.first), ("last", t.last),
                 ("quantities (judged)", f"{len(t.charts)} ({sum(c.judged for c in t.charts)})"),
                 ("baseline", t.settings.baseline if t.settings.baseline is not None else
                  f"{t.settings.baseline_from or '...'} to {t.settings.baseline_to or '...'}"),
                 ("limits", f"individuals up to +/- {t.settings.k_shewhart:.2f} sigma, EWMA lambda "
                            f"{EWMA_LAMBDA:g} up to +/- {t.settings.L_ewma:.2f} sigma (sigma = mean moving "
                            f"range / {D2})" + (f", CUSUM k {CUSUM_K:g} up to h {t.settings.h_cusum:.1f} sigma"
                                                if t.settings.h_cusum is not None else "")
                  if t.settings.k_shewhart is not None else "none: nothing judged yet"),
                 ("false-alarm rate per record (all quantities)", t.settings.false_alarm_per_record)]
    rd.facts += [("note", n) for n in t.notes]
    if t.alarms:
        rd.tables.append({"title": "Out of control", "header": ["quantity", "method", "since", "latest", "value",
                                                               "EWMA", "CUSUM", "centre", "sigma", "units", "rules"],
                          "rows": [[a["quantity"], a.get("method") or "-", a["since"], a["latest"], a["value"],
                                    a["ewma"], "-" if a.get("cusum") is None else a["cusum"], a["centre"],
                                    a["sigma"], a["units"], "; ".join(a["rules"])] for a in t.alarms],
                          "caption": "Each quantity whose latest point breaks a rule, since the first of its run "
                                     "of out-of-control points (or, when the CUSUM is out, since it last left "
                                     "zero, if earlier). CUSUM: the larger of C+ and C- (sigma)."})
    rd.figures = trend_figures(t)
    return rd


def write_trend(t: Trend, output, *, force: bool = False) -> TrendPage:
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
    TrendPage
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
    return TrendPage(str(output), len(rd.figures))

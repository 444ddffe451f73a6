"""The history database and `cbctcal trend` (issue 23; docs/HISTORY.md).

1. Insert: 1000 nightly flexmap records (30 quantities each) into a new SQLite history in one
   transaction (target < 2 s), and one transaction per record (as 1000 cron runs would); baseline:
   the same rows written by Python's sqlite3 ``executemany`` into two bare tables, same run.
2. Trend: a history of 5 machines x 5 years of nights (9000 records); the trend of one machine
   (read, charts, verdict) and its HTML page (target: both < 3 s); baseline: reading the same rows
   with sqlite3 alone.
3. Detection: 60 simulated nights, detector u drifting 0.02 mm a night from night 40, baseline the
   first 20 nights; per noise level (detector u sigma 0.02, 0.03, 0.05 mm) and per rule set
   (Shewhart + EWMA, the budget split over 2 rules; Shewhart + EWMA + CUSUM, split over 3):
   a) over 200 histories: the nights to the first flag and the histories flagged before night 40
      (targets at 0.03 mm, the default rule set, Shewhart + EWMA: every drift flagged within 12
      nights, <= 5 %; the CUSUM's rule set (opt-in, --cusum) is held to them in the report only);
   b) the issue's own measure, over the first 20 of those seeds: every drift flagged within 12
      nights and at most 1 of the 20 histories flagged before night 40 (targets at 0.02 and
      0.03 mm, each rule set; at 0.05 mm reported, no target: see docs/HISTORY.md).
   The constants are the textbook ones, not fitted to these figures: EWMA lambda 0.2, CUSUM
   k = 0.5 sigma (half of a 1-sigma sustained shift, the smallest worth finding fast); the limits
   (k, L, h) follow from the false-alarm budget 0.001 per night.

With ``CBCTCAL_BENCH_POSTGRES=postgresql://...`` (an empty database) the insert runs there too.
Exit status 1 if a target is missed.
"""

from __future__ import annotations

import os
import sqlite3
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # tests/synthetic_history.py: the simulated nights

from cbctcal.history import add_records, open_history, trend, write_trend  # noqa: E402
from cbctcal.history.control import DEFAULT_BASELINE, trend_of  # noqa: E402
from tests.synthetic_history import night_records, records_series  # noqa: E402

INSERT_TARGET_S = 2.0
TREND_TARGET_S = 3.0
DELAY_TARGET = 12
FALSE_TARGET = 0.05


def _raw_insert(path: Path, records) -> float:
    t = time.perf_counter()
    with sqlite3.connect(path) as c:
        c.execute("CREATE TABLE r (id INTEGER PRIMARY KEY, sha TEXT, taken TEXT)")
        c.execute("CREATE TABLE m (rid INTEGER, q TEXT, v REAL, e REAL, u TEXT)")
        for i, r in enumerate(records):
            c.execute("INSERT INTO r VALUES (?, ?, ?)", (i, r.sha256, r.taken_at))
        c.executemany("INSERT INTO m VALUES (?, ?, ?, ?, ?)",
                      [(i, m.quantity, m.value, m.error, m.units) for i, r in enumerate(records) for m in r.measurements])
    return time.perf_counter() - t


def bench_insert(d: Path) -> bool:
    recs = night_records(1000, seed=0, machine_tag="bench", start="2023-01-01T02:00:00Z")
    t_raw = _raw_insert(d / "raw.sqlite", recs)
    with open_history(d / "one.sqlite", create=True) as db:
        t = time.perf_counter()
        add_records(db, "linac1", recs)
        t_one = time.perf_counter() - t
    with open_history(d / "each.sqlite", create=True) as db:
        t = time.perf_counter()
        for r in recs:
            add_records(db, "linac1", [r])
        t_each = time.perf_counter() - t
    print(f"insert 1000 records (30 values each), SQLite: one transaction {t_one:.2f} s (target < {INSERT_TARGET_S:g} s), "
          f"one transaction each {t_each:.2f} s; baseline raw sqlite3 executemany {t_raw:.3f} s; "
          f"ratio {t_one / t_raw:.1f}x")
    pg = os.environ.get("CBCTCAL_BENCH_POSTGRES")
    if pg:
        with open_history(pg, create=True) as db:
            t = time.perf_counter()
            add_records(db, "bench-pg", night_records(1000, seed=1, machine_tag=f"pg{time.time()}",
                                                           start="2023-01-01T02:00:00Z"))
            print(f"insert 1000 records, PostgreSQL ({db.name}): {time.perf_counter() - t:.2f} s")
    return t_one < INSERT_TARGET_S


def bench_trend(d: Path) -> bool:
    path = d / "five.sqlite"
    with open_history(path, create=True) as db:
        for m in range(5):
            add_records(db, f"linac{m}", night_records(1800, seed=10 + m, machine_tag=f"m{m}",
                                                       start="2021-01-01T02:00:00Z"))
    t = time.perf_counter()
    with sqlite3.connect(path) as c:
        rows = c.execute("SELECT q.quantity, q.value, r.taken_at FROM measurements q JOIN records r ON q.record_id = r.id "
                         "JOIN machines m ON r.machine_id = m.id WHERE m.name = 'linac2' ORDER BY r.taken_at").fetchall()
    t_raw = time.perf_counter() - t
    t = time.perf_counter()
    with open_history(path) as db:
        tr = trend(db, "linac2")
    t_trend = time.perf_counter() - t
    t = time.perf_counter()
    write_trend(tr, d / "trend.html", force=True)
    t_html = time.perf_counter() - t
    print(f"trend of one machine of 5 x 1800 nights (9000 records; {len(rows)} values read): {t_trend:.2f} s to the "
          f"verdict, + HTML page with {len(tr.charts)} charts {t_html:.2f} s: total {t_trend + t_html:.2f} s (target "
          f"< {TREND_TARGET_S:g} s); baseline raw sqlite3 read {t_raw:.3f} s; ratio (verdict) {t_trend / t_raw:.1f}x; "
          f"verdict {'in control' if tr.passed else 'OUT: ' + ', '.join(a['quantity'] for a in tr.alarms)}")
    with open_history(path) as db:
        tc = trend(db, "linac2", cusum=True)
    print(f"  the same history with the CUSUM too (k 0.5, h up to {tc.settings.h_cusum:.1f} sigma): verdict "
          f"{'in control' if tc.passed else 'OUT: ' + ', '.join(a['series'] for a in tc.alarms)}; in-control "
          "points flagged, of the 1780 after the baseline, per chart: "
          + ", ".join(f"{c.name} {int(c.out[20:].sum())}" for c in tc.charts if c.judged and c.out[20:].any()))
    return t_trend + t_html < TREND_TARGET_S


RULE_SETS = (("Shewhart + EWMA", False), ("Shewhart + EWMA + CUSUM", True))
ISSUE_SEEDS = 20
ISSUE_FALSE = 1
ISSUE_TARGET_LEVELS = (0.02, 0.03)


def _flags(recs, cusum: bool) -> np.ndarray:
    """The nights a nightly cron run would flag (any rule, any chart; the baseline's own nights not)."""
    t = trend_of("m", records_series(recs), cusum=cusum)
    flag = np.zeros(len(recs), bool)
    for c in t.charts:
        if c.judged:
            flag |= c.out
    flag[:DEFAULT_BASELINE] = False
    return flag


def bench_detection(seeds: int = 200) -> bool:
    ok = True
    issue = []
    cusum_note = ""
    print("| detector u sigma (mm) | rules | histories | flagged before night 40 | nights to the first flag: "
          "median / 95 % / max | never flagged |")
    print("|---|---|---|---|---|---|")
    for sd in (0.02, 0.03, 0.05):
        for label, cus in RULE_SETS:
            false, first = [], []
            for seed in range(seeds):
                recs = night_records(60, seed=seed, drift={"detector_u.mean": 0.02}, drift_from=40,
                                     noise_scale=sd / 0.03)
                flag = _flags(recs, cus)
                false.append(bool(flag[:40].any()))
                after = np.flatnonzero(flag[40:])
                first.append(after[0] + 1 if after.size else None)
            delays = [d for d in first if d is not None]
            never = len(first) - len(delays)
            nf = sum(false)
            q = np.percentile(delays, [50, 95, 100]) if delays else [np.nan] * 3
            print(f"| {sd:g} | {label} | {seeds} | {nf} ({100 * nf / seeds:.1f} %) | {q[0]:.0f} / {q[1]:.0f} / "
                  f"{q[2]:.0f} | {never} |")
            if sd == 0.03:
                met = bool(q[2] <= DELAY_TARGET and never == 0 and nf / seeds <= FALSE_TARGET)
                if not cus:
                    ok &= met
                else:
                    cusum_note = "met" if met else f"missed (max {q[2]:.0f} nights, {nf} flagged before night 40)"
            f20 = sum(false[:ISSUE_SEEDS])
            d20 = [d for d in first[:ISSUE_SEEDS] if d is not None]
            worst = max(d20) if len(d20) == ISSUE_SEEDS else None
            met = f20 <= ISSUE_FALSE and worst is not None and worst <= DELAY_TARGET
            issue.append((sd, label, f20, worst, ISSUE_SEEDS - len(d20), met))
            if sd in ISSUE_TARGET_LEVELS:
                ok &= met
    print(f"targets at 0.03 mm (200 histories, Shewhart + EWMA, the default): every drift flagged within "
          f"{DELAY_TARGET} nights, <= {100 * FALSE_TARGET:g} % of the histories flagged before it (baseline: the "
          f"first {DEFAULT_BASELINE} nights); with the CUSUM (not a target): {cusum_note}")
    print()
    print(f"The issue's measure (seeds 0-{ISSUE_SEEDS - 1}): flagged within {DELAY_TARGET} nights, false flags "
          f"<= {ISSUE_FALSE} in {ISSUE_SEEDS} histories")
    print("| detector u sigma (mm) | rules | histories flagged before night 40 | latest first flag (nights) | "
          "never flagged | met | target? |")
    print("|---|---|---|---|---|---|---|")
    for sd, label, f20, worst, never, met in issue:
        print(f"| {sd:g} | {label} | {f20} / {ISSUE_SEEDS} | {worst if worst is not None else '-'} | {never} | "
              f"{'yes' if met else 'NO'} | {'target' if sd in ISSUE_TARGET_LEVELS else 'reported'} |")
    print(f"targets: the issue's measure at {', '.join(f'{x:g}' for x in ISSUE_TARGET_LEVELS)} mm, each rule set")
    return ok


def main() -> int:
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        ok = [bench_insert(d), bench_trend(d), bench_detection()]
    print(f"load average after: {os.getloadavg()[0]:.1f}")
    return 0 if all(ok) else 1


if __name__ == "__main__":
    sys.exit(main())

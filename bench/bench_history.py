"""The history database and `cbctcal trend` (issue 23; docs/HISTORY.md).

1. Insert: 1000 nightly flexmap records (30 quantities each) into a new SQLite history in one
   transaction (target < 2 s), and one transaction per record (as 1000 cron runs would); baseline:
   the same rows written by Python's sqlite3 ``executemany`` into two bare tables, same run.
2. Trend: a history of 5 machines x 5 years of nights (9000 records); the trend of one machine
   (read, charts, verdict) and its HTML page (target: both < 3 s); baseline: reading the same rows
   with sqlite3 alone.
3. Detection: 60 simulated nights, detector u drifting 0.02 mm a night from night 40; over 200
   histories per noise level (detector u sigma 0.02, 0.03, 0.05 mm): the nights to the first flag
   and the histories flagged before night 40 (targets at 0.03 mm: within 12 nights, <= 5 %).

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

from cbctcal.history import add_records, open_history, trend, write_trend
from cbctcal.history.control import DEFAULT_BASELINE, trend_of
from cbctcal.history.synthetic import night_records, records_series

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
    return t_trend + t_html < TREND_TARGET_S


def bench_detection(seeds: int = 200) -> bool:
    ok = True
    print("| detector u sigma (mm) | histories | flagged before night 40 | nights to the first flag: median / 95 % / max | never flagged |")
    print("|---|---|---|---|---|")
    for sd in (0.02, 0.03, 0.05):
        false, delays, never = 0, [], 0
        for seed in range(seeds):
            recs = night_records(60, seed=seed, drift={"detector_u.mean": 0.02}, drift_from=40, noise_scale=sd / 0.03)
            t = trend_of("m", records_series(recs))
            flag = np.zeros(60, bool)
            for c in t.charts:
                if c.judged:
                    flag |= c.out_shewhart | c.out_ewma
            flag[:DEFAULT_BASELINE] = False
            false += bool(flag[:40].any())
            after = np.flatnonzero(flag[40:])
            if after.size:
                delays.append(after[0] + 1)
            else:
                never += 1
        q = np.percentile(delays, [50, 95, 100]) if delays else [np.nan] * 3
        print(f"| {sd:g} | {seeds} | {false} ({100 * false / seeds:.1f} %) | {q[0]:.0f} / {q[1]:.0f} / {q[2]:.0f} | {never} |")
        if sd == 0.03:
            ok = q[2] <= DELAY_TARGET and never == 0 and false / seeds <= FALSE_TARGET
    print(f"targets at 0.03 mm: every drift flagged within {DELAY_TARGET} nights, <= {100 * FALSE_TARGET:g} % of the "
          f"histories flagged before it (baseline: the first {DEFAULT_BASELINE} nights)")
    return ok


def main() -> int:
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        ok = [bench_insert(d), bench_trend(d), bench_detection()]
    print(f"load average after: {os.getloadavg()[0]:.1f}")
    return 0 if all(ok) else 1


if __name__ == "__main__":
    sys.exit(main())

"""Issue 23 items 2 and 3: the history database (SQLite, and PostgreSQL against a real server the
suite starts) and `cbctcal trend`'s control charts (docs/HISTORY.md)."""

from __future__ import annotations

import glob
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from cbctcal.cli import main
from cbctcal.history import (HistoryError, SCHEMA_VERSION, add_records, harmonic_fit, list_records, open_history,
                             record_from_file, show_record, trend)
from cbctcal.history.control import DEFAULT_BASELINE, trend_of
from cbctcal.history.synthetic import night_records, records_series

ROOT = Path(__file__).resolve().parent.parent
PY = sys.executable
TINY = ["--views", "12", "--cols", "128", "--rows", "128", "--pitch", "1.6", "--seed", "1", "--quiet"]


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=True)


def one_error_line(r) -> str:
    lines = [x for x in r.stderr.splitlines() if x.strip()]
    assert r.exit_code == 2, (r.exit_code, r.output)
    assert len(lines) == 1 and lines[0].startswith("cbctcal: error: "), r.stderr
    return lines[0]


# --------------------------------------------------------------------------------------------
# Files: a tiny calibrated scan, a flexmap of another geometry, a compare JSON, a volume
# --------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def files(tmp_path_factory):
    import h5py

    d = tmp_path_factory.mktemp("history_files")
    f = {k: d / n for k, n in [("scan", "scan.h5"), ("bbs", "bbs.h5"), ("flexmap", "flexmap.h5"),
                                ("volume", "vol.h5")]}
    for step in (["simulate", *TINY, "--kind", "line-integral", "-o", f["scan"]],
                 ["detect", f["scan"], "-o", f["bbs"], "--quiet"],
                 ["calibrate", f["bbs"], "-o", f["flexmap"], "--quiet"],
                 ["reconstruct", f["scan"], "--size", "64", "64", "64", "--voxel", "2", "-o", f["volume"], "--quiet"]):
        r = run(*step)
        assert r.exit_code in (0, 1), (step, r.output)
    f["other"] = d / "other_geometry.h5"  # the same flexmap, as if calibrated on a machine of SID 1100
    shutil.copy(f["flexmap"], f["other"])
    with h5py.File(f["other"], "r+") as h:
        h["nominal/sid"][...] = 1100.0
    r = run("compare", f["flexmap"], f["flexmap"], "--json")
    assert r.exit_code in (0, 1), r.output
    f["compare"] = d / "compare.json"
    f["compare"].write_text(r.stdout)
    f["qa"] = d / "qa.json"
    shutil.copy(ROOT / "tests" / "pinned" / "demo_qa_file.json", f["qa"])
    return f


# --------------------------------------------------------------------------------------------
# Back ends: SQLite always; PostgreSQL when its binaries are installed
# --------------------------------------------------------------------------------------------

def _pg_bin() -> str | None:
    for d in sorted(glob.glob("/usr/lib/postgresql/*/bin"), reverse=True):
        if os.path.exists(os.path.join(d, "postgres")) and os.path.exists(os.path.join(d, "initdb")):
            return d
    exe = shutil.which("postgres")
    return os.path.dirname(exe) if exe and shutil.which("initdb") else None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="session")
def pg_server():
    """A PostgreSQL server of the suite's own: initdb into a temporary folder, started with pg_ctl on
    a free loopback port (as the postgres or nobody user when run as root), stopped at the end."""
    bindir = _pg_bin()
    if bindir is None:
        pytest.skip("PostgreSQL is not installed (no postgres/initdb; Debian: apt-get install postgresql)")
    try:
        import psycopg  # noqa: F401
    except ImportError:
        pytest.skip("the PostgreSQL driver is not installed (pip install 'cbctcal[postgres]')")
    base = tempfile.mkdtemp(prefix="cbctcal-pg-")
    data = os.path.join(base, "data")
    prefix: list[str] = []
    if os.geteuid() == 0:
        import pwd

        user = next((u for u in ("postgres", "nobody") if _has_user(u)), None)
        if user is None or shutil.which("runuser") is None:
            pytest.skip("running as root, and no postgres or nobody user with runuser to start PostgreSQL")
        pw = pwd.getpwnam(user)
        os.chown(base, pw.pw_uid, pw.pw_gid)
        os.chmod(base, 0o700)
        prefix = ["runuser", "-u", user, "--"]
    port = _free_port()
    env = {**os.environ, "LC_ALL": "C"}
    subprocess.run([*prefix, f"{bindir}/initdb", "-D", data, "-U", "postgres", "--auth=trust", "-E", "UTF8",
                    "--no-sync"], check=True, capture_output=True, env=env)
    log = os.path.join(base, "log")
    opts = f"-c listen_addresses=127.0.0.1 -p {port} -k {base} -c fsync=off"
    subprocess.run([*prefix, f"{bindir}/pg_ctl", "-D", data, "-o", opts, "-l", log, "-w", "-t", "60", "start"],
                   check=True, capture_output=True, env=env)
    try:
        yield f"postgresql://postgres@127.0.0.1:{port}"
    finally:
        subprocess.run([*prefix, f"{bindir}/pg_ctl", "-D", data, "-m", "immediate", "-w", "stop"],
                       capture_output=True, env=env)
        shutil.rmtree(base, ignore_errors=True)


def _has_user(name: str) -> bool:
    import pwd

    try:
        pwd.getpwnam(name)
        return True
    except KeyError:
        return False


def _new_pg_db(server: str) -> str:
    import sqlalchemy as sa

    name = "h_" + uuid.uuid4().hex[:12]
    eng = sa.create_engine(server.replace("postgresql://", "postgresql+psycopg://") + "/postgres",
                           isolation_level="AUTOCOMMIT")
    with eng.connect() as c:
        c.exec_driver_sql(f"CREATE DATABASE {name}")
    eng.dispose()
    return f"{server}/{name}"


@pytest.fixture(params=["sqlite", "postgresql"])
def db_spec(request, tmp_path):
    """A new, empty history of each back end (a path for SQLite, a URL for PostgreSQL)."""
    if request.param == "sqlite":
        return str(tmp_path / "history.sqlite")
    return _new_pg_db(request.getfixturevalue("pg_server"))


def _counts(spec: str) -> tuple[int, int, bool]:
    """Records, measurement rows, and whether every record has all its measurements."""
    import sqlalchemy as sa

    with open_history(spec) as db:
        rt, qt = db.tables["records"], db.tables["measurements"]
        with db.engine.connect() as c:
            n_r = c.execute(sa.select(sa.func.count()).select_from(rt)).scalar()
            n_m = c.execute(sa.select(sa.func.count()).select_from(qt)).scalar()
            per = dict(c.execute(sa.select(qt.c.record_id, sa.func.count()).group_by(qt.c.record_id)).all())
            ok = all(per.get(r.id, 0) == r.n_measurements for r in c.execute(sa.select(rt.c.id, rt.c.n_measurements)))
    return n_r, n_m, ok


# --------------------------------------------------------------------------------------------
# Records
# --------------------------------------------------------------------------------------------

def test_harmonic_fit_recovers_mean_harmonics_and_errors():
    rng = np.random.default_rng(0)
    g = np.radians(np.arange(0, 360, 2.0))
    sd = np.full(g.size, 0.05)
    est = []
    for _ in range(300):
        y = 0.4 + 0.1 * np.cos(g) - 0.2 * np.sin(g) + rng.normal(0, 0.05, g.size)
        est.append(harmonic_fit(g, y, sd))
    for k, truth in (("mean", 0.4), ("cos1", 0.1), ("sin1", -0.2)):
        v = np.array([e[k] for e in est])
        err = est[0][f"{k}_err"]
        assert abs(v.mean() - truth) < 3 * err / np.sqrt(len(v))
        assert 0.85 < v.std() / err < 1.15  # the formal error is the scatter of the estimates
    short = harmonic_fit(np.radians([0, 10, 20]), [1.0, 1.1, 0.9], [0.1] * 3)
    assert np.isfinite(short["mean"]) and np.isnan(short["cos1"])  # too short an arc for a harmonic


def test_flexmap_record_summarises_the_orbit(files):
    r = record_from_file(files["flexmap"])
    assert r.kind == "flexmap" and len(r.sha256) == 64 and r.fingerprint.startswith("panel 128x128 px at 1.6x1.6 mm")
    q = {m.quantity: m for m in r.measurements}
    for fam in ("sid", "sdd", "gantry", "detector_u", "detector_v", "source_u", "source_v", "out_of_plane", "in_plane"):
        for h in ("mean", "cos1", "sin1"):
            m = q[f"{fam}.{h}"]
            assert m.value is not None and m.error is not None and m.error > 0, (fam, h)
    assert abs(q["sid.mean"].value - 1000) < 20 and q["sid.mean"].units == "mm" and q["in_plane.mean"].units == "deg"
    assert {"isocentre_x", "isocentre_y", "isocentre_z"} <= set(q)
    c = record_from_file(files["compare"])
    assert c.kind == "compare" and c.verdict and any(m.quantity == "compare.detector_u" for m in c.measurements)
    qa = record_from_file(files["qa"])
    assert qa.kind == "qa" and any(m.quantity == "qa.wire_fwhm_mm" and m.tolerance == 1.0 for m in qa.measurements)


# --------------------------------------------------------------------------------------------
# The database, both back ends
# --------------------------------------------------------------------------------------------

def test_add_is_idempotent_and_reads_back(db_spec, files):
    with open_history(db_spec, create=True) as db:
        assert db.schema_version == SCHEMA_VERSION
        recs = [record_from_file(files[k]) for k in ("flexmap", "qa", "compare")]
        res = add_records(db, "linac1", recs)
        assert len(res.added) == 3 and not res.skipped
        again = add_records(db, "linac1", [record_from_file(files["flexmap"])])
        assert not again.added and len(again.skipped) == 1
        rows = list_records(db, "linac1")
        assert [r["kind"] for r in rows].count("flexmap") == 1 and len(rows) == 3
        s = show_record(db, "latest", "linac1")
        assert s["measurements"] and s["machine"] == "linac1"
        fm = show_record(db, rows[[r["kind"] for r in rows].index("flexmap")]["sha256"][:10])
        assert any(m["quantity"] == "detector_u.mean" and m["error"] > 0 for m in fm["measurements"])
        with pytest.raises(HistoryError, match="no machine 'linac9'"):
            list_records(db, "linac9")
        # the same file named as another machine's
        with pytest.raises(HistoryError, match="already in the history as a record of machine 'linac1'"):
            add_records(db, "linac2", [record_from_file(files["flexmap"])])
        # another machine's scan (other nominal geometry) named as linac1's
        with pytest.raises(HistoryError, match="is not a scan of machine 'linac1'"):
            add_records(db, "linac1", [record_from_file(files["other"])])
        # from the future
        future = night_records(1, seed=5, start="2999-01-01T00:00:00Z", machine_tag="future")
        with pytest.raises(HistoryError, match="in the future"):
            add_records(db, "linac1", future)
        assert len(list_records(db, "linac1")) == 3  # nothing refused was written


def test_cli_history_add_list_show(tmp_path, files):
    db = tmp_path / "h.sqlite"
    r = run("history", "add", files["flexmap"], files["qa"], "--db", db, "--machine", "linac1")
    assert r.exit_code == 0 and r.stdout.count("added ") == 2, r.output
    r = run("history", "add", files["flexmap"], "--db", db, "--machine", "linac1", "--json")
    assert r.exit_code == 0 and json.loads(r.stdout)["skipped"] and not json.loads(r.stdout)["added"]
    r = run("history", "list", "--db", db, "--machine", "linac1", "--json")
    assert r.exit_code == 0 and len(json.loads(r.stdout)["records"]) == 2
    r = run("history", "list", "--db", db)
    assert r.exit_code == 0 and "linac1" in r.stdout
    r = run("history", "show", "latest", "--db", db, "--machine", "linac1", "--json")
    assert r.exit_code == 0 and json.loads(r.stdout)["measurements"]
    r = run("history", "add", files["other"], "--db", db, "--machine", "linac1")
    assert "is not a scan of machine 'linac1'" in one_error_line(r)
    r = run("history", "add", files["flexmap"], "--db", db, "--machine", "linac1", "--when", "2999-01-01")
    assert "in the future" in one_error_line(r)


def test_cron_options_add_each_commands_output(tmp_path, files):
    db = tmp_path / "cron.sqlite"
    out = tmp_path / "fm.h5"
    r = run("calibrate", files["bbs"], "-o", out, "-q", "--history", db, "--machine", "linac1")
    assert r.exit_code in (0, 1), r.output
    r = run("compare", files["flexmap"], out, "-q", "--history", db, "--machine", "linac1")
    assert r.exit_code in (0, 1), r.output
    r = run("qa", files["volume"], "-q", "--history", db, "--machine", "linac1")
    assert r.exit_code in (0, 1), r.output
    kinds = sorted(x["kind"] for x in json.loads(run("history", "list", "--db", db, "--machine", "linac1",
                                                     "--json").stdout)["records"])
    assert kinds == ["compare", "flexmap", "qa"]
    r = run("compare", files["flexmap"], out, "--history", db, "--machine", "linac1")
    assert "already in" in r.stderr  # the same comparison again: nothing added
    r = run("calibrate", files["bbs"], "-o", tmp_path / "x.h5", "-q", "--history", db)
    assert r.exit_code == 2 and "--history and --machine go together" in r.stderr


# --------------------------------------------------------------------------------------------
# Bad input: one line, exit 2
# --------------------------------------------------------------------------------------------

def test_bad_input_is_one_line_exit_2(tmp_path, files):
    import sqlite3

    junk = tmp_path / "junk.sqlite"
    junk.write_bytes(os.urandom(4096))
    assert "not a cbctcal history" in one_error_line(run("history", "list", "--db", junk))
    assert "not a cbctcal history" in one_error_line(run("history", "add", files["flexmap"], "--db", junk,
                                                         "--machine", "m"))
    other = tmp_path / "other.sqlite"
    with sqlite3.connect(other) as c:
        c.execute("CREATE TABLE patients (id INTEGER)")
    assert "not a cbctcal history" in one_error_line(run("trend", "--db", other, "--machine", "m"))
    newer = tmp_path / "newer.sqlite"
    open_history(newer, create=True).close()
    with sqlite3.connect(newer) as c:
        c.execute("INSERT INTO schema_version VALUES (99, 'cbctcal-history', '2030-01-01T00:00:00Z', '9.0')")
    assert "newer than this cbctcal" in one_error_line(run("history", "list", "--db", newer))
    url = f"postgresql://nobody@127.0.0.1:{_free_port()}/nothing"  # a loopback port nobody listens on
    assert "cannot reach the history" in one_error_line(run("history", "list", "--db", url))
    db = tmp_path / "h.sqlite"
    assert "cbctcal-bbs file" in one_error_line(run("history", "add", files["bbs"], "--db", db, "--machine", "m"))
    txt = tmp_path / "notes.txt"
    txt.write_text("hello\n")
    one_error_line(run("history", "add", txt, "--db", db, "--machine", "m"))
    assert "no such history" in one_error_line(run("trend", "--db", tmp_path / "none.sqlite", "--machine", "m"))
    assert "ISO 8601" in one_error_line(run("history", "add", files["flexmap"], "--db", db, "--machine", "m",
                                            "--when", "yesterday"))


# --------------------------------------------------------------------------------------------
# Concurrency and crashes (both back ends)
# --------------------------------------------------------------------------------------------

_WRITER = """
import sys
from cbctcal.history import open_history, add_records
from cbctcal.history.synthetic import night_records
spec, tag, n, batch = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
recs = night_records(n, seed=sum(map(ord, tag)), machine_tag=tag, start="1980-01-01T02:00:00Z")
with open_history(spec, create=True) as db:
    print("open", flush=True)
    for i in range(0, n, batch):
        add_records(db, tag, recs[i:i + batch])
"""


def test_two_writers_lose_nothing(db_spec):
    open_history(db_spec, create=True).close()
    procs = [subprocess.Popen([PY, "-c", _WRITER, db_spec, tag, "150", "1"], stdout=subprocess.DEVNULL,
                              stderr=subprocess.PIPE, text=True) for tag in ("cron_a", "cron_b")]
    for p in procs:
        _, err = p.communicate(timeout=300)
        assert p.returncode == 0, err
    n_r, n_m, ok = _counts(db_spec)
    assert n_r == 300 and ok and n_m == 300 * 30


def test_writer_killed_mid_insert_leaves_it_consistent(db_spec):
    with open_history(db_spec, create=True) as db:
        add_records(db, "m", night_records(5, seed=1, machine_tag="before"))
    p = subprocess.Popen([PY, "-c", _WRITER, db_spec, "killed", "10000", "10000"], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "open"
    time.sleep(0.5)  # inside its one transaction of 10000 records (several seconds)
    p.send_signal(signal.SIGKILL)
    p.wait(timeout=60)
    assert p.returncode == -signal.SIGKILL, p.stderr.read()  # killed, not finished nor failed
    n_r, n_m, ok = _counts(db_spec)
    assert ok and n_r == 5 and n_m == 5 * 30  # none of the killed transaction
    with open_history(db_spec, create=True) as db:  # and it takes writes again
        assert add_records(db, "m", night_records(2, seed=2, machine_tag="after")).added


# --------------------------------------------------------------------------------------------
# Trend
# --------------------------------------------------------------------------------------------

def _first_flags(recs, baseline=DEFAULT_BASELINE):
    """Night of each flag a nightly cron run would raise (each night judged on the records so far)."""
    t = trend_of("m", records_series(recs), baseline=baseline)
    flag = np.zeros(len(recs), bool)
    for c in t.charts:
        if c.judged:
            flag |= c.out_shewhart | c.out_ewma
    flag[:baseline] = False
    return np.flatnonzero(flag)


def test_trend_finds_a_slow_drift_in_time_and_no_false_alarm():
    """60 nights, detector u sd 0.03 mm (and every other quantity's own noise); 0.02 mm a night from
    night 40: flagged within 12 nights, never before night 40 in more than 1 of 20 histories."""
    false, delays = 0, []
    for seed in range(20):
        recs = night_records(60, seed=seed, drift={"detector_u.mean": 0.02}, drift_from=40)
        flags = _first_flags(recs)
        false += bool(np.any(flags < 40))
        after = flags[flags >= 40]
        assert after.size, f"seed {seed}: the drift was never flagged"
        delays.append(int(after[0]) - 40 + 1)
    assert max(delays) <= 12, delays
    assert false <= 1, false


def test_trend_cli_exit_status_html_and_json(tmp_path):
    db = tmp_path / "t.sqlite"
    recs = night_records(60, seed=3, drift={"detector_u.mean": 0.02}, drift_from=40)
    first = int(_first_flags(recs)[0])
    assert first >= 40
    with open_history(db, create=True) as h:
        add_records(h, "linac1", recs[:first])  # up to the night before the flag
    html = tmp_path / "trend.html"
    r = run("trend", "--db", db, "--machine", "linac1", "-o", html)
    assert r.exit_code == 0 and "in control" in r.stdout, r.output
    with open_history(db, create=True) as h:
        add_records(h, "linac1", [recs[first]])
    r = run("trend", "--db", db, "--machine", "linac1", "-o", html, "--force")
    assert r.exit_code == 1, r.output
    assert "detector_u.mean out of control since" in r.stdout and recs[first].taken_at[:10] in r.stdout
    d = json.loads(run("trend", "--db", db, "--machine", "linac1", "--json").stdout)
    assert not d["passed"] and d["alarms"][0]["quantity"] == "detector_u.mean"
    assert d["alarms"][0]["latest"] == recs[first].taken_at
    text = html.read_text()
    assert text.startswith("<!DOCTYPE html>") and text.count("data:image/png;base64,") >= 10
    assert "detector_u.mean" in text and "Out of control" in text and "src='http" not in text
    r = run("trend", "--db", db, "--machine", "linac1", "--baseline-from", recs[0].taken_at[:10],
            "--baseline-to", recs[24].taken_at[:10], "-q")
    assert r.exit_code == 1
    r = run("trend", "--db", db, "--machine", "linac1", "--since", recs[45].taken_at[:10], "-q")
    assert r.exit_code == 0  # a baseline of the drifted nights alone: the drift is its normal
    if shutil.which("chromium"):
        shot = tmp_path / "trend.png"
        subprocess.run(["chromium", "--headless", "--no-sandbox", "--disable-gpu", f"--screenshot={shot}",
                        "--window-size=1200,2000", html.as_uri()], capture_output=True, timeout=120)
        assert shot.is_file() and shot.stat().st_size > 10000


def test_trend_on_a_postgres_history(pg_server):
    spec = _new_pg_db(pg_server)
    with open_history(spec, create=True) as db:
        add_records(db, "linac1", night_records(30, seed=4))
        t = trend(db, "linac1")
    assert t.passed and sum(c.judged for c in t.charts) == 30


# --------------------------------------------------------------------------------------------
# Schema versions, times, the default path
# --------------------------------------------------------------------------------------------

def test_an_older_schema_is_migrated_by_a_writer_only(tmp_path):
    import sqlite3

    from cbctcal.history import MIGRATIONS

    p = tmp_path / "v0.sqlite"
    with sqlite3.connect(p) as c:  # a history left at version 0: the version table and nothing else
        c.execute("CREATE TABLE schema_version (version INTEGER PRIMARY KEY, application VARCHAR(64) NOT NULL, "
                  "applied VARCHAR(32) NOT NULL, cbctcal_version VARCHAR(32) NOT NULL)")
    with pytest.raises(HistoryError, match="history add` migrates it"):
        open_history(p)
    with open_history(p, create=True) as db:
        assert db.schema_version == SCHEMA_VERSION == len(MIGRATIONS) and db.migrated_from == 0
    with sqlite3.connect(p) as c:
        assert [r[0] for r in c.execute("SELECT version FROM schema_version")] == list(range(1, SCHEMA_VERSION + 1))
        assert {"machines", "records", "measurements"} <= {r[0] for r in c.execute(
            "SELECT name FROM sqlite_master WHERE type = 'table'")}
    with open_history(p) as db:  # a reader now opens it as it is
        assert db.migrated_from is None


def test_times_and_the_default_history(monkeypatch, tmp_path):
    from cbctcal.history import default_history, format_time, parse_time

    assert format_time(parse_time("2026-01-31T02:00:00+01:00")) == "2026-01-31T01:00:00Z"
    assert format_time(parse_time("2026-01-31T02:00:00Z")) == "2026-01-31T02:00:00Z"
    with pytest.raises(HistoryError, match="ISO 8601"):
        parse_time("31/01/2026")
    monkeypatch.setenv("CBCTCAL_HISTORY", str(tmp_path / "env.sqlite"))
    assert default_history() == str(tmp_path / "env.sqlite")
    monkeypatch.delenv("CBCTCAL_HISTORY")
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "xdg"))
    assert default_history() == str(tmp_path / "xdg" / "cbctcal" / "history.sqlite")
    monkeypatch.delenv("XDG_DATA_HOME")
    assert default_history().endswith(os.path.join(".local", "share", "cbctcal", "history.sqlite"))

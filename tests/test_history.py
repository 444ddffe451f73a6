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
from cbctcal.history import (HistoryError, SCHEMA_VERSION, add_records, harmonic_fit, list_records, machines,
                             open_history, record_from_file, show_record, trend)
from cbctcal.history.control import DEFAULT_BASELINE, trend_of
from tests.synthetic_history import night_records, records_series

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


def test_flexmap_record_takes_the_phantoms_placement_out(tmp_path):
    """One machine scanned twice with the phantom placed 2 mm and 0.5 deg apart: in the phantom's
    frame every offset and the isocentre move with the placement; the record keeps the machine's
    geometry (the source orbit's frame) and reads the same twice, while a panel shifted 0.3 mm
    along the axis reads as that."""
    from cbctcal.geometry import PARAM_NAMES, Detector, Orbit, circular_orbit, transform_orbit
    from cbctcal.flex import FlexModel, perturb_orbit
    from cbctcal.rotations import rotation_from_vector
    from .interop_util import write_test_flexmap

    nom = circular_orbit(90, Detector(256, 256, 1.6, 1.6))
    orbit = perturb_orbit(nom, FlexModel.preset("linac"), seed=0)
    placed = transform_orbit(orbit, rotation_from_vector(np.radians([0.5, -0.3, 0.4])), np.array([2.0, -1.5, 1.0]))
    slipped = orbit.params.copy()
    slipped[:, PARAM_NAMES.index("proj_offset_y")] += 0.3
    values = {}
    for name, o in (("a", orbit), ("b", placed), ("slip", transform_orbit(Orbit(slipped, nom.detector),
                                                                        np.eye(3), np.array([0.0, 1.0, 0.0])))):
        write_test_flexmap(tmp_path / f"{name}.h5", o, nom)
        r = record_from_file(tmp_path / f"{name}.h5")
        assert r.details["frame"] == "the source orbit's"
        values[name] = {m.quantity: m.value for m in r.measurements}
    for q in ("detector_u.mean", "detector_v.mean", "source_u.mean", "source_v.mean", "in_plane.mean",
              "out_of_plane.mean", "detector_u.cos1", "detector_v.sin1", "gantry.mean", "isocentre_x", "isocentre_z"):
        assert values["b"][q] == pytest.approx(values["a"][q], abs=2e-3), q
    assert values["slip"]["detector_v.mean"] - values["a"]["detector_v.mean"] == pytest.approx(0.3, abs=0.01)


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
        assert [r.kind for r in rows].count("flexmap") == 1 and len(rows) == 3
        assert list(rows[0].to_dict()) == ["id", "machine", "kind", "taken_at", "added_at", "verdict", "passed",
                                           "method", "measurements", "path", "sha256"]
        s = show_record(db, "latest", "linac1")
        assert s.measurements and s.machine == "linac1"
        assert list(s.to_dict()) == ["id", "machine", "kind", "taken_at", "added_at", "verdict", "passed", "method",
                                     "measurements", "path", "sha256", "fingerprint", "command", "cbctcal_version",
                                     "details"]
        assert list(s.to_dict()["measurements"][0]) == ["quantity", "value", "error", "units", "tolerance", "passed"]
        ms = machines(db)
        assert [m.name for m in ms] == ["linac1"] and ms[0].records == 3 and ms[0].last == rows[-1].taken_at
        assert list(ms[0].to_dict()) == ["name", "fingerprint", "records", "first", "last"]
        fm = show_record(db, rows[[r.kind for r in rows].index("flexmap")].sha256[:10])
        assert any(m.quantity == "detector_u.mean" and m.error > 0 for m in fm.measurements)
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
from tests.synthetic_history import night_records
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


# --------------------------------------------------------------------------------------------
# CUSUM, and one series per calibration method
# --------------------------------------------------------------------------------------------

def _series(values, start="2026-01-01T02:00:00Z", quantity="q", method=None):
    from cbctcal.history.db import format_time, parse_time
    from cbctcal.history.store import Series

    t0 = parse_time(start)
    import datetime as dt

    return Series(quantity, method, "mm", [format_time(t0 + dt.timedelta(days=i)) for i in range(len(values))],
                  list(map(float, values)), [None] * len(values), list(range(len(values))))


def test_cusum_catches_a_slow_drift_that_shewhart_misses():
    """One quantity, sigma 1, a 100-record baseline, then 80 records drifting 0.02 sigma a record (1.6
    sigma at the end): the individuals chart, at its limit for this budget (about 3.9 sigma), never
    sees it; the CUSUM (h about 7.5) does, and dates the shift to around its start."""
    from cbctcal.history.control import chart, cusum_interval, judge, limit_multipliers

    rng = np.random.default_rng(11)
    n0, n1 = 100, 80
    x = np.concatenate([rng.normal(0, 1, n0), 0.02 * np.arange(1, n1 + 1) + rng.normal(0, 1, n1)])
    c = chart("q", _series(x), baseline=n0)
    k, L = limit_multipliers(n0, 1, 0.001, 3)
    h = cusum_interval(n0, 1, 0.001, 3)
    assert 3.5 < k < 4.5 and 6 < h < 10, (k, h)
    judge(c, k, L, h)
    assert not c.out_shewhart.any()
    assert c.out_cusum[n0:].any() and not c.out_cusum[:n0].any()
    assert c.alarm is not None and "cusum" in c.alarm["rules_broken"] and "shewhart" not in c.alarm["rules_broken"]
    since = c.taken_at.index(c.alarm["cusum_since"])
    assert n0 - 5 <= since <= n0 + 40, since  # the CUSUM left zero near where the drift began (mean 0.5 at +25)
    assert c.alarm["since"] <= c.alarm["out_since"]
    d = c.to_dict()
    assert d["h"] == h and d["points"][-1]["cusum_out"] and d["points"][-1]["cusum_pos"] > h


def test_cusum_in_control_false_alarm_rate_is_its_design_value():
    """Known centre and sigma, h for a two-sided in-control ARL of 200 (Siegmund): the run lengths of
    3000 in-control series give 1 / 200 a record within 8 % (the estimate's own standard error is about
    2 %, Siegmund's approximation about 1 %; a one-sided h, or no overshoot correction, is off by a
    factor of 2 or more)."""
    from cbctcal.history.control import cusum, cusum_arl, cusum_false_alarm, cusum_interval

    p = 1 / 200
    h = cusum_interval(None, 1, p, 1)
    assert abs(cusum_arl(h) - 200) < 0.5 and abs(cusum_false_alarm(h, None) - p) < 1e-6
    assert abs(cusum_arl(4.0) - 168) < 3 and abs(cusum_arl(5.0) - 465) < 6  # the tables (Montgomery 9.1)
    rng = np.random.default_rng(2026)
    m, t = 3000, 3000
    u = rng.normal(0, 1, (t, m))
    cp, cm = np.zeros(m), np.zeros(m)
    rl = np.full(m, t)
    alive = np.ones(m, bool)
    for i in range(t):
        cp = np.maximum(0, cp + u[i] - 0.5)
        cm = np.maximum(0, cm - u[i] - 0.5)
        hit = alive & ((cp > h) | (cm > h))
        rl[hit] = i + 1
        alive &= ~hit
    signals = int((~alive).sum())
    rate = signals / rl.sum()  # signals per record of exposure (censored run lengths)
    assert abs(rate / p - 1) < 0.08, (rate, p, signals)
    for j in range(5):  # the chart's CUSUM is the same recursion
        a, b = cusum(u[:, j], 0.0, 1.0)
        first = np.flatnonzero((a > h) | (b > h))
        assert (first[0] + 1 if first.size else t) == rl[j]
    # a sigma estimated from 20 records needs a wider h for the same rate; a long baseline nearly none
    assert cusum_interval(20, 1, p, 1) > 1.3 * h and cusum_interval(10 ** 5, 1, p, 1) < 1.01 * h


def test_refine_and_smooth_series_are_kept_apart(tmp_path):
    """A machine calibrated with refine (detector u sd 0.03 mm) at 02:00 and smooth (3 times the noise)
    at 03:00 each night, and a qa record a night: separate charts per method, each with its own limits
    from its own baseline; qa unaffected; --quantity picks a quantity's series or one of them."""
    from cbctcal.history import Measurement, Record, alarm_line

    ref = night_records(30, seed=7, machine_tag="mix")
    smo = night_records(30, seed=8, machine_tag="mix", start="2026-01-01T03:00:00Z", method="smooth", noise_scale=3)
    qa = [Record("qa", f"{i:064x}", None, r.taken_at.replace("T02", "T04"), verdict="pass", passed=True,
                 measurements=[Measurement("qa.wire_fwhm_mm", 0.6 + 0.01 * np.sin(i), "mm")])
          for i, r in enumerate(ref)]
    db = tmp_path / "mix.sqlite"
    with open_history(db, create=True) as h:
        add_records(h, "linac1", ref + smo + qa)
        assert {r.method for r in list_records(h, "linac1") if r.kind == "flexmap"} == {"refine", "smooth"}
        t = trend(h, "linac1")
        one = trend(h, "linac1", quantities=["detector_u.mean@smooth"], cusum=True)
        both = trend(h, "linac1", quantities=["detector_u.mean"])
    by = {c.name: c for c in t.charts}
    assert len(t.charts) == 2 * 30 + 1 and t.passed
    r, s = by["detector_u.mean@refine"], by["detector_u.mean@smooth"]
    assert r.method == "refine" and s.method == "smooth" and r.quantity == s.quantity == "detector_u.mean"
    assert len(r.value) == len(s.value) == 30 and set(r.record).isdisjoint(s.record)
    assert 0.015 < r.sigma < 0.05 and 0.05 < s.sigma < 0.15 and s.sigma > 1.8 * r.sigma
    assert s.k * s.sigma > 1.8 * r.k * r.sigma  # its own limits
    assert by["qa.wire_fwhm_mm"].method is None and len(by["qa.wire_fwhm_mm"].value) == 30
    assert any("2 calibration methods" in n for n in t.notes)
    assert [c.name for c in one.charts] == ["detector_u.mean@smooth"] and one.charts[0].h is not None
    assert sorted(c.name for c in both.charts) == ["detector_u.mean@refine", "detector_u.mean@smooth"]
    # a refine night 6 smooth sigmas off is out of the refine series' control, the smooth series untouched
    from tests.synthetic_history import records_series

    bad = night_records(1, seed=9, machine_tag="mix", start="2026-01-31T02:00:00Z")[0]
    for m in bad.measurements:
        if m.quantity == "detector_u.mean":
            m.value = r.centre + 6 * s.sigma
    data = records_series(ref + smo + [bad])
    t2 = trend_of("m", data)
    assert [a["series"] for a in t2.alarms] == ["detector_u.mean@refine"] and t2.alarms[0]["method"] == "refine"
    assert "refine flexmaps" in alarm_line(t2.alarms[0])
    res = run("trend", "--db", db, "--machine", "linac1", "--cusum", "--json")
    assert res.exit_code == 0, res.output
    d = json.loads(res.stdout)
    assert d["settings"]["cusum"] and d["settings"]["h_cusum"] > 0 and d["settings"]["methods"] == ["refine", "smooth"]
    c = next(x for x in d["charts"] if x["series"] == "detector_u.mean@smooth")
    assert c["method"] == "smooth" and "cusum_pos" in c["points"][0] and "ewma" in c["points"][0]

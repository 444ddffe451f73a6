"""The history database: one schema (SQLAlchemy Core) for SQLite and PostgreSQL, versioned, with
ordered migrations (docs/HISTORY.md).

A history is named by a path (an SQLite file, created on the first ``add``) or a URL
(``postgresql://user@host/db``, ``sqlite:///path``). :func:`open_history` checks that it is a
cbctcal history of a version this cbctcal reads, migrates an older one, and returns a
:class:`HistoryDB`. Every write is one transaction (SQLite: ``BEGIN IMMEDIATE``, so two writers
queue instead of failing; PostgreSQL: the unique content hash decides a race), so a writer killed
mid-insert leaves the database as it was before.
"""

from __future__ import annotations

import datetime as _dt
import os
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

from .. import __version__
from ..errors import CbctcalError, one_line

#: The name a history's ``schema_version`` table carries in its ``application`` column.
APPLICATION = "cbctcal-history"
#: How long a writer waits for another one's transaction (SQLite's busy timeout; PostgreSQL's
#: connection timeout), seconds.
BUSY_TIMEOUT_S = 60.0
CONNECT_TIMEOUT_S = 5


class HistoryError(CbctcalError):
    """A history that cannot be opened or used, or a record it refuses (one line, exit 2)."""


def default_history() -> str:
    """The history used without ``--db``: ``$CBCTCAL_HISTORY``, else
    ``$XDG_DATA_HOME/cbctcal/history.sqlite``, else ``~/.local/share/cbctcal/history.sqlite``.

    Returns
    -------
    str
        A path or URL.
    """
    env = os.environ.get("CBCTCAL_HISTORY")
    if env:
        return env
    base = os.environ.get("XDG_DATA_HOME") or os.path.join(os.path.expanduser("~"), ".local", "share")
    return os.path.join(base, "cbctcal", "history.sqlite")


def _tables():
    """The schema's tables (the newest version), on one MetaData."""
    import sqlalchemy as sa

    md = sa.MetaData()
    sa.Table("schema_version", md,
             sa.Column("version", sa.Integer, primary_key=True, autoincrement=False),
             sa.Column("application", sa.String(64), nullable=False),
             sa.Column("applied", sa.String(32), nullable=False),
             sa.Column("cbctcal_version", sa.String(32), nullable=False))
    sa.Table("machines", md,
             sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
             sa.Column("name", sa.String(200), nullable=False, unique=True),
             sa.Column("fingerprint", sa.Text, nullable=True),
             sa.Column("created", sa.String(32), nullable=False))
    sa.Table("records", md,
             sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
             sa.Column("machine_id", sa.Integer, sa.ForeignKey("machines.id", ondelete="CASCADE"), nullable=False),
             sa.Column("kind", sa.String(16), nullable=False),
             sa.Column("sha256", sa.String(64), nullable=False, unique=True),
             sa.Column("path", sa.Text, nullable=True),
             sa.Column("taken_at", sa.String(32), nullable=False),
             sa.Column("added_at", sa.String(32), nullable=False),
             sa.Column("fingerprint", sa.Text, nullable=True),
             sa.Column("method", sa.String(32), nullable=True),
             sa.Column("verdict", sa.String(32), nullable=True),
             sa.Column("passed", sa.Boolean, nullable=True),
             sa.Column("command", sa.Text, nullable=True),
             sa.Column("cbctcal_version", sa.String(32), nullable=True),
             sa.Column("n_measurements", sa.Integer, nullable=False),
             sa.Column("details", sa.Text, nullable=True),
             sa.Index("ix_records_machine_taken", "machine_id", "taken_at"))
    sa.Table("measurements", md,
             sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
             sa.Column("record_id", sa.Integer, sa.ForeignKey("records.id", ondelete="CASCADE"), nullable=False),
             sa.Column("quantity", sa.String(120), nullable=False),
             sa.Column("value", sa.Float, nullable=True),
             sa.Column("error", sa.Float, nullable=True),
             sa.Column("units", sa.String(16), nullable=False),
             sa.Column("tolerance", sa.Float, nullable=True),
             sa.Column("passed", sa.Boolean, nullable=True),
             sa.Index("ix_measurements_record", "record_id"))
    return md


def _migrate_v1(conn, md) -> None:
    """Version 1: machines, records (one per file added), measurements (one per quantity)."""
    for name in ("machines", "records", "measurements"):
        md.tables[name].create(conn)


#: The migrations, in order: ``MIGRATIONS[i]`` takes a history from version ``i`` to ``i + 1``.
#: A new version appends a function here (never edits one that shipped).
MIGRATIONS = (_migrate_v1,)
#: The schema version this cbctcal writes and reads (the newest).
SCHEMA_VERSION = len(MIGRATIONS)


def now_utc() -> str:
    """Now, as the history stores times: ISO 8601, UTC, seconds, ``Z``.

    Returns
    -------
    str
        E.g. ``2026-01-31T02:00:00Z``.
    """
    return format_time(_dt.datetime.now(_dt.timezone.utc))


def format_time(t: _dt.datetime) -> str:
    """A time as the history stores it (sortable text, the same on both back ends).

    Parameters
    ----------
    t : datetime
        Aware (any zone), or naive: the local time of this machine.

    Returns
    -------
    str
        ``YYYY-MM-DDTHH:MM:SSZ`` (UTC).
    """
    if t.tzinfo is None:
        t = t.astimezone()
    return t.astimezone(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


def parse_time(s: str, *, what: str = "time") -> _dt.datetime:
    """An ISO 8601 date or time (``2026-01-31``, ``2026-01-31T02:00``, ``...Z``, ``...+01:00``);
    without an offset, the local time of this machine.

    Parameters
    ----------
    s : str
        The text.
    what : str
        What it is, for the error message.

    Returns
    -------
    datetime
        Aware, UTC.

    Raises
    ------
    HistoryError
        Not an ISO 8601 date or time.
    """
    text = str(s).strip()
    try:
        t = _dt.datetime.fromisoformat(text[:-1] + "+00:00" if text.endswith(("Z", "z")) else text)
    except ValueError:
        raise HistoryError(f"{what} {s!r} is not an ISO 8601 date or time (e.g. 2026-01-31T02:00:00Z)") from None
    if t.tzinfo is None:
        t = t.astimezone()
    return t.astimezone(_dt.timezone.utc)


def _is_url(spec: str) -> bool:
    return "://" in spec


def _display(spec: str) -> str:
    """A URL without its password (for messages)."""
    if not _is_url(spec):
        return spec
    try:
        import sqlalchemy as sa

        return sa.make_url(spec).render_as_string(hide_password=True)
    except Exception:  # noqa: BLE001 - only for a message
        return spec.split("@")[-1]


_WRITE = "cbctcal_write"


@contextmanager
def write_transaction(engine):
    """One write transaction (``with write_transaction(db.engine) as conn:``): committed at the end,
    rolled back on any error; on SQLite it takes the write lock at its start (``BEGIN IMMEDIATE``),
    waiting up to :data:`BUSY_TIMEOUT_S` for another writer.

    Parameters
    ----------
    engine : sqlalchemy.engine.Engine
        The history's engine (:attr:`HistoryDB.engine`).

    Yields
    ------
    sqlalchemy.engine.Connection
        The connection, in its transaction.
    """
    with engine.connect() as conn:
        conn.info[_WRITE] = True
        try:
            with conn.begin():
                yield conn
        finally:
            conn.info.pop(_WRITE, None)


def _engine(spec: str, *, create: bool):
    """The SQLAlchemy engine of a path or URL (not yet connected)."""
    import sqlalchemy as sa
    from sqlalchemy import event

    if _is_url(spec):
        try:
            url = sa.make_url(spec)
        except Exception as e:  # noqa: BLE001 - SQLAlchemy's ArgumentError and friends
            raise HistoryError(f"{spec!r} is not a database URL ({one_line(e)})") from None
        backend = url.get_backend_name()
        if backend == "postgresql":
            if url.drivername == "postgresql":
                url = url.set(drivername="postgresql+psycopg")
            try:
                eng = sa.create_engine(url, connect_args={"connect_timeout": CONNECT_TIMEOUT_S},
                                       pool_pre_ping=False)
            except ModuleNotFoundError:
                raise HistoryError("a PostgreSQL history needs the driver: pip install 'cbctcal[postgres]'") from None
            return eng, "postgresql", None
        if backend != "sqlite":
            raise HistoryError(f"{_display(spec)}: unsupported database ({backend}); use a file path, "
                               "sqlite:///PATH or postgresql://...")
        path = url.database or ""
        if not path or path == ":memory:":
            raise HistoryError(f"{spec}: an SQLite history needs a file (sqlite:///PATH)")
    else:
        path = spec
    p = Path(path).expanduser()
    if p.is_dir():
        raise HistoryError(f"{p} is a directory, not a history database")
    if not p.exists():
        if not create:
            raise HistoryError(f"{p}: no such history (`cbctcal history add` creates one)")
        try:
            p.parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise HistoryError(f"{p.parent}: cannot create the folder ({e.strerror or e})") from None
    elif not p.is_file():
        raise HistoryError(f"{p} is not a regular file")
    eng = sa.create_engine(f"sqlite:///{p}", connect_args={"timeout": BUSY_TIMEOUT_S})

    @event.listens_for(eng, "connect")
    def _on_connect(dbapi_conn, record):
        dbapi_conn.isolation_level = None  # SQLAlchemy emits BEGIN itself (below)
        cur = dbapi_conn.cursor()
        cur.execute("PRAGMA foreign_keys=ON")
        cur.close()

    @event.listens_for(eng, "begin")
    def _on_begin(conn):
        # a writer takes the lock at once (no deadlock upgrading a read lock); a reader does not
        conn.exec_driver_sql("BEGIN IMMEDIATE" if conn.info.get(_WRITE) else "BEGIN")

    return eng, "sqlite", p


@dataclass
class HistoryDB:
    """An open history: ``engine`` (SQLAlchemy), ``backend`` ("sqlite" or "postgresql"), ``tables``
    (name -> ``sqlalchemy.Table``), ``name`` (the path or URL, password hidden) and the
    ``schema_version`` it has."""

    engine: object
    backend: str
    tables: dict
    name: str
    schema_version: int
    path: Path | None = None
    migrated_from: int | None = field(default=None)

    def close(self) -> None:
        """Release the connections."""
        self.engine.dispose()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _sa_errors():
    import sqlalchemy.exc as sx

    return sx


def open_history(spec: str | os.PathLike | None = None, *, create: bool = False) -> HistoryDB:
    """Open (with ``create``: create or migrate) a history database.

    Parameters
    ----------
    spec : str, PathLike or None
        An SQLite file path, ``sqlite:///PATH`` or ``postgresql://...``; None: :func:`default_history`.
    create : bool
        Create the file and the schema when missing, and migrate an older schema (what ``add``
        does); without it a missing history is refused and an older schema is read as it is only
        when no migration is needed.

    Returns
    -------
    HistoryDB
        The open history (close it, or use it as a context manager).

    Raises
    ------
    HistoryError
        A file that is not a cbctcal history (or not a database), a newer schema, a server that
        cannot be reached, a missing history without ``create``.
    """
    import sqlalchemy as sa

    sx = _sa_errors()
    spec = str(default_history() if spec is None else os.fspath(spec))
    eng, backend, path = _engine(spec, create=create)
    name = _display(spec)
    md = _tables()
    try:
        with eng.connect() as conn:
            insp = sa.inspect(conn)
            names = set(insp.get_table_names())
        if "schema_version" not in names:
            if names:
                raise HistoryError(f"{name} is a database but not a cbctcal history (no schema_version table; "
                                   f"it has {', '.join(sorted(names)[:5])})")
            if not create:
                raise HistoryError(f"{name} is empty: not a cbctcal history yet (`cbctcal history add` creates one)")
        current, migrated_from = _migrate(eng, md, create=create, name=name)
    except HistoryError:
        eng.dispose()
        raise
    except sx.DBAPIError as e:
        eng.dispose()
        raise HistoryError(_db_error(name, e, backend)) from None
    except sx.SQLAlchemyError as e:
        eng.dispose()
        raise HistoryError(f"{name}: {one_line(e)}") from None
    return HistoryDB(eng, backend, dict(md.tables), name, current, path, migrated_from)


def _db_error(name: str, e, backend: str) -> str:
    """One line for a driver's error on opening."""
    orig = getattr(e, "orig", e)
    text = one_line(orig)
    if backend == "sqlite" and ("not a database" in text or "malformed" in text or "encrypted" in text):
        return f"{name} is not a cbctcal history (not an SQLite database: {text})"
    if backend == "postgresql" and isinstance(e, _sa_errors().OperationalError):
        return f"cannot reach the history at {name}: {text}"
    return f"{name}: {text}"


def _version(conn, sv, name: str) -> int:
    """The schema version a history records (0: a schema_version table without rows)."""
    import sqlalchemy as sa

    if not sa.inspect(conn).has_table("schema_version"):
        return 0
    rows = conn.execute(sa.select(sv.c.version, sv.c.application)).all()
    if rows and any(r.application != APPLICATION for r in rows):
        raise HistoryError(f"{name} is not a cbctcal history (its schema_version table belongs to "
                           f"{rows[0].application!r})")
    current = max((r.version for r in rows), default=0)
    if current > SCHEMA_VERSION:
        raise HistoryError(f"{name} has history schema version {current}, newer than this cbctcal "
                           f"({__version__}) reads (<= {SCHEMA_VERSION}); upgrade cbctcal")
    return current


def _migrate(eng, md, *, create: bool, name: str) -> tuple[int, int | None]:
    """Bring the schema to :data:`SCHEMA_VERSION` (in one write transaction, taken only when a
    migration is needed); the version now and the one migrated from (None: none needed)."""
    sv = md.tables["schema_version"]
    with eng.connect() as conn:
        current = _version(conn, sv, name)
    if current == SCHEMA_VERSION:
        return current, None
    if not create:
        raise HistoryError(f"{name} has history schema version {current}; `cbctcal history add` migrates "
                           f"it to {SCHEMA_VERSION}")
    with write_transaction(eng) as conn:
        current = _version(conn, sv, name)  # again, under the lock: another writer may have migrated it
        if current == SCHEMA_VERSION:
            return current, None
        if current == 0:
            import sqlalchemy as sa

            if not sa.inspect(conn).has_table("schema_version"):
                sv.create(conn)
        for v in range(current, SCHEMA_VERSION):
            MIGRATIONS[v](conn, md)
            conn.execute(sv.insert().values(version=v + 1, application=APPLICATION, applied=now_utc(),
                                            cbctcal_version=__version__))
    return SCHEMA_VERSION, current

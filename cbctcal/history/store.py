"""Adding records to a history and reading them back (docs/HISTORY.md).

:func:`add_records` writes many records in one transaction: all or none. A record whose content
hash is already there is skipped (idempotent); one from the future, or one whose flexmap
fingerprint (panel, nominal geometry) differs from the machine's, is refused and nothing is
written. :func:`list_records`, :func:`show_record` and :func:`series` read, as typed rows
(:class:`MachineRow`, :class:`RecordRow`, :class:`ShownRecord` with its :class:`MeasurementRow`;
``to_dict()``: what ``cbctcal history ... --json`` prints).
"""

from __future__ import annotations

import datetime as _dt
import json
from dataclasses import dataclass, field

from ..errors import one_line
from ..results import Result
from .db import HistoryDB, HistoryError, format_time, now_utc, parse_time, write_transaction
from .records import Record

#: How far in the future a record may claim to be (clocks of several machines differ), seconds.
CLOCK_SLACK_S = 300
#: A measurement's columns, as a record's rows are written and shown (:class:`.records.Measurement`'s fields).
_MEASUREMENT_COLUMNS = ("quantity", "value", "error", "units", "tolerance", "passed")


@dataclass
class AddResult:
    """What :func:`add_records` did: ``added`` and ``skipped`` (already there) as
    ``(path or sha256, record id)``."""

    added: list
    skipped: list

    def to_dict(self) -> dict:
        """The JSON form (``cbctcal history add --json``).

        Returns
        -------
        dict
            ``added`` and ``skipped``: lists of ``{"file", "id"}``.
        """
        return {"added": [{"file": f, "id": i} for f, i in self.added],
                "skipped": [{"file": f, "id": i} for f, i in self.skipped]}


@dataclass
class MachineRow(Result):
    """One machine of a history (:func:`machines`): its name, its flexmaps' fingerprint (None:
    none yet), its record count and the first and last record's time (None: no record)."""

    name: str
    fingerprint: str | None
    records: int
    first: str | None
    last: str | None


@dataclass
class RecordRow(Result):
    """One record of a history as :func:`list_records` lists it: ``measurements`` is the count of
    its values."""

    id: int
    machine: str
    kind: str
    taken_at: str
    added_at: str
    verdict: str | None
    passed: bool | None
    method: str | None
    measurements: int
    path: str | None
    sha256: str


@dataclass
class MeasurementRow(Result):
    """One value of a record as :func:`show_record` reads it back (the measurements table's columns)."""

    quantity: str
    value: float | None
    error: float | None
    units: str
    tolerance: float | None
    passed: bool | None


@dataclass
class ShownRecord(Result):
    """One record with its values (:func:`show_record`): :class:`RecordRow`'s fields, ``measurements``
    the rows themselves (:class:`MeasurementRow`), then the provenance and the stored details."""

    id: int
    machine: str
    kind: str
    taken_at: str
    added_at: str
    verdict: str | None
    passed: bool | None
    method: str | None
    measurements: list
    path: str | None
    sha256: str
    fingerprint: str | None
    command: str | None
    cbctcal_version: str | None
    details: dict


@dataclass
class Series(Result):
    """One quantity's values over time (:func:`series`), oldest first: ``quantity``, ``method`` (a
    flexmap's calibration method; None for qa, compare and flexmaps without one), ``units``, and per
    record its time (``taken_at``), ``value``, ``error`` (None: unknown) and id (``record``)."""

    quantity: str
    method: str | None
    units: str
    taken_at: list = field(default_factory=list)
    value: list = field(default_factory=list)
    error: list = field(default_factory=list)
    record: list = field(default_factory=list)


def _check_machine_name(machine: str) -> str:
    name = str(machine).strip()
    if not name or len(name) > 200 or any(ord(c) < 32 for c in name):
        raise HistoryError(f"machine name {machine!r}: give 1 to 200 printable characters")
    return name


def add_records(db: HistoryDB, machine: str, records: list[Record], *, when: str | None = None,
                now: _dt.datetime | None = None) -> AddResult:
    """Add records of one machine, in one transaction.

    Parameters
    ----------
    db : HistoryDB
        The open history (:func:`cbctcal.history.open_history` with ``create=True``).
    machine : str
        The machine's name (created on its first record).
    records : list of Record
        What to add (:func:`cbctcal.history.record_from_file`).
    when : str, optional
        ISO 8601 time that replaces every record's own ``taken_at`` (``--when``).
    now : datetime, optional
        The present (tests); default the clock.

    Returns
    -------
    AddResult
        Which were added, which were already there.

    Raises
    ------
    HistoryError
        A record from the future (beyond now + :data:`CLOCK_SLACK_S`), a flexmap whose fingerprint
        differs from the machine's, a record already kept under another machine, or a database error.
    """
    import sqlalchemy.exc as sx

    name = _check_machine_name(machine)
    now = now or _dt.datetime.now(_dt.timezone.utc)
    limit = format_time(now + _dt.timedelta(seconds=CLOCK_SLACK_S))
    if when is not None:
        when = format_time(parse_time(when, what="--when"))
    for r in records:
        taken = when or r.taken_at
        if taken > limit:
            raise HistoryError(f"{r.path or r.sha256[:12]}: taken {taken}, in the future (now {format_time(now)}); "
                               "check the clock or --when")
    for attempt in range(3):
        try:
            return _add(db, name, records, when)
        except sx.IntegrityError:  # another writer added the same machine or file meanwhile: look again
            if attempt == 2:
                raise HistoryError(f"{db.name}: could not add the records (another writer keeps adding the same)") from None
        except sx.DBAPIError as e:
            raise HistoryError(f"{db.name}: {one_line(getattr(e, 'orig', e))}") from None


def _add(db, name, records, when) -> AddResult:
    import sqlalchemy as sa

    mt, rt, qt = db.tables["machines"], db.tables["records"], db.tables["measurements"]
    added, skipped = [], []
    with write_transaction(db.engine) as conn:
        row = conn.execute(sa.select(mt.c.id, mt.c.fingerprint).where(mt.c.name == name)).first()
        if row is None:
            mid = conn.execute(mt.insert().values(name=name, fingerprint=None, created=now_utc())).inserted_primary_key[0]
            fingerprint = None
        else:
            mid, fingerprint = row.id, row.fingerprint
        shas = [r.sha256 for r in records]
        have = {}
        for i in range(0, len(shas), 500):
            for h in conn.execute(sa.select(rt.c.sha256, rt.c.id, rt.c.machine_id).where(rt.c.sha256.in_(shas[i:i + 500]))):
                have[h.sha256] = h
        seen = set()
        rows_m = []
        for r in records:
            label = r.path or r.sha256[:12]
            h = have.get(r.sha256)
            if h is not None or r.sha256 in seen:
                if h is not None and h.machine_id != mid:
                    other = conn.execute(sa.select(mt.c.name).where(mt.c.id == h.machine_id)).scalar()
                    raise HistoryError(f"{label} is already in the history as a record of machine {other!r}, "
                                       f"not {name!r}")
                skipped.append((label, h.id if h is not None else None))
                continue
            seen.add(r.sha256)
            if r.fingerprint is not None:
                if fingerprint is None:
                    fingerprint = r.fingerprint
                    conn.execute(mt.update().where(mt.c.id == mid).values(fingerprint=fingerprint))
                elif r.fingerprint != fingerprint:
                    raise HistoryError(f"{label} is not a scan of machine {name!r}: {r.fingerprint}, but its "
                                       f"earlier calibrations have {fingerprint}")
            rid = conn.execute(rt.insert().values(
                machine_id=mid, kind=r.kind, sha256=r.sha256, path=r.path, taken_at=when or r.taken_at,
                added_at=now_utc(), fingerprint=r.fingerprint, method=r.method, verdict=r.verdict, passed=r.passed,
                command=r.command, cbctcal_version=r.cbctcal_version, n_measurements=len(r.measurements),
                details=json.dumps(r.details, default=str))).inserted_primary_key[0]
            added.append((label, rid))
            rows_m += [{"record_id": rid, **_measurement_dict(m)} for m in r.measurements]
        if rows_m:
            conn.execute(qt.insert(), rows_m)
    return AddResult(added, skipped)


def machines(db: HistoryDB) -> list[MachineRow]:
    """The machines of a history with their record counts and time span.

    Parameters
    ----------
    db : HistoryDB
        The open history.

    Returns
    -------
    list of MachineRow
        ``name``, ``fingerprint``, ``records``, ``first``, ``last``.
    """
    import sqlalchemy as sa

    mt, rt = db.tables["machines"], db.tables["records"]
    q = (sa.select(mt.c.name, mt.c.fingerprint, sa.func.count(rt.c.id).label("n"),
                   sa.func.min(rt.c.taken_at).label("first"), sa.func.max(rt.c.taken_at).label("last"))
         .select_from(mt.outerjoin(rt, rt.c.machine_id == mt.c.id)).group_by(mt.c.id, mt.c.name, mt.c.fingerprint)
         .order_by(mt.c.name))
    with db.engine.connect() as conn:
        return [MachineRow(r.name, r.fingerprint, int(r.n), r.first, r.last) for r in conn.execute(q)]


def _machine_id(conn, db, machine: str) -> int:
    import sqlalchemy as sa

    mt = db.tables["machines"]
    mid = conn.execute(sa.select(mt.c.id).where(mt.c.name == machine)).scalar()
    if mid is None:
        names = [r[0] for r in conn.execute(sa.select(mt.c.name).order_by(mt.c.name).limit(10))]
        raise HistoryError(f"{db.name}: no machine {machine!r} in the history"
                           + (f" (it has {', '.join(names)})" if names else " (it is empty)"))
    return mid


def _measurement_dict(m) -> dict:
    """A :class:`.records.Measurement` or a measurements row as the dict of its columns."""
    return {k: getattr(m, k) for k in _MEASUREMENT_COLUMNS}


def _records_query(conn, db, machine: str | None):
    """The records with their machine's name (of ``machine`` only, when given)."""
    import sqlalchemy as sa

    mt, rt = db.tables["machines"], db.tables["records"]
    q = sa.select(rt, mt.c.name.label("machine")).select_from(rt.join(mt, rt.c.machine_id == mt.c.id))
    if machine is not None:
        q = q.where(rt.c.machine_id == _machine_id(conn, db, machine))
    return q


def _record_row(r) -> RecordRow:
    return RecordRow(r.id, r.machine, r.kind, r.taken_at, r.added_at, r.verdict, r.passed, r.method, r.n_measurements,
                     r.path, r.sha256)


def list_records(db: HistoryDB, machine: str | None = None, *, since: str | None = None,
                 limit: int | None = None) -> list[RecordRow]:
    """The records of a history (of one machine), oldest first.

    Parameters
    ----------
    db : HistoryDB
        The open history.
    machine : str, optional
        Only this machine's.
    since : str, optional
        Only those taken at or after this ISO 8601 time.
    limit : int, optional
        Only the latest this many.

    Returns
    -------
    list of RecordRow
        ``id``, ``machine``, ``kind``, ``taken_at``, ``added_at``, ``verdict``, ``passed``,
        ``method``, ``measurements`` (their count), ``path``, ``sha256``.

    Raises
    ------
    HistoryError
        No such machine.
    """
    rt = db.tables["records"]
    with db.engine.connect() as conn:
        q = _records_query(conn, db, machine)
        if since is not None:
            q = q.where(rt.c.taken_at >= format_time(parse_time(since, what="--since")))
        q = q.order_by(rt.c.taken_at.desc(), rt.c.id.desc())
        if limit is not None:
            q = q.limit(limit)
        rows = [_record_row(r) for r in conn.execute(q)]
    return rows[::-1]


def show_record(db: HistoryDB, record: str, machine: str | None = None) -> ShownRecord:
    """One record with its measurements: by id, by SHA-256 (or a prefix of 8 or more hex digits),
    or ``latest`` (of ``machine``).

    Parameters
    ----------
    db : HistoryDB
        The open history.
    record : str
        The record's id, hash or ``latest``.
    machine : str, optional
        With ``latest``: whose (required then); otherwise a check.

    Returns
    -------
    ShownRecord
        As :func:`list_records`' entries, plus ``fingerprint``, ``command``, ``cbctcal_version``,
        ``details`` and ``measurements`` (list of :class:`MeasurementRow`: quantity, value, error, units,
        tolerance, passed).

    Raises
    ------
    HistoryError
        No such record (of that machine).
    """
    import sqlalchemy as sa

    rt, qt = db.tables["records"], db.tables["measurements"]
    key = str(record).strip()
    with db.engine.connect() as conn:
        q = _records_query(conn, db, machine)
        if key == "latest":
            q = q.order_by(rt.c.taken_at.desc(), rt.c.id.desc()).limit(1)
        elif key.isdigit() and len(key) < 12:
            q = q.where(rt.c.id == int(key))
        elif len(key) >= 8 and all(c in "0123456789abcdefABCDEF" for c in key):
            q = q.where(rt.c.sha256.like(key.lower() + "%")).limit(2)
        else:
            raise HistoryError(f"record {record!r}: give its id, its SHA-256 (8 or more hex digits) or 'latest'")
        rows = conn.execute(q).all()
        if not rows:
            raise HistoryError(f"{db.name}: no record {record!r}" + (f" of machine {machine!r}" if machine else ""))
        if len(rows) > 1:
            raise HistoryError(f"{db.name}: {record!r} names several records; give more of the hash")
        r = rows[0]
        ms = conn.execute(sa.select(qt).where(qt.c.record_id == r.id).order_by(qt.c.id)).all()
    try:
        details = json.loads(r.details) if r.details else {}
    except ValueError:
        details = {}
    return ShownRecord(r.id, r.machine, r.kind, r.taken_at, r.added_at, r.verdict, r.passed, r.method,
                       [MeasurementRow(**_measurement_dict(m)) for m in ms], r.path, r.sha256, r.fingerprint,
                       r.command, r.cbctcal_version, details)


def series_name(quantity: str, method: str | None) -> str:
    """The name of a quantity's series: ``quantity@method`` for a flexmap's, else the quantity.

    Parameters
    ----------
    quantity : str
        The measurement's quantity (``detector_u.mean``).
    method : str or None
        The flexmap's calibration method (None: qa, compare, a flexmap without one).

    Returns
    -------
    str
        E.g. ``detector_u.mean@refine``, ``qa.wire_fwhm_mm``.
    """
    return quantity if not method else f"{quantity}@{method}"


def series(db: HistoryDB, machine: str, *, since: str | None = None) -> dict[str, Series]:
    """Every quantity of one machine over time, for :func:`cbctcal.history.trend`.

    Parameters
    ----------
    db : HistoryDB
        The open history.
    machine : str
        The machine.
    since : str, optional
        Only records taken at or after this ISO 8601 date or time.

    Returns
    -------
    dict
        series name -> :class:`Series` (``quantity``, ``method``, ``units``, ``taken_at``, ``value``,
        ``error``, ``record``), oldest first (records without a value left out). A
        flexmap's quantities are kept per calibration method (the records' ``method``: refine and
        smooth flexmaps have different noise), named ``quantity@method``; qa and compare
        quantities (and flexmaps without a method) by the quantity alone, ``method`` None.

    Raises
    ------
    HistoryError
        No such machine.
    """
    import sqlalchemy as sa

    rt, qt = db.tables["records"], db.tables["measurements"]
    with db.engine.connect() as conn:
        mid = _machine_id(conn, db, machine)
        q = (sa.select(qt.c.quantity, qt.c.value, qt.c.error, qt.c.units, rt.c.taken_at, rt.c.id, rt.c.kind,
                       rt.c.method)
             .select_from(qt.join(rt, qt.c.record_id == rt.c.id))
             .where(rt.c.machine_id == mid, qt.c.value.is_not(None)))
        if since is not None:
            q = q.where(rt.c.taken_at >= format_time(parse_time(since, what="--since")))
        q = q.order_by(rt.c.taken_at, rt.c.id)
        out: dict = {}
        for quantity, value, error, units, taken, rid, kind, method in conn.execute(q):
            method = method if kind == "flexmap" and method else None
            key = series_name(quantity, method)
            s = out.get(key)
            if s is None:
                s = out[key] = Series(quantity, method, units)
            s.taken_at.append(taken)
            s.value.append(value)
            s.error.append(error)
            s.record.append(rid)
    return out

"""The history of a machine's calibrations and QA, and its control charts (docs/HISTORY.md).

:func:`open_history` opens (creates, migrates) a history database: an SQLite file or a PostgreSQL
URL, one schema (:mod:`.db`). :func:`record_from_file` turns a flexmap, a qa JSON or a compare JSON
into a :class:`Record` (:mod:`.records`); :func:`add_records` adds records of one machine in one
transaction, idempotent by content hash (:mod:`.store`); :func:`trend` draws the control charts
and judges them (:mod:`.control`).
"""

from __future__ import annotations

from .db import (MIGRATIONS, SCHEMA_VERSION, HistoryDB, HistoryError, default_history, format_time, now_utc,
                 open_history, parse_time, write_transaction)
from .records import Measurement, Record, compare_record, flexmap_record, harmonic_fit, qa_record, record_from_file
from .store import AddResult, add_records, list_records, machines, series, show_record
from .control import Chart, Trend, alarm_line, limit_multipliers, trend, write_trend

__all__ = ["AddResult", "Chart", "HistoryDB", "HistoryError", "MIGRATIONS", "Measurement", "Record", "SCHEMA_VERSION",
           "Trend", "add_records", "alarm_line", "compare_record", "default_history", "flexmap_record", "format_time",
           "harmonic_fit", "limit_multipliers", "list_records", "machines", "now_utc", "open_history", "parse_time",
           "qa_record", "record_from_file", "series", "show_record", "trend", "write_trend"]

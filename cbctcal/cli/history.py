"""``cbctcal history`` (add, list, show) and ``cbctcal trend``: a machine's history of calibrations,
qa and compare results, and its control charts (:mod:`cbctcal.history`; docs/HISTORY.md)."""

from __future__ import annotations

from pathlib import Path

import click

from .common import LibraryHelp, common_options, emit_json
from .types import Finite


def _db_option(f):
    return click.option("--db", default=None, metavar="DB",
                        help="The history: an SQLite file or a postgresql:// URL [default: $CBCTCAL_HISTORY, "
                             "else ~/.local/share/cbctcal/history.sqlite].")(f)


@click.group(name="history")
def history_group():
    """A machine's history: calibrations, qa and compare results in one database (docs/HISTORY.md).

    SQLite by default (a file; created by the first `add`), or PostgreSQL through a URL
    (postgresql://user@host/db) for several machines writing to one store.

    \b
    Example:
      cbctcal history add flexmap.h5 qa.json --machine linac1
      cbctcal history list --machine linac1
      cbctcal history show latest --machine linac1 --json
      cbctcal calibrate bbs.h5 -o flexmap.h5 --history ~/qa.sqlite --machine linac1   # in cron
    """


@history_group.command(name="add")
@click.argument("files", nargs=-1, required=True, type=click.Path(path_type=Path), metavar="FILE...")
@_db_option
@click.option("--machine", required=True, metavar="NAME", help="The machine the files measured.")
@click.option("--when", default=None, metavar="ISO-8601",
              help="When they were measured [default: each file's creation time]; without an offset, local time.")
@common_options(output=None, quiet_help="Print nothing.", json_help="Print what was added as JSON on stdout.")
def history_add(files, db, machine, when, as_json, quiet):
    """Add flexmaps (calibrate), qa JSON (qa -o) and compare JSON (compare --json) to the history.

    Kept per file: its SHA-256 and path, when it was measured, its verdict and, for a flexmap,
    the orbit's mean and first harmonics of every parameter with their errors. A file already in
    the history (same content) is skipped; all the files are added in one transaction, or none: a
    file from the future, or a flexmap of another panel or geometry than the machine's earlier
    ones, is refused (exit 2).

    \b
    Example:
      cbctcal history add night-*.h5 --machine linac1 --db qa.sqlite
      cbctcal history add verdict.json --machine linac1 --when 2026-01-31T02:00
    """
    from ..history import add_records, open_history, record_from_file

    records = [record_from_file(f) for f in files]
    with open_history(db, create=True) as h:
        res = add_records(h, machine, records, when=when)
    if as_json:
        emit_json({"db": h.name, "machine": machine, **res.to_dict()})
    elif not quiet:
        for f, i in res.added:
            click.echo(f"added {f} (record {i})")
        for f, i in res.skipped:
            click.echo(f"already in the history: {f}" + (f" (record {i})" if i is not None else ""))


@history_group.command(name="list")
@_db_option
@click.option("--machine", default=None, metavar="NAME", help="Only this machine's records [default: the machines].")
@click.option("--since", default=None, metavar="DATE", help="Only records measured since this ISO 8601 date.")
@click.option("--limit", default=None, type=Finite(1, 10 ** 9, integer=True), help="Only the latest this many.")
@common_options(output=None)
def history_list(db, machine, since, limit, as_json, quiet):
    """List the machines of a history, or one machine's records (oldest first).

    \b
    Example:
      cbctcal history list
      cbctcal history list --machine linac1 --since 2026-01-01 --json
    """
    from ..history import list_records, machines, open_history

    with open_history(db) as h:
        if machine is None and since is None and limit is None:
            rows = machines(h)
            if as_json:
                emit_json({"db": h.name, "machines": [r.to_dict() for r in rows]})
            elif not quiet:
                _table(f"{h.name}: machines", ["name", "records", "first", "last", "fingerprint"],
                       [[r.name, r.records, r.first, r.last, r.fingerprint or "-"] for r in rows])
            return
        rows = list_records(h, machine, since=since, limit=limit)
    if as_json:
        emit_json({"db": h.name, "machine": machine, "records": [r.to_dict() for r in rows]})
    elif not quiet:
        _table(f"{h.name}: records" + (f" of {machine}" if machine else ""),
               ["id", "machine", "kind", "taken", "verdict", "values", "file"],
               [[r.id, r.machine, r.kind, r.taken_at, r.verdict or "-", r.measurements, r.path or r.sha256[:12]]
                for r in rows])


@history_group.command(name="show")
@click.argument("record", default="latest", required=False)
@_db_option
@click.option("--machine", default=None, metavar="NAME", help="The machine (needed with 'latest').")
@common_options(output=None)
def history_show(record, db, machine, as_json, quiet):
    """Show one record and its values: RECORD is its id, its SHA-256 (8+ hex digits) or 'latest'.

    \b
    Example:
      cbctcal history show latest --machine linac1
      cbctcal history show 42 --json | jq '.measurements[] | select(.quantity == "detector_u.mean")'
    """
    from ..history import HistoryError, open_history, show_record

    if record == "latest" and machine is None:
        raise HistoryError("'latest' needs --machine")
    with open_history(db) as h:
        r = show_record(h, record, machine)
    if as_json:
        emit_json({"db": h.name, **r.to_dict()})
        return
    if quiet:
        return
    for k in ("id", "machine", "kind", "taken_at", "added_at", "verdict", "method", "path", "sha256", "fingerprint",
              "command"):
        if getattr(r, k) is not None:
            click.echo(f"{k:12s} {getattr(r, k)}")
    _table("values", ["quantity", "value", "error", "units", "tolerance", "passed"],
           [[m.quantity, _g(m.value), _g(m.error), m.units, _g(m.tolerance),
             "-" if m.passed is None else ("PASS" if m.passed else "FAIL")] for m in r.measurements])


def _g(v) -> str:
    return "-" if v is None else f"{v:.6g}"


def _table(title: str, header: list, rows: list) -> None:
    from rich.console import Console
    from rich.table import Table

    t = Table(title=title)
    for c in header:
        t.add_column(c)
    for r in rows:
        t.add_row(*[str(x) for x in r])
    con = Console()
    if not con.is_terminal:
        con = Console(width=max(con.width, 140))
    con.print(t)


@click.command(name="trend")
@_db_option
@click.option("--machine", required=True, metavar="NAME", help="The machine.")
@click.option("--since", default=None, metavar="DATE", help="Only the records measured since this ISO 8601 date.")
@click.option("--baseline", default=None, type=Finite(2, 10 ** 6, integer=True),
              cls=LibraryHelp, help_values={"n": ".history.control:DEFAULT_BASELINE"},
              help="The limits come from the first N records [default: {n}].")
@click.option("--baseline-from", default=None, metavar="DATE",
              help="... or from the records measured between --baseline-from and --baseline-to (ISO 8601).")
@click.option("--baseline-to", default=None, metavar="DATE", help="See --baseline-from.")
@click.option("--quantity", "quantities", multiple=True, metavar="NAME",
              help="Chart only this quantity (repeatable; e.g. detector_u.mean, qa.wire_fwhm_mm; one calibration "
                   "method's series: detector_u.mean@smooth).")
@click.option("--cusum/--no-cusum", default=False,
              help="Judge with a tabular CUSUM (k 0.5 sigma) too, the false-alarm budget then split over three "
                   "rules; meant for a long baseline (100+ records) [default: --no-cusum].")
@click.option("--false-alarm", default=None, type=Finite(0, 1, lo_open=True, hi_open=True),
              cls=LibraryHelp, help_values={"p": ".history.control:DEFAULT_FALSE_ALARM"},
              help="The machine's false-alarm probability per record, all charts together [default: {p:g}].")
@common_options(required=False, output_help="Write the charts as a self-contained HTML page.",
                quiet_help="Print nothing; the exit status says.",
                json_help="Print the charts and the verdict as JSON on stdout.")
@click.pass_context
def trend(ctx, db, machine, since, baseline, baseline_from, baseline_to, quantities, cusum, false_alarm, output, force,
          quiet, as_json):
    """Control charts of a machine's history: is it still as it was in the baseline?

    Per quantity (a flexmap's orbit means and harmonics, qa's measurements, compare's checks), an
    individuals chart (centre and sigma from the baseline: mean, mean moving range / 1.128) and an
    EWMA (lambda 0.2) for slow drifts, and with --cusum a tabular CUSUM (k 0.5 sigma); the limits widen with the
    number of charts and for a short baseline, so the machine as a whole gets a false alarm about
    once in 1000 records (--false-alarm). Out-of-control points are marked. A flexmap quantity is
    charted per calibration method (detector_u.mean@refine, detector_u.mean@smooth), each with
    its own baseline and limits.

    Exit status: 0 in control; 1 a quantity's latest record is out of control (named, with the date
    its run began); 2 an error.

    \b
    Example:
      cbctcal trend --machine linac1 -o trend.html
      cbctcal trend --machine linac1 --baseline-from 2026-01-01 --baseline-to 2026-01-31 --json
      cbctcal trend --machine linac1 -q || echo "linac1 drifts"
    """
    from ..history import HistoryError, alarm_line, open_history, write_trend
    from ..history import trend as trend_fn
    from ..history.control import DEFAULT_BASELINE, DEFAULT_FALSE_ALARM
    from ..io import check_outputs

    if baseline is not None and (baseline_from or baseline_to):
        raise HistoryError("give --baseline or --baseline-from/--baseline-to, not both")
    check_outputs([output], [], force)
    with open_history(db) as h:
        t = trend_fn(h, machine, since=since, baseline=baseline or DEFAULT_BASELINE, baseline_from=baseline_from,
                     baseline_to=baseline_to, false_alarm=false_alarm or DEFAULT_FALSE_ALARM,
                     quantities=list(quantities) or None, cusum=cusum)
    if output is not None:
        write_trend(t, output, force=force)
    if as_json:
        emit_json({"db": h.name, **t.to_dict(), **({"output": str(output)} if output is not None else {})})
    elif not quiet:
        judged = sum(c.judged for c in t.charts)
        click.echo(f"{machine}: {t.records} records {t.first[:10] if t.first else ''} to "
                   f"{t.last[:10] if t.last else ''}, {len(t.charts)} quantities ({judged} judged)"
                   + (f", limits up to +/- {t.settings.k_shewhart:.2f} sigma (individuals), "
                      f"{t.settings.L_ewma:.2f} (EWMA)"
                      + (f", CUSUM h {t.settings.h_cusum:.1f}" if t.settings.h_cusum is not None else "")
                      if judged else ""))
        for n in t.notes:
            click.echo(f"  note: {n}")
        for a in t.alarms:
            click.echo(f"  OUT OF CONTROL: {alarm_line(a)}")
        click.echo(f"  verdict: {'in control' if t.passed else 'OUT OF CONTROL'}"
                   + (f"; charts in {output}" if output is not None else ""))
    ctx.exit(0 if t.passed else 1)

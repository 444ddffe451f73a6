"""What every ``cbctcal`` command shares: its options, its defaults from the library, its printing.

* Options: :func:`common_options` (-o/--output, --force, --quiet, --json), :func:`history_options`
  (--history, --machine), :func:`phantom_pose_options` (--phantom-offset, --phantom-tilt).
* Defaults and choices written once, in the library: :func:`library_option` and
  :func:`library_default` (a settings dataclass's field, a function's keyword or a module's
  constant), :class:`LibraryChoice` (a constant's words), read when the command runs or shows its
  help, so that ``cbctcal --help`` imports no library module.
* Printing: :func:`report` (a summary as a table, or JSON through :func:`emit_json`, the one
  --json emitter), :func:`warn`, :func:`progress_bar`.
* After the work: :func:`add_to_history`; :func:`command_provenance`, the command line the output
  files record.

The command modules (``cbctcal.cli.simulate``, ...) import this one and not each other.
"""

from __future__ import annotations

import functools
import json
import sys
from contextlib import contextmanager
from pathlib import Path

import click

from .. import __version__
from .types import Finite

COMMAND_KEY = "cbctcal.command"  # the command line in click's context (Context.meta), see command_provenance
_HISTORY_KEY = "cbctcal.history"  # (--history, --machine) of the command being run, see history_options


def _stderr_console():
    from rich.console import Console

    return Console(stderr=True)


@contextmanager
def progress_bar(total: int | None, label: str, quiet: bool):
    """A rich progress bar on a terminal; nothing in pipes, cron or with --quiet.

    Parameters
    ----------
    total : int or None
        The bar's length (None: a bar without a length until ``advance`` gives it).
    label : str
        The bar's description.
    quiet : bool
        No bar (as in a pipe).

    Yields
    ------
    callable
        ``advance(n, total=None)``: ``total`` sets the length once the library knows it.
    """
    if quiet or not sys.stderr.isatty():
        yield lambda n, total=None: None
        return
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                  console=_stderr_console(), transient=True) as prog:
        task = prog.add_task(label, total=total)

        def advance(n, total=None):
            if total is not None:
                prog.update(task, total=total)
            prog.advance(task, n)

        yield advance


# -- defaults from the library -------------------------------------------------------------

class LibraryDefault(click.Option):
    """An option whose default is the library's own (a settings dataclass's field, a function's
    keyword or a module's constant; :func:`library_default`), written once there. It is read when
    the command runs or shows its help, so a module is imported only by the command that uses it."""

    def __init__(self, *decls, library_default: str, **kw):
        self.library_default = library_default
        super().__init__(*decls, **kw)

    def get_default(self, ctx, call=True):
        """The library's default, read now (:func:`library_default`).

        Parameters
        ----------
        ctx : click.Context
            The command's context (unused).
        call : bool
            As :meth:`click.Option.get_default` (the value is never a callable).

        Returns
        -------
        object
            The default.
        """
        return library_default(self.library_default)


def library_default(spec: str):
    """The library's value named ``"module:Class.field"`` (a dataclass field's default),
    ``"module:function(param)"`` (a keyword's default) or ``"module:NAME"`` (a constant).

    Parameters
    ----------
    spec : str
        The name; ``module`` relative to ``cbctcal`` (``".calibrate:calibrate(max_rms_px)"``).

    Returns
    -------
    object
        The value (the module is imported now).
    """
    import dataclasses
    import importlib
    import inspect

    module, _, name = spec.partition(":")
    obj = importlib.import_module(module, "cbctcal")
    if name.endswith(")"):
        func, _, param = name[:-1].partition("(")
        return inspect.signature(getattr(obj, func)).parameters[param].default
    owner, _, attr = name.rpartition(".")
    if not owner:
        return getattr(obj, attr)
    return {f.name: f.default for f in dataclasses.fields(getattr(obj, owner))}[attr]


class LibraryHelp(click.Option):
    """An option whose help quotes library defaults: ``{name:g}`` in the help, ``help_values`` naming
    each as :func:`library_default` does, read when the help is shown."""

    def __init__(self, *decls, help_values: dict[str, str], **kw):
        self.help_values = help_values
        super().__init__(*decls, **kw)

    def get_help_record(self, ctx):
        """The option's help line with the library's values filled in.

        Parameters
        ----------
        ctx : click.Context
            The command's context.

        Returns
        -------
        tuple of str or None
            As :meth:`click.Option.get_help_record`.
        """
        text = self.help
        self.help = text.format(**{k: library_default(v) for k, v in self.help_values.items()})
        try:
            return super().get_help_record(ctx)
        finally:
            self.help = text


def library_option(*decls, default: str, **kw):
    """``click.option`` with the library's default (:func:`library_default`), e.g.
    ``library_option("--max-tilt", default=".detect:DetectSettings.max_tilt", ...)``.

    Parameters
    ----------
    *decls : str
        The option's names, as for ``click.option``.
    default : str
        The library default's name (:func:`library_default`).
    **kw
        The rest of ``click.option``'s keywords.

    Returns
    -------
    callable
        The decorator.
    """
    return click.option(*decls, cls=LibraryDefault, library_default=default, **kw)


class LibraryChoice(click.Choice):
    """One of a library constant's words: ``LibraryChoice(".reconstruct:WINDOWS")``.

    The choices are the tuple named ``"module:NAME"`` (``module`` relative to ``cbctcal``), read
    when click first asks for them (to parse a value, to show the help or to complete a word); with
    ``dashes``, each word's underscores are written as dashes (``line_integral`` is the CLI's
    ``line-integral``).
    """

    def __init__(self, spec: str, *, dashes: bool = False, case_sensitive: bool = True):
        self.spec, self.dashes, self._words = spec, dashes, None
        super().__init__((), case_sensitive=case_sensitive)

    @property
    def choices(self) -> tuple[str, ...]:
        """The words: the library constant, read on first use."""
        if self._words is None:
            words = tuple(library_default(self.spec))
            self._words = tuple(w.replace("_", "-") for w in words) if self.dashes else words
        return self._words

    @choices.setter
    def choices(self, value) -> None:  # click.Choice.__init__ assigns them: the constant decides
        pass

    def __repr__(self) -> str:
        return f"LibraryChoice({self.spec!r})"


# -- options shared by several commands ----------------------------------------------------

def common_options(f=None, *, output: tuple[str, ...] | None = ("-o", "--output"), required: bool = True,
                   output_help: str = "Output file (written to a temporary name, then renamed into place).",
                   force_help: str = "Overwrite an existing output file.",
                   quiet_help: str = "No progress bar and no summary on a terminal.",
                   json_help: str = "Print a machine-readable summary on stdout."):
    """-o/--output, --force, --quiet and --json, the same on every subcommand.

    ``@common_options`` as it stands; ``@common_options(...)`` for a command whose output is
    optional (``required=False``), named otherwise (``output=("--table",)``) or absent
    (``output=None``: no --force either, and --json is listed before --quiet), or whose help words
    them for what it prints.

    Parameters
    ----------
    f : callable, optional
        The command function (absent when called with keywords).
    output : tuple of str or None
        The output option's names (None: no output option and no --force).
    required : bool
        Whether the output option is required.
    output_help, force_help, quiet_help, json_help : str
        The options' help texts.

    Returns
    -------
    callable
        ``f`` with the options, or a decorator that adds them.
    """
    if f is None:
        return functools.partial(common_options, output=output, required=required, output_help=output_help,
                                 force_help=force_help, quiet_help=quiet_help, json_help=json_help)
    quiet = click.option("--quiet", "-q", is_flag=True, help=quiet_help)
    as_json = click.option("--json", "as_json", is_flag=True, help=json_help)
    if output is None:
        opts = [as_json, quiet]
    else:
        opts = [click.option(*output, type=click.Path(dir_okay=False, path_type=Path), help=output_help,
                             **({"required": True} if required else {"default": None})),
                click.option("--force", is_flag=True, help=force_help), quiet, as_json]
    for o in reversed(opts):  # as if stacked in that order above the function
        f = o(f)
    return f


def phantom_pose_options(f):
    """--phantom-offset and --phantom-tilt: the phantom's pose instead of its file's (see :meth:`cbctcal.phantom.Phantom.posed`).

    Parameters
    ----------
    f : callable
        The command function.

    Returns
    -------
    callable
        ``f`` with the two options.
    """
    f = click.option("--phantom-tilt", nargs=3, type=Finite(-360, 360), default=None, metavar="TX TY TZ",
                     help="Phantom tilt about the fixed x, y, z axes, degrees (overrides the file's pose).")(f)
    return click.option("--phantom-offset", nargs=3, type=Finite(-1e4, 1e4), default=None, metavar="X Y Z",
                        help="Phantom centre in the fixed frame, mm (overrides the phantom file's pose).")(f)


def phantom_file(spec):
    """The file a --phantom NAME_OR_PATH reads (a name is a file in phantoms/), for the output check.

    Parameters
    ----------
    spec : str or None
        The --phantom value.

    Returns
    -------
    Path or None
        The file (None without a phantom).
    """
    if spec is None:
        return None
    from ..phantom import phantom_path

    return phantom_path(spec)


def history_options(f):
    """--history DB and --machine NAME (together): after the command's own work its output is added
    to that history (:func:`add_to_history`, docs/HISTORY.md), for a cron job's one line.

    Parameters
    ----------
    f : callable
        The command function.

    Returns
    -------
    callable
        ``f`` with the two options (it receives neither: they wait in the context for
        :func:`add_to_history`).
    """

    @functools.wraps(f)
    def wrapper(*args, history=None, machine=None, **kw):
        if (history is None) != (machine is None):
            raise click.UsageError("--history and --machine go together")
        click.get_current_context().meta[_HISTORY_KEY] = (history, machine)
        return f(*args, **kw)

    wrapper = click.option("--machine", default=None, metavar="NAME",
                           help="With --history: the machine this run measured.")(wrapper)
    return click.option("--history", default=None, metavar="DB",
                        help="Also add the result to this history (an SQLite file or a postgresql:// URL; "
                             "docs/HISTORY.md).")(wrapper)


def add_to_history(*, path=None, to_doc=None, kind: str = "", quiet: bool = False) -> None:
    """With --history (:func:`history_options`): add the command's output to the history; nothing
    without --history.

    Parameters
    ----------
    path : path-like, optional
        The file the command wrote (a flexmap, a qa report), added as it is.
    to_doc : callable, optional
        Without ``path``: makes the document to add (called only with --history).
    kind : str
        ``to_doc``'s kind: ``"qa"`` or ``"compare"``.
    quiet : bool
        No line on stderr saying what was added.
    """
    history, machine = click.get_current_context().meta.get(_HISTORY_KEY, (None, None))
    if history is None:
        return
    from ..history import add_records, compare_record, open_history, qa_record, record_from_file

    if path is not None:
        rec = record_from_file(path)
    else:
        rec = (qa_record if kind == "qa" else compare_record)({"cbctcal_version": __version__, **to_doc()})
    with open_history(history, create=True) as db:
        res = add_records(db, machine, [rec])
    if not quiet:
        what = path if path is not None else f"the {kind} result"
        click.echo(f"cbctcal: history: {what} " + (f"added to {db.name} as a record of {machine}" if res.added
                                                   else f"is already in {db.name}"), err=True)


def command_provenance() -> str | None:
    """The command line being run, as the files it writes record it (``command=`` of the library
    calls).

    Returns
    -------
    str or None
        The command line; None for a subcommand invoked without the ``cbctcal`` group (the
        library's mark then).
    """
    return click.get_current_context().meta.get(COMMAND_KEY)


# -- printing ------------------------------------------------------------------------------

def emit_json(doc: dict, *, versioned: bool = True) -> None:
    """The one --json emitter: ``doc`` on stdout, led by ``cbctcal_version``.

    Parameters
    ----------
    doc : dict
        The document (JSON-serialisable; numpy scalars become floats).
    versioned : bool
        False: a document that names its own version and schema, printed as it is.
    """
    click.echo(json.dumps({"cbctcal_version": __version__, **doc} if versioned else doc, indent=2, default=float))


def report(summary, *, as_json: bool, quiet: bool, title: str) -> None:
    """Print a summary: JSON on stdout with --json, else a short table unless --quiet.

    Parameters
    ----------
    summary : Result or dict
        The library's result (:class:`cbctcal.results.Result`, written by its ``to_dict()``) or a
        summary dict (nested details and empty entries are for --json only).
    as_json : bool
        Print it with :func:`emit_json`.
    quiet : bool
        Print nothing (unless ``as_json``).
    title : str
        The table's title.
    """
    if quiet and not as_json:
        return
    from ..results import Result

    doc = summary.to_dict() if isinstance(summary, Result) else summary  # the one place a result is written
    if as_json:
        emit_json(doc)
        return
    from rich.console import Console
    from rich.table import Table

    t = Table(title=title, show_header=False, box=None)
    for k, v in doc.items():
        if isinstance(v, dict) or v is None or (isinstance(v, (list, tuple)) and not v):
            continue  # nested details and empty entries are for --json
        t.add_row(str(k), _fmt(v))
    Console().print(t)


def warn(lines, *, as_json: bool) -> None:
    """Each line on stderr as ``cbctcal: warning: ...``; nothing with --json (the summary carries them).

    Parameters
    ----------
    lines : iterable of str
        The warnings.
    as_json : bool
        Print nothing.
    """
    for w in ([] if as_json else lines):
        click.echo(f"cbctcal: warning: {w}", err=True)


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, (list, tuple)):
        return ", ".join(_fmt(x) for x in v)
    return str(v)

"""The options and the --json emitter every ``cbctcal`` command shares (:func:`common_options`,
:func:`emit_json`): one home for the CLI modules (cli.py, cli_history.py), which import it and not
each other."""

from __future__ import annotations

import functools
import json
from pathlib import Path

import click

from . import __version__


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

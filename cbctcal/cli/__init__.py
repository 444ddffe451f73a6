"""The ``cbctcal`` command line (the console entry point ``cbctcal.cli:main``): the group, its
error handling, and the registration of the commands, one module each (after RTK's one application
per task): ``simulate``, ``info``, ``detect``, ``calibrate``, ``reconstruct``, ``import``,
``export``, ``compare``, ``report``, ``phantom``, ``qa``, ``experiment``, ``history`` and ``trend``.

A command module parses, calls the library, prints; what they share is in
:mod:`cbctcal.cli.common`, their parameter types in :mod:`cbctcal.cli.types`.
"""

from __future__ import annotations

import sys
from contextlib import contextmanager

import click

from .. import __version__
from ..errors import CbctcalError, Terminated
from .common import COMMAND_KEY

EXIT_USER_ERROR = 2


class _Group(click.Group):
    """Turns user errors into one line on stderr and exit code 2; no traceback.

    Click's own usage errors (unknown option, missing argument, bad value) print the same
    ``cbctcal: error: ...`` line, then the usage hint. SIGTERM and SIGHUP unwind the command like
    Ctrl-C, so the temporary files of unfinished outputs are removed, then exit 128 + signal.
    """

    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True, **extra):
        if not standalone_mode:
            return super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        try:
            rv = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except click.UsageError as e:
            if type(e).__name__ == "NoArgsIsHelpError":  # `cbctcal` alone: the help, as click shows it
                e.show()
                sys.exit(EXIT_USER_ERROR)
            click.echo(f"cbctcal: error: {e.format_message()}", err=True)
            syntax = not isinstance(e, click.BadParameter) or isinstance(e, click.MissingParameter)
            if e.ctx is not None and syntax:  # a bad value is the one line; a misspelt command line gets the hint
                click.echo(f"Try '{e.ctx.command_path} {e.ctx.help_option_names[0]}' for help.", err=True)
            sys.exit(EXIT_USER_ERROR)
        except click.ClickException as e:
            click.echo(f"cbctcal: error: {e.format_message()}", err=True)
            sys.exit(e.exit_code)
        except click.Abort:
            click.echo("cbctcal: interrupted", err=True)
            sys.exit(130)
        except BrokenPipeError:  # stdout closed early (| head): not an error of ours
            sys.stderr.close()
            sys.exit(1)
        sys.exit(rv if isinstance(rv, int) else 0)

    def parse_args(self, ctx, args):
        from ..io import command_line

        ctx.meta[COMMAND_KEY] = command_line(["cbctcal", *args])  # shared with the subcommand's context
        return super().parse_args(ctx, args)

    def invoke(self, ctx):
        with _terminate_on_signals():
            try:
                return super().invoke(ctx)
            except CbctcalError as e:
                click.echo(f"cbctcal: error: {_printable(e)}", err=True)
                ctx.exit(EXIT_USER_ERROR)
            except OSError as e:  # a file we could not read or write
                where = f": {e.filename}" if getattr(e, "filename", None) else ""
                click.echo(f"cbctcal: error: {_printable(e.strerror or e)}{_printable(where)}", err=True)
                ctx.exit(EXIT_USER_ERROR)
            except KeyboardInterrupt:
                click.echo("cbctcal: interrupted", err=True)
                ctx.exit(130)
            except Terminated as e:
                import signal

                click.echo(f"cbctcal: terminated by {signal.Signals(e.signum).name}", err=True)
                ctx.exit(128 + e.signum)


def _printable(x) -> str:
    """Text safe to print: bytes of a file name that are not UTF-8 shown as ``\\xNN``."""
    s = str(x)
    try:
        return s.encode("utf-8", "surrogateescape").decode("utf-8", "backslashreplace")
    except UnicodeEncodeError:
        return s.encode("utf-8", "backslashreplace").decode("utf-8")


@contextmanager
def _terminate_on_signals():
    """While a command runs, SIGTERM and SIGHUP raise :class:`Terminated` (in the main thread only;
    elsewhere, as under a test runner's worker thread, nothing changes)."""
    import signal
    import threading

    sigs = [s for s in (getattr(signal, "SIGTERM", None), getattr(signal, "SIGHUP", None)) if s is not None]
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        for s in sigs:  # one is enough: let the cleanup run undisturbed
            signal.signal(s, signal.SIG_IGN)
        raise Terminated(signum)

    old = {s: signal.signal(s, handler) for s in sigs}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(__version__, prog_name="cbctcal")
def main():
    """Geometric calibration of cone-beam CT from a two-ring BB phantom (after Cho et al. 2005).

    Subcommands chain through HDF5 files:

    \b
      cbctcal simulate -o scan.h5                       # render a phantom scan with known truth
      cbctcal detect scan.h5 -o bbs.h5                  # find, label and centre the BBs
      cbctcal calibrate bbs.h5 -o flexmap.h5            # 9-DOF geometry of every view
      cbctcal reconstruct scan.h5 --geometry flexmap.h5 -o vol.h5   # FDK with that geometry
      cbctcal qa vol.h5 --fwhm-max 0.8                  # wire FWHM, contrast, MTF, BB positions
      cbctcal compare baseline.h5 flexmap.h5            # drift since the baseline (exit 1)
      cbctcal export flexmap.h5 --format rtk -o g.xml   # RTK, ASTRA, TIGRE, matrices, CSV
      cbctcal info scan.h5                              # what a file holds, its provenance
    """


def _register() -> None:
    """Every command on :func:`main` (click lists them in alphabetical order)."""
    from .calibrate import calibrate
    from .compare import compare_
    from .detect import detect
    from .experiment import experiment
    from .export import export_
    from .history import history_group, trend
    from .import_ import import_
    from .info import info
    from .phantom import phantom_group
    from .qa import qa
    from .reconstruct import reconstruct
    from .report import report_
    from .simulate import simulate

    for command in (simulate, info, calibrate, detect, reconstruct, import_, export_, compare_, report_,
                    phantom_group, qa, experiment, history_group, trend):
        main.add_command(command)


_register()

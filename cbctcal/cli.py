"""The ``cbctcal`` command line: parses, calls the library, prints. Nothing else lives here."""

from __future__ import annotations

import functools
import sys
from contextlib import contextmanager
from pathlib import Path

import click

from . import __version__
from .errors import CbctcalError, Terminated
from .cli_options import common_options, emit_json
from .validate import ANGLE_MAX_DEG, I0_MAX, LENGTH_MAX_MM, Finite, FiniteOr

EXIT_USER_ERROR = 2
_COMMAND_KEY = "cbctcal.command"  # the command line in click's context (Context.meta), see command_provenance


def _stderr_console():
    from rich.console import Console

    return Console(stderr=True)


@contextmanager
def progress_bar(total: int | None, label: str, quiet: bool):
    """A rich progress bar on a terminal; nothing in pipes, cron or with --quiet.

    Yields ``advance(n, total=None)``: ``total`` sets the length once the library knows it
    (``total=None`` here: a bar without a length until then)."""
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


class _LibraryDefault(click.Option):
    """An option whose default is the library's own (a settings dataclass's field, a function's
    keyword or a module's constant; :func:`library_default`), written once there. It is read when
    the command runs or shows its help, so a module is imported only by the command that uses it."""

    def __init__(self, *decls, library_default: str, **kw):
        self.library_default = library_default
        super().__init__(*decls, **kw)

    def get_default(self, ctx, call=True):
        return library_default(self.library_default)


def library_default(spec: str):
    """The default named ``"module:Class.field"`` (a dataclass field), ``"module:function(param)"``
    (a keyword's default) or ``"module:NAME"`` (a constant); ``module`` relative to ``cbctcal``."""
    import dataclasses
    import importlib
    import inspect

    module, _, name = spec.partition(":")
    obj = importlib.import_module(module, __package__)
    if name.endswith(")"):
        func, _, param = name[:-1].partition("(")
        return inspect.signature(getattr(obj, func)).parameters[param].default
    owner, _, attr = name.rpartition(".")
    if not owner:
        return getattr(obj, attr)
    return {f.name: f.default for f in dataclasses.fields(getattr(obj, owner))}[attr]


class _LibraryHelp(click.Option):
    """An option whose help quotes library defaults: ``{name:g}`` in the help, ``help_values`` naming
    each as :func:`library_default` does, read when the help is shown."""

    def __init__(self, *decls, help_values: dict[str, str], **kw):
        self.help_values = help_values
        super().__init__(*decls, **kw)

    def get_help_record(self, ctx):
        text = self.help
        self.help = text.format(**{k: library_default(v) for k, v in self.help_values.items()})
        try:
            return super().get_help_record(ctx)
        finally:
            self.help = text


def library_option(*decls, default: str, **kw):
    """``click.option`` with the library's default (:class:`_LibraryDefault`), e.g.
    ``library_option("--max-tilt", default=".detect:DetectSettings.max_tilt", ...)``."""
    return click.option(*decls, cls=_LibraryDefault, library_default=default, **kw)


def phantom_pose_options(f):
    """--phantom-offset and --phantom-tilt: the phantom's pose instead of its file's (see :func:`_posed`)."""
    f = click.option("--phantom-tilt", nargs=3, type=Finite(-360, 360), default=None, metavar="TX TY TZ",
                     help="Phantom tilt about the fixed x, y, z axes, degrees (overrides the file's pose).")(f)
    return click.option("--phantom-offset", nargs=3, type=Finite(-1e4, 1e4), default=None, metavar="X Y Z",
                        help="Phantom centre in the fixed frame, mm (overrides the phantom file's pose).")(f)


_HISTORY_KEY = "cbctcal.history"  # (--history, --machine) of the command being run, see history_options


def history_options(f):
    """--history DB and --machine NAME (together): after the command's own work its output is added
    to that history (:func:`add_to_history`, docs/HISTORY.md), for a cron job's one line."""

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
    """With --history (:func:`history_options`): add the command's output to the history: the file
    ``path`` if given, else the document ``to_doc()`` returns (of ``kind`` "qa" or "compare"; made
    only then); one line on stderr unless ``quiet``. Nothing without --history."""
    history, machine = click.get_current_context().meta.get(_HISTORY_KEY, (None, None))
    if history is None:
        return
    from .history import add_records, compare_record, open_history, qa_record, record_from_file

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


def _posed(ph, offset, tilt):
    """The phantom with --phantom-offset/--phantom-tilt applied (each alone keeps the file's other half)."""
    if offset is None and tilt is None:
        return ph
    from .phantom import Pose

    return ph.with_pose(Pose(tuple(offset or ph.pose.offset), tuple(tilt or ph.pose.tilt_deg)))


def command_provenance() -> str | None:
    """The command line being run, as the files it writes record it (``command=`` of the library
    calls); None for a subcommand invoked without the ``cbctcal`` group (the library's mark then)."""
    return click.get_current_context().meta.get(_COMMAND_KEY)


def report(summary: dict, *, as_json: bool, quiet: bool, title: str) -> None:
    """Print a summary: JSON on stdout with --json, else a short table unless --quiet."""
    if as_json:
        emit_json(summary)
        return
    if quiet:
        return
    from rich.console import Console
    from rich.table import Table

    t = Table(title=title, show_header=False, box=None)
    for k, v in summary.items():
        if isinstance(v, dict) or v is None or (isinstance(v, (list, tuple)) and not v):
            continue  # nested details and empty entries are for --json
        t.add_row(str(k), _fmt(v))
    Console().print(t)


def warn(lines, *, as_json: bool) -> None:
    """Each line on stderr as ``cbctcal: warning: ...``; nothing with --json (the summary carries them)."""
    for w in ([] if as_json else lines):
        click.echo(f"cbctcal: warning: {w}", err=True)


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, (list, tuple)):
        return ", ".join(_fmt(x) for x in v)
    return str(v)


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
        from .io import command_line

        ctx.meta[_COMMAND_KEY] = command_line(["cbctcal", *args])  # shared with the subcommand's context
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


@main.command()
@click.option("--phantom", default="cho24", show_default=True,
              help="Phantom by name (a file in phantoms/) or path to a phantom .json file.")
@click.option("--views", default=360, show_default=True, type=Finite(1, 100000, integer=True), help="Number of projections.")
@click.option("--arc", default=360.0, show_default=True, type=Finite(0, 720, lo_open=True), help="Scan arc, degrees.")
@click.option("--start", "start_deg", default=0.0, show_default=True, type=Finite(-ANGLE_MAX_DEG, ANGLE_MAX_DEG),
              help="First gantry angle, degrees.")
@click.option("--direction", type=click.Choice(["cw", "ccw"]), default="ccw", show_default=True,
              help="ccw: gantry angle increasing (RTK sense); cw: decreasing.")
@click.option("--sid", default=1000.0, show_default=True, type=Finite(1, LENGTH_MAX_MM), help="Source to isocentre, mm.")
@click.option("--sdd", default=1536.0, show_default=True, type=Finite(1, LENGTH_MAX_MM), help="Source to detector, mm.")
@click.option("--cols", default=512, show_default=True, type=Finite(8, 8192, integer=True), help="Detector columns (u).")
@click.option("--rows", default=512, show_default=True, type=Finite(8, 8192, integer=True), help="Detector rows (v).")
@click.option("--pitch", default=0.8, show_default=True, type=Finite(1e-3, 100), help="Pixel pitch, mm.")
@click.option("--lateral-offset", default=0.0, show_default=True, type=Finite(-1e4, 1e4),
              help="Panel shift along u for a half-fan scan, mm (RTK ProjectionOffsetX).")
@click.option("--flexmap", default="linac", show_default=True,
              help="Flexmap preset ('linac', 'carm', 'none') or a JSON file of channel terms (docs/GEOMETRY.md).")
@click.option("--flex-scale", default=1.0, show_default=True, type=Finite(0, 100), help="Scale every flexmap amplitude.")
@phantom_pose_options
@library_option("--i0", default=".simulate:SimulationSettings.i0", show_default=True, type=Finite(1.0, I0_MAX),
                help="Bare-beam photons per pixel: intensity scale and dose.")
@click.option("--no-noise", is_flag=True, help="Write expected values (no Poisson noise).")
@click.option("--kind", type=click.Choice(["intensity", "line-integral"]), default="intensity", show_default=True,
              help="Write intensities (counts) or line integrals -ln(I/I0).")
@library_option("--blur", default=".simulate:SimulationSettings.blur_sigma_px", show_default=True, type=Finite(0),
                help="Gaussian detector blur, standard deviation in pixels.")
@library_option("--supersample", default=".simulate:SimulationSettings.ss_sphere", show_default=True,
                type=Finite(1, 32, integer=True), help="Rays per pixel side over BB shadows.")
@library_option("--seed", default=".simulate:SimulationSettings.seed", show_default=True,
                type=Finite(0, 2 ** 63 - 1, integer=True), help="Seed for noise and jitter.")
@common_options
def simulate(phantom, views, arc, start_deg, direction, sid, sdd, cols, rows, pitch, lateral_offset, flexmap,
             flex_scale, phantom_offset, phantom_tilt, i0, no_noise, kind, blur, supersample, seed,
             output, force, quiet, as_json):
    """Render projections of a phantom with exact analytic line integrals and known truth.

    The scan file holds the projections, the nominal (ideal) orbit and, under /truth, the true
    orbit (nominal + flexmap) with every BB's exact projected centre. Same command, same file.

    \b
    Example:
      cbctcal simulate --views 360 --flexmap linac --i0 1e5 -o scan.h5
      cbctcal simulate --views 90 --cols 256 --rows 256 --pitch 1.6 --flexmap carm -o small.h5
    """
    from .geometry import Detector, circular_orbit
    from .phantom import load_phantom
    from .io import check_outputs
    from .simulate import SimulationSettings, simulate_scan

    check_outputs([output], [_phantom_file(phantom), flexmap], force)
    ph = _posed(load_phantom(phantom), phantom_offset, phantom_tilt)
    det = Detector(cols, rows, pitch, pitch)
    nominal = circular_orbit(views, det, sid=sid, sdd=sdd, arc_deg=arc, start_deg=start_deg,
                             lateral_offset=lateral_offset, direction=1 if direction == "ccw" else -1)
    flex = _load_flex(flexmap)
    if flex_scale != 1.0:
        flex = flex.scaled(flex_scale)
    settings = SimulationSettings(i0=i0, noise=not no_noise, kind=kind.replace("-", "_"), blur_sigma_px=blur,
                                  seed=seed, ss_sphere=supersample)
    with progress_bar(views, "simulate", quiet or as_json) as adv:
        summary = simulate_scan(output, ph, nominal, flex, settings, force=force, progress=adv,
                                command=command_provenance())
    report(summary, as_json=as_json, quiet=quiet, title=f"cbctcal simulate -> {output}")
    warn(summary["warnings"], as_json=as_json)
    if not as_json and not quiet:
        from .summary import flexmap_table

        flexmap_table(summary["flexmap_peak"], title=f"true flexmap '{summary['flexmap']}' (peak |deviation|)")


def _defect_summary(path) -> dict:
    """A scan's defect map for `info`: ``defect_pixels`` (total), ``defects_by_cause`` (a line) and
    ``defects`` (the counts per cause); nothing when the scan has no map."""
    from .io import read_scan_info

    info = read_scan_info(path)
    if info.defects is None:
        return {}
    counts = {"total": int(info.defects.sum()), **{k: int(v) for k, v in info.defect_counts.items() if k != "total"}}
    causes = ", ".join(f"{v} {k}" for k, v in counts.items() if k != "total" and v) or "none"
    return {"defect_pixels": counts["total"],
            "defect_fraction": counts["total"] / info.defects.size,
            "defects_by_cause": causes, "defects": counts}


@main.command()
@click.argument("file", type=click.Path(path_type=Path))
@common_options(output=None, quiet_help="Check the file only; print nothing.")
def info(file, as_json, quiet):
    """Check a cbctcal file and summarise it: kind, provenance, orbit, phantom, true flexmap.

    Any cbctcal file: a scan, a BB file, a flexmap, a volume (HDF5) or a phantom (JSON).

    \b
    Example:
      cbctcal info sample_data/scan_small.h5
      cbctcal info scan.h5 --json | jq .flexmap_peak
      cbctcal info flexmap.h5 --json | jq .views_filled
    """
    from .summary import file_summary, flexmap_table

    summary = file_summary(file)
    if summary.get("schema") == "cbctcal-scan":
        summary = {**summary, **_defect_summary(file)}
    report(summary, as_json=as_json, quiet=quiet, title=f"{file}")
    if not as_json and not quiet and "flexmap_peak" in summary:
        flexmap_table(summary["flexmap_peak"], title="true flexmap (peak |deviation| over the orbit)")


@main.command()
@click.argument("bbs", type=click.Path(path_type=Path))
@library_option("--method", type=click.Choice(["refine", "cho", "dlt", "smooth", "single-bb"]),
                default=".calibrate:calibrate_file(method)", show_default=True,
                help="refine: per-view Levenberg-Marquardt from Cho's closed form (from the DLT for a phantom "
                     "without two rings, or if Cho fails), with standard errors; cho: closed form only "
                     "(two-ring phantoms); dlt: normalised DLT; smooth: whole orbit as Fourier series "
                     "in gantry angle (order by cross-validation; steps and deviating views detected); "
                     "single-bb: detector shifts from one BB (Fahrig & Holdsworth 2000), for comparison.")
@click.option("--bb", type=Finite(0, 100000, integer=True), default=None, help="BB index for single-bb (default: nearest the isocentre).")
@library_option("--max-rms", default=".calibrate:calibrate(max_rms_px)", show_default=True, type=Finite(0, 1e6),
                help="Flag a view whose BB residual RMS exceeds this, px.")
@library_option("--max-chi2", default=".calibrate:calibrate(max_chi2_dof)", show_default=True, type=Finite(0, 1e12),
                help="Flag a view whose reduced chi-square (residual/sigma) exceeds this.")
@click.option("--no-robust", is_flag=True, help="Plain least squares (no Huber down-weighting of outlier BBs).")
@click.option("--no-subpixel-bias", is_flag=True,
              help="refine/smooth: do not measure and remove the BB centres' sub-pixel phase bias from the fit's "
                   "residuals (see docs/CALIBRATE.md).")
@click.option("--phantom", default=None,
              help="Phantom by name or .json path instead of the one in the BB file (e.g. one measured by "
                   "`cbctcal phantom measure`); same BBs and labels.")
@click.option("--refine-phantom", type=click.Choice(["always", "auto"]), is_flag=False, flag_value="always",
              default=None, metavar="[auto]",
              help="Also measure the phantom: joint bundle adjustment of every view and the 3-D BB positions "
                   "(gauge: the phantom's centroid and orientation, scale from the best similarity of all BBs to "
                   "the drawing or --known-distance), the drawing a prior of its fabrication tolerance, narrowed to the "
                   "BBs' scatter about the drawing that the data show. '--refine-phantom auto': "
                   "test the drawing against the data first (chi-square, p-value) and keep it when they agree. "
                   "For home-made or knocked phantoms. See docs/CALIBRATE.md.")
@click.option("--fabrication-tolerance", type=FiniteOr(("inf",), Finite(0, 1000)), default=None, metavar="MM",
              cls=_LibraryHelp, help_values={"fab": ".phantom:DEFAULT_FABRICATION_TOLERANCE_MM"},
              help="With --refine-phantom: how far a BB may be from the drawing, one sigma per coordinate, mm "
                   "(default: the phantom file's fabrication_tolerance_mm, else {fab:g}; inf: no prior).")
@click.option("--known-distance", nargs=3, default=None, metavar="I J MM",
              type=(Finite(0, 100000, integer=True), Finite(0, 100000, integer=True),
                    Finite(0, LENGTH_MAX_MM, lo_open=True)),
              help="With --refine-phantom: the scale from the distance between BBs I and J, mm (e.g. measured "
                   "with calipers) instead of the drawing's scale.")
@library_option("--max-filled-fraction", default=".calibrate:DEFAULT_MAX_FILLED_FRACTION", show_default=True,
                type=Finite(0, 1),
                help="The calibration is incomplete (exit 1) if more than this fraction of the views had to be "
                     "filled from their neighbours.")
@library_option("--max-gap", "max_gap_deg", default=".calibrate:DEFAULT_MAX_GAP_DEG", show_default=True,
                type=Finite(0, 360), help="... or if a gantry arc wider than this (deg) has no measured view.")
@common_options
@history_options
@click.pass_context
def calibrate(ctx, bbs, method, bb, max_rms, max_chi2, no_robust, no_subpixel_bias, phantom, refine_phantom,
              fabrication_tolerance, known_distance, max_filled_fraction, max_gap_deg, output, force, quiet, as_json):
    """Turn labelled BB positions (from `cbctcal detect`) into the 9-DOF geometry of every view.

    Writes a cbctcal-flexmap file: the calibrated orbit (RTK parameters, physical form, 3x4
    matrices) with per-view standard errors, residuals and flags, the orbit summary (rotation
    axis, isocentre, SID/SDD, trajectories, piercing points, phantom pose), the nominal orbit,
    and, for simulated input, the errors against the truth. Views that cannot be calibrated are
    flagged and filled from their neighbours in gantry angle: an estimate, not a measurement.

    Exit status: 0 calibrated; 1 incomplete (more than --max-filled-fraction of the views, or an
    arc wider than --max-gap, filled from neighbours: the flexmap is written, marked incomplete,
    and `export` refuses it without --allow-filled) or a measured orbit that disagrees with the
    nominal one beyond what a flexing gantry does (its turns between views by more than 10 deg, its
    distances by more than 50 mm or 5 %: the flexmap is written, the disagreement in its details);
    2 an error. See docs/CALIBRATE.md.

    \b
    Example:
      cbctcal calibrate bbs.h5 -o flexmap.h5
      cbctcal calibrate bbs.h5 --method smooth -o flexmap_smooth.h5 --json | jq .vs_truth
      cbctcal calibrate bbs.h5 --refine-phantom -o flexmap.h5 && cbctcal phantom measure flexmap.h5 -o mine.json
    """
    from .calibrate import calibrate_file, phantom_refinement
    from .io import check_outputs, read_bbs
    from .phantom import load_phantom

    check_outputs([output], [bbs, _phantom_file(phantom)], force)
    extra = {}
    if phantom:
        extra["phantom"] = load_phantom(phantom)
    extra.update(phantom_refinement(refine_phantom, known_distance, fabrication_tolerance))
    bf = read_bbs(bbs)
    with progress_bar(bf.detections.uv.shape[0], f"calibrate ({method})", quiet or as_json) as adv:
        res, head = calibrate_file(bbs, output, bbfile=bf, method=method, force=force, bb=bb,
                                   max_rms_px=max_rms, max_chi2_dof=max_chi2, robust=not no_robust,
                                   subpixel_bias=not no_subpixel_bias, progress=adv,
                                   max_filled_fraction=max_filled_fraction, max_gap_deg=max_gap_deg,
                                   command=command_provenance(), **extra)
    report(head, as_json=as_json, quiet=quiet, title=f"cbctcal calibrate ({method}) -> {output}")
    if not as_json and not quiet:
        _calibration_table(res)
        if "phantom_refinement" in head:  # which it did and why (the drawing test, the prior's width)
            pr = head["phantom_refinement"]
            click.echo(f"phantom: {pr['decision']}: {pr['why']}")
    for w in head.get("phantom_refinement", {}).get("warnings", []):  # one line each (a BB never seen)
        click.echo(f"cbctcal: warning: {w}", err=True)
    add_to_history(path=output, quiet=quiet)
    cov = res.details["coverage"]
    if not cov["complete"]:
        click.echo(f"cbctcal: warning: calibration incomplete: {cov['why_incomplete']}; {output} is written, "
                   "marked incomplete (export needs --allow-filled)", err=True)
    oc = res.details.get("orbit_check") or {}
    if not oc.get("agrees", True):
        click.echo(f"cbctcal: warning: {oc['why']}; {output} is written: check the scan's views and its nominal "
                   "geometry (angles, SID, SDD)", err=True)
    if not cov["complete"] or not oc.get("agrees", True):
        ctx.exit(1)


def _calibration_table(res) -> None:
    """Per-parameter range over views of the calibrated flexmap (deviation from nominal)."""
    from rich.console import Console
    from rich.table import Table

    from .summary import calibration_ranges

    t = Table(title="flexmap: calibrated - nominal over views (and median standard error)")
    for c in ("parameter", "min", "max", "median std err", "units"):
        t.add_column(c)
    for r in calibration_ranges(res.orbit, res.nominal, res.fits.std):
        t.add_row(r["parameter"], f"{r['min']:.4g}", f"{r['max']:.4g}", f"{r['median_std_err']:.3g}", r["units"])
    Console().print(t)
    if res.accuracy is not None:
        t2 = Table(title="against the simulated truth (after 6-DOF alignment)")
        for c in ("quantity", "RMS", "max", "units"):
            t2.add_column(c)
        for k, v in res.accuracy.items():
            if isinstance(v, dict) and "rms" in v:
                t2.add_row(k, f"{v['rms']:.4g}", f"{v['max']:.4g}" if "max" in v else "-", v.get("units", ""))
        Console().print(t2)


@main.command()
@click.argument("scan", type=click.Path(path_type=Path))
@click.option("--phantom", default=None,
              help="Phantom by name or .json path, overriding the one stored in the scan (e.g. for a real scan).")
@library_option("--min-found", default=".detect:DetectSettings.min_found", type=Finite(0, 100000, integer=True),
                help="A view needs this many BBs to be usable for calibration (view_ok) "
                     "[default: from the phantom's layout, the rule calibrate applies].")
@library_option("--min-per-ring", default=".detect:DetectSettings.min_per_ring", type=Finite(0, 100000, integer=True),
                help="... and at least this many in every ring [default: from the layout].")
@library_option("--max-tilt", default=".detect:DetectSettings.max_tilt", show_default=True, type=Finite(0, 45),
                help="Largest tilt of the phantom axis out of the panel plane searched by the pose-free start, deg.")
@library_option("--max-offset", default=".detect:DetectSettings.max_offset", show_default=True,
                type=Finite(0, 1e5, lo_open=True),
                help="Reject a centre farther than this from a projection fitted to the other BBs, px. Raise it "
                     "(e.g. 2.5) with --max-moved for a phantom whose BBs are off its file (before --refine-phantom).")
@library_option("--max-moved", default=".detect:DetectSettings.max_moved", show_default=True,
                type=Finite(0, 1e5, lo_open=True),
                help="Reject a centre that moved farther than this from the matched model's prediction, px.")
@library_option("--centres", default=".detect:DetectSettings.centres", show_default=True,
                type=type("_CentreModes", (click.Choice,), {
                    # the choices are the library's (cbctcal.detect.settings.CENTRE_MODES), read when used
                    "choices": property(lambda self: library_default(".detect.settings:CENTRE_MODES"),
                                        lambda self, v: None)})(()),
                help="How BB centres are measured: 'centroid' (windowed centroid) or 'model' (the panel's "
                     "blur estimated from the scan, each shadow fitted with the sphere's blurred projection; "
                     "docs/DETECT.md).")
@common_options
def detect(scan, phantom, min_found, min_per_ring, max_tilt, max_offset, max_moved, centres, output, force, quiet,
           as_json):
    """Find, label and localise every BB of the phantom in every projection.

    Detection is told only the phantom's layout (its file) and the scan's rough nominal
    geometry: not the phantom's pose, not the panel's rotation. A few views spread over the scan
    are aligned pose-free (any panel rotation, phantom offset, tilt, turn and magnification);
    tracking starts from the best of them and runs both ways. For each view the tube's and the
    wire's background is removed (opening along the phantom axis), shadows are segmented,
    matched and labelled (ring, index) as the phantom file defines them; the phantom's symmetry
    is resolved by the marker BB if it has one, else by the neighbouring views and the phantom
    file's pose (the summary says which). Centres are intensity-weighted centroids of the line
    integrals with a local background, with a one-sigma uncertainty. BBs that are merged with
    another shadow, off the panel, missing or rejected are NaN with a status code; views with
    too few BBs are flagged (view_ok = false) with the reason. The phantom's pose as measured
    (offset, tilts, turn about its axis, with uncertainties) is printed and stored. A panel read
    out mirrored is refused (re-import with --flip-cols or --flip-rows). The output
    (cbctcal-bbs) carries the nominal geometry and the phantom, so `cbctcal calibrate` needs only
    it. See docs/DETECT.md.

    \b
    Example:
      cbctcal detect scan.h5 -o bbs.h5
      cbctcal detect scan.h5 --phantom cho24 -o bbs.h5 --json | jq .phantom_pose
    """
    from .detect import DetectSettings, detect_file
    from .io import check_outputs, read_scan_info
    from .phantom import load_phantom

    check_outputs([output], [scan, _phantom_file(phantom)], force)
    info = read_scan_info(scan)
    ph = load_phantom(phantom) if phantom else None
    settings = DetectSettings(min_found=min_found, min_per_ring=min_per_ring, max_tilt=max_tilt,
                              max_offset=max_offset, max_moved=max_moved, centres=centres)
    with progress_bar(info.n_views, "detect", quiet or as_json) as adv:
        summary = detect_file(info, output, phantom=ph, settings=settings, force=force, progress=adv,
                              command=command_provenance())
    report(summary, as_json=as_json, quiet=quiet, title=f"cbctcal detect -> {output}")
    if not as_json and not quiet:
        for k, v in summary["status_counts"].items():
            click.echo(f"  {k}: {v}")
        for k, v in summary["rejections"].items():
            click.echo(f"  rejected/fallback - {k}: {v}")
        pose = summary.get("phantom_pose")
        if pose:
            o, so = pose["offset_mm"], pose["offset_std_mm"]
            click.echo("  phantom pose: offset " + ", ".join(f"{a:.2f}" for a in o) + " mm (+/- " +
                       ", ".join(f"{a:.2f}" for a in so) + f"), tilt about x {pose['tilt_x_deg']:.2f} "
                       f"+/- {pose['tilt_x_std_deg']:.2f} deg, about z {pose['tilt_z_deg']:.2f} +/- "
                       f"{pose['tilt_z_std_deg']:.2f} deg, turned {pose['turn_deg']:.2f} +/- {pose['turn_std_deg']:.2f} deg "
                       "about its axis" + (f" (not decided by the marker: only modulo {pose['turn_undecided_modulo_deg']:g} "
                                           "deg)" if "turn_undecided_modulo_deg" in pose else ""))
        if summary["labels"]["ambiguity"]:
            click.echo(f"  labels: {summary['labels']['ambiguity']} "
                       f"({summary['labels']['reported_as'] or 'no pose measured'})")
        bad = summary["views_not_ok_reasons"]
        if bad:
            click.echo(f"  {summary['views_not_ok']} views not usable, e.g. " +
                       "; ".join(f"view {k}: {v}" for k, v in list(bad.items())[:3]), err=True)
    warn(summary["warnings"], as_json=as_json)


@main.command()
@click.argument("scan", type=click.Path(path_type=Path))
@click.option("--geometry", default="nominal", show_default=True,
              help="'nominal' (the scan's own orbit), 'true' (a simulated scan's truth) or a FLEXMAP.h5 from calibrate.")
@click.option("--size", nargs=3, type=Finite(1, 4096, integer=True), default=None, metavar="NX NY NZ",
              help="Volume size in voxels along x, y (rotation axis), z. Default: the field of view.")
@click.option("--voxel", type=Finite(1e-3, 1000), default=None,
              help="Voxel size, mm. Default: detector pitch at the isocentre.")
@library_option("--center", nargs=3, type=Finite(-1e10, 1e10), default=".reconstruct:reconstruct_to_file(center)",
                show_default=True, metavar="X Y Z", help="Volume centre, mm.")
@library_option("--window", type=click.Choice(["ram-lak", "shepp-logan", "cosine", "hann"]),
                default=".reconstruct:reconstruct_to_file(window)", show_default=True,
                help="Apodisation window of the ramp filter.")
@library_option("--chunk", type=Finite(1, 1024, integer=True), default=".reconstruct:reconstruct_to_file(chunk)",
                show_default=True, help="Views read from the file and backprojected at a time.")
@click.option("--tiff", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Also write the axial slices as a float32 TIFF stack.")
@click.option("--slab", type=Finite(1, 4096, integer=True), default=None, metavar="N",
              help="Build the volume N voxels of y (the rotation axis) at a time, each slab written straight into "
                   "the output: memory of one slab, not the volume (projections filtered once into a temporary "
                   "file, see --scratch).")
@click.option("--scheduler", default=None, metavar="local:N|tcp://HOST:PORT",
              cls=_LibraryHelp, help_values={"slab": ".reconstruct:DEFAULT_SLAB"},
              help="Backproject the slabs as Dask tasks: N local worker processes, or a running Dask scheduler "
                   "(its workers must read --scratch). Needs pip install 'cbctcal[dask]'. Slabs of {slab} unless --slab.")
@click.option("--scratch", type=click.Path(file_okay=False, path_type=Path), default=None,
              cls=_LibraryHelp, help_values={"slab": ".reconstruct:DEFAULT_SLAB"},
              help="Folder for the slab path's filtered projections (views x rows x cols float32, removed at "
                   "the end). Default: beside the output. Implies slabs (of {slab} unless --slab).")
@common_options
def reconstruct(scan, geometry, size, voxel, center, window, chunk, tiff, slab, scheduler, scratch, output, force,
                quiet, as_json):
    """FDK reconstruction of a scan with the geometry of every view as given.

    The result is attenuation per mm in a cbctcal-volume file (array z, y, x; rotation axis y, so
    an axial slice is volume[:, j, :]). Projections are streamed from the scan in chunks of views.

    \b
    Example:
      cbctcal reconstruct scan.h5 --geometry nominal -o vol_nominal.h5
      cbctcal reconstruct scan.h5 --geometry flexmap.h5 --size 256 256 256 --voxel 0.5 -o vol.h5
      cbctcal reconstruct scan.h5 --size 1024 1024 1024 --slab 32 --scheduler local:2 -o vol.h5
    """
    from .io import check_outputs, read_scan_info
    from .reconstruct import reconstruct_to_file

    check_outputs([output, tiff], [scan, geometry], force)
    slabs = slab is not None or scheduler is not None or scratch is not None
    total = None if slabs else read_scan_info(scan).n_views  # slabs: the library gives their number
    with progress_bar(total, "reconstruct (slabs)" if slabs else "reconstruct", quiet or as_json) as adv:
        summary = reconstruct_to_file(scan, output, geometry=geometry, size=size, voxel=voxel, center=center,
                                      window=window, chunk=chunk, tiff=tiff, force=force, progress=adv,
                                      slab=slab, scheduler=scheduler, scratch=scratch, command=command_provenance())
    report(summary, as_json=as_json, quiet=quiet, title=f"cbctcal reconstruct -> {output}")
    warn(summary["warnings"], as_json=as_json)


def _phantom_file(spec):
    """The file a --phantom NAME_OR_PATH reads (a name is a file in phantoms/), for the output check."""
    if spec is None:
        return None
    from .phantom import phantom_path

    return phantom_path(spec)


def _import_inputs(paths, fmt: str) -> list:
    """The files `import` will read from FILES (folders expanded), for the output check; as given
    when they cannot be expanded (the importer then says why)."""
    from .importers import expand_inputs

    try:
        return expand_inputs(list(paths), fmt) if paths else []
    except CbctcalError:
        return list(paths)


def _check_raw_options(inputs, fmt: str, given: dict) -> None:
    """Options of raw files given for files that are not raw (a TIFF or HIS file knows its own frame
    size and header) are an error, not ignored."""
    from .importers import detect_format

    given = [k for k, v in given.items() if v]
    if not given:
        return
    for p in inputs:
        if Path(p).is_file():
            kind = detect_format(Path(p), fmt)
            if kind != "raw":
                raise CbctcalError(f"{', '.join(given)}: for raw files only, and {p} is {kind.upper()} (its frame "
                                   "size and header come from the file; drop the option, or give --format raw)")


def _parse_lag(text):
    """``--lag a1[,a2...]``: the coefficients (checked by :func:`cbctcal.importers.check_lag`), None
    when not given."""
    if text is None:
        return None
    from .importers import ImportFormatError, check_lag

    try:
        vals = [float(t) for t in str(text).replace(" ", "").split(",")]
    except ValueError:
        raise ImportFormatError(f"--lag {text!r}: give the coefficients as numbers a1[,a2...], e.g. 0.03,0.01") from None
    return check_lag(vals)


def _load_flex(spec: str):
    from .geometry import FlexModel

    return FlexModel.from_spec(spec)


# -- interoperability: import / export / compare (issue 7) ---------------------------------

@main.command(name="import")
@click.argument("files", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--phantom", required=True, help="The phantom scanned: a name (file in phantoms/) or a .json path.")
@phantom_pose_options
@library_option("--format", "fmt", type=click.Choice(["auto", "tiff", "raw", "his", "hnd", "hnc", "xim", "dicom"]),
                default=".importers:import_scan(fmt)", show_default=True,
                help="Input format; auto: by extension (.tif/.tiff, .his, .hnd, .hnc, .xim, .dcm), else by content "
                   "(TIFF, HIS, XIM and DICOM magic numbers), else raw. DICOM needs pydicom (cbctcal[dicom]).")
@click.option("--raw-shape", nargs=2, type=Finite(1, 1 << 20, integer=True), default=None, metavar="ROWS COLS",
              help="Raw files: frame size (rows x columns).")
@library_option("--raw-dtype", type=click.Choice(["uint8", "uint16", "int16", "uint32", "int32", "float32", "float64"]),
                default=".importers:RawSpec.dtype", show_default=True, help="Raw files: pixel type.")
@library_option("--raw-endian", type=click.Choice(["little", "big"]), default=".importers:RawSpec.endian",
                show_default=True, help="Raw files: byte order.")
@library_option("--raw-header", type=Finite(0, 1 << 62, integer=True), default=".importers:RawSpec.header",
                show_default=True, help="Raw files: bytes to skip at the start of each file.")
@library_option("--raw-frame-header", type=Finite(0, 1 << 62, integer=True), default=".importers:RawSpec.frame_header",
                show_default=True, help="Raw files: bytes to skip before every frame (a per-frame header).")
@click.option("--kind", type=click.Choice(["intensity", "line-integral"]), default="intensity", show_default=True,
              help="What the files hold: detector counts, or line integrals -ln(I/I0).")
@click.option("--i0", type=Finite(0, I0_MAX, lo_open=True), default=None,
              help="Bare-beam counts per pixel (intensity). Default with --flat: median(flat - dark).")
@click.option("--dark", multiple=True, type=click.Path(path_type=Path),
              help="Dark field file(s) or folder, same format; frames are averaged. Repeatable.")
@click.option("--flat", multiple=True, type=click.Path(path_type=Path),
              help="Flat (bare-beam) field file(s) or folder, same format; frames are averaged. Repeatable.")
@click.option("--defect-map", "defect_map", type=click.Path(path_type=Path), default=None, metavar="FILE",
              help="Defective pixels: a TIFF or .npy mask the size of a frame as read (before --flip-rows/--flip-cols), "
                   "nonzero = defective; OR-ed with the map measured from --dark/--flat (dead, bright, hot, noisy). "
                   "Defects are interpolated in the stored projections and left out of the BB fits.")
@click.option("--lag", "lag", default=None, metavar="A1[,A2...]",
              help="Panel lag: frame n reads a_k of frame n-k's signal (y_n = (1 - sum a) x_n + sum a_k x_(n-k)); "
                   "removed recursively in the order the frames are given, after the dark and before the gain. "
                   "Each a_k >= 0, sum < 1. See docs/INTEROP.md.")
@click.option("--flip-rows", is_flag=True, help="Reverse the row order (so that row 0 is at the top, world +y down).")
@click.option("--flip-cols", is_flag=True, help="Reverse the column order.")
@click.option("--pitch", type=Finite(1e-4, 100), default=None,
              help="Pixel pitch (RTK projection spacing), mm. Default: the frames' headers (Varian, DICOM), or "
                   "409.6 mm / size with --elekta-frames (as RTK reads HIS); required for the others.")
@click.option("--pitch-v", type=Finite(1e-4, 100), default=None, help="Row pitch if it differs, mm.")
@click.option("--origin", nargs=2, type=Finite(-LENGTH_MAX_MM, LENGTH_MAX_MM), default=None, metavar="U V",
              help="RTK projection origin: detector coordinate of pixel (0, 0), mm. Default: panel centred on (0, 0).")
@click.option("--rtk-geometry", type=click.Path(path_type=Path), default=None,
              help="Nominal geometry from an RTK ThreeDCircularProjectionGeometry XML file (instead of the flags below).")
@click.option("--varian-xml", type=click.Path(path_type=Path), default=None,
              help="Varian OBI (.hnd/.hnc): the acquisition's XML information file; the geometry comes from it and the "
                   "frames' headers (RTK's VarianObiGeometryReader).")
@click.option("--scan-xml", type=click.Path(path_type=Path), default=None,
              help="Varian TrueBeam/ProBeam (.xim): Scan.xml; the geometry comes from it and the frames' properties "
                   "(RTK's VarianProBeamGeometryReader).")
@click.option("--elekta-frames", type=click.Path(path_type=Path), default=None,
              help="Elekta XVI (.his): _Frames.xml; per-frame gantry angle and U/V centre "
                   "(RTK's ElektaXVI5GeometryXMLFileReader). Flags given with a vendor file override single values.")
@library_option("--dicom-increments", type=click.Choice(["relative", "steps"]),
                default=".importers:GeometrySpec.dicom_increments", show_default=True,
              help="DICOM frames whose positioner gives the angles (used when no --rtk-geometry/--start/--step): "
                   "PositionerPrimary/SecondaryAngleIncrement holds each frame's angle from the first (relative) or "
                   "the change from frame to frame (steps). See docs/INTEROP.md.")
@click.option("--sid", type=Finite(1, LENGTH_MAX_MM), default=None, help="Source to isocentre, mm.")
@click.option("--sdd", type=Finite(1, LENGTH_MAX_MM), default=None, help="Source to detector, mm.")
@click.option("--start", "start_deg", type=Finite(-ANGLE_MAX_DEG, ANGLE_MAX_DEG), default=0.0, show_default=True,
              help="First gantry angle, degrees.")
@click.option("--step", "step_deg", type=Finite(-360, 360), default=None, help="Gantry step per projection, degrees [default: 360/N].")
@click.option("--angles", "angles_file", type=click.Path(path_type=Path), default=None,
              help="Text file of gantry angles, degrees, one per projection (overrides --start/--step).")
@click.option("--direction", type=click.Choice(["ccw", "cw"]), default="ccw", show_default=True,
              help="ccw: gantry angle increasing (RTK sense); cw: decreasing.")
@click.option("--detector-offset", nargs=2, type=Finite(-1e4, 1e4), default=(0.0, 0.0), show_default=True,
              metavar="DX DY",
              help="Panel offset, mm (RTK ProjectionOffsetX/Y; DX for a half-fan scan).")
@common_options
def import_(files, phantom, phantom_offset, phantom_tilt, fmt, raw_shape, raw_dtype, raw_endian, raw_header,
            raw_frame_header, kind,
            i0, dark, flat, flip_rows, flip_cols, pitch, pitch_v, origin, rtk_geometry, sid, sdd, start_deg, step_deg,
            angles_file, direction, detector_offset, varian_xml, scan_xml, elekta_frames, output, force, quiet,
            as_json, dicom_increments, defect_map, lag):
    """Make a scan file from a real imager's projections: TIFF, raw, HIS, Varian HND/HNC/XIM, DICOM.

    FILES are files or folders (a folder's files of its one format, TIFF, HIS, HND, HNC, XIM or DICOM,
    are taken in natural order; a folder of several formats needs --format). The nominal geometry
    comes from flags (a circular orbit), from an RTK geometry
    XML file, or from the machine's own files (--varian-xml, --scan-xml, --elekta-frames). The
    scan file works with detect, calibrate and reconstruct like a simulated one. See docs/INTEROP.md.

    \b
    Example:
      cbctcal import proj/ --phantom cho24 --pitch 0.8 --sid 1000 --sdd 1536 -o scan.h5
      cbctcal import scan.raw --raw-shape 512 512 --raw-dtype float32 --kind line-integral \\
          --pitch 0.8 --rtk-geometry geometry.xml --phantom cho24 -o scan.h5
      cbctcal import frames/*.his --dark dark.his --flat flat.his --pitch 0.8 --sid 1000 --sdd 1536 \\
          --angles angles.txt --phantom cho24 -o scan.h5
      cbctcal import Acquisitions/ --scan-xml Scan.xml --flat Calibrations/Air/Filter.xim \\
          --phantom cho24 -o scan.h5
    """
    from .importers import GeometrySpec, RawSpec, import_scan
    from .phantom import load_phantom

    if rtk_geometry is not None and (sid is not None or sdd is not None or angles_file is not None
                                     or step_deg is not None or start_deg != 0.0 or any(detector_offset)):
        raise CbctcalError("--rtk-geometry gives the whole orbit; drop --sid/--sdd/--start/--step/--angles/--detector-offset")
    vendor = [(name, path) for name, opt, path in (("varian-obi", "--varian-xml", varian_xml),
                                                    ("varian-probeam", "--scan-xml", scan_xml),
                                                    ("elekta-xvi", "--elekta-frames", elekta_frames)) if path is not None]
    if len(vendor) > 1 or (vendor and rtk_geometry is not None):
        raise CbctcalError("give one geometry file: --rtk-geometry, --varian-xml, --scan-xml or --elekta-frames")
    if vendor and (step_deg is not None or start_deg != 0.0):
        raise CbctcalError("--start/--step: the vendor's files give each frame's angle; override them with --angles FILE")
    offset_given = click.get_current_context().get_parameter_source("detector_offset") == \
        click.core.ParameterSource.COMMANDLINE
    from .io import check_outputs

    lag_coefficients = _parse_lag(lag)
    inputs = _import_inputs(files, fmt)
    check_outputs([output], [*inputs, *_import_inputs(dark, fmt), *_import_inputs(flat, fmt),
                             rtk_geometry, angles_file, varian_xml, scan_xml, elekta_frames, _phantom_file(phantom),
                             defect_map],
                  force)
    _check_raw_options(inputs, fmt, {"--raw-shape": raw_shape, "--raw-header": raw_header,
                                     "--raw-frame-header": raw_frame_header})
    ph = _posed(load_phantom(phantom), phantom_offset, phantom_tilt)
    geo = GeometrySpec(pitch, pitch_v or pitch, tuple(origin) if origin else None,
                       str(rtk_geometry) if rtk_geometry else None, sid, sdd, start_deg, step_deg,
                       str(angles_file) if angles_file else None, 1 if direction == "ccw" else -1, tuple(detector_offset),
                       vendor[0][0] if vendor else None, str(vendor[0][1]) if vendor else None, offset_given,
                       dicom_increments=dicom_increments)
    raw = (RawSpec(raw_shape[0], raw_shape[1], raw_dtype, raw_endian, raw_header, raw_frame_header)
           if raw_shape else None)
    with progress_bar(None, "import", quiet or as_json) as adv:
        summary = import_scan(files, output, ph, geo, fmt=fmt, raw=raw, kind=kind.replace("-", "_"), i0=i0,
                              dark=list(dark) or None, flat=list(flat) or None, flip_rows=flip_rows,
                              flip_cols=flip_cols, force=force, progress=adv, command=command_provenance(),
                              defect_file=defect_map, lag=lag_coefficients)
    report(summary, as_json=as_json, quiet=quiet, title=f"cbctcal import -> {output}")
    warn(summary["warnings"], as_json=as_json)


@main.command(name="export")
@click.argument("flexmap", type=click.Path(path_type=Path))
@click.option("--format", "fmt", type=click.Choice(["rtk", "astra", "tigre", "matrices", "csv"]), required=True,
              help="rtk: RTK geometry XML v3; astra: cone_vec vectors (.npy + .txt); tigre: per-angle arrays (.npz); "
                   "matrices: 3x4 per view (.npy + .txt); csv: the 9 parameters and physical quantities per view.")
@library_option("--matrix-units", type=click.Choice(["px", "mm"]), default=".export:export(matrix_units)",
                show_default=True, help="matrices: to pixel indices (as in cbctcal files) or to detector mm (RTK's GetMatrix).")
@click.option("--allow-filled", is_flag=True,
              help="Export a flexmap with views filled from their neighbours (estimates, not measurements); "
                   "CSV, matrices and ASTRA text, the RTK comment and TIGRE's meta then name them.")
@common_options
def export_(flexmap, fmt, matrix_units, allow_filled, output, force, quiet, as_json):
    """Write a calibrated geometry (a flexmap file, or a scan's nominal one) for other software.

    Two-file formats write OUT's stem with both suffixes (-o geo gives geo.npy and geo.txt).
    Conventions (axes, units, image orientation) for each format: docs/INTEROP.md.

    \b
    Example:
      cbctcal export flexmap.h5 --format rtk -o geometry.xml
      rtkfdk -p . -r 'proj.*mha' -g geometry.xml -o vol.mha     # images' origin/spacing: see the XML comment
      cbctcal export flexmap.h5 --format astra -o astra_vectors
      cbctcal export flexmap.h5 --format csv -o flexmap.csv
    """
    from .export import export, output_paths
    from .io import check_outputs

    check_outputs(output_paths(fmt, output), [flexmap], force)
    summary = export(flexmap, fmt, output, force=force, matrix_units=matrix_units, allow_filled=allow_filled)
    report(summary, as_json=as_json, quiet=quiet, title=f"cbctcal export ({fmt})")
    if summary["views_filled"] and not as_json:
        click.echo(f"cbctcal: warning: {summary['views_filled']} views filled from neighbours exported "
                   f"(views {summary['filled_views']}): estimates, not measurements", err=True)


@main.command(name="compare")
@click.argument("baseline", type=click.Path(path_type=Path))
@click.argument("tonight", type=click.Path(path_type=Path))
@library_option("--tol-mm", default=".compare:DEFAULT_TOL_MM", show_default=True, type=Finite(0, 1e4, lo_open=True),
                help="Tolerance for positions and the reprojection shift at the isocentre, mm.")
@library_option("--tol-deg", default=".compare:DEFAULT_TOL_DEG", show_default=True, type=Finite(0, 360, lo_open=True),
                help="Tolerance for angles, degrees.")
@library_option("--smooth", "smooth_deg", default=".compare:DEFAULT_SMOOTH_DEG", show_default=True,
                type=Finite(0, 360),
                help="Moving-average window over gantry angle for the per-quantity drift, degrees (0: none).")
@click.option("--no-align", is_flag=True,
              help="Do not align tonight's orbit rigidly to the baseline (only if the phantom sits in a fixed mount).")
@click.option("--strict", is_flag=True,
              help="Let every quantity decide the verdict, the poorly determined along-beam ones and RTK parameters too.")
@library_option("--max-filled-fraction", default=".calibrate:DEFAULT_MAX_FILLED_FRACTION", show_default=True,
                type=Finite(0, 1),
                help="Fail if more than this fraction of either flexmap's views was filled from neighbours "
                     "(not measured: never compared).")
@library_option("--max-gap", "max_gap_deg", default=".calibrate:DEFAULT_MAX_GAP_DEG", show_default=True,
                type=Finite(0, 360),
                help="Fail if either flexmap has a gantry arc wider than this (deg) without a measured view.")
@click.option("--vendor", is_flag=True,
              help="BASELINE is the vendor's own correction (2 DOF: panel offsets per view): a scan file imported "
                   "with --varian-xml, --scan-xml or --elekta-frames, or a flexmap (its /nominal); TONIGHT is the "
                   "cbctcal flexmap calibrated from that scan.")
@common_options(output=("--table",), required=False, output_help="Also write the per-view drift (raw and smoothed) as CSV.",
                force_help="Overwrite an existing --table file.", quiet_help="Print nothing; the exit code says it.",
                json_help="Print the verdict and every check as JSON on stdout.")
@history_options
@click.pass_context
def compare_(ctx, baseline, tonight, tol_mm, tol_deg, smooth_deg, no_align, strict, max_filled_fraction, max_gap_deg,
             table, force, quiet, as_json, vendor=False):
    """Has the machine drifted? Compare tonight's flexmap with a baseline flexmap.

    The baseline is interpolated at tonight's gantry angles, tonight's orbit is aligned rigidly
    to it (phantom placement), then held-out points are reprojected with both (shift in mm at the
    isocentre) and every quantity's drift is checked per gantry angle against the tolerances,
    with its standard error from both flexmaps' covariances (and the data's own scatter): DRIFT
    only when over the tolerance with 99 % confidence (corrected for the quantities and gantry
    positions looked at), PASS when within it with that confidence, otherwise INCONCLUSIVE (the
    calibrations are too noisy to judge the tolerance). Views filled from neighbours are not
    measured: never compared, and their share and largest gap are checks of their own. Flexmaps from different panels (pitch, size) are compared in mm.

    Exit status: 0 within tolerance, 1 drift, inconclusive (or too few views measured), 2 error
    (unreadable or incomparable input).

    \b
    Example:
      cbctcal compare baseline.h5 tonight.h5 || echo "machine drifted"
      cbctcal compare baseline.h5 tonight.h5 --json --table drift.csv > verdict.json
      cbctcal compare scan.h5 flexmap.h5 --vendor     # the vendor's own correction against cbctcal's
    """
    from .compare import compare_flexmaps, write_drift_table
    from .io import check_outputs

    check_outputs([table], [baseline, tonight], force)
    kw = dict(tol_mm=tol_mm, tol_deg=tol_deg, smooth_deg=smooth_deg, align=not no_align, strict=strict,
              max_filled_fraction=max_filled_fraction, max_gap_deg=max_gap_deg)
    if vendor:
        from .vendor.correction import compare_with_vendor

        c = compare_with_vendor(tonight, baseline, **kw)
    else:
        c = compare_flexmaps(baseline, tonight, **kw)
    if table is not None:
        write_drift_table(table, c, force=force)
    s = c.summary
    if as_json:
        emit_json(s)
    elif not quiet:
        from rich.console import Console
        from rich.table import Table

        t = Table(title=f"cbctcal compare: {baseline} -> {tonight} ({s['views_compared']} views)")
        for col in ("check", "value +/- error", "tolerance", "at gantry", "verdict"):
            t.add_column(col)
        words = {"pass": ("PASS", "ok"), "drift": ("DRIFT", "over (info)"), "inconclusive": ("INCONCLUSIVE", "? (info)")}
        for ch in s["checks"]:
            state = ch.get("verdict")
            if state in words:
                decides = ch["gating"] or (ch.get("judged_for_drift") and state == "drift")
                verdict = words[state][0 if decides else 1] + (" (mean)" if ch.get("decided_by") == "orbit mean"
                                                               and state == "drift" else "")
            else:
                verdict = ("PASS" if ch["passed"] else "FAIL") if ch["gating"] else ("ok" if ch["passed"] else "over (info)")
            at = ch["at_gantry_deg"]
            err = ch.get("error")
            t.add_row(ch["name"], f"{ch['value']:.3g}" + (f" +/- {err:.2g}" if err is not None else "") + f" {ch['units']}",
                      f"{ch['tolerance']:g} {ch['units']}", f"{at:.1f} deg" if at is not None and at == at else "-",
                      verdict)
        Console().print(t)
        for ch in s["checks"]:
            if ch.get("decided_by") == "orbit mean" and ch.get("verdict") == "drift":
                click.echo(f"  {ch['name']}: its orbit mean {ch['orbit_mean']:+.3g} +/- {ch['orbit_mean_error']:.2g} "
                           f"{ch['units']} is over the tolerance with confidence (a constant offset)")
        al = s["alignment"]
        if al.get("applied"):
            click.echo(f"  phantom placement (rigid alignment): {al['rotation_deg']:.3f} deg, translation "
                       + ", ".join(f"{x:.2f}" for x in al["translation_mm"]) + " mm")
        if vendor:
            from .vendor.correction import vendor_lines

            for line in vendor_lines(s):
                click.echo(line)
        named = s["failed"] or (s["inconclusive"] if s["verdict"] == "inconclusive" else [])
        click.echo(f"  verdict: {s['verdict'].upper()}" + (f" ({', '.join(named)})" if named else ""))
        if s.get("inconclusive_reason"):
            click.echo(f"  {s['inconclusive_reason']}")
    add_to_history(to_doc=c.summary.to_dict, kind="compare", quiet=quiet)
    ctx.exit(0 if c.passed else 1)


@main.command(name="report")
@click.argument("flexmap", type=click.Path(path_type=Path), required=False)
@click.option("--bbs", type=click.Path(path_type=Path), default=None,
              help="A BB file (cbctcal-bbs from detect): what detection found, drawn over the best, the worst and "
                   "the flagged views' projections, and its summary. Without FLEXMAP: a detection-only report.")
@click.option("--baseline", type=click.Path(path_type=Path), default=None,
              help="Baseline flexmap: adds the drift check (as cbctcal compare) and its plot.")
@click.option("--scan", type=click.Path(path_type=Path), default=None,
              help="The scan calibrated (provenance); with --bbs, the projections to draw [default: the scan the "
                   "BB file names].")
@click.option("--volume", type=click.Path(path_type=Path), default=None,
              help="A reconstruction (cbctcal-volume): slices through the wire and the BB rings.")
@click.option("--qa", "qa_json", type=click.Path(path_type=Path), default=None,
              help="The JSON written by cbctcal qa: its measurements and MTF.")
@click.option("--png-dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Folder for the PNG figures [default: <output stem>_figures beside the HTML].")
@library_option("--tol-mm", default=".compare:DEFAULT_TOL_MM", show_default=True, type=Finite(0, 1e4, lo_open=True),
                help="Drift tolerance for positions, mm (with --baseline).")
@library_option("--tol-deg", default=".compare:DEFAULT_TOL_DEG", show_default=True, type=Finite(0, 360, lo_open=True),
                help="Drift tolerance for angles, degrees (with --baseline).")
@common_options
def report_(flexmap, bbs, baseline, scan, volume, qa_json, png_dir, tol_mm, tol_deg, output, force, quiet, as_json):
    """Write a self-contained HTML report (figures embedded) and its PNG figures.

    The flexmap against gantry angle, per-view residuals and flags, and, when given, the drift
    against a baseline, slices of a reconstruction, the qa measurements; a pass/fail table of every
    check and the provenance (path, SHA-256, command, time) of every input.

    With --bbs: what detection found. For the best and the worst usable view and every flagged
    view (a dozen at most), the projection with each BB marked by status (found, merged, rejected,
    missing, off the panel) and labelled (ring, index), the fitted projection of the phantom over
    it and why a flagged view is not usable; a table of usable views, BB status counts and
    rejection reasons. FLEXMAP may then be left out (a detection-only report, e.g. before
    calibrating). The BB file, the flexmap and the scan must describe one scan (same views,
    panel, angles), or the report is refused.

    \b
    Example:
      cbctcal report flexmap.h5 -o report.html
      cbctcal report --bbs bbs.h5 -o detect.html
      cbctcal report tonight.h5 --bbs bbs.h5 --baseline baseline.h5 --volume vol.h5 --qa qa.json -o qa.html
    """
    from .io import check_outputs
    from .report import write_report

    check_outputs([output], [flexmap, bbs, baseline, scan, volume, qa_json], force)
    summary = write_report(flexmap, output, baseline=baseline, scan=scan, volume=volume, qa=qa_json, bbs=bbs,
                           png_dir=png_dir, force=force, compare_kw={"tol_mm": tol_mm, "tol_deg": tol_deg})
    report(summary, as_json=as_json, quiet=quiet, title=f"cbctcal report -> {output}")


@main.group(name="phantom")
def phantom_group():
    """A phantom measured by `calibrate --refine-phantom`: write it as a phantom file, compare two.

    \b
    Example:
      cbctcal calibrate bbs.h5 --refine-phantom -o flexmap.h5
      cbctcal phantom measure flexmap.h5 -o my-phantom.json
      cbctcal phantom diff my-phantom.json my-phantom-after-knock.json
    """


@phantom_group.command(name="measure")
@click.argument("flexmaps", nargs=-1, required=True, type=click.Path(path_type=Path), metavar="FLEXMAP...")
@library_option("--tol", "tol_mm", default=".phantom_measure:write_measured_phantom(tol_mm)", show_default=True,
                type=Finite(0, 1000, lo_open=True),
                help="With several FLEXMAPs: refuse if a BB of one scan is further than this (mm, and 4 sigma) "
                   "from the pooled position (the phantom changed between the scans).")
@common_options
def phantom_measure(flexmaps, tol_mm, output, force, quiet, as_json):
    """Write the BBs measured in FLEXMAP (from `calibrate --refine-phantom`) as a phantom file.

    The file (schema cbctcal-phantom, kind bb-list, in the phantom's own frame) keeps the tube,
    wires, materials and pose of the phantom it was measured from, adds each BB's one-sigma
    uncertainty (std_mm), and can be given as --phantom to detect and calibrate later scans.

    Several FLEXMAPs (scans of the same phantom, each calibrated with --refine-phantom against the
    same phantom file and gauge) are pooled with their joint covariances. One scan's measurement
    costs a later calibration's along-beam and tilt parameters about 1.7x their perfect-phantom
    error (the Cramer-Rao bound). K scans bring the bound to sqrt(1 + 2/K); in the simulated bench,
    with detected centres, the measured ratio stayed at 1.3-1.45 (docs/CALIBRATE.md).

    \b
    Example:
      cbctcal phantom measure flexmap.h5 -o my-phantom.json
      cbctcal calibrate bbs_next_week.h5 --phantom my-phantom.json -o flexmap2.h5
      cbctcal phantom measure night-*.h5 -o my-phantom.json   # pooled over the nightly scans
    """
    from .io import check_outputs
    from .phantom_measure import write_measured_phantom

    check_outputs([output], flexmaps, force)
    summary = write_measured_phantom(list(flexmaps), output, force=force, tol_mm=tol_mm)
    report(summary, as_json=as_json, quiet=quiet, title=f"cbctcal phantom measure -> {output}")


@phantom_group.command(name="diff")
@click.argument("a")
@click.argument("b")
@library_option("--tol", "tol_mm", default=".phantom_measure:phantom_diff(tol_mm)", show_default=True,
                type=Finite(0, 1000, lo_open=True),
                help="A BB moved if its displacement exceeds this (mm) and 3 sigma of the files' uncertainties.")
@common_options(output=None, quiet_help="Print nothing; the exit status says (1 if a BB moved).")
def phantom_diff(a, b, tol_mm, as_json, quiet):
    """Show which BBs moved between phantom files A and B (after a robust rigid alignment).

    Exit status 0 when no BB moved, 1 when some did, 2 on bad input.

    \b
    Example:
      cbctcal phantom diff my-phantom.json my-phantom-after-knock.json
      cbctcal phantom diff cho24 my-phantom.json --tol 0.1 --json | jq .moved
    """
    from .phantom import load_phantom
    from .phantom_measure import phantom_diff as diff

    d = diff(load_phantom(a), load_phantom(b), tol_mm=tol_mm)
    if as_json:
        emit_json(d)
    elif not quiet:
        click.echo(f"{d['a']} -> {d['b']}: aligned on {d['alignment']['reference_bbs']} BBs "
                   f"(rotation {d['alignment']['rotation_deg']:.4f} deg); RMS of the others "
                   f"{d['rms_distance_mm']:.4f} mm; tolerance {tol_mm:g} mm and 3 sigma")
        click.echo(f"{'BB':>3} {'label':>7} {'dx':>8} {'dy':>8} {'dz':>8} {'|d| mm':>8} {'sigma':>7} {'moved':>6}")
        for r in d["bbs"]:
            dx, dy, dz = r["displacement_mm"]
            click.echo(f"{r['bb']:>3} {str(tuple(r['label'])):>7} {dx:>8.4f} {dy:>8.4f} {dz:>8.4f} "
                       f"{r['distance_mm']:>8.4f} {r['sigma_mm']:>7.4f} {'MOVED' if r['moved'] else '':>6}")
        click.echo(f"moved: {', '.join(map(str, d['moved'])) or 'none'}")
    sys.exit(1 if d["moved"] else 0)


# --------------------------------------------------------------------------------------------
# qa and experiment (docs/QA.md)
# --------------------------------------------------------------------------------------------

def _tolerance_options(f):
    """One option per tolerance of :data:`cbctcal.tolerances.TOLERANCES` (--fwhm-max, --bb-error-max, ...)."""
    from .tolerances import TOLERANCES

    for name, (_, kind, units, what) in reversed(list(TOLERANCES.items())):
        f = click.option(f"--{name.replace('_', '-')}", name, type=Finite(0, 1e6), default=None,
                         help=f"Fail if the {what} is {'above' if kind == 'max' else 'below'} this"
                              f"{'' if units == '1' else ', ' + units}.")(f)
    return f


class _ContrastReference(click.ParamType):
    """``--contrast-reference``: parsed by :func:`cbctcal.qa.parse_contrast_reference` (one parser),
    its error as click's one line naming the option."""

    name = "choice or number"

    def convert(self, value, param, ctx):
        from .qa import QAError, parse_contrast_reference

        try:
            return parse_contrast_reference(value, name="")
        except QAError as e:
            self.fail(str(e).strip(), param, ctx)


@main.command(name="qa")
@click.argument("volumes", nargs=-1, required=True, type=click.Path(path_type=Path), metavar="VOLUME...")
@click.option("--tolerances", "tol_file", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="JSON or TOML file of tolerances named as the flags (fwhm_max = 0.8, ...); flags override it.")
@_tolerance_options
@click.option("--phantom", default=None, help="Phantom by name or .json path, instead of the one stored in the volume.")
@click.option("--wire", "wire_index", default=0, show_default=True, type=Finite(0, 1000, integer=True),
              help="Which wire of the phantom to measure.")
@library_option("--patch-radius", default=".qa:QASettings.patch_radius", show_default=True,
                type=Finite(0, 1000, lo_open=True), help="Radius of the disc the wire's 2-D Gaussian is fitted on, mm.")
@library_option("--noise-inner", default=".qa:QASettings.noise_inner", show_default=True,
                type=Finite(0, 1000, lo_open=True),
                help="Background noise (CNR) from the annulus between this radius and the patch radius, mm.")
@library_option("--search-radius", default=".qa:QASettings.search_radius", show_default=True,
                type=Finite(0, 1000, lo_open=True),
                help="Look for the wire this far from where the phantom (after the BBs' rigid fit) puts it, mm.")
@library_option("--bb-search-radius", default=".qa:QASettings.bb_search_radius", show_default=True,
                type=Finite(0, 1000, lo_open=True), help="Look for each BB this far from its model position, mm.")
@library_option("--contrast-reference", default=".qa:QASettings.contrast_reference", show_default=True,
                type=_ContrastReference(),
                help="Denominator of the contrast: 'auto' (the local background, or water if the wire is in air), "
                     "'local', or an attenuation in 1/mm.")
@library_option("--min-slice-fraction", default=".qa:QASettings.min_slice_fraction", show_default=True,
                type=Finite(0, 1),
                help="The wire's FWHM, contrast, CNR and MTF are not measured (and fail their tolerances) when "
                     "fitted in fewer than this fraction of the slices it crosses.")
@library_option("--min-bb-fraction", default=".qa:QASettings.min_bb_fraction", show_default=True,
                type=Finite(0, 1),
                help="The BB errors and sizes are not measured (and fail) with fewer than this fraction of the "
                     "phantom's BBs found.")
@common_options(required=False, output_help="Also write the JSON report to this file (atomically).",
                quiet_help="Print nothing; the exit status says.", json_help="Print the JSON report on stdout (for cron).")
@history_options
@click.pass_context
def qa(ctx, volumes, tol_file, phantom, wire_index, patch_radius, noise_inner, search_radius, bb_search_radius,
       contrast_reference, min_slice_fraction, min_bb_fraction, output, force, quiet, as_json, **tol_flags):
    """Image quality of a reconstructed phantom: wire FWHM, contrast, CNR, MTF; BB positions.

    The wire is fitted slice by slice with a 2-D Gaussian plus background (FWHM, contrast
    (peak - bg) / bg, CNR against the background noise; MTF50/MTF10 from its line spread function);
    the BB centres are compared with the phantom model after a rigid fit (RMS and max error,
    apparent size). Every measurement with a tolerance gets its own verdict. Exit status: 0 all
    checked measurements pass, 1 one fails (or could not be measured), 2 an error. Several volumes
    of one reconstruction may be given (say a fine one about the wire and a coarse one holding the
    BBs): each object is measured in the finest that holds it. See docs/QA.md.

    \b
    Example:
      cbctcal qa vol.h5
      cbctcal qa wire_roi.h5 vol.h5 --fwhm-max 0.8
      cbctcal qa vol.h5 --fwhm-max 0.8 --bb-error-max 0.5 --json > qa.json
      cbctcal qa vol.h5 --tolerances nightly.toml -o qa.json -q || echo "QA failed"
    """
    from .io import check_outputs
    from .phantom import load_phantom
    from .qa import QASettings, Tolerances, qa_volume, write_report

    check_outputs([output], [*volumes, tol_file, _phantom_file(phantom)], force)
    tol = Tolerances.from_file(tol_file) if tol_file is not None else Tolerances()
    tol = tol.merged(**tol_flags)
    settings = QASettings(patch_radius=patch_radius, noise_inner=noise_inner, search_radius=search_radius,
                          bb_search_radius=bb_search_radius,
                          contrast_reference=contrast_reference,
                          min_slice_fraction=min_slice_fraction, min_bb_fraction=min_bb_fraction)
    rep = qa_volume(list(volumes), tol, phantom=load_phantom(phantom) if phantom else None, settings=settings,
                    wire_index=wire_index)
    if output is not None:
        write_report(output, rep, force=force)
    if as_json:
        emit_json(rep.to_dict(), versioned=False)
    elif not quiet:
        _qa_table(rep)
    add_to_history(path=output, to_doc=rep.to_dict, kind="qa", quiet=quiet)
    ctx.exit(0 if rep.passed else 1)


def _qa_table(rep) -> None:
    import numpy as np
    from rich.console import Console
    from rich.table import Table

    geo = rep.info.get("geometry", "")
    t = Table(title=f"cbctcal qa {rep.input}" + (f" (geometry: {geo})" if geo else ""))
    for c in ("measurement", "value", "spread", "worst", "n", "tolerance", "result"):
        t.add_column(c, justify="left" if c in ("measurement", "result") else "right", no_wrap=True)
    notes = []
    for m in rep.measurements:
        val = "-" if not np.isfinite(m.value) else f"{m.value:.4g} {'' if m.units == '1' else m.units}".strip()
        tol = "" if m.tolerance is None else f"{'<=' if m.bound == 'max' else '>='} {m.tolerance:g}"
        res = {True: "[green]PASS[/green]", False: "[red]FAIL[/red]", None: "[dim]-[/dim]"}[m.passed]
        if m.note:
            notes.append(f"  {m.name}: {m.note}")
        spread, worst, n = (m.details.get(k) for k in ("spread", "worst", "n"))
        t.add_row(m.name, val, _fmt_opt(spread), _fmt_opt(worst), "" if n is None else str(n), tol, res)
    con = Console()
    if not con.is_terminal:
        con = Console(width=max(con.width, 110))  # a pipe or a log: no need to squeeze the table
    con.print(t)
    for n in notes:
        con.print(n)
    w = rep.wire
    if w is not None:
        con.print(f"wire: {w.n_ok} of {w.n_slices} slices fitted" + (", skipped: " + "; ".join(f"{k} ({v})" for k, v in w.reasons.items())
                                                     if w.reasons else "") + "".join(f"\n  {n}" for n in w.notes))
    b = rep.bbs
    if b is not None:
        fit = (f"; rigid fit {b.rotation_deg:.3f} deg, [{', '.join(f'{x:.2f}' for x in b.translation_mm)}] mm"
               if np.isfinite(b.error).any() else "")
        con.print(f"BBs: {b.n_found} of {len(b.found)} found{fit}"
                  + ("; " + "; ".join(f"{k} ({v})" for k, v in b.reasons.items()) if b.reasons else ""))
    verdict = ("[green]PASSED[/green]" if rep.passed else "[red]FAILED[/red]") if rep.n_checked else \
        "[dim]no tolerances given: nothing checked[/dim]"
    con.print(f"{verdict} ({rep.n_checked} checked)")


def _fmt_opt(v) -> str:
    import math

    return "" if v is None or not math.isfinite(v) else f"{v:.3g}"


@main.command(name="experiment")
@library_option("--views", default=".experiment:Scenario.views", show_default=True, type=Finite(8, 100000, integer=True),
                help="Number of projections.")
@library_option("--cols", default=".experiment:Scenario.cols", show_default=True, type=Finite(8, 8192, integer=True),
                help="Detector columns.")
@library_option("--rows", default=".experiment:Scenario.rows", show_default=True, type=Finite(8, 8192, integer=True),
                help="Detector rows.")
@library_option("--pitch", default=".experiment:Scenario.pitch", show_default=True, type=Finite(1e-3, 100),
                help="Pixel pitch, mm.")
@library_option("--flexmap", default=".experiment:Scenario.flexmap", show_default=True,
                help="How source and detector are perturbed during the rotation: a preset ('linac', 'carm') or a "
                     "JSON file of channel terms.")
@library_option("--flex-scale", default=".experiment:Scenario.flex_scale", show_default=True,
                type=Finite(0, 100, lo_open=True), help="Scale every flexmap amplitude.")
@library_option("--i0", default=".experiment:Scenario.i0", show_default=True, type=Finite(1.0, I0_MAX),
                help="Bare-beam photons per pixel.")
@library_option("--blur", default=".experiment:Scenario.blur_px", show_default=True, type=Finite(0),
                help="Detector blur, px (sigma).")
@library_option("--seed", default=".experiment:Scenario.seed", show_default=True,
                type=Finite(0, 2 ** 63 - 1, integer=True), help="Seed of the scan (noise and flexmap jitter).")
@library_option("--wire-voxel", default=".experiment:Scenario.wire_voxel", show_default=True, type=Finite(0.01, 100),
                help="Voxel (x, z) of the wire's region, mm.")
@click.option("--workdir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Keep the scan, BB file, flexmaps and wire volumes here (default: a temporary folder).")
@common_options(required=False, output_help="Also write the results as JSON to this file (atomically).",
                force_help="Overwrite an existing output file (and the work directory's files).",
                quiet_help="No progress and no table; the exit status says.",
                json_help="Print the results as JSON on stdout.")
@click.pass_context
def experiment(ctx, views, cols, rows, pitch, flexmap, flex_scale, i0, blur, seed, wire_voxel, workdir, output, force,
               quiet, as_json):
    """The paper's comparison in simulation: full 9-DOF calibration against a single-BB correction.

    One seeded scan of the cho24 phantom with source and detector perturbed during the rotation,
    reconstructed five ways (nominal geometry, single-BB correction, full calibration by `refine`
    and by `smooth`, true geometry) and measured as `cbctcal qa` does: wire FWHM, contrast, CNR,
    BB position error; then the improvement of the full calibration over single-BB beside Cho et
    al.'s 27.5 % (FWHM) and 52.8 % (contrast). Exit status 0 if the full calibration is within 3 %
    of the true geometry in FWHM and contrast and true <= full < single-BB < nominal in FWHM, else 1.

    \b
    Example:
      cbctcal experiment                       # the default scan (360 views, 512 x 512 at 0.8 mm)
      cbctcal experiment --flexmap carm --json > experiment.json
    """
    import time

    from .experiment import Scenario, format_table, run_experiment
    from .io import check_outputs, write_json

    check_outputs([output], [flexmap], force)
    sc = Scenario(views=views, cols=cols, rows=rows, pitch=pitch, flexmap=flexmap, flex_scale=flex_scale, i0=i0,
                  blur_px=blur, seed=seed, wire_voxel=wire_voxel)
    t0 = time.perf_counter()
    log = None if quiet or as_json else (lambda s: click.echo(f"[{time.perf_counter() - t0:6.1f} s] {s}", err=True))
    res = run_experiment(sc, workdir=workdir, log=log, force=force)
    d = {"cbctcal_version": __version__, **res.to_dict()}
    if output is not None:
        write_json(output, d, force=force)
    if as_json:
        emit_json(d, versioned=False)
    elif not quiet:
        click.echo(format_table(res))
        click.echo(f"\ncontrast relative to {res.reports['true'].wire.contrast_reference_kind}; "
                   f"{res.timings['total']:.0f} s in all")
        for c in res.check_list():
            click.echo(f"  {'ok  ' if c.passed else 'FAIL'} {c.name}")
    ctx.exit(0 if res.passed else 1)


if __name__ == "__main__":  # pragma: no cover
    main()


from .cli_history import history_group as _history, trend as _trend  # noqa: E402

main.add_command(_history)
main.add_command(_trend)

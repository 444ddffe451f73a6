"""``cbctcal qa``: image quality of a reconstructed phantom, each measurement against its
tolerance (:mod:`cbctcal.qa`; docs/QA.md)."""

from __future__ import annotations

from pathlib import Path

import click

from .common import phantom_file, add_to_history, common_options, emit_json, history_options, library_option
from .types import Finite


def _tolerance_options(f):
    """One option per tolerance of :data:`cbctcal.tolerances.TOLERANCES` (--fwhm-max, --bb-error-max, ...)."""
    from ..tolerances import TOLERANCES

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
        from ..qa import QAError, parse_contrast_reference

        try:
            return parse_contrast_reference(value, name="")
        except QAError as e:
            self.fail(str(e).strip(), param, ctx)


@click.command(name="qa")
@click.argument("volumes", nargs=-1, required=True, type=click.Path(path_type=Path), metavar="VOLUME...")
@click.option("--tolerances", "tol_file", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="JSON or TOML file of tolerances named as the flags (fwhm_max = 0.8, ...); flags override it.")
@_tolerance_options
@click.option("--phantom", default=None, help="Phantom by name or .json path, instead of the one stored in the volume.")
@library_option("--wire", "wire_index", default=".qa:qa_volume(wire_index)", show_default=True,
                type=Finite(0, 1000, integer=True), help="Which wire of the phantom to measure.")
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
    from ..io import check_outputs
    from ..phantom import load_phantom
    from ..qa import QASettings, Tolerances, qa_volume, write_report

    check_outputs([output], [*volumes, tol_file, phantom_file(phantom)], force)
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

    geo = rep.geometry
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

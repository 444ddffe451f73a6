"""Tolerances, the verdicts of the measurements (:func:`evaluate`) and the qa report, written and
read back as the ``cbctcal-qa`` JSON (docs/QA.md; docs/FORMAT.md, "qa JSON")."""

from __future__ import annotations

import datetime as _dt
import json
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np

from .. import __version__
from ..checks import Check
from ..errors import one_line
from ..tolerances import TOLERANCES
from .bbs import BBResult
from .settings import QAError, QASettings
from .wire import WireResult

#: The ``schema`` and ``schema_version`` of the qa JSON (docs/FORMAT.md).
QA_SCHEMA = "cbctcal-qa"
QA_SCHEMA_VERSION = 1


@dataclass(frozen=True)
class Tolerances:
    """Pass/fail limits; ``None`` = not checked (the measurement is reported, ``passed`` is null)."""

    fwhm_max: float | None = None
    contrast_min: float | None = None
    cnr_min: float | None = None
    mtf50_min: float | None = None
    mtf10_min: float | None = None
    bb_error_max: float | None = None
    bb_rms_max: float | None = None
    bb_size_tol: float | None = None

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if v is None:
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or v < 0:
                raise QAError(f"tolerance {f.name} must be a non-negative number, got {v!r}")

    @classmethod
    def from_mapping(cls, d: dict, where: str = "tolerances") -> "Tolerances":
        """Tolerances from a mapping of names (as in :data:`TOLERANCES`, ``-`` or ``_``) to limits.

        Parameters
        ----------
        d : dict
            Tolerance name -> limit (the measurement's units).
        where : str
            What the error message calls the mapping (a file's name).

        Returns
        -------
        Tolerances

        Raises
        ------
        QAError
            Not a mapping, an unknown name, or a limit that is not a non-negative number.
        """
        if not isinstance(d, dict):
            raise QAError(f"{where}: expected a mapping of tolerance names to numbers")
        d = {str(k).replace("-", "_"): v for k, v in d.items()}
        unknown = sorted(set(d) - set(TOLERANCES))
        if unknown:
            raise QAError(f"{where}: unknown tolerance {unknown[0]!r}; known: {', '.join(TOLERANCES)}")
        return cls(**d)

    @classmethod
    def from_file(cls, path: str | Path) -> "Tolerances":
        """A JSON or TOML file of ``name = value`` (names as in :data:`TOLERANCES`, ``-`` or ``_``).

        Parameters
        ----------
        path : str or Path
            The ``.toml`` or JSON file; a ``tolerances`` table in it is read if there is one.

        Returns
        -------
        Tolerances

        Raises
        ------
        QAError
            No such file, a file over 1 MiB, not readable as JSON/TOML (JSON parsed strictly:
            :func:`cbctcal.validate.load_json`), or a bad tolerance (:meth:`from_mapping`).
        """
        from ..validate import ValidationError, load_json

        p = Path(path)
        if not p.is_file():
            raise QAError(f"tolerance file {p}: no such file")
        try:
            big = p.stat().st_size > 1 << 20
        except OSError:
            big = False
        if big:
            raise QAError(f"tolerance file {p}: larger than any tolerance file (at most 1 MiB)")
        try:
            text = p.read_text()
            if p.suffix.lower() == ".toml":
                import tomllib

                d = tomllib.loads(text)
            else:  # strictly, as every JSON file cbctcal reads: a duplicate key, NaN or Infinity refused
                d = load_json(text, f"cannot read tolerance file {p}")
        except ValidationError as e:
            raise QAError(str(e)) from None
        except (OSError, UnicodeDecodeError, ValueError) as e:
            raise QAError(f"cannot read tolerance file {p}: {one_line(e)}") from None
        if isinstance(d, dict) and "tolerances" in d and isinstance(d["tolerances"], dict):
            d = d["tolerances"]
        return cls.from_mapping(d, str(p))

    def merged(self, **overrides) -> "Tolerances":
        """A copy with every override that is not None.

        Parameters
        ----------
        **overrides : float or None
            Tolerance name -> limit (None: keep this one's).

        Returns
        -------
        Tolerances
        """
        return Tolerances(**{**asdict(self), **{k: v for k, v in overrides.items() if v is not None}})


@dataclass
class QAReport:
    """Everything ``cbctcal qa`` reports: measurements with verdicts, details, provenance."""

    measurements: list
    wire: WireResult | None
    bbs: BBResult | None
    input: str = ""
    info: dict = field(default_factory=dict)
    date: str = field(default_factory=lambda: _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"))

    @property
    def passed(self) -> bool:
        """True unless a checked measurement failed."""
        return all(m.passed is not False for m in self.measurements)

    @property
    def geometry(self) -> str:
        """The geometry the volume was reconstructed with (its ``info``' ``geometry``; "" when not known)."""
        return str(self.info.get("geometry") or "")

    @property
    def n_checked(self) -> int:
        return sum(m.passed is not None for m in self.measurements)

    def measurement(self, name: str) -> Check:
        """The measurement (a :class:`cbctcal.checks.Check`) of that name.

        Parameters
        ----------
        name : str
            Its name, e.g. ``"wire_fwhm_mm"``.

        Returns
        -------
        Check

        Raises
        ------
        KeyError
            No measurement of that name.
        """
        for m in self.measurements:
            if m.name == name:
                return m
        raise KeyError(name)

    def value(self, name: str) -> float:
        """The value of the measurement of that name (NaN if it was not measured).

        Parameters
        ----------
        name : str
            Its name, e.g. ``"wire_fwhm_mm"``.

        Returns
        -------
        float
        """
        return self.measurement(name).value

    def to_dict(self) -> dict:
        """The ``cbctcal-qa`` JSON document (docs/FORMAT.md, "qa JSON").

        Returns
        -------
        dict
            Schema and provenance, the verdict, the measurements and the wire's and BBs' details.
        """
        out = {"schema": QA_SCHEMA, "schema_version": QA_SCHEMA_VERSION, "cbctcal_version": __version__, "date": self.date, "input": self.input, **self.info,
               "passed": self.passed, "checked": self.n_checked,
               "failed": [m.name for m in self.measurements if m.passed is False],
               "measurements": [m.to_dict() for m in self.measurements]}
        if self.wire is not None:
            w = self.wire
            out["wire"] = {
                "slices_used": w.n_ok, "slices_rejected": {k: int(v) for k, v in w.reasons.items()},
                "contrast_reference_per_mm": _num(w.contrast_reference), "contrast_reference": w.contrast_reference_kind,
                "nyquist_lp_mm": _num(w.nyquist), "notes": w.notes,
                "per_slice": {k: [_num(x) for x in getattr(w, k)[w.ok]] for k in
                              ("y", "x", "z", "fwhm", "fwhm_major", "fwhm_minor", "peak", "background", "noise",
                               "contrast", "cnr")},
                "mtf": {"freq_lp_mm": [_num(x) for x in w.mtf_freq[::4]], "mtf": [_num(x) for x in w.mtf[::4]]},
            }
        if self.bbs is not None:
            b = self.bbs
            out["bbs"] = {
                "found": b.n_found, "of": int(len(b.found)), "not_found": {k: int(v) for k, v in b.reasons.items()},
                "rigid_fit": {"rotation_deg": _num(b.rotation_deg), "translation_mm": [_num(x) for x in b.translation_mm]},
                "per_bb": [{"label": [int(x) for x in b.labels[i]], "model_mm": [_num(x) for x in b.model[i]],
                            "measured_mm": [_num(x) for x in b.measured[i]], "error_mm": _num(b.error[i]),
                            "apparent_diameter_mm": _num(b.apparent_diameter[i]),
                            "nominal_diameter_mm": _num(b.nominal_diameter[i])} for i in range(len(b.found))],
            }
        return out


def _num(x):
    x = float(x)
    return x if np.isfinite(x) else None


def evaluate(wire: WireResult | None, bbs: BBResult | None, tolerances: Tolerances | None = None, *,
             input: str = "", info: dict | None = None,
             min_slice_fraction: float = QASettings.min_slice_fraction,
             min_bb_fraction: float = QASettings.min_bb_fraction) -> QAReport:
    """Measurements with their verdicts. A checked measurement that could not be made fails; so
    does one made on too little: the wire's in fewer than ``min_slice_fraction`` of the slices it
    can be measured on (the MTF: of single-lobe fits), the BBs' with fewer than
    ``min_bb_fraction`` of the phantom's BBs found. Those are reported as not measured (value
    null), with what the few slices or BBs gave in the note.

    Parameters
    ----------
    wire : WireResult or None
        The wire's measurement (:func:`measure_wire`), or None.
    bbs : BBResult or None
        The BBs' measurement (:func:`measure_bbs`), or None.
    tolerances : Tolerances or None
        The limits (None: nothing checked).
    input : str
        What was measured, as the report names it.
    info : dict or None
        More keys for the report's top level.
    min_slice_fraction : float
        Default :attr:`QASettings.min_slice_fraction`.
    min_bb_fraction : float
        Default :attr:`QASettings.min_bb_fraction`.

    Returns
    -------
    QAReport
    """
    tol = tolerances or Tolerances()
    ms: list[Check] = []
    short = {}  # measurement-name prefix -> why it is not measured

    def add(name, value, units, desc, spread=None, worst=None, n=None, why=""):
        for pre, w in short.items():
            if name.startswith(pre):
                got = f"{float(value):.4g}" if np.isfinite(value) else "nothing"
                why = f"not measured: {w} (they gave {got})"
                value, spread, worst = float("nan"), None, None
        ms.append(Check("qa", name, float(value), units, description=desc, note=why,
                        details={"spread": spread, "worst": worst, "n": n}))

    if wire is not None and wire.n_ok > 0 and wire.n_ok < min_slice_fraction * wire.n_slices:
        short["wire_"] = (f"the wire was fitted in {wire.n_ok} of {wire.n_slices} slices "
                          f"(< {100 * min_slice_fraction:g} %)")
    elif wire is not None and wire.n_ok > 0 and wire.mtf_slices < min_slice_fraction * wire.n_slices:
        short["wire_mtf"] = (f"the LSF came from {wire.mtf_slices} single-lobe slices of {wire.n_slices} "
                             f"(< {100 * min_slice_fraction:g} %)")
    if bbs is not None and 0 < bbs.n_found < min_bb_fraction * len(bbs.found):
        short["bb_"] = f"{bbs.n_found} of {len(bbs.found)} BBs found (< {100 * min_bb_fraction:g} %)"

    if wire is not None and wire.n_ok > 0:
        st = wire.stats("fwhm")
        add("wire_fwhm_mm", st["mean"], "mm", "wire FWHM (2-D Gaussian fit), mean over slices", st["std"],
            st["worst"], st["n"])
        st = wire.stats("contrast")
        add("wire_contrast", st["mean"], "1", f"wire contrast (peak - bg) / {'bg' if wire.contrast_reference_kind == 'local background' else 'reference'}",
            st["std"], st["worst"], st["n"])
        st = wire.stats("cnr")
        add("wire_cnr", st["mean"], "1", "wire CNR (peak - bg) / background noise", st["std"], st["worst"], st["n"])
        if len(wire.mtf_freq) == 0:
            nyq = "not measured: no fitted slice has the wire's whole LSF patch inside the volume"
        else:
            nyq = f"does not fall to this level below Nyquist ({wire.nyquist:.3g} lp/mm)"
        add("wire_mtf50_lp_mm", wire.mtf50, "lp/mm", "MTF50 from the wire's LSF", why=nyq if not np.isfinite(wire.mtf50) else "")
        add("wire_mtf10_lp_mm", wire.mtf10, "lp/mm", "MTF10 from the wire's LSF", why=nyq if not np.isfinite(wire.mtf10) else "")
    if bbs is not None and bbs.n_found > 0:
        why = "" if bbs.n_found >= 3 else f"only {bbs.n_found} BBs found: no rigid fit"
        add("bb_error_rms_mm", bbs.rms, "mm", "BB position error after the rigid fit, RMS", n=bbs.n_found, why=why)
        add("bb_error_max_mm", bbs.max, "mm", "BB position error after the rigid fit, max", n=bbs.n_found, why=why)
        d = bbs.apparent_diameter[bbs.found] / bbs.nominal_diameter[bbs.found]
        add("bb_size_error_mm", bbs.size_error, "mm", "largest |apparent - nominal| BB diameter",
            spread=None, n=bbs.n_found)
        add("bb_apparent_size_ratio", float(np.nanmean(d)) if d.size and np.isfinite(d).any() else float("nan"), "1",
            "apparent / nominal BB diameter, mean", float(np.nanstd(d)) if d.size > 1 else None, n=bbs.n_found)
    by_name = {m.name: m for m in ms}
    for tname, (mname, kind, units, _) in TOLERANCES.items():
        limit = getattr(tol, tname)
        if limit is None:
            continue
        m = by_name.get(mname)
        if m is None:
            what = "the wire" if mname.startswith("wire") else "no BB"
            m = Check("qa", mname, float("nan"), units, description=f"not measured ({what} was not found in the volume)",
                      note=f"not measured: {'wire' if mname.startswith('wire') else 'BBs'} not found",
                      details={"spread": None, "worst": None, "n": None})
            ms.append(m)
            by_name[mname] = m
        m.tolerance, m.bound = float(limit), kind
        if not np.isfinite(m.value):
            m.passed = False
            m.note = m.note or "not measured"
        else:
            m.passed = bool(m.value <= limit) if kind == "max" else bool(m.value >= limit)
    return QAReport(ms, wire, bbs, input, info or {})


def write_report(path: str | Path, report: QAReport, *, force: bool = False) -> None:
    """The JSON report (:meth:`QAReport.to_dict`), written atomically.

    Parameters
    ----------
    path : str or Path
        The JSON file.
    report : QAReport
        The report.
    force : bool
        Whether an existing file may be replaced.

    Raises
    ------
    FormatError
        The file exists and ``force`` is not given, or it cannot be written (:func:`cbctcal.io.write_json`).
    """
    from ..io import write_json

    write_json(path, report.to_dict(), force=force)


@dataclass
class QAFile:
    """A ``cbctcal qa`` JSON file read back (:func:`read_report`): its checks and what the report
    draws. ``schema_version`` 0: written before the file named its schema."""

    path: str
    checks: list
    date: str | None
    input: str | None
    passed: bool | None
    mtf_freq_lp_mm: list
    mtf: list
    schema_version: int
    data: dict


def read_report(path: str | Path) -> QAFile:
    """Read a qa JSON file (:func:`write_report`; docs/FORMAT.md, "qa JSON"). A file that is not
    JSON, names another schema or a newer version, or has no list of measurements raises
    :class:`QAError` (one line).

    Parameters
    ----------
    path : str or Path
        The qa JSON file.

    Returns
    -------
    QAFile

    Raises
    ------
    QAError
        No such file, or not a qa JSON file this version reads.
    """
    p = Path(path)
    what = f"{p}: not a cbctcal qa JSON file"
    try:
        d = json.loads(p.read_text())
    except FileNotFoundError:
        raise QAError(f"{p}: no such file") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise QAError(f"{what} ({one_line(e)})") from None
    if not isinstance(d, dict):
        raise QAError(f"{what} (not a JSON object)")
    schema = d.get("schema", QA_SCHEMA)
    if schema != QA_SCHEMA:
        raise QAError(f"{what} (its schema is {schema!r}, not {QA_SCHEMA!r})")
    version = d.get("schema_version", 0 if "schema" not in d else None)
    if isinstance(version, bool) or not isinstance(version, int) or not 0 <= version <= QA_SCHEMA_VERSION:
        raise QAError(f"{what} (schema_version {version!r}; this cbctcal reads up to {QA_SCHEMA_VERSION})")
    if not isinstance(d.get("measurements"), list):
        raise QAError(f"{what} (no 'measurements' list)")
    try:
        checks = [Check.from_qa_dict(m) for m in d["measurements"]]
    except ValueError as e:
        raise QAError(f"{what} ({one_line(e)})") from None
    wire = d.get("wire") if isinstance(d.get("wire"), dict) else {}
    mtf = wire.get("mtf") if isinstance(wire.get("mtf"), dict) else {}
    return QAFile(str(p), checks, d.get("date"), d.get("input"), d.get("passed"),
                  list(mtf.get("freq_lp_mm") or []), list(mtf.get("mtf") or []), version, d)

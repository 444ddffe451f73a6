"""What the history keeps of a file: a :class:`Record` (kind, content hash, time, verdict) with its
:class:`Measurement` rows (docs/HISTORY.md).

* a flexmap (``cbctcal-flexmap``): per RTK parameter, the orbit's mean and first harmonic over the
  gantry angle (``value = mean + cos1 cos(g) + sin1 sin(g)``), weighted least squares over the
  measured views with the per-view standard errors, and their errors from that fit
  (:func:`harmonic_fit`); the isocentre of the orbit summary; both in the source orbit's frame
  (:func:`cbctcal.compare.source_frame`: the phantom's nightly placement taken out);
* a qa JSON (``cbctcal-qa``): every measurement, its tolerance and verdict;
* a compare JSON (``cbctcal compare --json``): every check's value, tolerance and verdict.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import one_line
from ..io.common import sha256_file
from .db import HistoryError, format_time, parse_time

#: RTK parameter -> the name its quantities carry in the history (detector u = ProjectionOffsetX ...).
PARAM_QUANTITIES = {"sid": "sid", "sdd": "sdd", "gantry": "gantry", "proj_offset_x": "detector_u",
                    "proj_offset_y": "detector_v", "out_of_plane": "out_of_plane", "in_plane": "in_plane",
                    "source_offset_x": "source_u", "source_offset_y": "source_v"}
#: The kinds of record, by the schema of the file they come from.
KINDS = {"cbctcal-flexmap": "flexmap", "cbctcal-qa": "qa", "cbctcal-compare": "compare"}


@dataclass
class Measurement:
    """One quantity of a record: ``quantity`` (e.g. ``detector_u.mean``, ``qa.wire_fwhm_mm``),
    ``value`` (None: not measured), ``error`` (one sigma, None: unknown), ``units``, ``tolerance``
    and ``passed`` (None: not checked)."""

    quantity: str
    value: float | None
    units: str
    error: float | None = None
    tolerance: float | None = None
    passed: bool | None = None


@dataclass
class Record:
    """One file's entry in the history, before it is added (:func:`record_from_file`).

    kind : "flexmap", "qa" or "compare"; sha256 : the content hash (the key: a file is added once;
    a flexmap's file bytes, a JSON document's canonical form, the file's own hash in ``details``);
    path : where it was read from (None for a document added from memory); taken_at : when the
    measurement was made (UTC ISO text); fingerprint : the panel and nominal geometry (flexmaps:
    a machine's records must agree); method, verdict, passed, command, cbctcal_version : its
    provenance and verdict; details : a short JSON-able summary; measurements : the rows.
    """

    kind: str
    sha256: str
    path: str | None
    taken_at: str
    fingerprint: str | None = None
    method: str | None = None
    verdict: str | None = None
    passed: bool | None = None
    command: str | None = None
    cbctcal_version: str | None = None
    details: dict = field(default_factory=dict)
    measurements: list = field(default_factory=list)


def harmonic_fit(gantry_rad, values, std) -> dict:
    """Mean and first harmonic of a per-view quantity over the orbit, weighted least squares:
    ``values ~ mean + cos1 cos(g) + sin1 sin(g)``, weights ``1 / std**2``, and their standard
    errors from the fit's covariance (the per-view errors taken as independent; the views share
    the phantom, so these are a lower bound).

    Parameters
    ----------
    gantry_rad : array
        Gantry angle of each view, radians.
    values : array
        The quantity per view (NaN: not measured, left out).
    std : array
        Its standard error per view (NaN, zero or missing: equal weights, errors from the scatter).

    Returns
    -------
    dict
        ``mean``, ``cos1``, ``sin1`` and ``mean_err``, ``cos1_err``, ``sin1_err`` (NaN when fewer
        than three views, or an arc too short for a harmonic: then only the mean).
    """
    g = np.asarray(gantry_rad, float)
    y = np.asarray(values, float)
    s = np.asarray(std, float) if std is not None else np.full_like(y, np.nan)
    ok = np.isfinite(g) & np.isfinite(y)
    nan = float("nan")
    out = {k: nan for k in ("mean", "cos1", "sin1", "mean_err", "cos1_err", "sin1_err")}
    if not ok.any():
        return out
    g, y, s = g[ok], y[ok], s[ok]
    weighted = bool(np.all(np.isfinite(s) & (s > 0)))
    w = 1.0 / s ** 2 if weighted else np.ones_like(y)
    a = np.column_stack([np.ones_like(g), np.cos(g), np.sin(g)])
    ncol = 3 if (y.size >= 4 and np.ptp(g) > np.radians(90)) else 1
    a = a[:, :ncol]
    ata = a.T @ (a * w[:, None])
    try:
        cov = np.linalg.inv(ata)
    except np.linalg.LinAlgError:
        return out
    coef = cov @ (a.T @ (w * y))
    if not weighted:  # errors from the scatter about the fit
        dof = y.size - ncol
        r = y - a @ coef
        cov = cov * (float(r @ r) / dof if dof > 0 else nan)
    err = np.sqrt(np.clip(np.diag(cov), 0, None))
    for i, k in enumerate(("mean", "cos1", "sin1")[:ncol]):
        out[k], out[f"{k}_err"] = float(coef[i]), float(err[i])
    return out


def _num(v) -> float | None:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return None
    v = float(v)
    return v if math.isfinite(v) else None


def _fingerprint(fm) -> str:
    """The panel and the nominal geometry of a flexmap: what one machine's calibrations share."""
    d = fm.nominal.detector
    sid = float(np.mean(fm.nominal.param("sid")))
    sdd = float(np.mean(fm.nominal.param("sdd")))
    return f"panel {d.n_u}x{d.n_v} px at {d.pitch_u:g}x{d.pitch_v:g} mm, nominal SID {sid:.0f} SDD {sdd:.0f} mm"


def flexmap_record(path: str | Path, sha: str | None = None) -> Record:
    """The record of a flexmap file: per RTK parameter the harmonic fit over the measured views
    (:func:`harmonic_fit`; the gantry as its deviation from nominal), and the isocentre of the orbit summary.

    Parameters
    ----------
    path : str or Path
        A ``cbctcal-flexmap`` file.
    sha : str, optional
        Its SHA-256 when already known.

    Returns
    -------
    Record
        kind "flexmap", ``taken_at`` the file's ``created``.

    Raises
    ------
    FormatError
        Not a readable flexmap.
    """
    from ..calib.common import BAD_FLAGS
    from ..calib.orbit import orbit_summary
    from ..compare import source_frame
    from ..geometry import ANGLE_PARAMS, PARAM_NAMES, wrap_angle
    from ..io import read_flexmap

    fm = read_flexmap(path)
    measured = (np.asarray(fm.flags, int) & BAD_FLAGS) == 0
    g = fm.nominal.param("gantry")
    # the phantom is placed anew each night: its placement is taken out (the source orbit's frame,
    # as compare judges the parts in), else it reads as a change of the offsets and the isocentre
    params = np.array(fm.orbit.params, float)
    iso = fm.summary.isocentre_mm
    frame = "the phantom's"
    if measured.sum() >= 3:
        aligned, qt = source_frame(fm.orbit[measured], fm.nominal[measured], fm.nominal[measured])
        if qt is not None:
            params[measured] = aligned.params
            iso = [float(x) for x in orbit_summary(aligned, fm.nominal[measured])[0]["isocentre_mm"]]
            frame = "the source orbit's"
    ms = []
    for i, n in enumerate(PARAM_NAMES):
        angle = n in ANGLE_PARAMS
        v = params[:, i].astype(float)
        if n == "gantry":
            v = wrap_angle(v - fm.nominal.params[:, i])
        k = math.degrees(1) if angle else 1.0
        v = np.where(measured, v * k, np.nan)
        fit = harmonic_fit(g, v, np.asarray(fm.std[:, i], float) * k)
        units = "deg" if angle else "mm"
        for h in ("mean", "cos1", "sin1"):
            ms.append(Measurement(f"{PARAM_QUANTITIES[n]}.{h}", _num(fit[h]), units, _num(fit[f"{h}_err"])))
    if isinstance(iso, list) and len(iso) == 3:
        ms += [Measurement(f"isocentre_{a}", _num(x), "mm") for a, x in zip("xyz", iso)]
    cov = fm.details.coverage
    complete = cov.complete if cov is not None else None
    prov = fm.provenance
    return Record("flexmap", sha or sha256_file(path), str(path), _created(prov.get("created"), path),
                  fingerprint=_fingerprint(fm), method=fm.method,
                  verdict=None if complete is None else ("complete" if complete else "incomplete"),
                  passed=None if complete is None else bool(complete), command=prov.get("command"),
                  cbctcal_version=prov.get("cbctcal_version"),
                  details={"views": len(fm.orbit), "views_measured": int(measured.sum()), "frame": frame,
                           "phantom": fm.phantom.name if fm.phantom else None}, measurements=ms)


def _created(text, path) -> str:
    """A file's ``created`` as the history stores times; the file's mtime when it has none."""
    if isinstance(text, str) and text:
        try:
            return format_time(parse_time(text))
        except HistoryError:
            pass
    return format_time(_dt.datetime.fromtimestamp(Path(path).stat().st_mtime, _dt.timezone.utc))


def _canonical_sha(doc: dict) -> str:
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()


def qa_record(doc: dict, *, path: str | None = None, sha: str | None = None) -> Record:
    """The record of a qa report (the ``cbctcal-qa`` JSON document): every measurement with its
    tolerance and verdict, as ``qa.<name>``.

    Parameters
    ----------
    doc : dict
        The document (:meth:`cbctcal.qa.QAReport.to_dict`, or a qa JSON file's content).
    path : str, optional
        The file it was read from.
    sha : str, optional
        The file's SHA-256 (default: of the document's canonical JSON).

    Returns
    -------
    Record
        kind "qa", ``taken_at`` the report's ``date``.

    Raises
    ------
    HistoryError
        A document without a list of measurements.
    """
    from ..checks import Check

    if not isinstance(doc.get("measurements"), list):
        raise HistoryError(f"{path or 'the qa report'}: not a cbctcal qa report (no 'measurements' list)")
    ms = []
    for m in doc["measurements"]:
        try:
            c = Check.from_qa_dict(m)
        except ValueError as e:
            raise HistoryError(f"{path or 'the qa report'}: {one_line(e)}") from None
        ms.append(Measurement(f"qa.{c.name}", _num(c.value), c.units or "1", _num(c.details.get("spread")),
                              _num(c.tolerance), c.passed))
    taken = _doc_time(doc.get("date"), path)
    passed = doc.get("passed") if isinstance(doc.get("passed"), bool) else None
    return Record("qa", sha or _canonical_sha(doc), path, taken, verdict=None if passed is None else
                  ("pass" if passed else "fail"), passed=passed, cbctcal_version=doc.get("cbctcal_version"),
                  details={"input": doc.get("input"), "geometry": doc.get("geometry"), "failed": doc.get("failed")},
                  measurements=ms)


def compare_record(doc: dict, *, path: str | None = None, sha: str | None = None) -> Record:
    """The record of a comparison (the ``cbctcal compare --json`` document): every check's value,
    tolerance and verdict as ``compare.<name>``.

    Parameters
    ----------
    doc : dict
        The document (``Comparison.summary.to_dict()``, or a compare JSON file's content).
    path : str, optional
        The file it was read from.
    sha : str, optional
        The file's SHA-256 (default: of the document's canonical JSON).

    Returns
    -------
    Record
        kind "compare", ``taken_at`` the ``created`` of the flexmap compared (``tonight``), else now.

    Raises
    ------
    HistoryError
        A document without a list of checks.
    """
    checks = doc.get("checks")
    if not isinstance(checks, list):
        raise HistoryError(f"{path or 'the comparison'}: not a cbctcal compare document (no 'checks' list)")
    ms = []
    for c in checks:
        if not isinstance(c, dict) or not isinstance(c.get("name"), str):
            raise HistoryError(f"{path or 'the comparison'}: a check is not a mapping with a name")
        ms.append(Measurement(f"compare.{c['name']}", _num(c.get("value")), str(c.get("units", "")),
                              _num(c.get("error", c.get("std_err"))), _num(c.get("tolerance")),
                              c.get("passed") if isinstance(c.get("passed"), bool) else None))
    tonight = doc.get("tonight") if isinstance(doc.get("tonight"), dict) else {}
    taken = _doc_time(tonight.get("created") or doc.get("date"), path)
    passed = doc.get("passed") if isinstance(doc.get("passed"), bool) else None
    verdict = doc.get("verdict") if isinstance(doc.get("verdict"), str) else None
    base = doc.get("baseline") if isinstance(doc.get("baseline"), dict) else {}
    return Record("compare", sha or _canonical_sha(doc), path, taken, verdict=verdict, passed=passed,
                  cbctcal_version=doc.get("cbctcal_version"),
                  details={"baseline": base.get("file"), "tonight": tonight.get("file"), "failed": doc.get("failed")},
                  measurements=ms)


def _doc_time(text, path) -> str:
    if isinstance(text, str) and text:
        return format_time(parse_time(text, what=f"{path or 'the document'}: its date"))
    if path is not None:
        return _created(None, path)
    return format_time(_dt.datetime.now(_dt.timezone.utc))


def record_from_file(path: str | Path) -> Record:
    """The record of any file the history takes: a flexmap, a qa JSON or a compare JSON, told apart
    by their schema (a compare JSON by its keys when it names none).

    Parameters
    ----------
    path : str or Path
        The file.

    Returns
    -------
    Record
        Its record.

    Raises
    ------
    HistoryError
        A file of another kind, or one that is not valid.
    FormatError
        Not a readable cbctcal file (missing, not HDF5 nor JSON).
    """
    from ..io import file_schema

    p = Path(path)
    schema = file_schema(p)
    if schema == "cbctcal-flexmap":
        return flexmap_record(p)
    if schema in ("cbctcal-qa", "cbctcal-compare", ""):
        data = p.read_bytes()  # once: parsed and hashed (a file the history refuses is never hashed)
        try:
            doc = json.loads(data)
        except (ValueError, RecursionError):
            doc = None
        if isinstance(doc, dict):  # keyed by the document's content, not its formatting
            rec = None
            if schema == "cbctcal-qa":
                from ..qa import read_report

                read_report(p)  # refuses a newer schema version or malformed measurements, in one line
                rec = qa_record(doc, path=str(p))
            elif schema == "cbctcal-compare" or {"checks", "verdict", "views_compared"} <= set(doc):
                rec = compare_record(doc, path=str(p))
            if rec is not None:
                rec.details["file_sha256"] = hashlib.sha256(data).hexdigest()
                return rec
    what = f"a {schema} file" if schema else "not a cbctcal file of a kind the history keeps"
    raise HistoryError(f"{p} is {what}; the history takes flexmaps (calibrate), qa JSON (qa -o) and "
                       "compare JSON (compare --json)")


__all__ = ["KINDS", "Measurement", "PARAM_QUANTITIES", "Record", "compare_record", "flexmap_record",
           "harmonic_fit", "qa_record", "record_from_file"]

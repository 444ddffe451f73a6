"""Every number and every file a user gives, checked in one place (issue 17).

* :func:`check_number` refuses NaN, infinity and a value outside a range, with one line naming the
  number: the check of the settings dataclasses (library users), in the words of the CLI's numeric
  options (:class:`cbctcal.cli.types.Finite`, which uses :func:`describe_range`).
* :func:`load_json` parses a JSON document strictly (duplicate keys, NaN/Infinity, huge integers,
  deep nesting are errors) and :func:`check_schema` validates it against a small declarative
  schema (:class:`Obj`, :class:`Num`, ...): unknown keys are errors that name the key and suggest
  the near miss. The phantom (docs/PHANTOM.md) and flexmap (docs/GEOMETRY.md) files use them.
* :func:`check_orbit_values` and :func:`check_detector_values` hold the limits of a geometry that
  every cbctcal file must keep (the readers' limits): ``import`` applies them to what the imager's
  headers and geometry files say, ``cbctcal.io`` to what a file holds (issue 24).
* :func:`load_xml` parses an XML file with bounded size, depth and element count, without entity
  declarations: every XML file cbctcal reads goes through it.
* :func:`available_memory` and :func:`check_fits` refuse a job that cannot fit in memory (or would
  run for days) before anything is allocated, naming the estimate and the limit.
"""

from __future__ import annotations

import difflib
import json
import math
import numbers
import os
from dataclasses import dataclass
from typing import Any

from .errors import CbctcalError


class ValidationError(CbctcalError, ValueError):
    """A number or a document that is not what it must be."""


# --------------------------------------------------------------------------------------------
# Numbers
# --------------------------------------------------------------------------------------------

def _g(x: float) -> str:
    return f"{x:g}"


def describe_range(lo=None, hi=None, *, lo_open: bool = False, hi_open: bool = False, integer: bool = False) -> str:
    """``'a finite number > 0'``, ``'an integer in [1, 4096]'``, ...

    Parameters
    ----------
    lo, hi : float, optional
        The bounds; None: unbounded on that side.
    lo_open, hi_open : bool
        Whether a bound itself is excluded.
    integer : bool
        Whether an integer is asked for.

    Returns
    -------
    str
        The range in words, for messages (``lo = 0`` open reads "a positive ...").
    """
    what = "an integer" if integer else "a finite number"
    if lo == 0 and lo_open:
        what, lo = ("a positive integer" if integer else "a positive finite number"), None
    if lo is not None and hi is not None:
        return f"{what} in {'(' if lo_open else '['}{_g(lo)}, {_g(hi)}{')' if hi_open else ']'}"
    if lo is not None:
        return f"{what} {'>' if lo_open else '>='} {_g(lo)}"
    if hi is not None:
        return f"{what} {'<' if hi_open else '<='} {_g(hi)}"
    return what


def in_range(v: float, lo, hi, lo_open: bool, hi_open: bool) -> bool:
    """Whether ``v`` lies in the range (``lo``/``hi`` None: unbounded on that side).

    Parameters
    ----------
    v : float
        The value.
    lo, hi : float or None
        The bounds.
    lo_open, hi_open : bool
        Whether each bound is excluded.

    Returns
    -------
    bool
    """
    if lo is not None and (v <= lo if lo_open else v < lo):
        return False
    if hi is not None and (v >= hi if hi_open else v > hi):
        return False
    return True


def check_number(value, name: str, lo=None, hi=None, *, lo_open: bool = False, hi_open: bool = False,
                 integer: bool = False, error: type[Exception] = ValidationError):
    """``value`` as a float (an int with ``integer``), finite and in range, else ``error`` with one
    line: ``"<name> must be a finite number > 0, got nan"``. A bool is not a number.

    Parameters
    ----------
    value : object
        The value to check (a real number; an integral float passes ``integer``).
    name : str
        What it is, as the message names it (an option or a settings field).
    lo, hi : float, optional
        The bounds; None: unbounded on that side.
    lo_open, hi_open : bool
        Whether a bound itself is excluded.
    integer : bool
        Ask for an integer.
    error : type of Exception
        The exception raised (default :class:`ValidationError`).

    Returns
    -------
    float or int
        ``value`` as a float, or as an int with ``integer``.

    Raises
    ------
    ValidationError
        (or ``error``) Not a number, not finite, not an integer when asked, or out of range.
    """
    desc = describe_range(lo, hi, lo_open=lo_open, hi_open=hi_open, integer=integer)
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise error(f"{name} must be {desc}, got {value!r}")
    if integer:
        if isinstance(value, numbers.Integral):
            v = int(value)
        elif math.isfinite(float(value)) and float(value).is_integer():
            v = int(value)
        else:
            raise error(f"{name} must be {desc}, got {value!r}")
    else:
        try:
            v = float(value)
        except OverflowError:
            raise error(f"{name} must be {desc}, got a number too large") from None
        if not math.isfinite(v):
            raise error(f"{name} must be {desc}, got {v}")
    if not in_range(v, lo, hi, lo_open, hi_open):
        raise error(f"{name} must be {desc}, got {_g(v) if not integer else v}")
    return v


#: Ranges shared by the CLI options and the file schemas (mm, degrees).
LENGTH_MAX_MM = 1e5       # 100 m: any position or distance in a file or an option
ANGLE_MAX_DEG = 3600.0    # ten turns: any angle
I0_MAX = 1e15             # photons per pixel; numpy's Poisson sampler stops near 9e18
PITCH_MAX_MM = 1e3        # a pixel pitch: no panel has metre-sized pixels
PANEL_MAX_PX = 1 << 20    # columns or rows of a panel
#: What a line integral -ln(I/I0) can be: at most ln(I0_MAX) (one count left of the brightest beam
#: cbctcal accepts), and not below -1 (I = e x I0: brighter than the bare beam beyond any noise).
LINE_INTEGRAL_MAX = math.log(I0_MAX)
LINE_INTEGRAL_MIN = -1.0


# --------------------------------------------------------------------------------------------
# Geometry: the limits every file keeps
# --------------------------------------------------------------------------------------------

#: How :func:`check_orbit_values` names an RTK parameter (mm, deg).
PARAM_WORDS = {"sid": "SID", "sdd": "SDD", "gantry": "gantry angle", "proj_offset_x": "panel offset x",
               "proj_offset_y": "panel offset y", "out_of_plane": "out-of-plane angle", "in_plane": "in-plane angle",
               "source_offset_x": "source offset x", "source_offset_y": "source offset y"}


def check_orbit_values(table, where: str, *, view=None, name=None, sdd_beyond_sid: bool = False,
                       error: type[Exception] = ValidationError) -> None:
    """Refuse RTK parameters (mm, deg) that no cbctcal file may hold: NaN or infinity, SID or SDD
    not in (0, :data:`LENGTH_MAX_MM`], any value beyond +-:data:`LENGTH_MAX_MM` (angles included);
    with ``sdd_beyond_sid``, an SDD not beyond the SID. One line names the first offender.

    Parameters
    ----------
    table : mapping of str to array_like
        RTK parameter name -> (N,) values, mm and deg (names of ``cbctcal.geometry.PARAM_NAMES``).
    where : str
        What the parameters come from, the message's start.
    view : callable, optional
        ``view(k)``: how the message names view ``k`` (default ``"view k"``).
    name : callable, optional
        ``name(param)``: how the message names a parameter (default "the " and its
        :data:`PARAM_WORDS`).
    sdd_beyond_sid : bool
        Also refuse ``SDD <= SID`` (a panel between the source and the isocentre).
    error : type of Exception
        The exception raised (default :class:`ValidationError`).

    Raises
    ------
    ValidationError
        (or ``error``) A value out of these limits.
    """
    import numpy as np

    def first(bad) -> int | None:  # the first view where ``bad`` holds, None if none
        k = np.flatnonzero(bad)
        return int(k[0]) if k.size else None

    view = view or (lambda k: f"view {k}")
    name = name or (lambda n: "the " + PARAM_WORDS.get(n, n))
    arrays = {n: np.atleast_1d(np.asarray(v, float)) for n, v in table.items()}
    for n, a in arrays.items():
        unit = "deg" if n in ("gantry", "out_of_plane", "in_plane") else "mm"
        if (k := first(~np.isfinite(a))) is not None:
            raise error(f"{where}: {view(k)}: {name(n)} is {a[k]}, not a finite number")
        if n in ("sid", "sdd") and (k := first(~((a > 0) & (a <= LENGTH_MAX_MM)))) is not None:
            raise error(f"{where}: {view(k)}: {name(n)} is {a[k]:g} mm, outside (0, {LENGTH_MAX_MM:g}] mm "
                        "(what any cbctcal file holds)")
        if (k := first(np.abs(a) > LENGTH_MAX_MM)) is not None:
            raise error(f"{where}: {view(k)}: {name(n)} is {a[k]:g} {unit}, beyond the +-{LENGTH_MAX_MM:g} {unit} "
                        "any cbctcal file holds")
    if sdd_beyond_sid and "sid" in arrays and "sdd" in arrays:
        sid, sdd = np.broadcast_arrays(arrays["sid"], arrays["sdd"])
        if (k := first(~(sdd > sid))) is not None:
            raise error(f"{where}: {view(k)}: need 0 < SID < SDD (the panel beyond the isocentre), got SID "
                        f"{sid[k]:g} mm, SDD {sdd[k]:g} mm")


def check_detector_values(n_u, n_v, pitch_u, pitch_v, origin_u, origin_v, where: str, *,
                          error: type[Exception] = ValidationError) -> None:
    """Refuse a panel no cbctcal file may hold: a size outside 1 .. :data:`PANEL_MAX_PX`, a pitch
    outside (0, :data:`PITCH_MAX_MM`], an origin beyond +-:data:`LENGTH_MAX_MM` (NaN and infinity
    included).

    Parameters
    ----------
    n_u, n_v : int
        Columns and rows.
    pitch_u, pitch_v : float
        Pixel pitch, mm.
    origin_u, origin_v : float
        Detector coordinate of pixel (0, 0), mm.
    where : str
        What the panel comes from, the message's start.
    error : type of Exception
        The exception raised (default :class:`ValidationError`).

    Raises
    ------
    ValidationError
        (or ``error``) A value out of these limits.
    """
    for label, v in (("columns", n_u), ("rows", n_v)):
        check_number(v, f"{where}: the panel's {label}", 1, PANEL_MAX_PX, integer=True, error=error)
    for label, v in (("pixel pitch u", pitch_u), ("pixel pitch v", pitch_v)):
        check_number(v, f"{where}: the {label} (mm)", 0, PITCH_MAX_MM, lo_open=True, error=error)
    for label, v in (("origin u", origin_u), ("origin v", origin_v)):
        check_number(v, f"{where}: the panel {label} (mm)", -LENGTH_MAX_MM, LENGTH_MAX_MM, error=error)


# --------------------------------------------------------------------------------------------
# XML files
# --------------------------------------------------------------------------------------------

MAX_XML_BYTES = 32 << 20      # 32 MiB: an RTK geometry of 50 000 projections with their matrices
MAX_XML_DEPTH = 64            # the machines' files nest 3 to 6 deep
MAX_XML_ELEMENTS = 1_000_000  # 50 000 RTK projections hold ~600 000


def load_xml(path, what: str, *, error: type[Exception] = ValidationError, max_bytes: int = MAX_XML_BYTES,
             max_depth: int = MAX_XML_DEPTH, max_elements: int = MAX_XML_ELEMENTS):
    """The root element of an XML file, parsed with bounds: a file over ``max_bytes``, elements
    nested deeper than ``max_depth`` or more than ``max_elements`` of them, an entity declaration
    (``<!ENTITY``: the billion-laughs expansion), a file that is missing, unreadable or not
    well-formed XML: one ``error`` line naming the file and ``what`` it is.

    Parameters
    ----------
    path : str or Path
        The file.
    what : str
        What the file is, the message's start (``"Elekta _Frames.xml"``).
    error : type of Exception
        The exception raised (default :class:`ValidationError`).
    max_bytes, max_depth, max_elements : int
        The bounds (defaults :data:`MAX_XML_BYTES`, :data:`MAX_XML_DEPTH`, :data:`MAX_XML_ELEMENTS`).

    Returns
    -------
    xml.etree.ElementTree.Element
        The document's root element, with its whole tree.

    Raises
    ------
    ValidationError
        (or ``error``) As above.
    """
    import xml.etree.ElementTree as ET
    from pathlib import Path

    from .errors import one_line

    p = Path(path)
    if not p.is_file():
        raise error(f"{what} {p}: no such file")
    try:
        size = p.stat().st_size
        if size > max_bytes:
            raise error(f"{what} {p}: {size} bytes, larger than any {what} (at most {format_bytes(max_bytes)})")
        with open(p, "rb") as f:  # at most one byte past the bound: a file grown since stat() is refused below
            data = f.read(max_bytes + 1)
    except OSError as e:
        raise error(f"{what} {p}: cannot read it ({one_line(e)})") from None
    if len(data) > max_bytes:
        raise error(f"{what} {p}: larger than any {what} (at most {format_bytes(max_bytes)})")
    if b"<!ENTITY" in data:
        raise error(f"{what} {p}: declares XML entities (<!ENTITY ...>), which no {what} does; refused (their "
                    "expansion can be made to fill any memory)")
    parser = ET.XMLPullParser(events=("start", "end"))
    depth = count = 0
    root = None
    try:
        for i in range(0, max(len(data), 1), 1 << 16):
            parser.feed(data[i:i + (1 << 16)])
            for ev, el in parser.read_events():
                if ev == "end":
                    depth -= 1
                    continue
                depth += 1
                count += 1
                if root is None:
                    root = el
                if depth > max_depth:
                    raise error(f"{what} {p}: elements nested deeper than {max_depth} levels (<{el.tag}> at level "
                                f"{depth}): no {what} nests so deep")
                if count > max_elements:
                    raise error(f"{what} {p}: more than {max_elements} elements: no {what} holds so many")
        parser.close()
    except ET.ParseError as e:
        raise error(f"{what} {p}: not well-formed XML ({e})") from None
    if root is None:  # pragma: no cover - close() raises on an empty document
        raise error(f"{what} {p}: no XML element in it")
    return root


# --------------------------------------------------------------------------------------------
# JSON documents
# --------------------------------------------------------------------------------------------

MAX_JSON_DEPTH = 32
MAX_INT_DIGITS = 18


def _no_duplicates(pairs):
    d = {}
    for k, v in pairs:
        if k in d:
            raise ValidationError(f"duplicate key {k!r} (each key may appear once)")
        d[k] = v
    return d


def _parse_int(s: str):
    if len(s.lstrip("-")) > MAX_INT_DIGITS:
        raise ValidationError(f"integer {s[:12]}... has {len(s.lstrip('-'))} digits; too large")
    return int(s)


def _parse_constant(s: str):
    raise ValidationError(f"{s} is not a number JSON allows (and never a valid value)")


def _depth(x, d: int = 0) -> int:
    if d > MAX_JSON_DEPTH:
        return d
    if isinstance(x, dict):
        return max([_depth(v, d + 1) for v in x.values()], default=d + 1)
    if isinstance(x, list):
        return max([_depth(v, d + 1) for v in x], default=d + 1)
    return d


def load_json_file(path, what: str, build, error: type[Exception], max_bytes: int, limit_text: str):
    """``build`` (e.g. a ``from_dict``) of a strictly parsed JSON file (:func:`load_json`): an
    unreadable file, one over ``max_bytes``, invalid JSON or a document ``build`` refuses (with
    ``error`` or :class:`ValidationError`) is one ``error`` line naming the file and the ``what``.

    Parameters
    ----------
    path : Path
        The file.
    what : str
        What the file is, for messages (e.g. ``"phantom"``).
    build : callable
        Makes the result from the parsed document; raises ``error`` or :class:`ValidationError`.
    error : type of Exception
        The exception raised.
    max_bytes : int
        The largest file read.
    limit_text : str
        ``max_bytes`` in words, for the message.

    Returns
    -------
    object
        What ``build`` returns.

    Raises
    ------
    error
        An unreadable file, one too large, invalid JSON, or a document ``build`` refuses.
    """
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise error(f"cannot read {what} file {path}: {e.strerror or e}") from None
    if len(raw) > max_bytes:
        raise error(f"{path}: {len(raw)} bytes is too large for a {what} file (at most {limit_text})")
    try:
        d = load_json(raw, f"cannot read {what} file {path}")
    except ValidationError as e:
        raise error(str(e)) from None
    try:
        return build(d)
    except (error, ValidationError) as e:
        raise error(f"{path}: {e}") from None


def load_json(text: str | bytes, what: str):
    """Parse ``text`` strictly: duplicate keys, NaN/Infinity, integers of more than 18 digits and
    nesting deeper than 32 are refused with one line starting with ``what``.

    Parameters
    ----------
    text : str or bytes
        The document (bytes are decoded as UTF-8).
    what : str
        The message's beginning, e.g. ``"cannot read phantom file p.json"``.

    Returns
    -------
    object
        The parsed document (dicts, lists, str, int, float, bool, None).

    Raises
    ------
    ValidationError
        Not UTF-8, not JSON, a duplicate key, NaN/Infinity, a huge integer or deep nesting.
    """
    try:
        if isinstance(text, bytes):
            text = text.decode("utf-8")
        out = json.loads(text, object_pairs_hook=_no_duplicates, parse_int=_parse_int, parse_constant=_parse_constant)
    except ValidationError as e:
        raise ValidationError(f"{what}: {e}") from None
    except UnicodeDecodeError as e:
        raise ValidationError(f"{what}: not UTF-8 text ({e.reason} at byte {e.start})") from None
    except json.JSONDecodeError as e:
        raise ValidationError(f"{what}: not valid JSON ({e.msg} at line {e.lineno} column {e.colno})") from None
    except RecursionError:
        raise ValidationError(f"{what}: nested too deeply") from None
    except ValueError as e:  # e.g. Python's limit on integer digits
        raise ValidationError(f"{what}: {str(e).splitlines()[0] if str(e) else 'unreadable'}") from None
    if _depth(out) > MAX_JSON_DEPTH:
        raise ValidationError(f"{what}: nested deeper than {MAX_JSON_DEPTH} levels")
    return out


# -- a small schema language ---------------------------------------------------------------

class Spec:
    """One node of a schema; :func:`check_schema` walks it."""

    def check(self, x, where: str):  # pragma: no cover - abstract
        """Check ``x`` against this node; each kind of node defines it.

        Parameters
        ----------
        x : object
            The parsed JSON value.
        where : str
            Its path in the document (``"bbs[3].position"``), for messages.

        Returns
        -------
        object
            The value as checked (numbers converted, containers rebuilt).

        Raises
        ------
        ValidationError
            ``x`` is not what the node describes; one line naming ``where``.
        """
        raise NotImplementedError


def _tname(x) -> str:
    if isinstance(x, bool):
        return "a boolean"
    if x is None:
        return "null"
    if isinstance(x, dict):
        return "an object"
    if isinstance(x, list):
        return "a list"
    if isinstance(x, str):
        return "a string"
    if isinstance(x, numbers.Real):
        return f"the number {x!r}"
    return type(x).__name__


@dataclass
class Num(Spec):
    """A number: ``lo``/``hi`` bounds (open with ``lo_open``/``hi_open``), an integer with ``integer``."""

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    integer: bool = False

    def check(self, x, where):
        """A number in range (:func:`check_number`).

        Returns
        -------
        float or int
            The number.

        Raises
        ------
        ValidationError
            Not a number (a bool is not one), not finite, or out of range.
        """
        if isinstance(x, bool) or not isinstance(x, numbers.Real):
            what = "an integer" if self.integer else "a number"
            raise ValidationError(f"{where} must be {what}, got {_tname(x)}")
        return check_number(x, where, self.lo, self.hi, lo_open=self.lo_open, hi_open=self.hi_open,
                            integer=self.integer)


@dataclass
class Str(Spec):
    """A string: one of ``choices`` (None: any), at most ``max_len`` characters."""

    choices: tuple[str, ...] | None = None
    max_len: int = 10000

    def check(self, x, where):
        """A string, one of ``choices`` if given, at most ``max_len`` characters.

        Returns
        -------
        str
            ``x``.

        Raises
        ------
        ValidationError
            Not a string, not one of the choices (the near one suggested), or too long.
        """
        if not isinstance(x, str):
            raise ValidationError(f"{where} must be a string, got {_tname(x)}")
        if self.choices is not None and x not in self.choices:
            near = difflib.get_close_matches(x, self.choices, n=1)
            hint = f" (did you mean {near[0]!r}?)" if near else ""
            raise ValidationError(f"{where} must be one of {', '.join(map(repr, self.choices))}, got {x!r}{hint}")
        if len(x) > self.max_len:
            raise ValidationError(f"{where} is longer than {self.max_len} characters")
        return x


@dataclass
class Const(Spec):
    """Exactly ``value`` (a schema tag such as ``"cbctcal-phantom"``)."""

    value: Any

    def check(self, x, where):
        """Exactly ``value`` (same type).

        Returns
        -------
        object
            ``x``.

        Raises
        ------
        ValidationError
            Anything else.
        """
        if type(x) is not type(self.value) or x != self.value:
            raise ValidationError(f"{where} must be {self.value!r}, got {x!r}")
        return x


@dataclass
class List(Spec):
    """A list of ``item``: exactly ``length`` long if given, else ``min_len`` to ``max_len``."""

    item: Spec
    min_len: int = 0
    max_len: int = 10000
    length: int | None = None

    def check(self, x, where):
        """A list of ``item``, ``length`` long or ``min_len`` to ``max_len``.

        Returns
        -------
        list
            The items as ``item`` checks them.

        Raises
        ------
        ValidationError
            Not a list, the wrong length, or an item refused (named by index).
        """
        if not isinstance(x, list):
            raise ValidationError(f"{where} must be a list, got {_tname(x)}")
        if self.length is not None and len(x) != self.length:
            raise ValidationError(f"{where} must list {self.length} values, got {len(x)}")
        if not self.min_len <= len(x) <= self.max_len:
            raise ValidationError(f"{where} must list {self.min_len} to {self.max_len} entries, got {len(x)}")
        return [self.item.check(v, f"{where}[{i}]") for i, v in enumerate(x)]


def Vec3(lo=-LENGTH_MAX_MM, hi=LENGTH_MAX_MM) -> List:
    """Three finite numbers.

    Parameters
    ----------
    lo, hi : float
        Bounds of each number (default +-:data:`LENGTH_MAX_MM`, for positions in mm).

    Returns
    -------
    List
        The schema node of a list of three numbers in [lo, hi].
    """
    return List(Num(lo, hi), length=3)


@dataclass
class Obj(Spec):
    """An object with known keys; ``required`` must be present, any other key is an error."""

    fields: dict[str, Spec]
    required: tuple[str, ...] = ()

    def check(self, x, where):
        """An object of the known ``fields``, the ``required`` ones present.

        Returns
        -------
        dict
            The values as their fields check them.

        Raises
        ------
        ValidationError
            Not an object, an unknown key (the near miss suggested), a missing key, or a value refused.
        """
        if not isinstance(x, dict):
            raise ValidationError(f"{where} must be an object {{...}}, got {_tname(x)}")
        for k in x:
            if k not in self.fields:
                near = difflib.get_close_matches(str(k), list(self.fields), n=1, cutoff=0.6)
                hint = f"; did you mean {near[0]!r}?" if near else f"; known keys: {', '.join(self.fields)}"
                raise ValidationError(f"{where}: unknown key {k!r}{hint}")
        for k in self.required:
            if k not in x:
                raise ValidationError(f"{where}: missing key {k!r}")
        return {k: self.fields[k].check(v, f"{where}.{k}" if where else k) for k, v in x.items()}


@dataclass
class Map(Spec):
    """An object with free keys (names) and values of one kind."""

    value: Spec
    keys: tuple[str, ...] | None = None
    max_len: int = 1000

    def check(self, x, where):
        """An object of at most ``max_len`` values of one kind, keys in ``keys`` if given.

        Returns
        -------
        dict
            The values as ``value`` checks them.

        Raises
        ------
        ValidationError
            Not an object, too many entries, an unknown key, or a value refused.
        """
        if not isinstance(x, dict):
            raise ValidationError(f"{where} must be an object {{...}}, got {_tname(x)}")
        if len(x) > self.max_len:
            raise ValidationError(f"{where} has more than {self.max_len} entries")
        for k in x:
            if self.keys is not None and k not in self.keys:
                near = difflib.get_close_matches(str(k), list(self.keys), n=1, cutoff=0.6)
                hint = f"; did you mean {near[0]!r}?" if near else f"; expected one of {', '.join(self.keys)}"
                raise ValidationError(f"{where}: unknown key {k!r}{hint}")
        return {k: self.value.check(v, f"{where}.{k}") for k, v in x.items()}


@dataclass
class AnyJSON(Spec):
    """Free-form content (a provenance block): anything JSON holds."""

    def check(self, x, where):
        """Anything: ``x`` as it is.

        Returns
        -------
        object
            ``x``.
        """
        return x


def check_schema(doc, spec: Spec, where: str = ""):
    """Validate ``doc`` against ``spec``; raises :class:`ValidationError` with one line.

    Parameters
    ----------
    doc : object
        The parsed document (:func:`load_json`).
    spec : Spec
        The schema.
    where : str
        The path of ``doc`` itself in messages (``""``: the document's root).

    Returns
    -------
    object
        The document as checked (numbers converted, containers rebuilt).

    Raises
    ------
    ValidationError
        The first value that does not match, named by its path.
    """
    return spec.check(doc, where)


# --------------------------------------------------------------------------------------------
# Memory and time, before allocating
# --------------------------------------------------------------------------------------------

def format_bytes(n: float, si: bool = False) -> str:
    """Bytes in words for messages, to 3 significant digits.

    Parameters
    ----------
    n : float
        A number of bytes.
    si : bool, optional
        Powers of 1000 (kB, MB, ..., as ``df -H`` counts disks) instead of 1024 (KiB, MiB, ...,
        as memory is counted; the default).

    Returns
    -------
    str
        E.g. ``"9.21 GiB"`` or ``"26.8 TB"``.
    """
    base, units = (1000, ("B", "kB", "MB", "GB", "TB", "PB", "EB")) if si else \
        (1024, ("B", "KiB", "MiB", "GiB", "TiB", "PiB", "EiB"))
    for unit in units:
        if abs(n) < base or unit == units[-1]:
            return f"{n:.3g} {unit}"
        n /= base
    return f"{n:.3g} {units[-1]}"  # pragma: no cover


def available_memory() -> int:
    """Bytes this process may still allocate: MemAvailable of /proc/meminfo (else the free pages of
    ``os.sysconf``), and no more than a cgroup's limit (``memory.max``) leaves.
    ``CBCTCAL_MEMORY_LIMIT`` (bytes) overrides it.

    Returns
    -------
    int
        Bytes.
    """
    env = os.environ.get("CBCTCAL_MEMORY_LIMIT")
    if env:
        try:
            return int(float(env))
        except ValueError:
            pass
    avail = None
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    avail = int(line.split()[1]) * 1024
                    break
    except OSError:
        pass
    if avail is None:
        try:
            avail = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError, AttributeError):
            avail = 1 << 62
    try:
        with open("/sys/fs/cgroup/memory.max") as f:
            lim = f.read().strip()
        with open("/sys/fs/cgroup/memory.current") as f:
            cur = int(f.read().strip())
        if lim != "max":
            avail = min(avail, max(int(lim) - cur, 0))
    except (OSError, ValueError):
        pass
    return int(avail)


#: The longest job we start: an estimate past this (at an optimistic rate) is refused.
WORK_LIMIT_S = 24 * 3600.0


def address_space_left() -> int | None:
    """Bytes of address space this process may still map under its ``RLIMIT_AS`` (``ulimit -v``):
    the soft limit less the current virtual size (``/proc/self/statm``); None without a limit (or
    where it cannot be read). A job past it dies of MemoryError however much RAM is free.

    Returns
    -------
    int or None
        Bytes, or None.
    """
    try:
        import resource

        soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    except (ImportError, OSError, ValueError):
        return None
    if soft == resource.RLIM_INFINITY or soft < 0:
        return None
    used = 0
    try:
        with open("/proc/self/statm") as f:
            used = int(f.read().split()[0]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        pass
    return max(int(soft) - used, 0)


def check_fits(what: str, nbytes: float, *, ops: float = 0.0, ops_per_s: float = 1e9,
               error: type[Exception] = ValidationError, hint: str = "", address_reserve: float | None = None) -> None:
    """Refuse ``what`` if it needs more than the available memory, or if ``ops`` operations at
    ``ops_per_s`` would take longer than :data:`WORK_LIMIT_S`; one line with the figure and the limit.

    Parameters
    ----------
    what : str
        The job, as the message names it (e.g. ``"reconstructing 512^3 voxels"``).
    nbytes : float
        Its estimated peak memory, bytes.
    ops : float
        Its estimated operations (0: no time check).
    ops_per_s : float
        An optimistic rate for them.
    error : type of Exception
        The exception raised (default :class:`ValidationError`).
    hint : str
        Appended to the message (what to do instead), if given.
    address_reserve : float, optional
        Also refuse ``what`` when ``nbytes`` plus this many bytes (threads' arenas and stacks) exceed
        the address space :func:`address_space_left` leaves under ``ulimit -v`` (None: not checked).

    Raises
    ------
    ValidationError
        (or ``error``) More memory than :func:`available_memory`, more time than
        :data:`WORK_LIMIT_S`, or more address space than :func:`address_space_left`.
    """
    avail = available_memory()
    hint = f"; {hint}" if hint else ""
    if nbytes > avail:
        raise error(f"{what} needs about {format_bytes(nbytes)} of memory, more than the {format_bytes(avail)} "
                    f"available{hint}")
    if ops and ops / ops_per_s > WORK_LIMIT_S:
        hours = ops / ops_per_s / 3600
        raise error(f"{what} would take about {hours:.3g} h ({ops:.3g} operations at {ops_per_s:.0e}/s), "
                    f"more than the {WORK_LIMIT_S / 3600:g} h limit{hint}")
    left = address_space_left() if address_reserve is not None else None
    if left is not None and nbytes + address_reserve > left:
        import resource

        limit = resource.getrlimit(resource.RLIMIT_AS)[0]
        raise error(f"{what} needs about {format_bytes(nbytes + address_reserve)} of address space, more than the "
                    f"{format_bytes(left)} this process's address-space limit leaves (ulimit -v {limit // 1024})"
                    f"{hint}, or raise the limit")

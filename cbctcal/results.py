"""Typed step results and their one serializer.

Every step function (simulate, import, detect, calibrate, reconstruct, export, compare, report, phantom
measure) returns a dataclass derived from :class:`Result`; the CLI reads its attributes, and ``--json``
prints :meth:`Result.to_dict`. The serializer is generic (in the spirit of pylinac's ``ResultBase`` and
``results_data(as_dict=True)``): the fields in their declared order, under their JSON key, each value
made JSON-ready by :func:`jsonable`. A field's metadata (:func:`rfield`) says how it is written:

- ``key``: the JSON key when it is not the field's name;
- ``omit``: ``"none"`` leaves the key out when the value is None, ``"empty"`` when it is empty or None
  (keys that a step writes only in some cases);
- ``flatten``: a mapping (or a :class:`Result`) whose items are written in place of the field;
- ``internal``: kept for the caller (an object, a large array), never written.

A result read back from a file's JSON may be written back as read (:func:`as_read`): that JSON's keys
in its order, each written even where a rule would leave it out (a key stored as null stays null), so
that a file written by another version, with its keys in another order or a null where this one writes
none, round-trips.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import PurePath
from typing import Any

import numpy as np

__all__ = ["Result", "rfield", "jsonable", "as_read"]

_OMIT = (None, "none", "empty")


def rfield(default: Any = dataclasses.MISSING, *, default_factory: Any = dataclasses.MISSING, key: str | None = None,
           omit: str | None = None, flatten: bool = False, internal: bool = False) -> Any:
    """A result field with its JSON writing rules (see the module's docstring).

    Parameters
    ----------
    default, default_factory
        As :func:`dataclasses.field`.
    key : str, optional
        The JSON key (default: the field's name).
    omit : {None, "none", "empty"}
        Leave the key out when the value is None ("none") or empty or None ("empty").
    flatten : bool
        Write a mapping's (or a result's) items in place of the field.
    internal : bool
        Never write the field.

    Returns
    -------
    dataclasses.Field
        The field, for a dataclass body.
    """
    if omit not in _OMIT:
        raise ValueError(f"omit is None, 'none' or 'empty', got {omit!r}")
    meta = {"key": key, "omit": omit, "flatten": flatten, "internal": internal}
    return dataclasses.field(default=default, default_factory=default_factory, metadata={"result": meta})


def jsonable(x: Any) -> Any:
    """``x`` made ready for :func:`json.dumps`: results and mappings as dicts, sequences and arrays as lists,
    numpy scalars as Python numbers, paths as strings; anything else as it is.

    Parameters
    ----------
    x : object
        The value.

    Returns
    -------
    object
        The JSON-ready value (floats stay floats, NaN included: the emitter decides about them).
    """
    if isinstance(x, Result):
        return x.to_dict()
    if isinstance(x, Mapping):
        return {k: jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, np.bool_):
        return bool(x)
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.floating):
        return float(x)
    if isinstance(x, PurePath):
        return str(x)
    return x


def _empty(v: Any) -> bool:
    if v is None:
        return True
    try:
        return len(v) == 0
    except TypeError:
        return False


@dataclasses.dataclass
class Result:
    """The base of every step's result: :meth:`to_dict` writes it as ``--json`` prints it."""

    def to_dict(self) -> dict:
        """The result as its step's JSON writes it (docs/FORMAT.md): the fields in order, by key.

        Returns
        -------
        dict
            JSON-ready (:func:`jsonable`).
        """
        out: dict = {}
        read = self.__dict__.get("_read_keys") or ()
        for f in dataclasses.fields(self):
            meta = f.metadata.get("result", {})
            if meta.get("internal"):
                continue
            v = getattr(self, f.name)
            omit = meta.get("omit")
            if ((omit == "none" and v is None) or (omit == "empty" and _empty(v))) and \
                    (meta.get("key") or f.name) not in read:
                continue
            if meta.get("flatten"):
                if v is not None:
                    out.update(jsonable(v))
                continue
            out[meta.get("key") or f.name] = jsonable(v)
        if read:  # as read (as_read): those keys first in their order, then any others as declared
            first = {k: out[k] for k in read if k in out}
            out = {**first, **{k: v for k, v in out.items() if k not in first}}
        return out

    @classmethod
    def from_fields(cls, d: dict):
        """The result from a flat dict keyed by its fields' names (as :meth:`to_dict` writes a result
        without keys, flattening or omissions; a BB file's notes): unknown keys are ignored, missing
        ones take their defaults.

        Parameters
        ----------
        d : dict
            The fields' values by name.

        Returns
        -------
        Result
            An instance of ``cls``.
        """
        return cls(**{f.name: d[f.name] for f in dataclasses.fields(cls) if f.name in d})


def as_read(result: Result, keys) -> Result:
    """Make ``result``'s :meth:`Result.to_dict` write ``keys`` (the keys of the JSON it was read from)
    first, in their order, each even where its ``omit`` rule would leave it out; any other key after
    them, in declared order: a result read from JSON is written back as read.

    Parameters
    ----------
    result : Result
        The result, read.
    keys : iterable of str
        The JSON's keys, in its order.

    Returns
    -------
    Result
        ``result`` itself.
    """
    result.__dict__["_read_keys"] = tuple(keys)
    return result

"""The one serializer of step results (cbctcal.results): field order, keys, omission, flattening, JSON-ready values."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from cbctcal.results import Result, jsonable, as_read, rfield


@dataclass
class _Inner(Result):
    a: float
    b: list = field(default_factory=list)


@dataclass
class _Outer(Result):
    z_first: int
    path: Path
    inner: _Inner
    klass: str = rfield("x", key="class")
    maybe: float | None = rfield(None, omit="none")
    extras: dict = rfield(default_factory=dict, omit="empty")
    details: dict = rfield(default_factory=dict, flatten=True)
    cache: object = rfield(None, internal=True)


def test_fields_in_order_by_key_with_rules():
    r = _Outer(np.int64(3), Path("/tmp/x.h5"), _Inner(np.float32(0.5), [np.arange(2)]), details={"k": np.bool_(True)},
               cache=object())
    d = r.to_dict()
    assert list(d) == ["z_first", "path", "inner", "class", "k"]
    assert d == {"z_first": 3, "path": "/tmp/x.h5", "inner": {"a": 0.5, "b": [[0, 1]]}, "class": "x", "k": True}
    assert type(d["z_first"]) is int and type(d["inner"]["a"]) is float and type(d["k"]) is bool
    json.dumps(d)  # JSON-ready
    r.maybe, r.extras = 0.0, {"e": 1}
    assert list(r.to_dict()) == ["z_first", "path", "inner", "class", "maybe", "extras", "k"]


def test_jsonable_leaves_plain_values_and_nan():
    assert jsonable({"a": (1, 2.5, None, "s")}) == {"a": [1, 2.5, None, "s"]}
    assert np.isnan(jsonable(np.float64("nan")))


def test_bad_omit_rule_refused():
    with pytest.raises(ValueError):
        rfield(None, omit="zero")


def test_as_read_writes_the_keys_as_read_then_the_others():
    r = _Outer(1, Path("p"), _Inner(0.5, []), details={"k": 2})
    assert list(as_read(r, ["k", "class", "unknown", "z_first"]).to_dict()) == ["k", "class", "z_first", "path",
                                                                                 "inner"]
    assert r == _Outer(1, Path("p"), _Inner(0.5, []), details={"k": 2})  # the order is no field
    r.maybe = 3.0  # set after reading: after the keys as read
    assert list(r.to_dict()) == ["k", "class", "z_first", "path", "inner", "maybe"]
    r = as_read(_Outer(1, Path("p"), _Inner(0.5, [])), ["maybe", "z_first"])  # read as null: written as null
    assert list(r.to_dict()) == ["maybe", "z_first", "path", "inner", "class"] and r.to_dict()["maybe"] is None

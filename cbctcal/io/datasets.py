"""Datasets with units (:func:`put`) and the checked readers of datasets, groups and attributes
(:func:`read_dataset`, :func:`read_scalar`, :func:`require_group`, :func:`attr_str`,
:func:`attr_json`, ...) that name what is wrong in a damaged file (``docs/FORMAT.md``)."""

from __future__ import annotations

import json

import h5py
import numpy as np

from ..errors import one_line
from .common import FormatError


def put(group: h5py.Group, name: str, data, units: str, **attrs) -> h5py.Dataset:
    """Write a dataset with its ``units`` attribute (and any other attributes).

    Parameters
    ----------
    group : h5py.Group
        Where the dataset goes.
    name : str
        Its name.
    data : array_like
        Its content.
    units : str
        The ``units`` attribute (``"mm"``, ``"deg"``, ``"px"``, ``"1"`` for dimensionless, ...).
    **attrs
        Further attributes (``description``, ``frame``, ``columns``, ...).

    Returns
    -------
    h5py.Dataset
        The new dataset.
    """
    ds = group.create_dataset(name, data=data)
    ds.attrs["units"] = units
    for k, v in attrs.items():
        ds.attrs[k] = v
    return ds


def dataset_name(group: h5py.Group, name: str) -> str:
    """The full name of ``name`` in ``group``, as messages name it (``/geometry/sdd``).

    Parameters
    ----------
    group : h5py.Group
        The parent group.
    name : str
        The member's name.

    Returns
    -------
    str
        The member's path in the file.
    """
    return f"{group.name.rstrip('/')}/{name}"


def require_group(parent: h5py.Group, name: str, path: str, *, what: str = "") -> h5py.Group:
    """A required group (``/geometry``, ``/phantom``, ...), or one line naming the file and it.

    Parameters
    ----------
    parent : h5py.Group
        Where it lies.
    name : str
        Its name.
    path : str
        The file, as messages name it.
    what : str
        What the group holds, for the message (``"the true orbit"``); empty: nothing said.

    Returns
    -------
    h5py.Group
        The group.

    Raises
    ------
    FormatError
        It is missing or a dataset.
    """
    where = dataset_name(parent, name)
    if name not in parent:
        raise FormatError(f"{path}: missing group {where}" + (f" ({what})" if what else ""))
    g = parent[name]
    if not isinstance(g, h5py.Group):
        raise FormatError(f"{path}: {where} is a dataset, not a group")
    return g


def optional_group(parent: h5py.Group, name: str, path: str) -> h5py.Group | None:
    """An optional group: :func:`require_group`'s when present, else None.

    Parameters
    ----------
    parent : h5py.Group
        Where it lies.
    name : str
        Its name.
    path : str
        The file, as messages name it.

    Returns
    -------
    h5py.Group or None
        The group, None when absent.
    """
    return require_group(parent, name, path) if name in parent else None


#: dtype kinds a dataset may have: numbers (bool counts as 0/1), integers, flags.
_KINDS = {"number": "fiub", "integer": "iub", "flag": "biu"}


def read_dataset(group: h5py.Group, name: str, path: str, *, shape: tuple | None = None,
                 kind: str | None = "number", finite: bool = False) -> np.ndarray:
    """A dataset's content, checked: present, a dataset, of ``kind`` (``"number"``, ``"integer"``,
    ``"flag"``), of ``shape`` (ints, None for any length) and, with ``finite``, free of NaN and
    infinity. Any failure is one :class:`FormatError` line naming the file and the dataset.

    Parameters
    ----------
    group : h5py.Group
        Where it lies.
    name : str
        Its name.
    path : str
        The file, as messages name it.
    shape : tuple, optional
        The shape it must have (None entries: any length); None: any.
    kind : str or None
        ``"number"``, ``"integer"`` or ``"flag"``; None: any dtype.
    finite : bool
        Refuse NaN and infinity.

    Returns
    -------
    numpy.ndarray
        Its content.
    """
    where = dataset_name(group, name)
    if name not in group:
        raise FormatError(f"{path}: missing dataset {where}")
    ds = group[name]
    if not isinstance(ds, h5py.Dataset):
        raise FormatError(f"{path}: {where} is a group, not a dataset")
    if kind is not None and ds.dtype.kind not in _KINDS[kind]:
        raise FormatError(f"{path}: {where} holds {ds.dtype} values, expected {'integers' if kind == 'integer' else 'numbers'}")
    if shape is not None:
        if len(ds.shape) != len(shape) or any(s is not None and s != d for s, d in zip(shape, ds.shape)):
            want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"
            raise FormatError(f"{path}: {where} has shape {ds.shape}, expected {want}")
    if ds.size * ds.dtype.itemsize > (1 << 26):
        from ..validate import available_memory

        if ds.size * ds.dtype.itemsize * 2 > available_memory():
            raise FormatError(f"{path}: {where} ({ds.size * ds.dtype.itemsize / 2 ** 30:.3g} GiB) does not fit in memory")
    try:
        a = ds[()]
    except (OSError, RuntimeError, ValueError, TypeError, KeyError) as e:
        raise FormatError(f"{path}: cannot read {where} (file truncated or damaged: {one_line(e)})") from None
    if finite and ds.dtype.kind == "f" and not np.all(np.isfinite(a)):
        raise FormatError(f"{path}: {where} holds NaN or infinity")
    return a


def read_scalar(group: h5py.Group, name: str, path: str, lo=None, hi=None, *, lo_open: bool = False,
                integer: bool = False):
    """A one-value dataset (shape () or (1,)), finite and in range.

    Parameters
    ----------
    group : h5py.Group
        Where it lies.
    name : str
        Its name.
    path : str
        The file, as messages name it.
    lo, hi : float, optional
        The range (None: unbounded on that side).
    lo_open : bool
        ``lo`` itself is out of range.
    integer : bool
        The value must be an integer.

    Returns
    -------
    int or float
        The value.
    """
    from ..validate import ValidationError, check_number

    a = read_dataset(group, name, path, kind="integer" if integer else "number")
    if np.size(a) != 1:
        raise FormatError(f"{path}: {dataset_name(group, name)} must hold one value, got shape {np.shape(a)}")
    v = np.asarray(a).reshape(-1)[0]
    try:
        return check_number(v.item(), f"{path}: {dataset_name(group, name)}", lo, hi, lo_open=lo_open,
                            integer=integer)
    except ValidationError as e:
        raise FormatError(str(e)) from None


def attr_str(obj, key: str, path: str, default: str = "") -> str:
    """A text attribute (bytes decoded); another type is one line naming it.

    Parameters
    ----------
    obj : h5py.Group or h5py.Dataset
        What carries the attribute.
    key : str
        The attribute's name.
    path : str
        The file, as messages name it.
    default : str
        The value when the attribute is absent.

    Returns
    -------
    str
        The text.
    """
    if key not in obj.attrs:
        return default
    v = obj.attrs[key]
    if isinstance(v, bytes):
        return v.decode("utf-8", "replace")
    if isinstance(v, str):
        return v
    raise FormatError(f"{path}: attribute {key!r} of {obj.name} must be text, got {type(v).__name__}")


def attr_json(obj, key: str, path: str, default=None, *, want: type = dict):
    """A JSON attribute (``notes``, ``summary``, ``settings``, ...) parsed, of type ``want``.

    Parameters
    ----------
    obj : h5py.Group or h5py.Dataset
        What carries the attribute.
    key : str
        The attribute's name.
    path : str
        The file, as messages name it.
    default : object, optional
        The value when the attribute is absent (None: an empty dict).
    want : type
        The type the parsed value must have.

    Returns
    -------
    object
        The parsed value.
    """
    if key not in obj.attrs:
        return {} if default is None else default
    text = attr_str(obj, key, path)
    try:
        v = json.loads(text)
    except (ValueError, RecursionError) as e:
        raise FormatError(f"{path}: attribute {key!r} of {obj.name} is not valid JSON ({one_line(e)})") from None
    if not isinstance(v, want):
        raise FormatError(f"{path}: attribute {key!r} of {obj.name} must be a JSON "
                          f"{'object' if want is dict else want.__name__}, got {type(v).__name__}")
    return v

"""Sets of view indices in words (``"3-7, 12"``), for messages and notes of detection, calibration,
export and reconstruction alike.
"""

from __future__ import annotations


def view_ranges(views) -> str:
    """View indices as ranges, e.g. ``"3-7, 12"`` (``"none"`` if empty).

    Parameters
    ----------
    views : iterable of int
        View indices.

    Returns
    -------
    str
    """
    v = sorted(int(x) for x in views)
    if not v:
        return "none"
    out, start = [], v[0]
    for a, b in zip(v, v[1:] + [None]):
        if b != a + 1:
            out.append(f"{start}-{a}" if a > start else f"{a}")
            start = b
    return ", ".join(out)

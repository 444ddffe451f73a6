"""What the readers of ``cbctcal import`` share: the error they raise (:class:`ImportFormatError`),
the bounded reading of an XML file and of the numbers its elements hold (:func:`xml_root`,
:func:`xml_float`: RTK's geometry files and the machines'), and the header record that the Varian
and DICOM readers give (:class:`VarianFrameInfo`).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import CbctcalError


class ImportFormatError(CbctcalError):
    """Input files that cannot be read as the projections or geometry they claim to be."""


def xml_root(path: str | Path, what: str) -> ET.Element:
    """The root element of an XML file, read or refused in one line; size, depth and element count
    bounded (:func:`cbctcal.validate.load_xml`).

    Parameters
    ----------
    path : str or Path
        The file.
    what : str
        The file's kind, for messages (``"RTK geometry"``, ``"Elekta _Frames.xml"``).

    Returns
    -------
    xml.etree.ElementTree.Element
        The document's root element, with its whole tree.

    Raises
    ------
    ImportFormatError
        What :func:`cbctcal.validate.load_xml` refuses: a file missing, unreadable, not well-formed,
        too large or too deep, or with an entity declaration.
    """
    from ..validate import load_xml

    return load_xml(path, what, error=ImportFormatError)


def xml_float(el: ET.Element, where: str) -> float:
    """The number an XML element holds (its text, white space around it ignored).

    Parameters
    ----------
    el : xml.etree.ElementTree.Element
        The element.
    where : str
        The file (and place in it) the element is in, for messages.

    Returns
    -------
    float
        The element's value, finite.

    Raises
    ------
    ImportFormatError
        A text that is not a number, or a number that is not finite.
    """
    try:
        v = float((el.text or "").strip())
    except ValueError:
        raise ImportFormatError(f"{where}: <{el.tag}> holds {el.text!r}, not a number") from None
    if not np.isfinite(v):
        raise ImportFormatError(f"{where}: <{el.tag}> is not finite")
    return v


# here, not in varian: dicom makes one too, and importing varian imports numba (~0.5 s)
@dataclass(frozen=True)
class VarianFrameInfo:
    """What a reader found in one file's header: frame shape (rows, cols), pixel type, where
    the pixels are, and the header values the geometry readers use."""

    shape: tuple[int, int]
    dtype: np.dtype
    pitch: tuple[float, float]  # (u, v) mm; 0 where the file does not say
    angle_deg: float  # the frame's gantry / source angle as the file gives it
    meta: dict
    empty: bool = False

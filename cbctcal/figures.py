"""Figures as PNG bytes, drawn without pyplot: each on its own Agg canvas, so that no global backend
is set and the report and the trend charts can be drawn inside any program."""

from __future__ import annotations

import io
from dataclasses import dataclass

__all__ = ["Figure", "PNG_DPI", "png_bytes", "subplots"]

#: The resolution of every PNG figure (the report's, the trend's).
PNG_DPI = 80


@dataclass
class Figure:
    """One figure of a page: ``name`` (the PNG's file stem), ``title``, ``caption`` and the PNG's bytes."""

    name: str  # file stem
    title: str
    caption: str
    png: bytes


def subplots(nrows: int = 1, ncols: int = 1, *, figsize, layout=None, **kw):
    """``pyplot.subplots`` without pyplot: a :class:`matplotlib.figure.Figure` on its own Agg canvas.

    Parameters
    ----------
    nrows, ncols : int
        The grid of axes.
    figsize : (float, float)
        Inches.
    layout : str, optional
        matplotlib's layout engine (e.g. ``"constrained"``).
    **kw
        Passed to :meth:`matplotlib.figure.Figure.subplots`.

    Returns
    -------
    tuple
        The figure and its axes.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure as MplFigure

    fig = MplFigure(figsize=figsize, dpi=PNG_DPI, layout=layout)
    FigureCanvasAgg(fig)
    return fig, fig.subplots(nrows, ncols, **kw)


def png_bytes(fig) -> bytes:
    """The figure as PNG bytes at :data:`PNG_DPI`.

    Parameters
    ----------
    fig : matplotlib.figure.Figure
        The figure.

    Returns
    -------
    bytes
        The PNG file's bytes.
    """
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=PNG_DPI)
    return buf.getvalue()

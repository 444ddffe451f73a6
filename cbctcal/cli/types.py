"""The click parameter types of the ``cbctcal`` numeric options: checked numbers.

* :class:`Finite` is the type of every numeric option: NaN and infinity are refused, and so is a
  value outside the option's range, with one line naming the option (the same words as
  :func:`cbctcal.validate.check_number`, the library's check).
* :class:`FiniteOr` is one of a few words or such a number.

The options that choose a word take :class:`cbctcal.cli.common.LibraryChoice`.
"""

from __future__ import annotations

import math
import numbers

import click

from ..validate import in_range, describe_range


class Finite(click.ParamType):
    """A finite number (or an integer) in a range: the type of every numeric CLI option.

    ``click.FloatRange`` lets NaN through (every comparison with NaN is false) and infinity
    through a one-sided range; this refuses both, with click's one-line message naming the option.
    """

    def __init__(self, lo=None, hi=None, *, lo_open: bool = False, hi_open: bool = False, integer: bool = False):
        self.lo, self.hi, self.lo_open, self.hi_open, self.integer = lo, hi, lo_open, hi_open, integer
        self.name = "integer" if integer else "number"

    def get_metavar(self, param, *args, **kwargs):  # click >= 8.2 passes ctx
        """The help text's placeholder.

        Parameters
        ----------
        param : click.Parameter
            The option (unused).
        *args, **kwargs
            What click passes besides (``ctx`` from click 8.2), unused.

        Returns
        -------
        str
            ``"INTEGER"`` or ``"FLOAT"``.
        """
        return "INTEGER" if self.integer else "FLOAT"

    def convert(self, value, param, ctx):
        """The option's value as a checked number (click calls it).

        Parameters
        ----------
        value : str or number
            The text from the command line (or a default).
        param : click.Parameter
            The option, named in the message.
        ctx : click.Context
            Click's context.

        Returns
        -------
        float or int
            The number, finite and in range.

        Raises
        ------
        click.BadParameter
            Not a number, NaN or infinite, not an integer when asked, or out of range (click
            prints it as one line naming the option and exits 2).
        """
        desc = describe_range(self.lo, self.hi, lo_open=self.lo_open, hi_open=self.hi_open, integer=self.integer)
        if isinstance(value, bool):
            self.fail(f"must be {desc}, got {value!r}", param, ctx)
        if isinstance(value, numbers.Real):
            v = value
        else:
            s = str(value).strip()
            try:
                v = int(s, 10) if self.integer else float(s)
            except ValueError:
                self.fail(f"must be {desc}, got {value!r}", param, ctx)
        if self.integer:
            if not isinstance(v, numbers.Integral):
                self.fail(f"must be {desc}, got {value!r}", param, ctx)
            v = int(v)
        else:
            try:
                v = float(v)
            except OverflowError:
                self.fail(f"must be {desc}, got a number too large", param, ctx)
            if not math.isfinite(v):
                self.fail(f"must be {desc}, got {value!r}", param, ctx)
        if not in_range(v, self.lo, self.hi, self.lo_open, self.hi_open):
            self.fail(f"must be {desc}, got {value!r}", param, ctx)
        return v

    def __repr__(self) -> str:
        return f"Finite({self.lo}, {self.hi})"


class FiniteOr(click.ParamType):
    """One of a few words, or a number of type :class:`Finite` (``--contrast-reference auto|local|MU``)."""

    name = "choice or number"

    def __init__(self, words: tuple[str, ...], number: Finite):
        self.words, self.number = tuple(words), number

    def convert(self, value, param, ctx):
        """One of the words as given, else :meth:`Finite.convert` of the number.

        Parameters
        ----------
        value : str or number
            The text from the command line (or a default).
        param : click.Parameter
            The option, named in the message.
        ctx : click.Context
            Click's context.

        Returns
        -------
        str, float or int
            The word, or the checked number.

        Raises
        ------
        click.BadParameter
            Neither a word nor a number in range; the message lists both.
        """
        if isinstance(value, str) and value in self.words:
            return value
        try:
            return self.number.convert(value, param, ctx)
        except click.BadParameter:
            self.fail(f"must be {' or '.join(map(repr, self.words))} or "
                      f"{describe_range(self.number.lo, self.number.hi, lo_open=self.number.lo_open, hi_open=self.number.hi_open)}, "
                      f"got {value!r}", param, ctx)


"""The corrections of what the panel recorded: dark / flat normalisation (:class:`Correction`,
:func:`make_correction`), the defective pixels' map and their interpolation (:func:`defect_map`,
:class:`DefectFill`), and the panel's lag (:class:`LagCorrection`).

Intensities are dark- and flat-corrected, ``I = (raw - dark) / (flat - dark) * I0`` with
``I0 = median(flat - dark)`` (bare-beam counts per pixel) unless ``--i0`` is given; without a flat
field, ``--i0`` is required. Line integrals are stored as read.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from ..errors import one_line
from .common import ImportFormatError
from .frames import FrameStack

#: A pixel is **dead** when its gain (flat - dark) is <= 0, or below this fraction of the median gain
#: of its neighbourhood (:data:`DEFECT_BLOCK` px square): a pixel that collects less than half the
#: charge of its neighbours under the same beam is no pixel to measure with (healthy panels' pixel
#: gains scatter by 5-20 % about their neighbours'; the heel effect and vignetting vary over tens of
#: pixels, which the local median follows).
DEAD_GAIN_FRACTION = 0.5
#: ... or below this fraction of the whole panel's median gain (a dead cluster larger than half a
#: neighbourhood, which its own local median cannot show; no panel's bare beam falls this far).
DEAD_GAIN_GLOBAL_FRACTION = 0.2
#: A pixel is **bright** (stuck high, or a gain far off its neighbours') when its gain exceeds this
#: multiple of its neighbourhood's median gain.
BRIGHT_GAIN_FACTOR = 2.0
#: A pixel is **hot** when its dark value exceeds its neighbourhood's median by this many robust
#: sigmas (1.4826 x the median absolute deviation of the dark's departures from its local median,
#: over the panel): 6 sigma is a false alarm in 1e9 Gaussian pixels; a hot pixel's dark current is
#: high and drifts, so the dark subtracted from it is not the one under the beam.
HOT_SIGMA = 6.0
#: ... and by at least this fraction of the median gain (so that a dark of almost no spread, e.g.
#: integer counts of one value, does not make every pixel one count above the median hot).
HOT_MIN_GAIN_FRACTION = 0.01
#: A pixel is **noisy** (with at least :data:`NOISY_MIN_FLATS` flat frames) when its temporal variance
#: over the flats, per count of gain (quantum noise grows with the gain), exceeds that of its
#: neighbourhood (median) by the chi-square quantile of
#: ``n - 1`` degrees of freedom at this false-alarm probability per pixel (0.01 false alarm on a 1 Mpx
#: panel, a few times more with the scatter of the local median itself) ...
NOISY_FALSE_ALARM = 1e-8
#: ... and its standard deviation that of its neighbourhood by at least this factor (with many flats
#: the chi-square bound alone would flag pixels only marginally noisier).
NOISY_MIN_FACTOR = 2.0
#: The fewest flat frames whose temporal spread says which pixels are noisy.
NOISY_MIN_FLATS = 3
#: The neighbourhood of the local medians, px (blocks of this size; :func:`_local_median`).
DEFECT_BLOCK = 16
#: More than this fraction of the panel defective is refused: a defect is interpolated from good
#: neighbours, which such a panel does not have (and a map that large is a wrong map or field).
DEFECT_MAX_FRACTION = 0.5
#: The causes of a defect, in the order the counts are given (``file``: ``--defect-map``).
DEFECT_CAUSES = ("dead", "bright", "hot", "noisy", "file")


def _local_median(a: np.ndarray, block: int = DEFECT_BLOCK, valid: np.ndarray | None = None) -> np.ndarray:
    """The median of each ``block`` x ``block`` tile of ``a`` (edge tiles padded by repeating the edge),
    spread back over the tile: a local median that follows a panel's slow variations at a fraction of a
    median filter's cost. ``valid``: pixels the median is taken over (NaN where a tile has none)."""
    n_v, n_u = a.shape
    b_v, b_u = min(block, n_v), min(block, n_u)
    pv, pu = (-n_v) % b_v, (-n_u) % b_u
    x = np.pad(np.asarray(a, float), ((0, pv), (0, pu)), mode="edge")
    if valid is not None:
        x = np.where(np.pad(valid, ((0, pv), (0, pu)), mode="edge"), x, np.nan)
    t = x.reshape(x.shape[0] // b_v, b_v, x.shape[1] // b_u, b_u).transpose(0, 2, 1, 3).reshape(
        x.shape[0] // b_v, x.shape[1] // b_u, -1)
    with np.errstate(all="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN tiles
            med = np.nanmedian(t, axis=-1) if valid is not None else np.median(t, axis=-1)
    return np.repeat(np.repeat(med, b_v, 0), b_u, 1)[:n_v, :n_u]


def _robust_sigma(x: np.ndarray) -> float:
    """1.4826 x the median absolute deviation of ``x`` from its median (the Gaussian sigma)."""
    x = np.asarray(x, float).ravel()
    return float(1.4826 * np.median(np.abs(x - np.median(x)))) if x.size else 0.0


def defect_map(dark: np.ndarray | None, flat: np.ndarray | None, *, flat_var: np.ndarray | None = None,
               n_flats: int = 1, extra: np.ndarray | None = None,
               i0: float | None = None) -> tuple[np.ndarray, dict]:
    """The panel's defective pixels, from its dark and flat fields and a given map.

    The rules (thresholds: this module's constants): **dead** ``flat - dark <= 0``, or a gain below
    :data:`DEAD_GAIN_FRACTION` x its neighbourhood's median (or :data:`DEAD_GAIN_GLOBAL_FRACTION` x
    the panel's); **bright** a gain above :data:`BRIGHT_GAIN_FACTOR` x its neighbourhood's median;
    **hot** a dark above its neighbourhood's median by :data:`HOT_SIGMA` robust sigmas (and at
    least :data:`HOT_MIN_GAIN_FRACTION` x the median gain); **noisy** (``n_flats`` >=
    :data:`NOISY_MIN_FLATS`) a temporal variance of the flats above its neighbourhood's by the
    chi-square bound of :data:`NOISY_FALSE_ALARM` and a standard deviation at least
    :data:`NOISY_MIN_FACTOR` x theirs; **file** nonzero in ``extra``. Neighbourhoods are the
    :data:`DEFECT_BLOCK` px tiles of :func:`_local_median`, their medians over the pixels not dead.

    Parameters
    ----------
    dark : ndarray (rows, cols) or None
        The mean dark frame, counts.
    flat : ndarray (rows, cols) or None
        The mean flat frame, counts (its gain is ``flat - dark``).
    flat_var : ndarray (rows, cols), optional
        The flats' temporal variance per pixel (each frame scaled to the frames' common median
        first, so that the tube's output changing between frames is no pixel noise), counts^2.
    n_flats : int
        How many flat frames ``flat_var`` is over.
    extra : ndarray (rows, cols) of bool, optional
        A given map (``--defect-map``), True = defective.
    i0 : float, optional
        The bare-beam counts: the scale of :data:`HOT_MIN_GAIN_FRACTION` without a flat field.

    Returns
    -------
    mask : ndarray (rows, cols) of bool
        True where the pixel is defective (any cause).
    counts : dict
        ``total`` and the pixels of each cause in :data:`DEFECT_CAUSES` (a pixel may have several).

    Raises
    ------
    ImportFormatError
        A flat field nowhere brighter than the dark.
    """
    shape = next(a.shape for a in (flat, dark, extra) if a is not None) if any(
        a is not None for a in (flat, dark, extra)) else (0, 0)
    causes = {c: np.zeros(shape, bool) for c in DEFECT_CAUSES}
    med_gain = None
    if flat is not None:
        gain = flat - dark if dark is not None else np.asarray(flat, float)
        nonpos = ~(gain > 0)
        if nonpos.all():
            raise ImportFormatError("flat field is not brighter than the dark field anywhere")
        med_gain = float(np.median(gain[~nonpos]))
        local = _local_median(gain, valid=~nonpos)
        local = np.where(np.isfinite(local), local, med_gain)
        causes["dead"] = nonpos | (gain < DEAD_GAIN_FRACTION * local) | (gain < DEAD_GAIN_GLOBAL_FRACTION * med_gain)
        causes["bright"] = ~nonpos & (gain > BRIGHT_GAIN_FACTOR * local)
        if flat_var is not None and n_flats >= NOISY_MIN_FLATS:
            from scipy.stats import chi2

            ok = ~causes["dead"]
            # quantum noise: a pixel's variance grows with its gain, so variance per gain is compared
            rel = np.asarray(flat_var, float) / np.where(ok, gain, 1.0)
            lv = _local_median(rel, valid=ok)
            lv = np.where(np.isfinite(lv), lv, float(np.median(rel[ok])) if ok.any() else 0.0)
            lv = lv / (chi2.median(n_flats - 1) / (n_flats - 1))  # a sample variance's median -> its mean
            ratio = chi2.isf(NOISY_FALSE_ALARM, n_flats - 1) / (n_flats - 1)
            bound = np.maximum(ratio, NOISY_MIN_FACTOR ** 2) * lv
            causes["noisy"] = ok & (rel > bound) & (lv > 0)
    if dark is not None:
        local_d = _local_median(dark)
        resid = dark - local_d
        sig = _robust_sigma(resid)
        scale = med_gain if med_gain is not None else i0
        floor = HOT_MIN_GAIN_FRACTION * scale if scale is not None else 0.0
        causes["hot"] = resid > max(HOT_SIGMA * sig, floor, 1e-12 * max(1.0, float(np.abs(local_d).max())))
    if extra is not None:
        causes["file"] = np.asarray(extra, bool)
    mask = np.zeros(shape, bool)
    for c in DEFECT_CAUSES:
        mask |= causes[c]
    counts = {"total": int(mask.sum()), **{c: int(causes[c].sum()) for c in DEFECT_CAUSES}}
    return mask, counts


def read_defect_file(path: str | Path, shape: tuple[int, int]) -> np.ndarray:
    """A defect map given as a file (``--defect-map``): a TIFF (one page) or a ``.npy`` array, nonzero =
    defective, in the orientation of the frames as read (before ``--flip-rows`` / ``--flip-cols``).

    Parameters
    ----------
    path : str or Path
        The file.
    shape : (int, int)
        The frames' (rows, cols): the map must have it.

    Returns
    -------
    ndarray (rows, cols) of bool
        True = defective.

    Raises
    ------
    ImportFormatError
        A file that cannot be read, a map of another size, or one with NaN.
    """
    p = Path(path)
    try:
        if p.suffix.lower() == ".npy":
            a = np.load(p, allow_pickle=False)
        else:
            import tifffile

            a = tifffile.imread(p)
    except (OSError, ValueError) as e:
        raise ImportFormatError(f"--defect-map {p}: cannot read it ({one_line(e)})") from None
    except Exception as e:  # tifffile raises many kinds on damaged files
        raise ImportFormatError(f"--defect-map {p}: cannot read it as a TIFF or .npy mask ({one_line(e)})") from None
    a = np.asarray(a)
    if a.ndim == 3 and a.shape[0] == 1:
        a = a[0]
    if a.shape != tuple(shape):
        raise ImportFormatError(f"--defect-map {p} is {' x '.join(map(str, a.shape))}, the frames are {shape[0]} x "
                                f"{shape[1]} (rows x cols, as read, before any flip)")
    if a.dtype.kind not in "biuf":
        raise ImportFormatError(f"--defect-map {p} holds {a.dtype} values, not a mask of numbers")
    if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
        raise ImportFormatError(f"--defect-map {p} holds NaN or infinity")
    return a != 0


class DefectFill:
    """Replaces a frame's defective pixels by a linear interpolation from the nearest good pixels of
    their row (left and right) and column (above and below), the two directions weighted by
    1 / their gap (a dead column is filled along its rows, a dead row along its columns); a pixel
    whose row and column hold no good pixel (where a dead row crosses a dead column) then takes the
    mean of its four neighbours once they are filled (the nearest good pixel's value first)."""

    def __init__(self, mask: np.ndarray):
        self.mask = np.asarray(mask, bool)
        n_v, n_u = self.mask.shape
        good = ~self.mask
        if not good.any():
            raise ImportFormatError("every pixel is defective: nothing to interpolate from")
        self.where = np.flatnonzero(self.mask)
        r, c = np.divmod(self.where, n_u)
        idx_u = np.broadcast_to(np.arange(n_u), (n_v, n_u))
        idx_v = np.broadcast_to(np.arange(n_v)[:, None], (n_v, n_u))
        left = np.maximum.accumulate(np.where(good, idx_u, -1), axis=1)[r, c]
        right = (n_u - 1 - np.maximum.accumulate(np.where(good, n_u - 1 - idx_u, -1)[:, ::-1], axis=1)[:, ::-1])[r, c]
        up = np.maximum.accumulate(np.where(good, idx_v, -1), axis=0)[r, c]
        down = (n_v - 1 - np.maximum.accumulate(np.where(good, n_v - 1 - idx_v, -1)[::-1], axis=0)[::-1])[r, c]
        right = np.where(right >= n_u, -1, right)
        down = np.where(down >= n_v, -1, down)
        n = len(self.where)
        idx = np.zeros((n, 4), np.int64)
        w = np.zeros((n, 4))

        def direction(lo, hi, pos, flat_of, k):
            both, only_lo, only_hi = (lo >= 0) & (hi >= 0), (lo >= 0) & (hi < 0), (lo < 0) & (hi >= 0)
            gap = np.where(both, hi - lo, np.where(only_lo, 2 * (pos - lo), np.where(only_hi, 2 * (hi - pos), 0)))
            wd = np.where(gap > 0, 1.0 / np.maximum(gap, 1), 0.0)
            t = np.where(both, (pos - lo) / np.maximum(hi - lo, 1), np.where(only_hi, 1.0, 0.0))
            idx[:, k] = flat_of(np.where(lo >= 0, lo, np.maximum(hi, 0)))
            idx[:, k + 1] = flat_of(np.where(hi >= 0, hi, np.maximum(lo, 0)))
            w[:, k] = wd * (1 - t)
            w[:, k + 1] = wd * t
            return wd

        wr = direction(left, right, c, lambda u: r * n_u + u, 0)
        wc = direction(up, down, r, lambda v: v * n_u + c, 2)
        tot = wr + wc
        lone = tot == 0
        if lone.any():  # neither row nor column has a good pixel: the nearest good pixel
            from scipy.ndimage import distance_transform_edt

            _, (iv, iu) = distance_transform_edt(self.mask, return_indices=True)
            idx[lone, 0] = iv.ravel()[self.where[lone]] * n_u + iu.ravel()[self.where[lone]]
            w[lone, 0] = 1.0
            tot = np.where(lone, 1.0, tot)
        self.idx, self.w = idx, w / tot[:, None]
        self.lone = self.where[lone]
        lr, lc = np.divmod(self.lone, n_u)
        nb = np.stack([np.clip(lr - 1, 0, n_v - 1) * n_u + lc, np.clip(lr + 1, 0, n_v - 1) * n_u + lc,
                       lr * n_u + np.clip(lc - 1, 0, n_u - 1), lr * n_u + np.clip(lc + 1, 0, n_u - 1)], axis=1)
        self.lone_nb = nb

    def apply(self, a: np.ndarray) -> np.ndarray:
        """``a`` (rows, cols) with its defective pixels interpolated (in place when it is a float array).

        Parameters
        ----------
        a : ndarray (rows, cols)
            A frame.

        Returns
        -------
        ndarray (rows, cols)
            The frame filled.
        """
        if not len(self.where):
            return a
        a = np.asarray(a, float) if a.dtype.kind != "f" else a
        flat = a.reshape(-1)
        flat[self.where] = np.sum(flat[self.idx] * self.w, axis=1)
        if len(self.lone):
            flat[self.lone] = np.mean(flat[self.lone_nb], axis=1)
        return a


#: The most lag coefficients ``--lag`` takes (frames of memory).
LAG_MAX_TERMS = 64


def check_lag(coefficients: Sequence[float]) -> tuple[float, ...]:
    """The lag coefficients ``a1, a2, ...`` (``--lag``), checked: each finite and >= 0, their sum < 1,
    at most :data:`LAG_MAX_TERMS`, and a model whose inverse is stable (the recursion of
    :class:`LagCorrection` would otherwise amplify each frame's noise without bound: e.g. one
    coefficient of 0.5 or more keeps more of the last frame than the new frame gives).

    Parameters
    ----------
    coefficients : sequence of float
        ``a_k``: the fraction of frame ``n - k``'s signal read out in frame ``n``.

    Returns
    -------
    tuple of float
        The coefficients.

    Raises
    ------
    ImportFormatError
        Any of the above violated.
    """
    a = np.asarray([float(x) for x in coefficients], float)
    if a.size == 0 or a.size > LAG_MAX_TERMS:
        raise ImportFormatError(f"--lag takes 1 to {LAG_MAX_TERMS} coefficients a1,a2,..., got {a.size}")
    if not np.all(np.isfinite(a)) or np.any(a < 0):
        raise ImportFormatError(f"--lag coefficients must be finite and >= 0, got {','.join(f'{x:g}' for x in a)}")
    if a.sum() >= 1:
        raise ImportFormatError(f"--lag coefficients must sum to less than 1 (the fraction of a frame's signal read "
                                f"out later), got {a.sum():g}")
    a0 = 1.0 - a.sum()
    roots = np.roots(np.concatenate([[a0], a])) if a.any() else np.zeros(0)
    if roots.size and np.max(np.abs(roots)) >= 1 - 1e-9:
        raise ImportFormatError(f"--lag {','.join(f'{x:g}' for x in a)}: the correction would be unstable (the "
                                f"recursion's pole at |z| = {np.max(np.abs(roots)):.3g} >= 1: the lagged signal exceeds "
                                "the new one); panels' first-frame lag is a few per cent")
    return tuple(float(x) for x in a)


class LagCorrection:
    """The inverse of the panel's lag, frame by frame in acquisition order.

    The model (a linear time-invariant lag, the discrete impulse response of Hsieh et al. 2000 and
    Starman et al. 2011 given sample by sample): the signal read in frame ``n`` is
    ``y_n = (1 - sum_k a_k) x_n + sum_k a_k x_(n-k)``, ``x`` the signal the beam gave (dark
    subtracted), ``x_(n<0) = 0`` (no beam before the first frame). Its inverse is the recursion
    ``x_n = (y_n - sum_k a_k x_(n-k)) / (1 - sum_k a_k)`` over the frames already corrected.
    """

    def __init__(self, coefficients: Sequence[float]):
        self.a = check_lag(coefficients)
        self.a0 = 1.0 - sum(self.a)
        from collections import deque

        self.history: "deque[np.ndarray]" = deque(maxlen=len(self.a))  # x_(n-1), x_(n-2), ...

    def apply(self, y: np.ndarray) -> np.ndarray:
        """The next frame's signal with the lag of the earlier frames removed.

        Parameters
        ----------
        y : ndarray (rows, cols)
            The frame as read (dark subtracted), counts.

        Returns
        -------
        ndarray (rows, cols)
            ``x_n``, float64.
        """
        acc = np.array(y, dtype=float, copy=True)
        for ak, prev in zip(self.a, self.history):
            if ak:
                acc -= ak * prev
        x = acc / self.a0
        self.history.appendleft(x)
        return x


def add_lag(frames: np.ndarray, coefficients: Sequence[float]) -> np.ndarray:
    """The forward lag model of :class:`LagCorrection` applied to a sequence (for tests and simulations).

    Parameters
    ----------
    frames : ndarray (n, rows, cols)
        The signals ``x_n`` in acquisition order.
    coefficients : sequence of float
        ``a1, a2, ...``.

    Returns
    -------
    ndarray (n, rows, cols)
        ``y_n = (1 - sum a) x_n + sum_k a_k x_(n-k)``, float64.
    """
    a = check_lag(coefficients)
    x = np.asarray(frames, float)
    y = (1.0 - sum(a)) * x
    for k, ak in enumerate(a, 1):
        if ak and k < len(x):
            y[k:] += ak * x[:-k]
    return y


def _flat_stats(stack: FrameStack) -> tuple[np.ndarray, np.ndarray | None]:
    """The flat frames' mean (as :meth:`FrameStack.mean`) and, with at least :data:`NOISY_MIN_FLATS`
    frames, their temporal variance per pixel with each frame scaled to the frames' mean median first,
    in one pass over the frames: frame k scaled is ``ref * (a_k / med_k)``, so the variance is ``ref^2``
    times that of ``a_k / med_k`` (Welford); a frame whose median is not positive is kept unscaled, its
    ``a_k / ref`` taken once ``ref`` is known."""
    acc = np.zeros(stack.shape)
    want_var = len(stack) >= NOISY_MIN_FLATS
    n, mean_y, m2 = 0, None, None
    meds, unscaled = [], []

    def add(y):
        nonlocal n, mean_y, m2
        n += 1
        if mean_y is None:
            mean_y, m2 = y.copy(), np.zeros_like(y)
        else:
            d = y - mean_y
            mean_y += d / n
            m2 += d * (y - mean_y)

    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        for a in stack.frames():
            acc += a
            if want_var:
                med = float(np.median(a))
                meds.append(med)
                if med > 0:
                    add(a / med)
                else:
                    unscaled.append(a)
        mean = acc / len(stack)
        if not want_var:
            return mean, None
        ref = float(np.mean(meds))
        for a in unscaled:
            add(a / ref)
        return mean, ref * ref * m2 / (n - 1)


@dataclass
class Correction:
    """Dark / flat correction, lag correction, defect interpolation and orientation applied to every
    frame (in acquisition order: the lag correction keeps the frames before)."""

    kind: str  # "intensity" or "line_integral"
    i0: float | None
    dark: np.ndarray | None = None
    gain: np.ndarray | None = None  # flat - dark, bad pixels set to 1
    bad: np.ndarray | None = None  # pixels whose flat - dark <= 0
    flip_rows: bool = False
    flip_cols: bool = False
    clipped: int = 0
    defects: np.ndarray | None = None  # (rows, cols) bool, frames as read; None: no map was made
    defect_counts: dict = field(default_factory=dict)
    fill: "DefectFill | None" = None
    lag: "LagCorrection | None" = None

    @property
    def stored_defects(self) -> np.ndarray | None:
        """The defect map in the orientation of the stored projections (flipped as they are), or None."""
        m = self.defects
        if m is None:
            return None
        if self.flip_rows:
            m = m[::-1, :]
        if self.flip_cols:
            m = m[:, ::-1]
        return np.ascontiguousarray(m)

    def apply(self, a: np.ndarray) -> np.ndarray:
        """One frame corrected: for intensities dark subtracted, the lag of the frames before removed
        (:class:`LagCorrection`), ``* i0 / (flat - dark)``; then the defective pixels interpolated
        (:class:`DefectFill`), negative intensities set to 0 and counted in ``clipped``, and the frame
        flipped as asked.

        Parameters
        ----------
        a : ndarray, (rows, cols)
            A raw frame, counts (or line integrals, which are only filled and flipped).

        Returns
        -------
        ndarray, (rows, cols)
            The corrected frame, float32, C-contiguous.
        """
        if self.kind == "intensity":
            if self.dark is not None:
                a = a - self.dark
            if self.lag is not None:
                a = self.lag.apply(a)
            if self.gain is not None:
                a = a / self.gain * self.i0
            if self.fill is not None:
                a = self.fill.apply(np.array(a, dtype=float, copy=True))
            neg = a < 0
            if neg.any():
                self.clipped += int(neg.sum())
                a = np.where(neg, 0.0, a)
        elif self.fill is not None:
            a = self.fill.apply(np.array(a, dtype=float, copy=True))
        if self.flip_rows:
            a = a[::-1, :]
        if self.flip_cols:
            a = a[:, ::-1]
        return np.ascontiguousarray(a, dtype=np.float32)


def make_correction(kind: str, shape: tuple[int, int], *, i0: float | None, dark: FrameStack | None,
                    flat: FrameStack | None, flip_rows: bool, flip_cols: bool,
                    defect_file: str | Path | None = None, lag: Sequence[float] | None = None
                    ) -> tuple[Correction, dict]:
    """The dark/flat correction of the projections (module docstring: ``I0 = median(flat - dark)``
    unless ``i0`` is given), their defect map (:func:`defect_map`) and lag correction.

    Parameters
    ----------
    kind : str
        ``"intensity"`` or ``"line_integral"`` (no dark or flat field, no lag then).
    shape : (int, int)
        The projections' (rows, cols); the fields must match it.
    i0 : float or None
        Bare-beam counts per pixel; None: from the flat field.
    dark, flat : FrameStack or None
        The dark and flat fields (their mean frames are used; the flats' temporal spread too).
    flip_rows, flip_cols : bool
        Reverse the rows (columns) of every frame after the correction.
    defect_file : str or Path, optional
        A defect map (``--defect-map``, :func:`read_defect_file`), OR-ed with the measured one.
    lag : sequence of float, optional
        The lag coefficients ``a1, a2, ...`` (``--lag``, :class:`LagCorrection`).

    Returns
    -------
    correction : Correction
        What :meth:`Correction.apply` does to each frame.
    notes : dict
        What was measured: the flat field's median and saturated fraction, bad pixels (flat <=
        dark), the dark field's mean (counts), ``defects`` (the counts of :func:`defect_map`) and
        ``lag`` (the coefficients).

    Raises
    ------
    ImportFormatError
        An unknown kind, fields or lag given for line integrals, fields or a defect map of another
        shape, a field with NaN or infinity, a flat field nowhere brighter than the dark, more than
        :data:`DEFECT_MAX_FRACTION` of the pixels defective, lag coefficients refused by
        :func:`check_lag`, intensities without ``i0`` or a flat field, or ``i0`` outside (0,
        :data:`cbctcal.validate.I0_MAX`] (what a scan file may hold).
    """
    from ..validate import I0_MAX, ValidationError, check_number

    notes: dict = {}
    if kind not in ("intensity", "line_integral"):
        raise ImportFormatError(f"unknown projection kind {kind!r}")
    extra = read_defect_file(defect_file, shape) if defect_file is not None else None
    if kind == "line_integral":
        if dark is not None or flat is not None:
            raise ImportFormatError("dark and flat fields apply to intensities, not to line integrals (--kind line-integral)")
        if lag:
            raise ImportFormatError("--lag corrects detector counts (the charge a pixel keeps), not line integrals "
                                    "(--kind line-integral)")
        corr = Correction(kind, None, flip_rows=flip_rows, flip_cols=flip_cols)
        if extra is not None:
            _set_defects(corr, *defect_map(None, None, extra=extra), notes)
        return corr, notes
    lag_corr = LagCorrection(lag) if lag else None
    for name, st in (("dark", dark), ("flat", flat)):
        if st is not None and st.shape != shape:
            raise ImportFormatError(f"{name} field is {st.shape[0]} x {st.shape[1]}, projections are "
                                    f"{shape[0]} x {shape[1]} (rows x cols)")
    d = dark.mean() if dark is not None else None
    if d is not None and not np.all(np.isfinite(d)):
        raise ImportFormatError(f"dark field holds NaN or infinity ({int(np.sum(~np.isfinite(d)))} pixels)")
    gain = bad = None
    f = f_var = None
    if flat is not None:
        f, f_var = _flat_stats(flat)
        if not np.all(np.isfinite(f)):
            raise ImportFormatError(f"flat field holds NaN or infinity ({int(np.sum(~np.isfinite(f)))} pixels)")
        if flat.saturation is not None:
            notes["flat_saturated_fraction"] = float(np.mean(f >= flat.saturation))
        gain = f - d if d is not None else f
        bad = ~(gain > 0)
        if bad.all():
            raise ImportFormatError("flat field is not brighter than the dark field anywhere")
        med = float(np.median(gain[~bad]))
        notes["flat_median_counts"] = med
        notes["bad_pixels"] = int(bad.sum())
        gain = np.where(bad, 1.0, gain)
        if i0 is None:
            i0 = med
    if i0 is None:
        raise ImportFormatError("intensity projections need the bare-beam counts: give --i0 or a --flat field")
    try:
        i0 = check_number(float(i0), "--i0" if flat is None else "I0 (the flat field's median counts, or --i0)", 0,
                          I0_MAX, lo_open=True)
    except ValidationError as e:
        raise ImportFormatError(str(e)) from None
    if d is not None:
        notes["dark_mean_counts"] = float(d.mean())
    corr = Correction(kind, float(i0), d, gain, bad, flip_rows, flip_cols, lag=lag_corr)
    if lag_corr is not None:
        notes["lag"] = {"coefficients": list(lag_corr.a), "model": "y_n = (1 - sum a_k) x_n + sum_k a_k x_(n-k), "
                        "x_(n<0) = 0, inverted recursively in acquisition order"}
    if d is not None or f is not None or extra is not None:
        _set_defects(corr, *defect_map(d, f, flat_var=f_var, n_flats=len(flat) if flat is not None else 0,
                                       extra=extra, i0=float(i0)), notes)
    return corr, notes


def _set_defects(corr: Correction, mask: np.ndarray, counts: dict, notes: dict) -> None:
    """Give ``corr`` the defect map and its interpolation; refuses a map of (nearly) every pixel."""
    n = mask.size
    if counts["total"] == n:
        raise ImportFormatError(f"every one of the {n} pixels is defective ({cause_text(counts)}): nothing to "
                                "interpolate from; is the dark, the flat or the --defect-map right?")
    if counts["total"] > DEFECT_MAX_FRACTION * n:
        raise ImportFormatError(f"{counts['total']} of the {n} pixels ({100 * counts['total'] / n:.3g} %) are defective "
                                f"({cause_text(counts)}), more than {100 * DEFECT_MAX_FRACTION:g} %: too few good pixels "
                                "to interpolate from; is the dark, the flat or the --defect-map right?")
    corr.defects = mask
    corr.defect_counts = counts
    corr.fill = DefectFill(mask) if counts["total"] else None
    notes["defects"] = counts


def cause_text(counts: dict) -> str:
    """``12 dead, 3 hot`` from :func:`defect_map`'s counts (causes with none left out).

    Parameters
    ----------
    counts : dict
        Pixels per cause, as :func:`defect_map` counts them (keys of :data:`DEFECT_CAUSES`).

    Returns
    -------
    str
        The causes that have pixels, with their counts (``none`` when none has).
    """
    parts = [f"{counts[c]} {'from the --defect-map' if c == 'file' else c}" for c in DEFECT_CAUSES if counts.get(c)]
    return ", ".join(parts) or "none"

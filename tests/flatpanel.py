"""A flat panel's artefacts on an ideal projection, for the tests and bench/bench_panel.py (docs/PANEL.md).

The ideal input is the per-view intensity fraction ``P = exp(-L)`` on the panel (the phantom's
transmission, 1 where nothing is in the beam), rendered by itk-rtk through ``tests/rtk_render.py``
(:func:`render_primary`: ``rays x rays`` rays per pixel, the mean of their ``exp(-L)``, as
:func:`tests.rtk_render.render_rtk_scan` does). :class:`FlatPanel` turns it into what a panel
delivers: uint16 counts, plus dark frames and flat (open-field) frames acquired through the same
panel. :func:`import_panel_scan` writes them as multi-page TIFFs and imports them with
``cbctcal import FRAMES.tif --dark DARK.tif --flat FLAT.tif`` (click's CliRunner), the truth beside
the scan as rtk_render writes it (:func:`tests.rtk_render.read_truth` reads it).

The model, per frame ``n`` of a sequence (scan, flats or darks; each family off by default, every
parameter a field of :class:`Panel`)::

    B(u, v)  = H(u or v) * W(u)                         beam profile (heel x bowtie), flats and frames alike
    H        = 1 + heel * x,      x in [-1/2, 1/2]       heel effect: linear, ``heel`` = total change end to end
    W(u)     = exp(-bowtie * xu^2), xu in [-1, 1]       bowtie: ``bowtie`` = its line integral at the u edges
    S_n      = k_n * G_wide[B * (1 - P_n)]              scatter (phantom frames only; 0 in the flats)
    k_n      : mean over the body of S_n / (B P_n) = spr  (body: pixels with 1 - P_n >= body_threshold)
    E_n      = I0 * t_n * K_blur[B * P_n + S_n]         expected photons; t_n = 1 + tube_rms * N(0, 1)
    N_n      = Poisson(E_n)                             (or E_n with ``poisson=False``)
    Q_n      = (1 - lag) * N_n + lag * N_(n-1),  N_(-1) = E_0     first-frame lag (lag_model "fir", default),
    Q_n      = (1 - lag) * N_n + lag * Q_(n-1),  Q_(-1) = E_0     or recursive (lag_model "iir"); acquisition order
    C_n      = g * Q_n + D + h_n + e_n,   e_n ~ N(0, noise_rms^2)  counts; g gain map, D dark offset
    C_n      = dead_value on dead lines;  C_n = clip(round(C_n), 0, 65535) as uint16

* Gain ``g = (1 + gain_rms * z_pix) * (1 + banding_rms * z_col)``: a per-pixel N(0, 1) draw and a
  per-column one (column banding), clipped to >= 0.05.
* Dark offset ``D = dark_level + dark_rms * z`` (per pixel, fixed pattern; the same in every frame).
* Dead lines (``dead_cols`` / ``dead_rows``: a number drawn from the seed, or the indices) read
  ``dead_value`` counts in every frame, darks and flats too: ``flat == dark`` there.
* Hot pixels (``hot_pixels``: a number drawn from the seed, or ``(row, col)`` pairs) carry an extra
  offset ``h`` drawn uniformly in ``hot_level`` counts that flickers from frame to frame,
  ``h_n = h * (1 + hot_flicker * N(0, 1))``: the dark frames' mean removes ``h`` but not its flicker.
* ``K_blur``: detector blur, the discrete Gaussian kernel ``T(k, s^2) = exp(-s^2) I_k(s^2)``
  (Lindeberg; its variance is exactly ``blur_px^2``, also for ``blur_px`` < 1), separable, edges
  replicated; applied to the expected signal before the noise.
* ``G_wide``: a Gaussian of ``scatter_sigma_px`` (pixels), edges zero (no attenuator beyond the
  panel), computed on a grid 8 times coarser (block means) and interpolated back (bilinear).
* The tube output ``t_n``: each phantom frame and each flat frame its own draw (darks: no beam).
* Lag: the panel was at steady state before the sequence (``N_(-1) = Q_(-1) = E_0``: the beam was on
  the first frame's scene). ``"fir"`` is the model ``cbctcal import --lag a`` inverts (``y_n = (1 - a)
  x_n + a x_(n-1)``): a frame after a bright one carries ``lag`` of it, the next nothing. ``"iir"``
  (a trap that empties by ``lag`` per frame): the next carries ``lag`` of the first one's reading,
  i.e. ``lag (1 - lag)`` of the bright signal, then ``lag^2 (1 - lag)``, ...; its impulse response
  ``(1 - lag) lag^k`` sums to 1 (charge is delayed, not lost), as the fir's does.

Random draws: the panel's maps from ``default_rng([seed, 0])``; frame ``n`` of sequence ``s``
(0 scan, 1 darks, 2 flats) from ``default_rng([seed, 1 + s, n])``; ``FlatPanel(...).tube`` holds
the scan's factors ``t_n``.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

#: sequence ids in the random streams
SCAN, DARK, FLAT = 0, 1, 2


@dataclass(frozen=True)
class Panel:
    """A flat panel's artefacts; every family is off by default (an ideal panel with Poisson noise).

    i0 : bare-beam photons per pixel (counts at gain 1) where ``B = 1``.
    poisson : draw Poisson photon noise (False: the expected signal).
    gain_rms, banding_rms : per-pixel and per-column gain variation (fractions, rms).
    heel, heel_axis : heel effect, the beam's total fractional change end to end along ``"u"`` or ``"v"``.
    bowtie : line integral of a bowtie filter at the panel's u edges (``W = exp(-bowtie xu^2)``).
    dark_level, dark_rms : dark offset, mean and per-pixel rms (counts).
    noise_rms : electronic noise per read (counts rms).
    dead_cols, dead_rows : how many dead lines (drawn from ``seed``, away from the edges) or their indices.
    dead_value : what a dead pixel reads (counts).
    hot_pixels : how many hot pixels (drawn) or their ``(row, col)`` pairs.
    hot_level : (low, high) of a hot pixel's extra offset (counts, uniform).
    hot_flicker : frame-to-frame rms of a hot pixel's offset (fraction of it).
    tube_rms : tube output fluctuation per frame (fraction, rms).
    blur_px : detector blur, Gaussian sigma (px).
    spr : scatter-to-primary ratio under the body (0: no scatter).
    scatter_sigma_px : the scatter kernel's sigma (px).
    body_threshold : a pixel is under the body where the phantom removes at least this fraction.
    lag : first-frame lag (fraction of the previous frame's signal carried).
    lag_model : ``"fir"`` (``y_n = (1 - a) x_n + a x_(n-1)``, what ``cbctcal import --lag`` inverts) or
        ``"iir"`` (``y_n = (1 - a) x_n + a y_(n-1)``, an exponential tail).
    n_dark, n_flat : dark and flat frames acquired.
    seed : the seed of every draw.
    """

    i0: float = 3e4
    poisson: bool = True
    gain_rms: float = 0.0
    banding_rms: float = 0.0
    heel: float = 0.0
    heel_axis: str = "u"
    bowtie: float = 0.0
    dark_level: float = 0.0
    dark_rms: float = 0.0
    noise_rms: float = 0.0
    dead_cols: int | tuple = 0
    dead_rows: int | tuple = 0
    dead_value: float = 0.0
    hot_pixels: int | tuple = 0
    hot_level: tuple = (2000.0, 20000.0)
    hot_flicker: float = 0.1
    tube_rms: float = 0.0
    blur_px: float = 0.0
    spr: float = 0.0
    scatter_sigma_px: float = 50.0
    body_threshold: float = 0.05
    lag: float = 0.0
    lag_model: str = "fir"
    n_dark: int = 16
    n_flat: int = 16
    seed: int = 0

    def with_(self, **kw) -> "Panel":
        return replace(self, **kw)

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}


#: The panel baseline of the bench's "gain" family: what dark and flat frames correct.
GAIN_FAMILY = dict(gain_rms=0.03, banding_rms=0.01, heel=0.10, dark_level=100.0, dark_rms=10.0, noise_rms=5.0)
DEFECT_FAMILY = dict(dead_cols=3, dead_rows=2, hot_pixels=200)


def discrete_gaussian_kernel(sigma: float) -> np.ndarray:
    """Lindeberg's discrete Gaussian ``exp(-t) I_k(t)``, ``t = sigma^2``: variance exactly ``sigma^2``."""
    from scipy.special import ive

    r = int(np.ceil(6 * sigma)) + 4
    k = ive(np.abs(np.arange(-r, r + 1)), sigma ** 2)
    return k / k.sum()


def blur(a: np.ndarray, sigma: float) -> np.ndarray:
    """``a`` through the detector PSF (:func:`discrete_gaussian_kernel`, separable, edges replicated)."""
    if sigma <= 0:
        return a
    from scipy import ndimage

    k = discrete_gaussian_kernel(sigma)
    return ndimage.correlate1d(ndimage.correlate1d(a, k, axis=0, mode="nearest"), k, axis=1, mode="nearest")


def wide_blur(a: np.ndarray, sigma: float, factor: int = 8) -> np.ndarray:
    """A Gaussian of ``sigma`` px (edges zero), on a grid ``factor`` times coarser, interpolated back."""
    from scipy import ndimage

    f = max(1, min(factor, int(sigma // 4)))
    r, c = a.shape
    pr, pc = -r % f, -c % f
    p = np.pad(a, ((0, pr), (0, pc)), mode="edge")
    coarse = p.reshape(p.shape[0] // f, f, p.shape[1] // f, f).mean(axis=(1, 3))
    g = ndimage.gaussian_filter(coarse, sigma / f, mode="constant", truncate=3.0)
    up = ndimage.zoom(g, f, order=1, mode="nearest", grid_mode=True)
    return up[:r, :c]


class FlatPanel:
    """A panel of ``shape`` (rows, cols) with the artefacts of ``panel``, its maps drawn once.

    Attributes: ``gain`` (rows, cols), ``dark_offset`` (rows, cols, counts), ``beam`` (rows, cols:
    heel x bowtie), ``dead`` (rows, cols bool), ``dead_cols``, ``dead_rows`` (index arrays), ``hot``
    ((K, 2) row, col), ``hot_offset`` (K,), ``tube`` (the scan's t_n, filled as frames are made),
    ``scatter_k`` (the scan's k_n).
    """

    def __init__(self, panel: Panel, shape: tuple[int, int]):
        if panel.lag_model not in ("fir", "iir"):
            raise ValueError(f"lag_model must be 'fir' or 'iir', not {panel.lag_model!r}")
        self.panel = p = panel
        self.shape = rows, cols = int(shape[0]), int(shape[1])
        rng = np.random.default_rng([p.seed, 0])
        z_pix, z_col = rng.standard_normal(shape), rng.standard_normal(cols)
        self.gain = np.maximum((1 + p.gain_rms * z_pix) * (1 + p.banding_rms * z_col)[None, :], 0.05)
        self.dark_offset = p.dark_level + p.dark_rms * rng.standard_normal(shape)
        x = (np.arange(cols if p.heel_axis == "u" else rows) + 0.5) / (cols if p.heel_axis == "u" else rows) - 0.5
        heel = 1 + p.heel * x
        heel = heel[None, :] if p.heel_axis == "u" else heel[:, None]
        xu = (np.arange(cols) + 0.5 - cols / 2) / (cols / 2)
        self.beam = np.broadcast_to(heel * np.exp(-p.bowtie * xu ** 2)[None, :], shape).copy()
        self.dead_cols = self._lines(p.dead_cols, cols, rng)
        self.dead_rows = self._lines(p.dead_rows, rows, rng)
        self.dead = np.zeros(shape, bool)
        self.dead[:, self.dead_cols] = True
        self.dead[self.dead_rows, :] = True
        if isinstance(p.hot_pixels, (int, np.integer)):
            n = int(p.hot_pixels)
            flat_idx = rng.choice(rows * cols, size=n, replace=False) if n else np.zeros(0, int)
            self.hot = np.stack(np.unravel_index(flat_idx, shape), 1).astype(int)
        else:
            self.hot = np.asarray(p.hot_pixels, int).reshape(-1, 2)
        self.hot_offset = rng.uniform(*p.hot_level, size=len(self.hot))
        self.tube: list[float] = []
        self.scatter_k: list[float] = []

    @staticmethod
    def _lines(spec, n: int, rng) -> np.ndarray:
        if isinstance(spec, (int, np.integer)):
            return np.sort(rng.choice(np.arange(8, n - 8), size=int(spec), replace=False)) if spec else np.zeros(0, int)
        return np.asarray(spec, int)

    # -- the model's pieces ------------------------------------------------------------------
    def scatter(self, primary: np.ndarray) -> tuple[np.ndarray, float]:
        """``(S, k)``: the scatter field (fraction of I0) for a view of transmission ``primary``."""
        p = self.panel
        if p.spr <= 0:
            return np.zeros(self.shape), 0.0
        body = (1 - primary) >= p.body_threshold
        if not body.any():
            return np.zeros(self.shape), 0.0
        a = wide_blur(self.beam * (1 - primary), p.scatter_sigma_px)
        k = p.spr / float(np.mean(a[body] / (self.beam * primary)[body]))
        return k * a, k

    def _expected(self, primary, t: float, with_scatter: bool) -> np.ndarray:
        sig = self.beam * primary
        if with_scatter:
            s, k = self.scatter(primary)
            sig = sig + s
            self.scatter_k.append(k)
        return self.panel.i0 * t * blur(sig, self.panel.blur_px)

    def _read(self, q: np.ndarray, rng) -> np.ndarray:
        """Photon-equivalent signal ``q`` -> uint16 counts (gain, dark, hot pixels, electronic noise, dead)."""
        p = self.panel
        c = self.gain * q + self.dark_offset
        if len(self.hot):
            flick = 1 + p.hot_flicker * rng.standard_normal(len(self.hot))
            np.add.at(c, (self.hot[:, 0], self.hot[:, 1]), self.hot_offset * flick)
        if p.noise_rms > 0:
            c = c + p.noise_rms * rng.standard_normal(self.shape)
        c[self.dead] = p.dead_value
        return np.clip(np.rint(c), 0, 65535).astype(np.uint16)

    def _sequence(self, scenes: Iterable[np.ndarray], seq: int, beam_on: bool) -> Iterator[np.ndarray]:
        p = self.panel
        q_prev = None
        for n, primary in enumerate(scenes):
            rng = np.random.default_rng([p.seed, 1 + seq, n])
            if beam_on:
                t = 1 + p.tube_rms * rng.standard_normal() if p.tube_rms > 0 else 1.0
                if seq == SCAN:
                    self.tube.append(float(t))
                e = self._expected(np.asarray(primary, float), t, with_scatter=seq == SCAN)
                x = rng.poisson(e).astype(float) if p.poisson else e
            else:
                e = x = np.zeros(self.shape)
            if p.lag > 0:
                if q_prev is None:
                    q_prev = e  # steady state before the sequence
                y = (1 - p.lag) * x + p.lag * q_prev
                q_prev = x if p.lag_model == "fir" else y
                x = y
            yield self._read(x, rng)

    # -- what the panel delivers -------------------------------------------------------------
    def scan(self, primaries: Iterable[np.ndarray]) -> Iterator[np.ndarray]:
        """The phantom frames (uint16), one per ``primaries`` view, in acquisition order."""
        self.tube, self.scatter_k = [], []
        return self._sequence(primaries, SCAN, True)

    def darks(self) -> np.ndarray:
        """``n_dark`` dark frames (no beam), uint16."""
        return np.stack(list(self._sequence((None for _ in range(self.panel.n_dark)), DARK, False)))

    def flats(self) -> np.ndarray:
        """``n_flat`` open-field frames (no phantom, the same beam and tube output, their own fluctuation)."""
        ones = np.ones(self.shape)
        return np.stack(list(self._sequence((ones for _ in range(self.panel.n_flat)), FLAT, True)))

    def truth(self) -> dict:
        """The panel's drawn defects and the scan's per-frame factors (JSON-serialisable)."""
        return {"panel": self.panel.to_dict(), "dead_cols": self.dead_cols.tolist(),
                "dead_rows": self.dead_rows.tolist(), "hot": self.hot.tolist(), "tube": list(self.tube),
                "scatter_k": list(self.scatter_k)}


def correct(frames: np.ndarray, darks: np.ndarray, flats: np.ndarray, i0: float | None = None) -> np.ndarray:
    """docs/INTEROP.md's correction, in numpy: ``(raw - dark) / (flat - dark) * I0`` with the frames'
    means, ``I0 = median(flat - dark)``; ``flat <= dark`` -> I0; negatives -> 0 (for the tests)."""
    dark = darks.astype(float).mean(0)
    flat = flats.astype(float).mean(0)
    den = flat - dark
    i0 = float(np.median(den)) if i0 is None else i0
    out = (np.asarray(frames, float) - dark) / np.where(den > 0, den, 1.0) * i0
    out = np.where(den > 0, out, i0)
    return np.maximum(out, 0.0)


# ---------------------------------------------------------------------------------------------
# itk-rtk rendering and the import
# ---------------------------------------------------------------------------------------------

def render_primary(true_orbit, phantom, *, rays: int = 3, chunk: int = 4, tube: bool = True,
                   wires: bool = False) -> Iterator[np.ndarray]:
    """Per view, the ideal transmission ``P = mean of exp(-L)`` over ``rays x rays`` sub-pixel rays
    (itk-rtk, :func:`tests.rtk_render.rtk_line_integrals` on :func:`tests.rtk_render.fine_detector`),
    as :func:`tests.rtk_render.render_rtk_scan` renders it (without its blur and noise)."""
    from cbctcal.geometry import Orbit

    from .rtk_render import fine_detector, rtk_line_integrals

    det = true_orbit.detector
    fine = fine_detector(det, rays)
    for s in range(0, len(true_orbit), chunk):
        e = min(len(true_orbit), s + chunk)
        li = rtk_line_integrals(Orbit(true_orbit.params[s:e], fine), phantom, tube=tube, wires=wires)
        yield from np.exp(-li).reshape(e - s, det.n_v, rays, det.n_u, rays).mean(axis=(2, 4))


def small_primaries(workdir: Path, phantom, *, views: int = 40, arc_deg: float = 80.0, size: int = 256,
                    pitch: float = 1.2):
    """A small scan rendered by cbctcal's own simulator, noise-free, as transmissions for :class:`FlatPanel`
    (the unit tests' scans: no itk-rtk needed): ``(primaries (views, size, size) float32, nominal orbit, the
    BBs' true centres (views, BBs, 2) px)``; ``views`` over ``arc_deg`` deg, ``size^2`` px at ``pitch`` mm, no
    flexmap, I0 1e5, 3 x 3 rays over the BB shadows."""
    from cbctcal.flex import FlexModel
    from cbctcal.geometry import Detector, circular_orbit
    from cbctcal.io import iter_projections, read_scan_info
    from cbctcal.simulate import SimulationSettings, simulate_scan

    nominal = circular_orbit(views, Detector(size, size, pitch, pitch), arc_deg=arc_deg)
    sim = Path(workdir) / "sim.h5"
    simulate_scan(sim, phantom, nominal, FlexModel(name="none"),
                  SimulationSettings(i0=1e5, seed=4, ss_sphere=3, noise=False))
    info = read_scan_info(sim)
    prim = np.concatenate([b for _, b in iter_projections(sim)]) / info.i0
    return prim.astype(np.float32), nominal, info.truth.bb_uv


def import_options() -> set[str]:
    """The long options ``cbctcal import --help`` lists (``--lag``, ``--defect-map`` when present)."""
    import re

    from click.testing import CliRunner

    from cbctcal.cli import main

    out = CliRunner().invoke(main, ["import", "--help"]).output
    return set(re.findall(r"(--[a-z][a-z0-9-]*)", out))


def write_tiff(path: Path, frames: Iterable[np.ndarray]) -> int:
    """Frames as one multi-page TIFF; returns how many."""
    import tifffile

    n = 0
    with tifffile.TiffWriter(path) as tw:
        for f in frames:
            tw.write(np.asarray(f), contiguous=True)
            n += 1
    return n


def write_rtk_xml(path: Path, nominal) -> None:
    """The nominal geometry as RTK's own ThreeDCircularProjectionGeometryXMLFileWriter writes it."""
    from .conftest import rtk_geometry
    from .rtk_render import rtk_modules

    _, rtk = rtk_modules()
    g = rtk_geometry(rtk, nominal)  # held: the writer keeps a raw pointer to it
    w = rtk.ThreeDCircularProjectionGeometryXMLFileWriter.New()
    w.SetFilename(str(path))
    w.SetObject(g)
    w.WriteFile()


@dataclass
class PanelScan:
    """What :func:`import_panel_scan` made: the scan, its TIFFs, and the panel's truth."""

    scan: Path
    frames: Path
    dark: Path
    flat: Path
    panel_truth: dict = field(default_factory=dict)
    import_args: list = field(default_factory=list)


def import_panel_scan(workdir: Path, primaries: Iterable[np.ndarray], panel: Panel, nominal, *, phantom_arg: str,
                      true_orbit=None, phantom=None, geometry: str = "rtk", lag_correct: bool = False,
                      defect_map: bool = False, name: str = "scan", extra_args: tuple = ()) -> PanelScan:
    """Write what ``panel`` delivers for ``primaries`` (the scan, ``n_dark`` darks, ``n_flat`` flats)
    as multi-page TIFFs and import them as a user would::

        cbctcal import FRAMES.tif --dark DARK.tif --flat FLAT.tif --phantom PHANTOM --pitch .. --pitch-v ..
            --origin U V --rtk-geometry NOMINAL.xml -o SCAN.h5 --force --quiet [--lag a]

    ``geometry="rtk"`` writes the nominal orbit as an RTK XML (needs itk-rtk); ``"flags"`` gives it
    as ``--sid/--sdd/--start/--step`` (a circular nominal orbit; no itk). ``lag_correct`` adds
    ``--lag panel.lag`` (only where import has it: :func:`import_options`); ``defect_map`` writes the
    panel's dead and hot pixels as a ``.npy`` mask and adds ``--defect-map`` with it. With ``true_orbit`` and
    ``phantom`` (as placed) the truth is written beside the scan as rtk_render does
    (:func:`tests.rtk_render.read_truth`), the panel's settings and draws in its ``render`` attribute.
    """
    from click.testing import CliRunner

    from cbctcal.cli import main

    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    det = nominal.detector
    fp = FlatPanel(panel, (det.n_v, det.n_u))
    frames, dark, flat = workdir / f"{name}.tif", workdir / f"{name}_dark.tif", workdir / f"{name}_flat.tif"
    n = write_tiff(frames, fp.scan(primaries))
    if n != len(nominal):
        raise ValueError(f"{n} frames for {len(nominal)} nominal views")
    write_tiff(dark, fp.darks())
    write_tiff(flat, fp.flats())
    scan = workdir / f"{name}.h5"
    args = ["import", str(frames), "--dark", str(dark), "--flat", str(flat), "--phantom", phantom_arg,
            "--pitch", repr(det.pitch_u), "--pitch-v", repr(det.pitch_v), "--origin", repr(det.origin_u),
            repr(det.origin_v)]
    if geometry == "rtk":
        xml = workdir / f"{name}_geometry.xml"
        write_rtk_xml(xml, nominal)
        args += ["--rtk-geometry", str(xml)]
    else:
        sid, sdd = float(nominal.params[0, 0]), float(nominal.params[0, 1])
        g = np.degrees(np.unwrap(nominal.params[:, 2]))
        step = float(np.mean(np.diff(g))) if len(g) > 1 else 1.0
        args += ["--sid", repr(sid), "--sdd", repr(sdd), "--start", repr(float(g[0] % 360)),
                 "--step", repr(abs(step)), "--direction", "ccw" if step >= 0 else "cw"]
    if lag_correct and panel.lag > 0:
        args += ["--lag", repr(float(panel.lag))]
    if defect_map:
        mask = fp.dead.copy()
        mask[fp.hot[:, 0], fp.hot[:, 1]] = True
        np.save(workdir / f"{name}_defects.npy", mask.astype(np.uint8))
        args += ["--defect-map", str(workdir / f"{name}_defects.npy")]
    args += list(extra_args) + ["-o", str(scan), "--force", "--quiet"]
    r = CliRunner().invoke(main, args)
    if r.exit_code != 0:
        raise RuntimeError(f"cbctcal import failed ({r.exit_code}): {r.output}"
                           + (f" {r.exception!r}" if r.exception else ""))
    if true_orbit is not None and phantom is not None:
        write_truth(scan, true_orbit, phantom, {**fp.truth(), "import_args": args[1:], "phantom_arg": phantom_arg})
    return PanelScan(scan, frames, dark, flat, fp.truth(), args)


def write_truth(scan: Path, true_orbit, phantom, settings: dict) -> Path:
    """The truth beside ``scan`` in rtk_render's layout (:func:`tests.rtk_render.write_truth`)."""
    from .rtk_render import write_truth as _write

    return _write(scan, true_orbit, phantom, {"renderer": "itk-rtk through tests/rtk_render.py + tests/flatpanel.py",
                                              "phantom": phantom.name, "pose": phantom.pose.to_dict(), **settings})


def render_panel_scan(workdir: Path, true_orbit, nominal, phantom, panel: Panel, *, rays: int = 3,
                      phantom_arg: str | None = None, primaries=None, lag_correct: bool = False,
                      defect_map: bool = False, name: str = "scan") -> PanelScan:
    """Render ``phantom`` (as placed) on ``true_orbit`` with itk-rtk (:func:`render_primary`), or take
    ``primaries`` (an array of views, rendered once and reused), put it through ``panel`` and import
    it with the nominal geometry as an RTK XML (:func:`import_panel_scan`). The truth is beside the scan."""
    if primaries is None:
        primaries = render_primary(true_orbit, phantom, rays=rays)
    return import_panel_scan(workdir, primaries, panel, nominal, phantom_arg=phantom_arg or phantom.name,
                             true_orbit=true_orbit, phantom=phantom, geometry="rtk", lag_correct=lag_correct,
                             defect_map=defect_map, name=name)

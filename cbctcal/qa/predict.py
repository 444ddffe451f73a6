"""What an ideal orbit should give: the transfer function and PSF of an ideal FDK image of the wire,
the check that the FWHM measures what it should (docs/QA.md, "Trust in the measure")."""

from __future__ import annotations

import numpy as np
from scipy import special

from ..grid import Volume
from ..phantom import Cylinder
from .settings import QAError, QASettings
from .wire import WireResult, measure_wire, slice_coords, wire_axis, wire_transfer


def discrete_gaussian_response(nu, sigma_px: float) -> np.ndarray:
    """Frequency response (``nu`` in cycles per pixel) of :func:`scipy.ndimage.gaussian_filter`'s
    sampled kernel (truncated at 4 sigma, normalised): periodic in ``nu``, unlike a continuous blur.

    Parameters
    ----------
    nu : array_like
        Frequencies, cycles per pixel.
    sigma_px : float
        The kernel's standard deviation, px (<= 0: no blur).

    Returns
    -------
    numpy.ndarray
        The response at each ``nu`` (1 at 0).
    """
    nu = np.asarray(nu, float)
    if sigma_px <= 0:
        return np.ones_like(nu)
    rad = int(4.0 * sigma_px + 0.5)
    n = np.arange(-rad, rad + 1)
    w = np.exp(-0.5 * (n / sigma_px) ** 2)
    w /= w.sum()
    return np.cos(2 * np.pi * nu[..., None] * n).dot(w)


def predicted_transfer(orbit, point, freq, *, wire_radius: float = 0.0, blur_px: float = 0.0,
                       window: str = "ram-lak") -> np.ndarray:
    """Radial transfer function (object space, lp/mm) of the mean FDK image at ``point`` on an
    ideal orbit, averaged over views (docs/QA.md, "Trust in the measure").

    Per view, with the detector pitch seen at the point ``a = pitch_u U / SDD`` (``U``: the point's
    distance from the source along the detector normal) and ``nu = f a`` (cycles per pixel):
    ``H = T_wire(f) sinc(nu) B(nu) R(nu) W(2 d(nu)) sinc^2(nu)`` - the wire's disc, the pixel
    aperture, the sampled Gaussian blur (periodic), the discrete ramp relative to the ideal one
    (``R = d(nu) / nu``, ``d`` the distance of ``nu`` to the nearest integer: the sampled ramp is
    periodic) with its window, and the linear interpolation of the backprojection. Averaging over
    the views' sub-pixel phases removes the aliased terms; what is above the detector's Nyquist
    frequency is the interpolated periodic spectrum.

    Parameters
    ----------
    orbit : Orbit
        The ideal orbit (its detector pitch and SDD, and its views' matrices).
    point : array_like
        (3,) the point, mm (fixed frame).
    freq : array_like
        Frequencies, lp/mm (object space).
    wire_radius : float
        The wire's radius, mm (0: a line).
    blur_px : float
        The projections' Gaussian blur, sigma in px.
    window : str
        The ramp filter's window: ``ram-lak``, ``shepp-logan``, ``cosine`` or ``hann``.

    Returns
    -------
    numpy.ndarray
        The transfer function at ``freq``.

    Raises
    ------
    QAError
        An unknown ``window``.
    """
    f = np.asarray(freq, float)
    m = orbit.matrices()
    m = m / np.linalg.norm(m[:, 2, :3], axis=1)[:, None, None]
    U = np.abs(m[:, 2, :3] @ np.asarray(point, float) + m[:, 2, 3])
    a = orbit.detector.pitch_u * U / orbit.param("sdd")
    nu = f[None, :] * a[:, None]
    dist = np.abs(nu - np.round(nu))
    x = 2 * dist  # the window's argument: frequency over the detector Nyquist frequency, folded
    w = {"ram-lak": np.ones_like(x), "shepp-logan": np.sinc(x / 2), "cosine": np.cos(np.pi * x / 2),
         "hann": 0.5 * (1 + np.cos(np.pi * x))}
    if window not in w:
        raise QAError(f"unknown window {window!r}")
    with np.errstate(invalid="ignore", divide="ignore"):
        ramp = np.where(nu > 1e-12, dist / np.where(nu > 1e-12, nu, 1.0), 1.0)
    h = np.sinc(nu) ** 3 * discrete_gaussian_response(nu, blur_px) * ramp * w[window]
    return wire_transfer(f, wire_radius) * h.mean(0)


def predict_wire_psf(orbit, wire: Cylinder, grid: Volume, y: float, *, blur_px: float = 0.0,
                     window: str = "ram-lak", amplitude: float | None = None) -> np.ndarray:
    """The axial slice (rows z, columns x of ``grid``) an ideal reconstruction of the wire should give:
    the radial PSF ``2 pi int H(f) J0(2 pi f rho) f df`` of :func:`predicted_transfer`, scaled to the
    wire's cross-section integral ``mu pi r^2`` (or ``amplitude``), sampled at the voxel centres.

    Parameters
    ----------
    orbit : Orbit
        The ideal orbit.
    wire : Cylinder
        The wire (fixed frame).
    grid : Volume
        The reconstruction grid whose slice is sampled.
    y : float
        The slice's position along y, mm.
    blur_px : float
        The projections' Gaussian blur, sigma in px.
    window : str
        The ramp filter's window (:func:`predicted_transfer`).
    amplitude : float or None
        The cross-section integral to scale to, 1/mm x mm^2 (default: ``mu pi r^2`` of the wire).

    Returns
    -------
    numpy.ndarray
        (nz, nx) the predicted slice, 1/mm.
    """
    c, a = wire_axis(wire)
    p = c + (y - c[1]) / a[1] * a
    fmax = 4.0 / (orbit.detector.pitch_u * 0.9 * float(np.min(orbit.param("sid") / orbit.param("sdd"))))
    f = np.linspace(0, fmax, 3001)  # up to 4 cycles per detector pixel: sinc^3 has decayed
    h = predicted_transfer(orbit, p, f, wire_radius=wire.radius, blur_px=blur_px, window=window)
    X, Z = slice_coords(grid)
    rho = np.hypot(X - p[0], Z - p[2])
    wts = np.full(f.size, f[1] - f[0])
    wts[[0, -1]] *= 0.5
    r1 = np.linspace(0.0, float(rho.max()) + 1e-6, max(200, int(rho.max() / 0.01)))  # radial profile, interpolated
    prof = 2 * np.pi * (special.j0(2 * np.pi * r1[:, None] * f[None, :]) @ (h * f * wts))
    psf = np.interp(rho, r1, prof)
    scale = (wire.mu * np.pi * wire.radius ** 2) if amplitude is None else amplitude
    return psf * scale


def predict_wire_measurement(orbit, wire: Cylinder, grid: Volume, *, blur_px: float = 0.0, window: str = "ram-lak",
                             settings: QASettings | None = None) -> WireResult:
    """:func:`measure_wire` on the predicted (noise-free, ideal-orbit) image of the wire on ``grid``:
    what the measurement should give on a reconstruction of that grid, scan and blur.

    Parameters
    ----------
    orbit : Orbit
        The ideal orbit.
    wire : Cylinder
        The wire (fixed frame).
    grid : Volume
        The grid of the predicted reconstruction.
    blur_px : float
        The projections' Gaussian blur, sigma in px.
    window : str
        The ramp filter's window (:func:`predicted_transfer`).
    settings : QASettings or None
        How the wire is measured (default: :class:`QASettings`).

    Returns
    -------
    WireResult
        What :func:`measure_wire` gives on the predicted image.
    """
    data = np.empty(grid.shape, np.float32)
    for j, y in enumerate(grid.axis(1)):
        data[:, j, :] = predict_wire_psf(orbit, wire, grid, float(y), blur_px=blur_px, window=window)
    return measure_wire(data, grid, wire, settings=settings)

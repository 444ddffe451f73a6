"""The rotation axis from the camera centres of the labelled views, and the phantom's pose (offset,
tilts, turn, bootstrap uncertainties) in the fixed frame it defines (docs/DETECT.md)."""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from ..geometry import wrap_angle
from ..phantom import Pose
from ..results import Result, rfield
from .model import PhantomModel


def fit_axis(centres: np.ndarray, g: np.ndarray):
    """Rotation axis from camera centres ``c_i = o + cos(g_i) U + sin(g_i) V`` (linear least squares).

    Parameters
    ----------
    centres : numpy.ndarray
        The camera centres of the labelled views (world, mm), (N, 3).
    g : numpy.ndarray
        Their nominal gantry angles, rad, (N,).

    Returns
    -------
    tuple or None
        ``(o, a, U, V, rms)`` with ``a = U x V / |U x V|`` (the sources turn about ``+a`` as the
        nominal angle grows) or None when the angles span too little or the fit is not a circle.
    """
    if len(g) < 3 or np.ptp(g) < np.radians(15):
        return None
    A = np.stack([np.ones_like(g), np.cos(g), np.sin(g)], 1)
    keep = np.ones(len(g), bool)
    for _ in range(4):  # a mislabelled or misfitted view is far off the circle: drop it
        if keep.sum() < 3 or np.ptp(g[keep]) < np.radians(15):
            return None
        sol, *_ = np.linalg.lstsq(A[keep], centres[keep], rcond=None)
        res = np.linalg.norm(A @ sol - centres, axis=1)
        new = res < max(20.0, 5.0 * float(np.median(res[keep])))
        if np.array_equal(new, keep):
            break
        keep = new
    o, U, V = sol
    ru, rv = np.linalg.norm(U), np.linalg.norm(V)
    if not (ru > 0 and rv > 0 and 0.7 < ru / rv < 1.4 and abs(U @ V) < 0.3 * ru * rv):
        return None
    a = np.cross(U, V)
    a /= np.linalg.norm(a)
    rms = float(np.sqrt(np.mean(np.sum((A @ sol - centres)[keep] ** 2, 1))))
    return o, a, U, V, rms


def pose_from_axis(model: PhantomModel, fit) -> tuple[np.ndarray, np.ndarray]:
    """The phantom's pose in the fixed frame (isocentre = the source circle's centre, y = rotation
    axis, z = the source's direction at nominal gantry 0).

    Parameters
    ----------
    model : PhantomModel
        The phantom (its pose in the file frame).
    fit : tuple
        The axis, as :func:`fit_axis` returns it.

    Returns
    -------
    tuple of numpy.ndarray
        (offset mm, (tx, ty, tz) rad).
    """
    o, a, U, _, _ = fit
    z = U - (U @ a) * a
    z /= np.linalg.norm(z)
    x = np.cross(a, z)
    Rwm = np.stack([x, a, z])  # file frame -> fixed frame (rows: fixed axes in file coordinates)
    pose = model.phantom.pose
    R = Rwm @ pose.rotation
    offset = Rwm @ (pose.apply(np.zeros((1, 3)))[0] - o)
    return offset, Pose.angles_of(R)


@dataclass
class PhantomPose(Result):
    """The phantom's pose as measured (:func:`pose_report`, as the detections' notes keep it; the
    detect summary's ``phantom_pose``): the offset (mm), the tilts about x and z and the turn about
    its axis (deg), each with its bootstrap standard deviation; the views, the orbit radius and the
    axis fit's rms they come from and the frame's convention; the labels' ``ambiguity`` and how the
    pose is ``reported_as`` (a symmetric phantom), and ``turn_undecided_modulo_deg`` when the marker
    did not decide the turn. The keys a pose does not have are not written; ``extra`` holds (and
    writes last) any key of the notes not named here."""

    offset_mm: list
    offset_std_mm: list
    tilt_x_deg: float
    tilt_z_deg: float
    turn_deg: float
    tilt_x_std_deg: float
    tilt_z_std_deg: float
    turn_std_deg: float
    views: int | None = rfield(None, omit="none")
    orbit_radius_mm: float | None = rfield(None, omit="none")
    axis_fit_rms_mm: float | None = rfield(None, omit="none")
    convention: str | None = rfield(None, omit="none")
    ambiguity: str | None = rfield(None, omit="none")
    reported_as: str | None = rfield(None, omit="none")
    turn_undecided_modulo_deg: float | None = rfield(None, omit="none")
    extra: dict = rfield(default_factory=dict, flatten=True)

    @classmethod
    def from_notes(cls, d: dict | None) -> "PhantomPose | None":
        """The pose of the detections' notes (``notes["phantom_pose"]``: :func:`pose_report`'s dict,
        with the scan's ``ambiguity``, ``reported_as``, ``turn_undecided_modulo_deg``).

        Parameters
        ----------
        d : dict or None
            The notes' pose.

        Returns
        -------
        PhantomPose or None
            None when ``d`` is (no pose measured).
        """
        if d is None:
            return None
        names = {f.name for f in fields(cls)} - {"extra"}
        return cls(**{k: v for k, v in d.items() if k in names},
                   extra={k: v for k, v in d.items() if k not in names})


def pose_report(model: PhantomModel, centres: np.ndarray, g: np.ndarray, seed: int = 0) -> dict | None:
    """The phantom's pose from the axis the camera centres define (:func:`fit_axis`,
    :func:`pose_from_axis`), with bootstrap uncertainties (64 resamplings of the views).

    Parameters
    ----------
    model : PhantomModel
        The phantom.
    centres : numpy.ndarray
        The camera centres of the labelled views (world, mm), (N, 3).
    g : numpy.ndarray
        Their nominal gantry angles, rad, (N,).
    seed : int
        The bootstrap's random seed.

    Returns
    -------
    dict or None
        Offset, tilts and turn with their standard deviations, the orbit radius, the axis fit's rms
        and the frame's convention; None when the axis cannot be fitted.
    """
    fit = fit_axis(centres, g)
    if fit is None:
        return None
    off, ang = pose_from_axis(model, fit)
    rng = np.random.default_rng(seed)
    boots = []
    for _ in range(64):
        k = rng.integers(0, len(g), len(g))
        f = fit_axis(centres[k], g[k])
        if f is not None:
            o2, a2 = pose_from_axis(model, f)
            boots.append(np.r_[o2, wrap_angle(a2 - ang)])
    b = np.array(boots) if boots else np.full((1, 6), np.nan)
    sd = np.std(b, 0) if len(b) > 1 else np.full(6, np.nan)
    return {"offset_mm": [float(v) for v in off], "offset_std_mm": [float(v) for v in sd[:3]],
            "tilt_x_deg": float(np.degrees(ang[0])), "tilt_z_deg": float(np.degrees(ang[2])),
            "turn_deg": float(np.degrees(ang[1])),
            "tilt_x_std_deg": float(np.degrees(sd[3])), "tilt_z_std_deg": float(np.degrees(sd[5])),
            "turn_std_deg": float(np.degrees(sd[4])),
            "views": int(len(g)), "orbit_radius_mm": float(0.5 * (np.linalg.norm(fit[2]) + np.linalg.norm(fit[3]))),
            "axis_fit_rms_mm": fit[4],
            "convention": "fixed frame: isocentre at the centre of the source circle, y the rotation axis, z toward "
                          "the source at nominal gantry 0; tilts as the phantom file's pose (R = Ry(turn) Rx(tilt_x) "
                          "Rz(tilt_z))"}

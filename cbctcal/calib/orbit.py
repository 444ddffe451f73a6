"""Orbit summary, rigid alignment to a reference, accuracy against truth and the Cramer-Rao bound."""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares

from ..geometry import Orbit, transform_orbit, wrap_angle
from ..camera.jacobian import project_with_jacobian
from ..rotations import rotation_angle_deg, rotation_from_vector

#: Physical quantities scored per view, in the nominal view's frame (u lateral, v axial, w toward
#: the source): mm and radians.
PHYS_NAMES = ("source_u", "source_v", "source_w", "detector_u", "detector_v", "detector_w",
              "eta", "theta", "phi", "gantry")
PHYS_UNITS = ("mm",) * 6 + ("rad",) * 4


def physical_local(orbit: Orbit, nominal: Orbit) -> np.ndarray:
    """(N, 10) :data:`PHYS_NAMES`: positions in the nominal view's (u, v, w) frame, angles.

    Parameters
    ----------
    orbit : Orbit
        The orbit to describe.
    nominal : Orbit
        The nominal orbit, view for view: its rotations give each view's (u, v, w) frame.

    Returns
    -------
    (N, 10) ndarray
        Source and detector centre (u, v, w; mm), ``eta``, ``theta``, ``phi`` and the source's
        gantry angle (rad).
    """
    rot = nominal.rotations()
    s = np.einsum("nij,nj->ni", rot, orbit.source_positions())
    d = np.einsum("nij,nj->ni", rot, orbit.detector_centers())
    r = orbit.detector_rotations()
    return np.concatenate([s, d, r, orbit.source_gantry_angles()[:, None]], 1)


def phys_difference(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a - b`` of two :func:`physical_local` arrays, the angles' differences wrapped into [-pi, pi).

    Parameters
    ----------
    a, b : (N, 10) ndarray
        :data:`PHYS_NAMES` per view, mm and rad.

    Returns
    -------
    (N, 10) ndarray
        The differences, mm and rad.
    """
    d = a - b
    d[:, 6:] = wrap_angle(d[:, 6:])
    return d


def physical_jacobian(params: np.ndarray, nominal: Orbit, eps: float = 1e-6) -> np.ndarray:
    """(N, 10, 9) d(physical_local)/d(params) by central differences.

    Parameters
    ----------
    params : (N, 9) ndarray
        RTK parameters per view, mm and rad.
    nominal : Orbit
        The nominal orbit (its detector and the views' frames).
    eps : float
        The step, mm (angles: ``eps * 1e-3`` rad).

    Returns
    -------
    (N, 10, 9) ndarray
        The Jacobian of :data:`PHYS_NAMES` (mm, rad) by the parameters.
    """
    det = nominal.detector
    out = np.empty((params.shape[0], 10, 9))
    for k in range(9):
        h = eps * (1.0 if k in (0, 1, 3, 4, 7, 8) else 1e-3)
        p1, p2 = params.copy(), params.copy()
        p1[:, k] += h
        p2[:, k] -= h
        out[:, :, k] = phys_difference(physical_local(Orbit(p1, det), nominal),
                                       physical_local(Orbit(p2, det), nominal)) / (2 * h)
    return out


def fov_grid(nominal: Orbit, n: int = 5) -> np.ndarray:
    """Held-out points filling the reconstruction FOV: a grid in the cylinder seen by every view.

    Parameters
    ----------
    nominal : Orbit
        The nominal orbit (the panel's size and the magnification set the radius).
    n : int
        Points per axis before the cylinder's cut (default 5).

    Returns
    -------
    (K, 3) ndarray
        The points, mm.
    """
    det = nominal.detector
    mag = float(np.mean(nominal.param("sid") / nominal.param("sdd")))
    r = 0.45 * min(det.n_u * det.pitch_u, det.n_v * det.pitch_v) * mag
    ax = np.linspace(-r, r, n)
    x, y, z = np.meshgrid(ax, 0.8 * ax, ax, indexing="ij")
    pts = np.stack([x.ravel(), y.ravel(), z.ravel()], 1)
    return pts[np.hypot(pts[:, 0], pts[:, 2]) <= r + 1e-9]


def align_rigid(cal: Orbit, ref: Orbit, grid: np.ndarray, views=None):
    """Rigid (Q, t) with ``x_ref = Q x_cal + t`` minimising the reprojection difference of ``grid``.

    A phantom-based calibration lives in the phantom's frame; this finds the frame change over
    all (selected) views. Returns (Q, t, rms_px).

    Parameters
    ----------
    cal : Orbit
        The calibrated orbit (in the phantom's frame).
    ref : Orbit
        The reference orbit, view for view.
    grid : (K, 3) ndarray
        The points whose reprojections are compared, mm (:func:`fov_grid`).
    views : (N,) array_like of bool, optional
        The views to use (None: all).

    Returns
    -------
    Q : (3, 3) ndarray
        The rotation.
    t : (3,) ndarray
        The translation, mm.
    rms_px : float
        The RMS reprojection difference left, px.
    """
    idx = np.arange(len(cal)) if views is None else np.flatnonzero(views)
    target = ref.project(grid)[idx]
    pc = cal.params[idx]

    def fun(x):
        q = rotation_from_vector(x[:3])
        pts = (grid - x[3:]) @ q  # Q^T (x - t)
        return (project_with_jacobian(pc, cal.detector, pts, jacobian=False) - target).ravel()

    res = least_squares(fun, np.zeros(6), x_scale=np.array([1e-3, 1e-3, 1e-3, 1, 1, 1]), method="lm")
    q = rotation_from_vector(res.x[:3])
    return q, res.x[3:], float(np.sqrt(np.mean(res.fun ** 2) * 2))


def accuracy(cal: Orbit, truth: Orbit, nominal: Orbit, *, views=None, grid=None, pose=None) -> dict:
    """Errors of a calibrated orbit against the true one, after a 6-DOF rigid alignment.

    RMS and max over ``views`` of the physical quantities (mm, deg) and of the reprojection of a
    held-out FOV grid (px, and mm at the isocentre). ``pose`` (the phantom's placement used by the
    calibration) is turned into the recovered pose.

    Parameters
    ----------
    cal : Orbit
        The calibrated orbit.
    truth : Orbit
        The true orbit, view for view.
    nominal : Orbit
        The nominal orbit (the views' frames and the panel).
    views : (N,) array_like of bool, optional
        The views scored (None: all).
    grid : (K, 3) ndarray, optional
        The held-out points, mm (None: :func:`fov_grid`).
    pose : Pose, optional
        The phantom's placement the calibration assumed.

    Returns
    -------
    dict
        Per :data:`PHYS_NAMES` ``{rms, max, units}`` (mm, deg); ``reprojection_px`` (rms, max),
        ``reprojection_mm_iso`` (rms, max, mm), ``alignment`` (``rotation_deg``, ``translation_mm``,
        ``matrix``) and, with ``pose``, ``recovered_pose`` (``offset_mm``, ``axis``).
    """
    grid = fov_grid(nominal) if grid is None else grid
    sel = np.ones(len(cal), bool) if views is None else np.asarray(views, bool)
    q, t, _ = align_rigid(cal, truth, grid, sel)
    aligned = transform_orbit(cal, q, t)
    err = phys_difference(physical_local(aligned, nominal), physical_local(truth, nominal))[sel]
    out = {}
    for i, name in enumerate(PHYS_NAMES):
        e = err[:, i] * (180 / np.pi if PHYS_UNITS[i] == "rad" else 1.0)
        out[name] = {"rms": float(np.sqrt(np.mean(e ** 2))), "max": float(np.max(np.abs(e))),
                     "units": "deg" if PHYS_UNITS[i] == "rad" else "mm"}
    d = (aligned.project(grid) - truth.project(grid))[sel]
    px = np.sqrt(np.mean(np.sum(d ** 2, -1)))
    mag = float(np.mean(truth.param("sid") / truth.param("sdd")))
    pitch = 0.5 * (nominal.detector.pitch_u + nominal.detector.pitch_v)
    px_max = float(np.sqrt(np.max(np.sum(d ** 2, -1))))
    out["reprojection_px"] = {"rms": float(px), "max": px_max, "units": "px"}
    out["reprojection_mm_iso"] = {"rms": float(px * pitch * mag), "max": float(px_max * pitch * mag), "units": "mm"}
    out["alignment"] = {"rotation_deg": float(rotation_angle_deg(q)),
                        "translation_mm": [float(x) for x in t], "matrix": q.tolist()}
    if pose is not None:
        rp = q @ pose.rotation
        op = q @ np.asarray(pose.offset, float) + t
        out["recovered_pose"] = {"offset_mm": [float(x) for x in op], "axis": [float(x) for x in rp[:, 1]]}
    return out


def cramer_rao(truth: Orbit, points: np.ndarray, sigma, nominal: Orbit, mask=None) -> dict:
    """Per-view Cramer-Rao standard deviations (RMS over views) of :data:`PHYS_NAMES`, mm/deg.

    Parameters
    ----------
    truth : Orbit
        The orbit at which the bound is taken.
    points : (M, 3) ndarray
        BB centres, mm.
    sigma : float or (N, M) array_like
        One-sigma of each image coordinate, px.
    nominal : Orbit
        The nominal orbit (the views' frames).
    mask : (N, M) ndarray of bool, optional
        The observations that count (None: all).

    Returns
    -------
    dict
        As :func:`physical_std`: ``{name: standard deviation}``, mm or deg.
    """
    _, j = project_with_jacobian(truth.params, truth.detector, points)
    s = np.broadcast_to(np.asarray(sigma, float), j.shape[:2])
    m = np.ones(j.shape[:2], bool) if mask is None else mask
    w = np.where(m, 1.0 / s ** 2, 0.0)
    f = np.einsum("nmai,nm,nmaj->nij", j, w, j)
    return physical_std(np.linalg.inv(f), truth.params, nominal)


def physical_std(cov: np.ndarray, params: np.ndarray, nominal: Orbit) -> dict:
    """RMS over views of the standard deviation of each of :data:`PHYS_NAMES` (mm, deg), from per-view
    covariances ``cov`` (N, 9, 9) of the RTK parameters at ``params``; views with a non-finite
    covariance are left out.

    Parameters
    ----------
    cov : (N, 9, 9) ndarray
        Per-view covariances of the RTK parameters (mm, rad).
    params : (N, 9) ndarray
        The parameters at which they hold, mm and rad.
    nominal : Orbit
        The nominal orbit (the views' frames).

    Returns
    -------
    dict
        ``{name: standard deviation}`` for each of :data:`PHYS_NAMES`, mm or deg.
    """
    g = physical_jacobian(params, nominal)
    cp = np.einsum("nai,nij,nbj->nab", g, cov, g)
    ok = np.all(np.isfinite(cp.reshape(len(cp), -1)), 1)
    sd = np.sqrt(np.mean(np.diagonal(cp[ok], axis1=1, axis2=2), 0))
    return {n: float(sd[i] * (180 / np.pi if PHYS_UNITS[i] == "rad" else 1.0)) for i, n in enumerate(PHYS_NAMES)}


def fit_circle(pts: np.ndarray):
    """Plane normal, centre and radius of points on a circle (SVD plane, algebraic in-plane fit).

    Parameters
    ----------
    pts : (K, 3) ndarray
        The points, K >= 3.

    Returns
    -------
    tuple
        The unit normal (3,), the centre (3,) and the radius.
    """
    c0 = pts.mean(0)
    _, _, vt = np.linalg.svd(pts - c0)
    e1, e2, n = vt
    x, y = (pts - c0) @ e1, (pts - c0) @ e2
    a = np.stack([x, y, np.ones_like(x)], 1)
    sol = np.linalg.lstsq(a, x ** 2 + y ** 2, rcond=None)[0]
    cx, cy = sol[0] / 2, sol[1] / 2
    r = np.sqrt(sol[2] + cx ** 2 + cy ** 2)
    return n, c0 + cx * e1 + cy * e2, r


def orbit_summary(orbit: Orbit, nominal: Orbit, phantom=None, good=None) -> dict:
    """Rotation axis, isocentre, mean SID/SDD, trajectories' deviation from circles, piercing points, pose.

    Vector quantities are in the calibration frame (the phantom as placed by its pose), mm.

    Parameters
    ----------
    orbit : Orbit
        The calibrated orbit.
    nominal : Orbit
        The nominal orbit (its gantry angles give the axis its sign).
    phantom : Phantom, optional
        The phantom as placed; gives ``phantom_pose`` (its axis' tilt and its centre from the
        isocentre).
    good : (N,) array_like of bool, optional
        The views summarised (None: all).

    Returns
    -------
    summary : dict
        Rotation axis (direction, point mm), isocentre (mm), central-ray miss, mean SID/SDD,
        source and detector circle radii, detector axis tilt (deg), the trajectories' RMS radial
        and axial deviations, the mean piercing point (px) and, with ``phantom``,
        ``phantom_pose``.
    per_view : dict
        (N,) arrays: the source's and detector's radial and axial deviations (mm), the piercing
        point (px) and the central-ray miss (mm).
    """
    good = np.ones(len(orbit), bool) if good is None else np.asarray(good, bool)
    src, dc = orbit.source_positions(), orbit.detector_centers()
    n, cs, rs = fit_circle(src[good]) if good.sum() >= 3 else (np.array([0, 1.0, 0]), np.zeros(3), np.nan)
    # axis sign: the source must turn positively about it when the gantry angle increases
    g = nominal.param("gantry")
    i0, i1 = np.flatnonzero(good)[[0, -1]] if good.sum() >= 2 else (0, 0)
    turn = np.cross(src[i0], src[min(i0 + 1, len(src) - 1)]) @ n
    if turn * np.sign(g[min(i0 + 1, len(g) - 1)] - g[i0] or 1) < 0:
        n = -n
    nd, cd, rd = fit_circle(dc[good]) if good.sum() >= 3 else (n, np.zeros(3), np.nan)
    # isocentre: point closest to every central ray (source -> piercing point)
    pp = orbit.piercing_points()
    dirs = -orbit.detector_axes()[2]  # the central ray runs along the panel's normal
    a = np.zeros((3, 3))
    b = np.zeros(3)
    for s_, d_ in zip(src[good], dirs[good]):
        pr = np.eye(3) - np.outer(d_, d_)
        a += pr
        b += pr @ s_
    iso = np.linalg.lstsq(a, b, rcond=None)[0]
    ray_dist = np.linalg.norm(np.cross(iso - src, dirs), axis=1)
    # deviation of each trajectory from its fitted circle: (radial, axial) mm
    def dev(p, c, nn, r):
        rel = p - c
        ax = rel @ nn
        rad = np.linalg.norm(rel - np.outer(ax, nn), axis=1) - r
        return rad, ax
    s_rad, s_ax = dev(src, cs, n, rs)
    d_rad, d_ax = dev(dc, cd, n, rd)
    out = {
        "rotation_axis_direction": [float(x) for x in n],
        "rotation_axis_point_mm": [float(x) for x in cs],
        "isocentre_mm": [float(x) for x in iso],
        "central_ray_miss_rms_mm": float(np.sqrt(np.mean(ray_dist[good] ** 2))),
        "mean_sid_mm": float(np.mean(orbit.param("sid")[good])),
        "mean_sdd_mm": float(np.mean(orbit.param("sdd")[good])),
        "source_circle_radius_mm": float(rs),
        "detector_circle_radius_mm": float(rd),
        "detector_axis_tilt_deg": float(np.degrees(np.arccos(np.clip(abs(nd @ n), -1, 1)))),
        "source_deviation_rms_mm": {"radial": float(np.sqrt(np.mean(s_rad[good] ** 2))),
                                    "axial": float(np.sqrt(np.mean(s_ax[good] ** 2)))},
        "detector_deviation_rms_mm": {"radial": float(np.sqrt(np.mean(d_rad[good] ** 2))),
                                      "axial": float(np.sqrt(np.mean(d_ax[good] ** 2)))},
        "piercing_point_mean_px": [float(x) for x in pp[good].mean(0)],
    }
    per_view = {"source_radial_dev_mm": s_rad, "source_axial_dev_mm": s_ax,
                "detector_radial_dev_mm": d_rad, "detector_axial_dev_mm": d_ax,
                "piercing_u_px": pp[:, 0], "piercing_v_px": pp[:, 1], "central_ray_miss_mm": ray_dist}
    if phantom is not None:
        pax = phantom.pose.apply_dir([0.0, 1.0, 0.0])
        tilt = np.degrees(np.arccos(np.clip(abs(pax @ n), -1, 1)))
        c = np.asarray(phantom.pose.offset, float) - iso
        out["phantom_pose"] = {"axis_tilt_to_rotation_axis_deg": float(tilt),
                               "centre_from_isocentre_mm": [float(x) for x in c],
                               "centre_off_axis_mm": float(np.linalg.norm(c - (c @ n) * n))}
    return out, per_view

"""Scans rendered by itk-rtk's analytic projector and brought in through ``cbctcal import``, as a
user's data would arrive (issues 15 and 16).

cbctcal's own simulator (``cbctcal.simulate``) writes its truth into the scan; a user's scan has
none, comes as TIFF frames and a geometry file, and was drawn by somebody else's projector. This
module renders with RTK (an independent reference; docs/INTEROP.md):

* BBs are spheres, projected by ``rtk.RayEllipsoidIntersectionImageFilter`` (through
  :func:`tests.conftest.rtk_bb_projections`); the acrylic tube is the difference of two finite
  cylinders, each a quadric ``rtk.RayQuadricIntersectionImageFilter`` clipped by two end planes
  (the inner one with negative attenuation); the wire likewise, only on request (a 0.2 mm wire is
  crossed by one or two of 3 x 3 rays per pixel, so it would be drawn jagged, which no panel does).
* ``rays x rays`` rays per pixel: RTK renders a detector ``rays`` times finer with the same extent,
  then each pixel is the mean of its sub-rays' *intensities* ``exp(-L)`` (the pixel's aperture);
  optional Gaussian blur of the intensity (scintillator light spread), then Poisson counts at
  ``i0`` (or none: the line integral ``-ln`` of the mean intensity is written).
* A multi-page TIFF (uint16 counts where ``i0`` fits, float32 otherwise) and the *nominal* geometry
  as an RTK XML written by RTK's own ``ThreeDCircularProjectionGeometryXMLFileWriter`` go through
  ``cbctcal import`` (the CLI, through click's CliRunner) with only the phantom's name or file: the
  scan carries the phantom as its file describes it, without the pose it was rendered in.
* The truth (true orbit, every BB's exact projected centre, the pose) is written next to the scan,
  ``<scan>.truth.h5``; :func:`read_truth` returns it as a :class:`cbctcal.io.Truth`.

Importing itk costs ~20 s: it happens on the first render, not on import of this module.
"""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np

from cbctcal.geometry import Detector, Orbit, rot_x, rot_y, rot_z
from cbctcal.io import Truth, put, read_orbit, write_orbit
from cbctcal.phantom import Phantom, Pose

from .conftest import rtk_bb_projections, rtk_geometry, rtk_zero_projections

_RTK: tuple | None = None


def rtk_modules():
    """``(itk, RTK)``, imported once per process (~20 s the first time)."""
    global _RTK
    if _RTK is None:
        import itk
        from itk import RTK

        _RTK = (itk, RTK)
    return _RTK


def pose_about_axis(offset=(0.0, 0.0, 0.0), tilt_x: float = 0.0, tilt_z: float = 0.0,
                    about_axis: float = 0.0) -> Pose:
    """The :class:`Pose` of a phantom turned by ``about_axis`` degrees about its own axis, then tilted
    by ``tilt_x`` about the fixed x and ``tilt_z`` about the fixed z axis (degrees), then moved by
    ``offset`` (mm): ``R = Rx(tilt_x) Rz(tilt_z) Ry(about_axis)``, written in :class:`Pose`'s own
    ``Ry(ty) Rx(tx) Rz(tz)`` order (an exact re-parametrisation)."""
    r = rot_x(np.radians(tilt_x)) @ rot_z(np.radians(tilt_z)) @ rot_y(np.radians(about_axis))
    # Ry(a) Rx(b) Rz(c): row 1 is (cos b sin c, cos b cos c, -sin b); column 2 is (sin a cos b, -sin b, cos a cos b)
    b = -np.arcsin(np.clip(r[1, 2], -1, 1))
    c = np.arctan2(r[1, 0], r[1, 1])
    a = np.arctan2(r[0, 2], r[2, 2])
    pose = Pose(tuple(float(x) for x in offset), tuple(float(x) for x in np.degrees([b, a, c])))
    assert np.allclose(pose.rotation, r, atol=1e-12)
    return pose


def fine_detector(det: Detector, rays: int) -> Detector:
    """The same panel ``rays`` times finer: same extent, pixel (0, 0)'s sub-pixel (0, 0) first."""
    return Detector(det.n_u * rays, det.n_v * rays, det.pitch_u / rays, det.pitch_v / rays,
                    det.origin_u - det.pitch_u / 2 + det.pitch_u / (2 * rays),
                    det.origin_v - det.pitch_v / 2 + det.pitch_v / (2 * rays))


def _cylinder_projections(itk, rtk, orbit: Orbit, cylinders) -> np.ndarray:
    """Line integrals (views, rows, cols) of finite cylinders, each a clipped quadric in RTK."""
    it = itk.Image[itk.F, 3]
    img = rtk_zero_projections(rtk, itk, orbit)
    g = rtk_geometry(rtk, orbit)
    for c in cylinders:
        a = np.asarray(c.axis, float)
        a /= np.linalg.norm(a)
        x0 = np.asarray(c.center, float)
        # |x - x0|^2 - ((x - x0).a)^2 - r^2 = x' M x - 2 (M x0)' x + x0' M x0 - r^2, M = I - a a'
        m = np.eye(3) - np.outer(a, a)
        lin = -2 * m @ x0
        f = rtk.RayQuadricIntersectionImageFilter[it, it].New()
        f.SetInput(img)
        f.SetGeometry(g)
        f.SetDensity(float(c.mu))
        for setter, v in zip("ABCDEFGHIJ", (m[0, 0], m[1, 1], m[2, 2], 2 * m[0, 1], 2 * m[0, 2], 2 * m[1, 2],
                                            lin[0], lin[1], lin[2], x0 @ m @ x0 - c.radius ** 2)):
            getattr(f, f"Set{setter}")(float(v))
        # inside where dir . x <= pos: the two end caps
        f.AddClipPlane([float(x) for x in a], float(a @ x0 + c.length / 2))
        f.AddClipPlane([float(x) for x in -a], float(-a @ x0 + c.length / 2))
        f.Update()
        img = f.GetOutput()
        img.DisconnectPipeline()
    return itk.array_from_image(img).astype(np.float64)


_CUBE = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], float)


def _bb_projections_boxed(itk, rtk, orbit: Orbit, phantom: Phantom) -> np.ndarray:
    """:func:`tests.conftest.rtk_bb_projections` (RTK's ray-ellipsoid projector), run per view and
    per BB on the sub-panel holding that BB's shadow only (the pixel box of the projected cube
    around the sphere, which contains the shadow, plus a pixel): the same line integrals as the
    whole panel, ~50 times faster on a fine detector. Line integrals add, so overlapping boxes sum."""
    from types import SimpleNamespace

    det = orbit.detector
    out = np.zeros((len(orbit), det.n_v, det.n_u))
    centres, radii = phantom.world_bbs(), phantom.bb_diameters / 2
    corners = (centres[:, None] + _CUBE[None] * radii[:, None, None] * 1.01).reshape(-1, 3)
    uv = orbit.project(corners).reshape(len(orbit), len(centres), 8, 2)
    lo = np.floor(uv.min(2)).astype(int) - 1
    hi = np.ceil(uv.max(2)).astype(int) + 1
    lo = np.maximum(lo, 0)
    hi = np.minimum(hi, [det.n_u - 1, det.n_v - 1])
    for k in range(len(orbit)):
        for m in range(len(centres)):
            (u0, v0), (u1, v1) = lo[k, m], hi[k, m]
            if u1 < u0 or v1 < v0:
                continue  # off the panel
            sub = Orbit(orbit.params[k:k + 1], Detector(u1 - u0 + 1, v1 - v0 + 1, det.pitch_u, det.pitch_v,
                                                        det.origin_u + u0 * det.pitch_u,
                                                        det.origin_v + v0 * det.pitch_v))
            one = SimpleNamespace(world_bbs=lambda m=m: centres[m:m + 1], bb_diameters=2 * radii[m:m + 1],
                                  bb_mu=phantom.bb_mu)
            out[k, v0:v1 + 1, u0:u1 + 1] += rtk_bb_projections(rtk, itk, sub, one)[0]
    return out


def rtk_line_integrals(orbit: Orbit, phantom: Phantom, *, tube: bool = True, wires: bool = False) -> np.ndarray:
    """RTK's line integrals (views, rows, cols), one ray per pixel centre of ``orbit.detector``:
    the BBs as spheres, plus the tube (and the wires) as clipped quadrics."""
    itk, rtk = rtk_modules()
    out = _bb_projections_boxed(itk, rtk, orbit, phantom)
    cyls = [c for c in phantom.world_cylinders() if (tube if 2 * c.radius >= 5.0 else wires)]
    if cyls:
        out += _cylinder_projections(itk, rtk, orbit, cyls)
    return out


def truth_path(scan: Path) -> Path:
    """Where :func:`render_rtk_scan` puts the truth of ``scan``."""
    scan = Path(scan)
    return scan.with_name(scan.stem + ".truth.h5")


def read_truth(scan: Path) -> Truth:
    """The truth of an RTK-rendered scan (true orbit, BB centres' exact projections), from beside it."""
    with h5py.File(truth_path(scan), "r") as f:
        return Truth(read_orbit(f["geometry"], str(truth_path(scan))), f["bb_uv"][()])


def render_settings(scan: Path) -> dict:
    """How an RTK-rendered scan was drawn (rays, I0, blur, pose, ...), from its truth file."""
    with h5py.File(truth_path(scan), "r") as f:
        return json.loads(f.attrs["render"])


def render_rtk_scan(workdir: Path, true_orbit: Orbit, nominal: Orbit, phantom: Phantom, *,
                    rays: int = 3, i0: float | None = 1e5, seed: int = 0, blur_px: float = 0.0,
                    tube: bool = True, phantom_arg: str | None = None, wires: bool = False,
                    chunk: int = 4, name: str = "scan") -> Path:
    """Render ``phantom`` (in its pose) on ``true_orbit`` with RTK and import it as a user would.

    Parameters
    ----------
    workdir : folder for the TIFF, the RTK XML, the scan and its truth (created if need be).
    true_orbit : the geometry the projections are drawn with (its detector is the panel's).
    nominal : what the machine believes, given to ``cbctcal import`` as an RTK XML (same detector).
    phantom : the phantom in its true pose (``phantom.world_bbs()``, ``world_cylinders()``).
    rays : rays per pixel side (the pixel aperture is averaged in intensity over ``rays**2`` rays).
    i0 : bare-beam photons per pixel, Poisson counts written (TIFF of intensities, imported with
        ``--i0``); ``None``: noise-free, the line integrals ``-ln mean(exp(-L))`` are written.
    seed : Poisson noise seed; view ``k`` draws from ``default_rng([seed, k])``.
    blur_px : Gaussian blur of the intensity, standard deviation in (coarse) pixels.
    tube, wires : draw the acrylic tube / the wires (see the module's docstring).
    phantom_arg : the ``--phantom`` given to import (a name or a .json path); ``phantom.name`` if
        ``None``. The scan carries that file's phantom, not the rendered pose.
    chunk : views rendered at once (memory: ``chunk * rays**2`` frames).
    name : stem of the files written.

    Returns
    -------
    The ``cbctcal-scan`` path; its truth is at :func:`truth_path` (read it with :func:`read_truth`).
    """
    import tifffile
    from click.testing import CliRunner
    from scipy import ndimage

    from cbctcal.cli import main

    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    det = true_orbit.detector
    if nominal.detector != det or len(nominal) != len(true_orbit):
        raise ValueError("the nominal and true orbits must share the detector and the number of views")
    if rays < 1:
        raise ValueError("rays must be >= 1")
    itk, rtk = rtk_modules()
    fine = fine_detector(det, rays)
    tif = workdir / f"{name}.tif"
    line_integral_out = i0 is None
    dtype = np.float32 if (line_integral_out or i0 * 1.2 > 65535) else np.uint16
    with tifffile.TiffWriter(tif) as tw:
        for s in range(0, len(true_orbit), chunk):
            e = min(len(true_orbit), s + chunk)
            li = rtk_line_integrals(Orbit(true_orbit.params[s:e], fine), phantom, tube=tube, wires=wires)
            inten = np.exp(-li).reshape(e - s, det.n_v, rays, det.n_u, rays).mean(axis=(2, 4))
            for k in range(e - s):
                a = inten[k]
                if blur_px > 0:
                    a = ndimage.gaussian_filter(a, blur_px, mode="nearest")
                if line_integral_out:
                    frame = (-np.log(a)).astype(np.float32)
                else:
                    frame = np.random.default_rng([seed, s + k]).poisson(i0 * a).astype(dtype)
                tw.write(frame, contiguous=True)
    xml = workdir / f"{name}_geometry.xml"
    g = rtk_geometry(rtk, nominal)  # held: the writer keeps a raw pointer to it
    w = rtk.ThreeDCircularProjectionGeometryXMLFileWriter.New()
    w.SetFilename(str(xml))
    w.SetObject(g)
    w.WriteFile()
    scan = workdir / f"{name}.h5"
    args = ["import", str(tif), "--phantom", phantom_arg or phantom.name, "--pitch", repr(det.pitch_u),
            "--pitch-v", repr(det.pitch_v), "--origin", repr(det.origin_u), repr(det.origin_v),
            "--rtk-geometry", str(xml), "--kind", "line-integral" if line_integral_out else "intensity",
            "-o", str(scan), "--force", "--quiet"]
    if not line_integral_out:
        args += ["--i0", repr(float(i0))]
    r = CliRunner().invoke(main, args)
    if r.exit_code != 0:
        raise RuntimeError(f"cbctcal import failed ({r.exit_code}): {r.output}"
                           + (f" {r.exception!r}" if r.exception else ""))
    settings = {"renderer": "itk-rtk RayEllipsoidIntersectionImageFilter + RayQuadricIntersectionImageFilter",
                "itk_version": str(itk.Version.GetITKVersion()), "rays_per_pixel_side": rays,
                "i0": i0, "noise": not line_integral_out, "seed": seed, "blur_sigma_px": blur_px,
                "tube": tube, "wires": wires, "tiff_dtype": np.dtype(dtype).name,
                "phantom": phantom.name, "phantom_arg": phantom_arg or phantom.name,
                "pose": phantom.pose.to_dict()}
    write_truth(scan, true_orbit, phantom, settings)
    return scan


def write_truth(scan: Path, true_orbit: Orbit, phantom: Phantom, settings: dict) -> Path:
    """The truth beside ``scan`` (:func:`truth_path`): the true orbit, the exact BB projections, the
    phantom's pose and how the scan was drawn (``settings``, JSON); :func:`read_truth` reads it."""
    bb_uv = true_orbit.project(phantom.world_bbs())
    tp = truth_path(scan)
    with h5py.File(tp, "w") as f:
        f.attrs["render"] = json.dumps(settings, default=float)
        write_orbit(f.create_group("geometry"), true_orbit)
        put(f, "bb_uv", bb_uv, "px", description="exact projection of each BB centre (u, v), view x BB x 2")
        put(f, "pose_offset", np.asarray(phantom.pose.offset, float), "mm")
        put(f, "pose_tilt", np.asarray(phantom.pose.tilt_deg, float), "deg",
            description="Pose.tilt_deg: R = Ry(ty) Rx(tx) Rz(tz)")
    return tp

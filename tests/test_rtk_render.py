"""tests/rtk_render.py, the RTK-rendered scans the benches import as a user's data: a BB's shadow
holds the analytic attenuation, the tube is the analytic chord, the import keeps the nominal
geometry and the phantom file's (not the rendered) pose, and the truth lies beside the scan."""

from __future__ import annotations

import numpy as np
import pytest

from cbctcal.geometry import Detector, circular_orbit
from cbctcal.flex import FlexModel, perturb_orbit
from cbctcal.io import iter_projections, read_scan_info
from cbctcal.phantom import load_phantom

from .conftest import rtk_bb_projections
from .rtk_render import _bb_projections_boxed, pose_about_axis, read_truth, render_rtk_scan, render_settings

pytestmark = pytest.mark.slow  # RTK-rendered scans (itk-rtk)

# A 100 x 50 mm panel at 0.5 mm, moved up so that ring 1's BB 0 (azimuth 0: toward the source at
# gantry 0) lies on it, isolated; and a 10 x 10 mm one at 0.1 mm around that BB's shadow (80.8 mm up),
# fine enough for one ray per pixel to integrate its 1.6 mm radius to 0.1 %.
DET = Detector(200, 100, 0.5, 0.5, -50.0, 40.0)
FINE = Detector(100, 100, 0.1, 0.1, -4.95, 75.9)
SID, SDD = 1000.0, 1536.0


@pytest.fixture(scope="module")
def scans(tmp_path_factory, rtk):
    nominal = circular_orbit(2, DET, sid=SID, sdd=SDD)
    ph = load_phantom("cho24")
    d = tmp_path_factory.mktemp("rtk")
    bbs = render_rtk_scan(d / "bbs", nominal, nominal, ph, rays=1, i0=None, tube=False)
    tube = render_rtk_scan(d / "tube", nominal, nominal, ph, rays=1, i0=None, tube=True)
    fine = circular_orbit(1, FINE, sid=SID, sdd=SDD)
    one = render_rtk_scan(d / "fine", fine, fine, ph, rays=1, i0=None, tube=False)
    return nominal, ph, bbs, tube, fine, one


def frames(path):
    return np.concatenate([b for _, b in iter_projections(path)]).astype(np.float64)


def test_bb_shadow_integral_is_volume_mu_magnification(scans):
    *_, ph, _, _, nominal, one = scans
    li = frames(one)[0]
    DET = FINE
    m = 12  # ring 1, BB 0: world (0, 50, 50)
    assert tuple(ph.bb_labels[m]) == (1, 0)
    x = ph.world_bbs()[m]
    u, v = nominal.project(x)[0, 0]
    uu, vv = np.meshgrid(np.arange(DET.n_u), np.arange(DET.n_v))
    window = np.hypot(uu - u, vv - v) < 40  # 4 mm; the shadow's radius is 1.6 mm, the far side's BB 6 7.7 mm off
    others = np.delete(nominal.project(ph.world_bbs())[0], m, 0)
    assert np.min(np.hypot(*(others - [u, v]).T)) > 70
    depth = SID - x[2]  # along the beam, from the source
    ray = np.array([DET.origin_u + u * DET.pitch_u, DET.origin_v + v * DET.pitch_v, -SDD])
    cos = SDD / np.linalg.norm(ray)
    # a small sphere's shadow integrates to mu V (SDD / depth)^2 / cos(ray angle): the cone's area growth
    expect = ph.bb_mu * 4 / 3 * np.pi * (ph.bb_diameters[m] / 2) ** 3 * (SDD / depth) ** 2 / cos
    got = li[window].sum() * DET.pitch_u * DET.pitch_v
    assert got == pytest.approx(expect, rel=2e-3)
    assert li[~window].max() == 0.0  # nothing else on this panel
    # the shadow is where the geometry says: centroid within 0.02 px of the projected centre
    w = li * window
    assert abs((w * uu).sum() / w.sum() - u) < 0.02 and abs((w * vv).sum() / w.sum() - v) < 0.1


def test_tube_is_the_analytic_chord(scans):
    nominal, ph, bbs, tube, *_ = scans
    t = frames(tube)[0] - frames(bbs)[0]  # the tube alone
    (outer, inner), = ph.tubes
    um = DET.origin_u + np.arange(DET.n_u) * DET.pitch_u
    vm = DET.origin_v + np.arange(DET.n_v) * DET.pitch_v
    uu, vv = np.meshgrid(um, vm)
    d = np.stack([uu, vv, np.full(uu.shape, -SDD)], -1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    a = np.sqrt(d[..., 0] ** 2 + d[..., 2] ** 2)  # in-plane part of the unit ray
    dist = SID * np.abs(d[..., 0]) / a  # ray's closest approach to the axis (y), mm

    def chord(r):
        return 2 * np.sqrt(np.maximum(r * r - dist ** 2, 0)) / a

    expect = outer.mu * (chord(outer.radius) - chord(inner.radius))
    # rays that stay within the tube's length and are not within a pixel of a wall's silhouette
    y_far = (SID + outer.radius) * d[..., 1] / np.abs(d[..., 2])  # y where the ray leaves the tube
    ok = (np.abs(y_far) < outer.length / 2 - 2) & (np.abs(dist - outer.radius) > 1) & (np.abs(dist - inner.radius) > 1)
    assert ok.sum() > 0.5 * ok.size
    np.testing.assert_allclose(t[ok], expect[ok], atol=1e-4)
    assert t.max() > 0.2  # the walls are seen


def test_import_keeps_nominal_geometry_and_file_pose_truth_beside(tmp_path, rtk):
    det = Detector(48, 40, 3.2, 3.2)
    nominal = circular_orbit(3, det, arc_deg=200, start_deg=250, direction=-1)
    true = perturb_orbit(nominal, FlexModel.preset("carm"), 3)
    pose = pose_about_axis((8.0, -3.0, 5.0), 2.0, -1.5, 11.0)
    ph = load_phantom("cho24").with_pose(pose)
    scan = render_rtk_scan(tmp_path, true, nominal, ph, rays=2, i0=3e4, seed=5, blur_px=0.5)
    info = read_scan_info(scan)
    assert info.truth is None and info.kind == "intensity" and info.i0 == 3e4
    assert info.nominal.detector == det
    np.testing.assert_allclose(info.nominal.matrices_mm(), nominal.matrices_mm(), rtol=1e-9, atol=1e-7)
    assert info.phantom.name == "cho24" and info.phantom.pose.offset == (0.0, 0.0, 0.0)
    np.testing.assert_allclose(info.phantom.world_bbs(), load_phantom("cho24").world_bbs())
    tr = read_truth(scan)
    np.testing.assert_allclose(tr.bb_uv, true.project(ph.world_bbs()), atol=1e-9)
    np.testing.assert_allclose(tr.orbit.matrices(), true.matrices(), rtol=1e-9, atol=1e-7)
    s = render_settings(scan)
    assert s["rays_per_pixel_side"] == 2 and s["tiff_dtype"] == "uint16"
    np.testing.assert_allclose(s["pose"]["offset_mm"], pose.offset)
    p = frames(scan)
    assert p.shape == (3, 40, 48) and np.all(p == np.rint(p)) and 0.6 * 3e4 < np.median(p) < 3e4


def test_pose_about_axis_and_boxed_projector(rtk, itk_mod):
    from cbctcal.geometry import rot_x, rot_y, rot_z

    pose = pose_about_axis((1.0, 2.0, 3.0), 6.0, 10.0, 29.0)
    r = rot_x(np.radians(6.0)) @ rot_z(np.radians(10.0)) @ rot_y(np.radians(29.0))
    np.testing.assert_allclose(pose.rotation, r, atol=1e-12)
    # the phantom's own axis is turned by the tilts only
    np.testing.assert_allclose(pose.apply_dir([0, 1, 0]), rot_x(np.radians(6.0)) @ rot_z(np.radians(10.0)) @ [0, 1, 0])
    det = Detector(64, 48, 3.2, 3.2, -90.0, -70.0)
    orbit = circular_orbit(2, det, start_deg=30)
    ph = load_phantom("cho24").with_pose(pose)
    np.testing.assert_allclose(_bb_projections_boxed(itk_mod, rtk, orbit, ph),
                               rtk_bb_projections(rtk, itk_mod, orbit, ph), atol=1e-6)

"""Geometry: exact conversions, pinned conventions, and agreement with itk-rtk."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cbctcal.geometry import (Detector, GeometryError, Orbit, circular_orbit, matrices_mm, params_from_matrices_mm,
                              params_from_matrices_pixel, wrap_angle)
from cbctcal.flex import FlexModel, perturb_orbit

from .conftest import rtk_geometry

DET = Detector(512, 512, 0.8, 0.8)


@st.composite
def geometries(draw):
    sid = draw(st.floats(200, 2000))
    sdd = sid + draw(st.floats(50, 1500))
    gantry = draw(st.floats(-np.pi, np.pi - 1e-6))
    out_ = draw(st.floats(-1.2, 1.2))  # away from RTK's gimbal lock at +-90 deg
    in_ = draw(st.floats(-np.pi, np.pi - 1e-6))
    px, py = draw(st.floats(-200, 200)), draw(st.floats(-200, 200))
    sx, sy = draw(st.floats(-100, 100)), draw(st.floats(-100, 100))
    return np.array([sid, sdd, gantry, px, py, out_, in_, sx, sy])


@st.composite
def detectors(draw):
    return Detector(draw(st.integers(16, 2048)), draw(st.integers(16, 2048)), draw(st.floats(0.05, 2.0)),
                    draw(st.floats(0.05, 2.0)), draw(st.floats(-300, 300)), draw(st.floats(-300, 300)))


def _close_params(a, b, tol=1e-9):
    a, b = np.atleast_2d(a), np.atleast_2d(b)
    d = a - b
    for i in (2, 5, 6):
        d[:, i] = wrap_angle(d[:, i])
    scale = np.maximum(1.0, np.abs(b))
    scale[:, [2, 5, 6]] = 1.0
    assert np.all(np.abs(d) / scale < tol), (a, b, d)


@settings(max_examples=300, deadline=None)
@given(geometries(), detectors(), st.floats(0.01, 100), st.sampled_from([1.0, -1.0]))
def test_params_matrix_params_round_trip(p, det, scale, sign):
    m = Orbit(p, det).matrices()[0] * scale * sign  # any scale and sign of the homogeneous matrix
    _close_params(params_from_matrices_pixel(m, det), p)


@settings(max_examples=100, deadline=None)
@given(geometries(), detectors())
def test_source_detector_vectors_round_trip(p, det):
    o = Orbit(p, det)
    u, v, n = o.detector_axes()
    back = Orbit.from_source_detector(o.source_positions(), o.detector_origins(), u, v, det)
    _close_params(back.params, p)
    np.testing.assert_allclose(np.cross(u, v), n, atol=1e-12)  # right-handed, normal toward the source
    s = o.source_positions()[0]
    assert np.dot(s - o.detector_centers()[0], n[0]) > 0


def test_matrix_with_known_pitch_decomposes_to_same_parameters():
    rng = np.random.default_rng(3)
    for _ in range(50):
        det = Detector(int(rng.integers(100, 1500)), int(rng.integers(100, 1500)), rng.uniform(0.1, 1.0),
                       rng.uniform(0.1, 1.0))
        p = np.array([rng.uniform(500, 1200), 0, rng.uniform(-3, 3), rng.uniform(-150, 150), rng.uniform(-50, 50),
                      rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2), rng.uniform(-10, 10), rng.uniform(-10, 10)])
        p[1] = p[0] + rng.uniform(300, 700)
        m = Orbit(p, det).matrices()
        _close_params(params_from_matrices_pixel(m, det), p)
        # the same matrix read with a wrong pitch is a different (and here invalid) camera
        wrong = Detector(det.n_u, det.n_v, det.pitch_u * 1.1, det.pitch_v)
        with pytest.raises(GeometryError):
            params_from_matrices_pixel(m, wrong)


def test_decomposition_refuses_skewed_matrix():
    m = Orbit(np.array([1000, 1536, 0.3, 0, 0, 0, 0, 0, 0.0]), DET).matrices()[0]
    m[0, :3] += 0.01 * m[1, :3]  # skew
    with pytest.raises(GeometryError, match="skew"):
        params_from_matrices_pixel(m, DET)


def test_matrix_equals_rtk_to_1e9(rtk, itk_mod):
    """Our matrix for given parameters equals RTK's, after the pixel-index conversion."""
    rng = np.random.default_rng(7)
    n = 40
    p = np.column_stack([
        rng.uniform(300, 1500, n), np.zeros(n), rng.uniform(-np.pi, np.pi, n), rng.uniform(-200, 200, n),
        rng.uniform(-100, 100, n), rng.uniform(-1.0, 1.0, n), rng.uniform(-np.pi, np.pi, n),
        rng.uniform(-50, 50, n), rng.uniform(-50, 50, n)])
    p[:, 1] = p[:, 0] + rng.uniform(100, 1000, n)
    det = Detector(400, 300, 0.7, 0.9, origin_u=-123.4, origin_v=-77.7)
    orbit = Orbit(p, det)
    g = rtk_geometry(rtk, orbit)
    ours_mm = orbit.matrices_mm()
    ours_px = orbit.matrices()
    for i in range(n):
        m_rtk = np.array(itk_mod.array_from_matrix(g.GetMatrix(i)))
        # RTK: world mm -> detector mm; pixel index = (mm - origin) / spacing
        m_rtk_px = det.mm_to_index @ m_rtk
        assert np.max(np.abs(ours_px[i] - m_rtk_px)) <= 1e-9 * np.max(np.abs(m_rtk_px))
        assert np.max(np.abs(ours_mm[i] - m_rtk)) <= 1e-9 * np.max(np.abs(m_rtk))
        src = np.array(g.GetSourcePosition(i))[:3]
        np.testing.assert_allclose(orbit.source_positions()[i], src, atol=1e-9 * 1000)


def test_rtk_decomposes_our_matrix_to_our_parameters(rtk, itk_mod):
    """RTK's own matrix decomposition (AddProjection(matrix)) recovers the parameters we built it from."""
    rng = np.random.default_rng(11)
    n = 20
    p = np.column_stack([
        rng.uniform(800, 1200, n), np.zeros(n), rng.uniform(-np.pi, np.pi, n), rng.uniform(-120, 120, n),
        rng.uniform(-20, 20, n), rng.uniform(-0.3, 0.3, n), rng.uniform(-0.3, 0.3, n),
        rng.uniform(-5, 5, n), rng.uniform(-5, 5, n)])
    p[:, 1] = p[:, 0] + rng.uniform(400, 600, n)
    orbit = Orbit(p, DET)
    g = rtk.ThreeDCircularProjectionGeometry.New()
    for m in orbit.matrices_mm():
        assert g.AddProjection(itk_mod.matrix_from_array(np.ascontiguousarray(m)))
    back = np.column_stack([
        np.array(g.GetSourceToIsocenterDistances()), np.array(g.GetSourceToDetectorDistances()),
        np.array(g.GetGantryAngles()), np.array(g.GetProjectionOffsetsX()), np.array(g.GetProjectionOffsetsY()),
        np.array(g.GetOutOfPlaneAngles()), np.array(g.GetInPlaneAngles()), np.array(g.GetSourceOffsetsX()),
        np.array(g.GetSourceOffsetsY())])
    _close_params(back, p, tol=1e-6)  # RTK's decomposition is iterative-free but float-noisy at ~1e-8


def test_rtk_source_detector_constructor_agrees(rtk, itk_mod):
    rng = np.random.default_rng(5)
    orbit = perturb_orbit(circular_orbit(12, DET, lateral_offset=115), FlexModel.preset("carm"), seed=2)
    u, v, _ = orbit.detector_axes()
    g = rtk.ThreeDCircularProjectionGeometry.New()
    for s, d, a, b in zip(orbit.source_positions(), orbit.detector_origins(), u, v):
        P = itk_mod.Point[itk_mod.D, 3]
        V = itk_mod.Vector[itk_mod.D, 3]
        assert g.AddProjection(P(list(map(float, s))), P(list(map(float, d))), V(list(map(float, a))),
                               V(list(map(float, b))))
    for i in range(len(orbit)):
        m = np.array(itk_mod.array_from_matrix(g.GetMatrix(i)))
        mo = orbit.matrices_mm()[i]
        assert np.max(np.abs(m - mo)) <= 1e-9 * np.max(np.abs(mo))
    del rng


# ---- pinned conventions (docs/GEOMETRY.md) -------------------------------------------------

def test_gantry_zero_and_ninety():
    o = circular_orbit(4, DET)  # 0, 90, 180, 270 deg
    s = o.source_positions()
    np.testing.assert_allclose(s[0], [0, 0, 1000], atol=1e-9)
    np.testing.assert_allclose(s[1], [1000, 0, 0], atol=1e-9)  # gantry 90: source on +x
    u, v, n = o.detector_axes()
    np.testing.assert_allclose(u[0], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(v[0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(o.detector_centers()[0], [0, 0, 1000 - 1536], atol=1e-9)


def test_world_x_and_y_directions_on_the_image():
    o = circular_orbit(1, DET)
    c = o.project([[0, 0, 0]])[0, 0]
    np.testing.assert_allclose(c, [255.5, 255.5], atol=1e-12)  # isocentre at the panel centre
    dx = o.project([[1, 0, 0]])[0, 0] - c
    dy = o.project([[0, 1, 0]])[0, 0] - c
    mag = 1536 / 1000
    np.testing.assert_allclose(dx, [mag / 0.8, 0], atol=1e-12)  # +x -> +u (columns), magnification SDD/SID
    np.testing.assert_allclose(dy, [0, mag / 0.8], atol=1e-12)  # +y -> +v: down the image with row 0 on top


def test_projection_offset_moves_image_by_minus_offset():
    base = circular_orbit(1, DET)
    shifted = Orbit(base.params + np.array([0, 0, 0, 10.0, -4.0, 0, 0, 0, 0]), DET)
    d = shifted.project([[3, 7, -2]])[0, 0] - base.project([[3, 7, -2]])[0, 0]
    np.testing.assert_allclose(d * 0.8, [-10.0, 4.0], atol=1e-9)


def test_point_on_central_ray_lands_on_piercing_point():
    rng = np.random.default_rng(1)
    orbit = perturb_orbit(circular_orbit(30, DET, lateral_offset=60), FlexModel.preset("carm"), seed=4)
    src = orbit.source_positions()
    _, _, n = orbit.detector_axes()
    pp = orbit.piercing_points()
    for i in range(len(orbit)):
        pt = src[i] - rng.uniform(100, 1400) * n[i]  # along the perpendicular from the source to the panel
        np.testing.assert_allclose(orbit[i].project([pt])[0, 0], pp[i], atol=1e-9)
        # and the piercing point is the foot of that perpendicular
        foot = orbit[i].pixel_to_world(pp[i, 0], pp[i, 1])[0]
        np.testing.assert_allclose(np.linalg.norm(src[i] - foot), orbit.param("sdd")[i], rtol=1e-12)


def test_magnification_at_isocentre_is_sdd_over_sid():
    for sid, sdd in ((1000, 1536), (600, 1200), (785, 1200)):
        o = circular_orbit(3, DET, sid=sid, sdd=sdd, start_deg=33)
        a = o.project([[0, 0, 0], [0, 10, 0]])
        np.testing.assert_allclose(np.linalg.norm(a[:, 1] - a[:, 0], axis=1) * 0.8, 10 * sdd / sid, rtol=1e-12)


def test_matrix_reproduces_pixel_to_world_rays():
    """project() and pixel_to_world() are inverse along each ray (one model, two directions)."""
    orbit = perturb_orbit(circular_orbit(8, DET), FlexModel.preset("carm"), seed=1)
    uv = np.array([[0.0, 0.0], [511, 0], [100.25, 300.75], [511, 511]])
    for i in range(len(orbit)):
        w = orbit[i].pixel_to_world(uv[:, 0], uv[:, 1])[0]
        s = orbit.source_positions()[i]
        pts = s + 0.37 * (w - s)
        np.testing.assert_allclose(orbit[i].project(pts)[0], uv, atol=1e-8)


# ---- orbits and flexmaps ---------------------------------------------------------------------

def test_circular_orbit_spacing_and_half_fan():
    o = circular_orbit(360, DET, lateral_offset=115)
    g = np.degrees(o.param("gantry"))
    np.testing.assert_allclose(np.diff(g), 1.0)
    assert g[0] == 0 and abs(g[-1] - 359) < 1e-9
    np.testing.assert_allclose(o.param("proj_offset_x"), 115)
    np.testing.assert_allclose(o.detector_centers()[0], [115, 0, -536], atol=1e-9)
    short = circular_orbit(200, DET, arc_deg=200, start_deg=-100)
    gs = np.degrees(short.param("gantry"))
    np.testing.assert_allclose([gs[0], gs[-1]], [-100, 100])
    cw = circular_orbit(4, DET, direction=-1)
    np.testing.assert_allclose(np.degrees(cw.param("gantry")), [0, -90, -180, -270])


def test_flexmap_channels_are_what_perturb_applies():
    nominal = circular_orbit(72, DET, lateral_offset=40)
    flex = FlexModel.preset("linac")
    true = perturb_orbit(nominal, flex, seed=9)
    vals = flex.evaluate(nominal.param("gantry"), seed=9)
    rot = nominal.rotations()
    d_src = np.einsum("nij,nj->ni", rot, true.source_positions() - nominal.source_positions())
    d_det = np.einsum("nij,nj->ni", rot, true.detector_centers() - nominal.detector_centers())
    np.testing.assert_allclose(d_src, np.stack([vals["source_u"], vals["source_v"], vals["source_w"]], -1), atol=1e-9)
    np.testing.assert_allclose(d_det, np.stack([vals["detector_u"], vals["detector_v"], vals["detector_w"]], -1),
                               atol=1e-9)
    # detector rotations relative to the ideal panel at the source's azimuth: eta and theta exactly,
    # phi up to the source's lateral move (which turns the ideal panel by source_u / sid)
    rot_true = np.degrees(true.detector_rotations())
    np.testing.assert_allclose(rot_true[:, 0], vals["eta"], atol=1e-9)
    np.testing.assert_allclose(rot_true[:, 1], vals["theta"], atol=1e-9)
    np.testing.assert_allclose(rot_true[:, 2], vals["phi"] - np.degrees(np.arctan2(vals["source_u"],
                               1000 + vals["source_w"])), atol=1e-6)


def test_flexmap_presets_magnitudes_and_seed():
    g = np.radians(np.arange(360.0))
    linac = FlexModel.preset("linac").evaluate(g, seed=0)
    for k in ("source_u", "source_v", "detector_u", "detector_v", "detector_w"):
        assert 0.5 < np.abs(linac[k]).max() < 2.5, k  # "up to ~2 mm"
    assert 0.2 < np.abs(linac["eta"]).max() < 0.45
    assert 0.3 < max(np.abs(linac["theta"]).max(), np.abs(linac["phi"]).max()) < 0.7
    carm = FlexModel.preset("carm").evaluate(g, seed=0)
    assert 6 < np.abs(carm["detector_u"]).max() < 10 and 6 < np.abs(carm["source_u"]).max() < 9
    assert 2 < np.abs(carm["phi"]).max() < 3.5
    # smooth: view-to-view change is dominated by the jitter, not by the harmonics
    a = FlexModel.preset("linac").evaluate(g, seed=1)
    b = FlexModel.preset("linac").evaluate(g, seed=1)
    c = FlexModel.preset("linac").evaluate(g, seed=2)
    assert all(np.array_equal(a[k], b[k]) for k in a)
    assert not np.array_equal(a["detector_u"], c["detector_u"])
    with pytest.raises(GeometryError):
        FlexModel.preset("nope")
    scaled = FlexModel.preset("linac").set("jitter" if False else "eta", cos=[1.0], sin=[], offset=0, jitter=0)
    np.testing.assert_allclose(scaled.evaluate(g)["eta"], np.cos(g))


def test_orbit_rejects_invalid():
    with pytest.raises(GeometryError):
        Orbit(np.full((2, 9), np.nan), DET)
    with pytest.raises(GeometryError):
        Orbit(np.zeros((2, 8)), DET)
    with pytest.raises(GeometryError):
        Detector(0, 10, 0.8, 0.8)


def test_vectorised_matrices_match_single_views():
    orbit = perturb_orbit(circular_orbit(10, DET), FlexModel.preset("carm"), seed=3)
    m = matrices_mm(orbit.params)
    for i in range(len(orbit)):
        np.testing.assert_array_equal(m[i], orbit[i].matrices_mm()[0])
    np.testing.assert_allclose(params_from_matrices_mm(m), orbit.params, atol=1e-9)

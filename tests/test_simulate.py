"""Simulator: analytic line integrals against closed forms and against RTK's analytic projector."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cbctcal.geometry import Detector, circular_orbit
from cbctcal.flex import FlexModel, perturb_orbit
from cbctcal.phantom import load_phantom, phantom_from_dict
from cbctcal.simulate import SimulationError, SimulationSettings, line_integrals, render_chunks

from .conftest import rtk_bb_projections

NOISE_FREE = SimulationSettings(noise=False, kind="line_integral")


def _custom(bbs=(), wires=(), tubes=()):
    return phantom_from_dict({
        "schema": "cbctcal-phantom", "schema_version": 1, "name": "t", "kind": "bb-list",
        "bbs": [{"position": list(p), "diameter": d} for p, d in bbs] or [{"position": [0, 900, 0], "diameter": 0.01}],
        "wires": list(wires), "tubes": list(tubes)})


@pytest.fixture(scope="module")
def cho24_bbs_only():
    ph = load_phantom("cho24")
    return dataclasses.replace(ph, tubes=[], wires=[])


def test_chord_through_sphere_centre_is_diameter_times_mu():
    det = Detector(101, 101, 0.5, 0.5)  # odd: pixel 50 is on the central ray
    ph = _custom(bbs=[((0, 0, 0), 10.0)])
    li = line_integrals(circular_orbit(3, det, start_deg=21), ph, dataclasses.replace(NOISE_FREE, ss_sphere=1))
    np.testing.assert_allclose(li[:, 50, 50], 10.0 * 0.47, rtol=1e-9)


def test_chord_through_tube_axis_is_two_walls():
    det = Detector(101, 101, 0.5, 0.5)
    ph = _custom(tubes=[{"outer_diameter": 120.0, "wall": 5.0, "length": 150.0}])
    li = line_integrals(circular_orbit(2, det, start_deg=7), ph)
    np.testing.assert_allclose(li[:, 50, 50], 2 * 5.0 * 0.0214, rtol=1e-9)


def test_bb_shadow_integral_is_volume_times_mu_times_magnification(cho24_bbs_only):
    det = Detector(512, 512, 0.8, 0.8)
    orbit = perturb_orbit(circular_orbit(6, det, start_deg=10), FlexModel.preset("linac"), seed=1)
    ph = cho24_bbs_only
    li = line_integrals(orbit, ph, NOISE_FREE)
    uv = orbit.project(ph.world_bbs())
    src = orbit.source_positions()
    _, _, n = orbit.detector_axes()
    checked = 0
    for k in range(len(orbit)):
        for b in range(ph.n_bbs):
            d = np.linalg.norm(uv[k] - uv[k, b], axis=1)
            d[b] = np.inf
            if d.min() < 12:
                continue  # overlapping shadows
            iu, iv = np.round(uv[k, b]).astype(int)
            total = li[k, iv - 7:iv + 8, iu - 7:iu + 8].sum() * det.pitch_u * det.pitch_v
            dist = np.dot(src[k] - ph.world_bbs()[b], n[k])
            expect = 4 / 3 * np.pi * (ph.bb_diameters[b] / 2) ** 3 * ph.bb_mu * (orbit.param("sdd")[k] / dist) ** 2
            assert abs(total / expect - 1) < 0.005
            checked += 1
    assert checked >= 6


def test_isolated_bb_centroid_matches_projected_centre(cho24_bbs_only):
    det = Detector(512, 512, 0.8, 0.8)
    orbit = perturb_orbit(circular_orbit(24, det), FlexModel.preset("carm"), seed=2)
    ph = cho24_bbs_only
    li = line_integrals(orbit, ph, NOISE_FREE)
    uv = orbit.project(ph.world_bbs())
    errs = []
    for k in range(len(orbit)):
        for b in range(ph.n_bbs):
            d = np.linalg.norm(uv[k] - uv[k, b], axis=1)
            d[b] = np.inf
            if d.min() < 10:
                continue
            iu, iv = np.round(uv[k, b]).astype(int)
            patch = li[k, iv - 6:iv + 7, iu - 6:iu + 7]
            vv, uu = np.mgrid[iv - 6:iv + 7, iu - 6:iu + 7]
            errs.append([(uu * patch).sum() / patch.sum() - uv[k, b, 0], (vv * patch).sum() / patch.sum() - uv[k, b, 1]])
    errs = np.array(errs)
    assert len(errs) >= 40
    assert np.abs(errs).max() < 0.01


def test_wire_shadow_carries_its_cross_section():
    """Sum across the 0.2 mm wire's shadow = mu * pi r^2 * magnification (rendered faithfully)."""
    det = Detector(128, 64, 0.8, 0.8)
    wire = {"center": [3.3, 0, 0], "axis": [0, 1, 0], "diameter": 0.2, "length": 300, "material": "steel"}
    ph = _custom(wires=[wire])
    orbit = circular_orbit(4, det, start_deg=0.0)
    li = line_integrals(orbit, ph)
    src = orbit.source_positions()
    for k in range(len(orbit)):
        wc = np.array(wire["center"])
        mag = 1536 / np.dot(src[k] - wc, src[k] / np.linalg.norm(src[k]))
        profile = li[k, 32].sum() * det.pitch_u
        assert abs(profile / (0.47 * np.pi * 0.1 ** 2 * mag) - 1) < 0.01
        assert li[k].max() < 0.47 * 0.2  # never more than the diameter's chord, averaged over a pixel


def test_sphere_line_integrals_equal_rtk_ray_ellipsoid(rtk, itk_mod, cho24_bbs_only):
    """Independent check of axes, pixel origin and angle signs: RTK's analytic ellipsoid projector."""
    det = Detector(96, 80, 0.8, 0.9, origin_u=-40.0, origin_v=-33.0)
    orbit = perturb_orbit(circular_orbit(5, det, start_deg=17, lateral_offset=3), FlexModel.preset("carm"), seed=5)
    ph = cho24_bbs_only
    ours = line_integrals(orbit, ph, dataclasses.replace(NOISE_FREE, ss_sphere=1))
    theirs = rtk_bb_projections(rtk, itk_mod, orbit, ph)
    assert theirs.max() > 0.5  # BBs are in the field
    np.testing.assert_allclose(ours, theirs, atol=2e-6)


def test_noise_is_poisson_at_i0_and_seeded():
    det = Detector(64, 64, 0.8, 0.8)
    orbit = circular_orbit(6, det)
    ph = _custom(bbs=[((0, 0, 0), 2.0)])
    s = SimulationSettings(i0=1e4, seed=3)
    a = np.concatenate([b for _, b in render_chunks(orbit, ph, s, chunk=4)])
    b = np.concatenate([b for _, b in render_chunks(orbit, ph, s, chunk=1)])
    np.testing.assert_array_equal(a, b)  # same seed, any chunking -> same scan
    c = np.concatenate([x for _, x in render_chunks(orbit, ph, dataclasses.replace(s, seed=4))])
    assert not np.array_equal(a, c)
    bare = a[:, :20, :20]
    assert abs(bare.mean() / 1e4 - 1) < 0.005
    assert abs(bare.var() / 1e4 - 1) < 0.05  # Poisson: variance = mean
    assert np.all(a == np.round(a))  # counts


def test_line_integral_kind_and_blur():
    det = Detector(64, 64, 0.8, 0.8)
    orbit = circular_orbit(2, det)
    ph = _custom(bbs=[((0, 0, 0), 3.0)])
    exact = line_integrals(orbit, ph)
    nf = np.concatenate([b for _, b in render_chunks(orbit, ph, SimulationSettings(noise=False, kind="intensity",
                                                                                   i0=1e5))])
    np.testing.assert_allclose(-np.log(nf / 1e5), exact, atol=1e-5)
    blurred = np.concatenate([b for _, b in render_chunks(orbit, ph, dataclasses.replace(NOISE_FREE, blur_sigma_px=1.0))])
    # blur spreads the shadow (lower peak) but conserves the intensity deficit
    assert blurred.max() < exact.max()
    np.testing.assert_allclose((1 - np.exp(-blurred)).sum(), (1 - np.exp(-exact)).sum(), rtol=1e-4)


def test_settings_validation():
    with pytest.raises(SimulationError):
        SimulationSettings(i0=-1)
    with pytest.raises(SimulationError):
        SimulationSettings(kind="photons")

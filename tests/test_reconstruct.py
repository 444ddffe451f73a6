"""FDK: reference backprojector, redundancy weights, accuracy on ideal orbits, RTK agreement,
and the value of the right geometry."""

from __future__ import annotations

import dataclasses
import json

import h5py
import numpy as np
import pytest
import tifffile
from click.testing import CliRunner

from cbctcal.cli import main
from cbctcal.geometry import Detector, circular_orbit
from cbctcal.flex import FlexModel, perturb_orbit
from cbctcal.io import read_volume
from cbctcal.phantom import load_phantom
from cbctcal.grid import Volume
from cbctcal.reconstruct import (
    ReconstructionError, _backproject, check_geometry_matches, fdk_arrays,
    parker_weight, redundancy_weights,
)
from cbctcal.simulate import SimulationSettings, line_integrals, simulate_scan

from .conftest import rtk_fdk, rtk_geometry

DET = Detector(128, 128, 1.6, 1.6)


def backproject_reference(vol: np.ndarray, proj: np.ndarray, mats: np.ndarray, volume) -> np.ndarray:
    """Slow, plain-numpy reference of :func:`cbctcal.reconstruct._backproject` (the test's oracle, on tiny
    volumes).

    Parameters
    ----------
    vol : (nz, ny, nx) ndarray
        The volume to add to (not changed).
    proj : (N, rows, cols) ndarray
        Weighted and filtered projections.
    mats : (N, 3, 4) ndarray
        The views' matrices as :class:`FDK` holds them (third row of unit-norm rotation part,
        ``w < 0`` in front of the source).
    volume : Volume
        The volume's grid (mm).

    Returns
    -------
    (nz, ny, nx) float64 ndarray
        ``vol`` plus the backprojection (bilinear, ``1 / w^2`` weighted).
    """
    out = vol.astype(np.float64).copy()
    nz, ny, nx = vol.shape
    xs, ys, zs = volume.axis(0), volume.axis(1), volume.axis(2)
    for k in range(proj.shape[0]):
        for a in range(nz):
            for b in range(ny):
                for c in range(nx):
                    h = mats[k] @ np.array([xs[c], ys[b], zs[a], 1.0])
                    u, v = h[0] / h[2], h[1] / h[2]
                    if 0 <= u <= proj.shape[2] - 1 and 0 <= v <= proj.shape[1] - 1:
                        i0, j0 = min(int(u), proj.shape[2] - 2), min(int(v), proj.shape[1] - 2)
                        fu, fv = u - i0, v - j0
                        p = proj[k]
                        val = ((1 - fv) * ((1 - fu) * p[j0, i0] + fu * p[j0, i0 + 1])
                               + fv * ((1 - fu) * p[j0 + 1, i0] + fu * p[j0 + 1, i0 + 1]))
                        out[a, b, c] += val / h[2] ** 2
    return out


@pytest.fixture(scope="module")
def ideal():
    """120 noise-free views of cho24 on an ideal orbit (128 x 128 at 1.6 mm) and its FDK."""
    orbit = circular_orbit(120, DET)
    ph = load_phantom("cho24")
    li = line_integrals(orbit, ph).astype(np.float32)
    vol = Volume.centred((96, 96, 96), 1.5)
    return orbit, ph, li, vol, fdk_arrays(li, orbit, vol)


def test_backprojector_equals_slow_reference():
    rng = np.random.default_rng(0)
    det = Detector(20, 16, 2.0, 2.5)
    orbit = perturb_orbit(circular_orbit(3, det, start_deg=40), FlexModel.preset("carm"), seed=1)
    vol = Volume((5, 4, 6), (7.0, 9.0, 8.0), (-20.0, -14.0, -17.0))
    proj = rng.normal(size=(3, 16, 20)).astype(np.float32)
    m = orbit.matrices()
    m = m / np.linalg.norm(m[:, 2, :3], axis=1)[:, None, None]
    m *= np.where(m[:, 2, 3] < 0, 1.0, -1.0)[:, None, None]
    start = rng.normal(size=vol.shape).astype(np.float32)
    fast = start.copy()
    _backproject(fast, proj, m, np.array(vol.origin), np.array(vol.spacing))
    slow = backproject_reference(start, proj, m, vol)
    assert np.abs(slow - start).max() > 1e-6  # something was backprojected
    np.testing.assert_allclose(fast, slow, rtol=1e-4, atol=1e-9)


def _line_weights(orbit_fn, arc_deg, n_rays, rng, u_range):
    """For random rays, the sum of redundancy weights over every measurement of the same line."""
    n = 720
    orbit = orbit_fn(n)
    det = orbit.detector
    u_mm = det.origin_u + det.pitch_u * np.arange(det.n_u)
    W = redundancy_weights(orbit, u_mm, arc_deg >= 360)
    beta = np.unwrap(orbit.source_gantry_angles())
    sums = []
    for _ in range(n_rays):
        k = int(rng.integers(0, n))
        iu = int(rng.integers(*u_range))
        src = orbit.source_positions()[k]
        pt = orbit[k].pixel_to_world(np.array(float(iu)), np.array((det.n_v - 1) / 2))[0]
        # the other end of the line on the source circle (central plane): the conjugate source
        d = pt - src
        d[1] = 0
        t = -2 * np.dot(src, d) / np.dot(d, d)
        conj = src + t * d
        bc = np.arctan2(conj[0], conj[2])
        total = W[k, iu]
        # the view nearest that angle (modulo 2 pi), if the orbit reaches it, measures the line again
        dist = np.abs(((beta - bc + np.pi) % (2 * np.pi)) - np.pi)
        j = int(np.argmin(dist))
        step = abs(beta[1] - beta[0])
        if dist[j] <= 0.5 * step + 1e-12:
            u = orbit[j].project([src])[0, 0, 0]  # the column where the conjugate ray lands
            if 0 <= u <= det.n_u - 1:
                total += np.interp(u, np.arange(det.n_u), W[j])
        sums.append(total)
    return np.array(sums)


def test_parker_weights_sum_to_one_over_conjugate_rays():
    rng = np.random.default_rng(2)
    fan = np.degrees(2 * np.arctan(DET.n_u * DET.pitch_u / 2 / 1536))
    arc = 180 + fan + 10

    def make(n):
        return circular_orbit(n, DET, arc_deg=arc, start_deg=-30)

    s = _line_weights(make, arc, 300, rng, (2, DET.n_u - 2))
    np.testing.assert_allclose(s, 1.0, atol=0.02)  # nearest-view sampling of smooth weights
    # the closed form: conjugate pairs sum to one exactly
    b = rng.uniform(0, np.pi + 0.6, 1000)
    g = rng.uniform(-0.25, 0.25, 1000)
    bc = b + np.pi + 2 * g
    inside = bc <= np.pi + 0.6
    w = parker_weight(b, g, 0.3) + np.where(inside, parker_weight(bc, -g, 0.3), 0)
    bc2 = b - np.pi + 2 * g  # or the conjugate lies before
    w += np.where(bc2 >= 0, parker_weight(bc2, -g, 0.3), 0)
    np.testing.assert_allclose(w, 1.0, atol=1e-12)


def test_half_fan_weights_sum_to_one_over_conjugate_rays():
    """Offset panel, full circle: every line is weighted once in total, measured once or twice."""
    rng = np.random.default_rng(3)
    u_mm = DET.origin_u + DET.pitch_u * np.arange(DET.n_u)
    sums = []
    for _ in range(300):
        b = rng.uniform(-180, 180)
        iu = int(rng.integers(0, DET.n_u))
        o = circular_orbit(360, DET, lateral_offset=60.0, start_deg=b)
        src = o.source_positions()[0]
        pt = o[0].pixel_to_world(np.array(float(iu)), np.array((DET.n_v - 1) / 2))[0]
        d = pt - src
        conj = src - 2 * np.dot(src, d) / np.dot(d, d) * d  # the line's other end on the source circle
        oc = circular_orbit(360, DET, lateral_offset=60.0, start_deg=np.degrees(np.arctan2(conj[0], conj[2])))
        total = redundancy_weights(o, u_mm, True)[0, iu]
        u = oc[0].project([src])[0, 0, 0]
        if 0 <= u <= DET.n_u - 1:
            total += np.interp(u, np.arange(DET.n_u), redundancy_weights(oc, u_mm, True)[0])
        sums.append(total)
    np.testing.assert_allclose(sums, 1.0, atol=1e-3)  # linear interpolation between columns only
    w = redundancy_weights(circular_orbit(720, DET), u_mm, True)
    np.testing.assert_allclose(w, 0.5)  # centred panel: every line twice, 1/2 each


def test_flex_of_a_centred_panel_is_not_half_fan():
    """A few mm of flex (or a calibrated piercing point off centre) keeps the full-fan weight 1/2;
    a real lateral offset switches to the half-fan weight."""
    u_mm = DET.origin_u + DET.pitch_u * np.arange(DET.n_u)
    flexed = perturb_orbit(circular_orbit(360, DET), FlexModel.preset("linac"), seed=1)
    shift = np.abs(flexed.piercing_points()[:, 0] - (DET.n_u - 1) / 2).max() * DET.pitch_u
    assert shift > 5.0  # the flex really moves the piercing point by several mm
    np.testing.assert_allclose(redundancy_weights(flexed, u_mm, True), 0.5)
    offset = redundancy_weights(circular_orbit(360, DET, lateral_offset=40.0), u_mm, True)
    assert offset.min() < 0.01 and offset.max() > 0.99


def test_short_arc_without_enough_data_is_refused():
    with pytest.raises(ReconstructionError, match="shorter than 180"):
        o = circular_orbit(100, DET, arc_deg=150)
        redundancy_weights(o, DET.origin_u + DET.pitch_u * np.arange(DET.n_u), False)


def _ring_mask(vol, r0, r1):
    xs, zs = vol.axis(0), vol.axis(2)
    X, Z = np.meshgrid(xs, zs)
    return (np.hypot(X, Z) > r0) & (np.hypot(X, Z) < r1)


@pytest.mark.slow
def test_ideal_orbit_acrylic_within_1_percent_and_bbs_within_0_1_voxel(ideal):
    orbit, ph, li, vol, rec = ideal
    j = int(np.argmin(np.abs(vol.axis(1))))  # central axial slice (y = 0)
    acrylic = rec[:, j, :][_ring_mask(vol, 56.0, 59.0)].mean()
    assert abs(acrylic / 0.0214 - 1) < 0.01
    # BB centres: reconstruct a 0.5 mm grid around each BB (off-grid by a fraction of a voxel)
    errs = []
    for c in ph.world_bbs()[[0, 3, 7, 12, 17, 22, 24]]:
        sub = Volume.centred((15, 15, 15), 0.5, center=c + np.array([0.13, -0.21, 0.07]))
        r = fdk_arrays(li, orbit, sub).astype(float)
        wts = np.clip(r - 0.3 * r.max(), 0, None)
        kk, jj, ii = np.mgrid[0:15, 0:15, 0:15]
        cen = np.array([(ii * wts).sum(), (jj * wts).sum(), (kk * wts).sum()]) / wts.sum()
        errs.append(cen - sub.world_to_index([c])[0])
    assert np.abs(errs).max() < 0.1, np.abs(errs).max()


def test_fdk_agrees_with_rtk(rtk, itk_mod, ideal):
    orbit, ph, li, vol, ours = ideal
    ref = rtk_fdk(rtk, itk_mod, li, DET, vol, rtk_geometry(rtk, orbit))
    c = slice(10, 86)  # central 80 %
    rel = np.linalg.norm(ours[c, c, c] - ref[c, c, c]) / np.linalg.norm(ref[c, c, c])
    assert rel <= 0.02


def test_short_scan_and_half_fan_keep_the_attenuation():
    ph = load_phantom("cho24")
    ph = dataclasses.replace(ph, wires=[])
    vol = Volume.centred((80, 3, 80), 1.6)
    fan = np.degrees(2 * np.arctan(DET.n_u * DET.pitch_u / 2 / 1536))
    cases = {
        "short": circular_orbit(110, DET, arc_deg=180 + fan + 10, start_deg=20),
        "half-fan": circular_orbit(180, Detector(96, 128, 1.6, 1.6), lateral_offset=40.0),
    }
    for name, orbit in cases.items():
        rec = fdk_arrays(line_integrals(orbit, ph).astype(np.float32), orbit, vol)
        acrylic = rec[:, 1, :][_ring_mask(vol, 56.5, 58.5)].mean()
        assert abs(acrylic / 0.0214 - 1) < 0.03, name


def test_true_geometry_is_sharper_than_nominal_on_a_misaligned_scan():
    det = Detector(256, 96, 0.8, 0.8)
    nominal = circular_orbit(90, det)
    true = perturb_orbit(nominal, FlexModel.preset("carm"), seed=3)
    ph = load_phantom("cho24")
    ph = dataclasses.replace(ph, tubes=[])
    li = line_integrals(true, ph).astype(np.float32)
    w = np.array(ph.wires[0].center)
    vol = Volume.centred((40, 5, 40), 0.2, center=(w[0], 0.0, w[2]))
    peaks, widths = {}, {}
    for name, orbit in (("true", true), ("nominal", nominal)):
        rec = fdk_arrays(li, orbit, vol)
        sl = rec[:, 2, :]
        peaks[name] = sl.max()
        widths[name] = (sl > sl.max() / 2).sum()  # area above half maximum, voxels
    assert peaks["true"] > 1.5 * peaks["nominal"]
    assert widths["true"] < widths["nominal"]


def test_geometry_mismatch_is_refused():
    o = circular_orbit(10, DET)
    with pytest.raises(ReconstructionError, match="10 views"):
        check_geometry_matches(o, 12, DET, "the geometry")
    with pytest.raises(ReconstructionError, match="panel"):
        check_geometry_matches(o, 10, Detector(64, 128, 1.6, 1.6), "the geometry")


def test_cli_reconstruct_intensity_scan_and_outputs(tmp_path):
    scan = tmp_path / "s.h5"
    det = Detector(96, 96, 1.6, 1.6)
    simulate_scan(scan, load_phantom("cho24"), circular_orbit(60, det), FlexModel.preset("linac"),
                  SimulationSettings(i0=1e5, noise=False), command="t")
    out, tif = tmp_path / "v.h5", tmp_path / "v.tif"
    r = CliRunner().invoke(main, ["reconstruct", str(scan), "--geometry", "true", "--size", "40", "30", "40",
                                  "--voxel", "2", "--window", "hann", "--tiff", str(tif), "-o", str(out), "--json"])
    assert r.exit_code == 0, r.output
    summary = json.loads(r.output)
    assert summary["volume_xyz"] == [40, 30, 40] and summary["geometry"] == "true"
    vf = read_volume(out)
    assert vf.data.shape == (40, 30, 40) and np.allclose(vf.spacing, 2.0)
    assert vf.phantom.name == "cho24" and vf.truth is not None
    with h5py.File(out) as f:
        assert f["volume"].attrs["units"] == "1/mm"
    stack = tifffile.imread(tif)
    assert stack.shape == (30, 40, 40)
    np.testing.assert_array_equal(stack[7], vf.data[:, 7, :])
    # the same scan as intensities and as line integrals gives the same volume (log-normalisation)
    li_scan = tmp_path / "li.h5"
    simulate_scan(li_scan, load_phantom("cho24"), circular_orbit(60, det), FlexModel.preset("linac"),
                  SimulationSettings(noise=False, kind="line_integral"), command="t")
    out2 = tmp_path / "v2.h5"
    assert CliRunner().invoke(main, ["reconstruct", str(li_scan), "--geometry", "true", "--size", "40", "30", "40",
                                     "--voxel", "2", "--window", "hann", "-o", str(out2), "-q"]).exit_code == 0
    np.testing.assert_allclose(read_volume(out2).data, vf.data, atol=2e-5)
    # refusals: existing output, unknown geometry, no truth
    for args in (["-o", str(out)], ["--geometry", "sideways", "-o", str(tmp_path / "x.h5")]):
        r = CliRunner().invoke(main, ["reconstruct", str(scan), *args])
        assert r.exit_code == 2 and "error" in r.output
    with h5py.File(scan, "a") as f:
        del f["truth"]
    r = CliRunner().invoke(main, ["reconstruct", str(scan), "--geometry", "true", "-o", str(tmp_path / "y.h5")])
    assert r.exit_code == 2 and "no /truth" in r.output
    assert not (tmp_path / "x.h5").exists() and not (tmp_path / "y.h5").exists()


@pytest.mark.slow
def test_windows_trade_noise_for_resolution(ideal):
    orbit, ph, li, vol, rec = ideal
    rng = np.random.default_rng(0)
    noisy = li + rng.normal(0, 0.01, li.shape).astype(np.float32)
    small = Volume.centred((40, 3, 40), 1.5)
    sd = {w: fdk_arrays(noisy, orbit, small, window=w)[:, 1, :][_ring_mask(small, 0, 20)].std()
          for w in ("ram-lak", "shepp-logan", "cosine", "hann")}
    assert sd["ram-lak"] > sd["shepp-logan"] > sd["cosine"] > sd["hann"]


def test_regions_in_one_pass_equal_one_reconstruction_each(tmp_path):
    """reconstruct_regions (the experiment's single pass: two geometries, two regions each) gives each
    region what reconstruct_scan gives it alone."""
    from cbctcal.io import read_scan_info
    from cbctcal.reconstruct import reconstruct_regions, reconstruct_scan

    scan = tmp_path / "scan.h5"
    simulate_scan(scan, load_phantom("cho24"), circular_orbit(24, Detector(48, 40, 3.2, 3.2)), FlexModel.preset("linac"),
                  SimulationSettings(i0=1e4, seed=2))
    info = read_scan_info(scan)
    rois = [Volume.centred((8, 8, 8), 2.0), Volume.centred((6, 10, 6), 1.5, (20.0, 0.0, -10.0))]
    cases = {"nominal": (info.nominal, rois), "true": (info.truth.orbit, rois)}
    done = []
    together = reconstruct_regions(scan, cases, chunk=5, progress=done.append)
    assert sum(done) == 24 and set(together) == set(cases)  # one pass over the 24 views
    for name, (orbit, regions) in cases.items():
        for roi, vol in zip(regions, together[name]):
            alone, _ = reconstruct_scan(scan, orbit, roi, chunk=5)
            assert vol.shape == roi.shape and np.abs(alone).max() > 0
            np.testing.assert_array_equal(vol, alone)
    assert np.abs(together["true"][0] - together["nominal"][0]).max() > 0  # the geometry matters

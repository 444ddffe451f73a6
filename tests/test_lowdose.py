"""Detection at low dose (issue 22, item 2): candidates from a filter matched to the BB's shadow with
the noise measured locally (Poisson's shape on the background), a significance threshold that holds
the false candidates a view near ``DetectSettings.false_candidates``, and an error that names the
measured noise against the BB's expected contrast when nothing is found."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cbctcal.camera.rule import view_rule
from cbctcal.detect import (DetectError, DetectSettings, PhantomModel, detect_scan, find_candidates, to_line_integral,
                            usable_from_truth)
from cbctcal.detect.candidates import false_peak_threshold
from cbctcal.detect.matrices import shadow_radii
from cbctcal.geometry import Detector, circular_orbit
from cbctcal.flex import FlexModel
from cbctcal.io import iter_projections, read_scan_info
from cbctcal.measured import BB_FOUND
from cbctcal.phantom import load_phantom, phantom_from_dict
from cbctcal.simulate import SimulationSettings, simulate_scan

from .rtk_render import pose_about_axis

SMALL = Detector(256, 256, 1.6, 1.6)
#: 384^2 over the default panel's field of view (512^2 at 0.8 mm)
MID = Detector(384, 384, 0.8 * 512 / 384, 0.8 * 512 / 384)
#: the issue's case: the phantom 30 mm off the isocentre and turned 90 deg about its axis
POSE = pose_about_axis((30.0, 0.0, 0.0), 0.0, 0.0, 90.0)


def wrong_labels(uv, status, truth) -> int:
    """Found BBs whose centre is > 1 px from their own truth or nearer another BB's truth."""
    d = np.linalg.norm(uv[:, :, None] - truth[:, None], axis=-1)
    own = np.einsum("njj->nj", d)
    other = np.where(np.eye(truth.shape[1], dtype=bool)[None], np.inf, d).min(2)
    return int(np.sum((status == BB_FOUND) & ((own > 1.0) | (other < own))))


def _frame(path, k):
    info = read_scan_info(path)
    for _, block in iter_projections(info.path, 1, k, k + 1):
        return info, to_line_integral(block[0], info.kind, info.i0)


def test_low_dose_scan_is_detected(tmp_path):
    """I0 3e3 photons a pixel, the phantom off-centre and turned, detect told only the layout:
    >= 90 % of the views the truth says can be used are found usable, no wrong label."""
    placed = load_phantom("cho24").with_pose(POSE)
    p = tmp_path / "low.h5"
    simulate_scan(p, placed, circular_orbit(24, MID), FlexModel.preset("linac"), SimulationSettings(i0=3e3, seed=3))
    det, info = detect_scan(p, phantom=load_phantom("cho24"))
    drawing = load_phantom("cho24")
    can, _ = usable_from_truth(info.truth.orbit, placed.world_bbs(), placed.bb_diameters,
                               view_rule(drawing.bb_labels, drawing.bb_positions), drawing.bb_labels)
    assert can.sum() >= 20
    assert (det.view_ok & can).sum() >= 0.9 * can.sum(), (det.view_ok.sum(), can.sum())
    assert wrong_labels(det.uv, det.status, info.truth.bb_uv) == 0


def test_first_look_at_low_dose(tmp_path):
    """The pose-free first look on a 300-photon frame of the tube phantom: the BBs are there, the
    tube wall's ridge and the noise give few candidates (the old fixed threshold gave ~30 a view)."""
    p = tmp_path / "f.h5"
    simulate_scan(p, load_phantom("cho24"), circular_orbit(4, SMALL), FlexModel.preset("linac"),
                  SimulationSettings(i0=300 * 4, seed=4))  # 1200 photons per 1.6 mm pixel: 300 per 0.8 mm
    s = DetectSettings()
    model = PhantomModel.from_phantom(load_phantom("cho24"), s)
    hits, false = [], []
    for k in range(4):
        info, L = _frame(p, k)
        c = find_candidates(L, model, shadow_radii(info.nominal[k], model.world, model.diameters), s, None,
                            i0=info.i0)
        truth = info.truth.bb_uv[k]
        d = np.linalg.norm(c.uv[:, None] - truth[None], axis=-1)
        hits.append(np.mean(d.min(0) < 2.0))
        false.append(int(np.sum(d.min(1) > 2.5)))
        # the measured noise is Poisson's (the frame: mostly air), the expected BB well above the threshold
        assert c.noise == pytest.approx(1 / math.sqrt(info.i0), rel=0.35)
        assert c.snr > 3 * c.z_threshold
    assert np.mean(hits) >= 0.85, hits
    assert np.mean(false) <= 8, false


def test_false_candidates_in_noise_follow_the_setting():
    """Noise only (a flat 512^2 frame, Poisson at 3e3 photons): the candidates a view are about
    ``false_candidates`` (the Gaussian field's expected peak count), more when it is raised."""
    rng = np.random.default_rng(7)
    model = PhantomModel.from_phantom(load_phantom("cho24"))
    radii = np.full(len(model.world), 1.9)
    counts = {}
    for fc in (2.0, 20.0):
        s = DetectSettings(false_candidates=fc, threshold_fraction=0.01)  # the significance alone decides
        n = []
        for _ in range(6):
            L = -np.log(np.maximum(rng.poisson(3e3 * np.exp(-0.5), (512, 512)), 0.5) / 3e3)
            n.append(len(find_candidates(L, model, radii, s, 0.0).uv))
        counts[fc] = float(np.mean(n))
    assert counts[2.0] <= 6, counts
    assert counts[20.0] > 2 * counts[2.0] + 2, counts
    assert false_peak_threshold(512 * 512, 0.37, 2.0) == pytest.approx(4.35, abs=0.05)
    assert false_peak_threshold(512 * 512, 0.37, 20.0) < false_peak_threshold(512 * 512, 0.37, 2.0)
    with pytest.raises(DetectError):
        DetectSettings(false_candidates=0)


def test_nothing_found_names_the_noise(tmp_path):
    """No BB found: the error names the expected peak, the measured noise and the cause."""
    # far too few photons (5 a pixel): too noisy
    noisy = tmp_path / "noisy.h5"
    simulate_scan(noisy, load_phantom("cho24"), circular_orbit(4, SMALL), FlexModel.preset("linac"),
                  SimulationSettings(i0=5, seed=8))
    with pytest.raises(DetectError) as e:
        detect_scan(noisy)
    msg = str(e.value)
    assert "no BBs" in msg and "expected peak line integral 0.94 (mu d)" in msg, msg
    assert "measured noise of" in msg and "Poisson at this I0 expects" in msg and "too noisy (dose too low?)" in msg
    # a scan of the empty tube (the only BB far off the panel): plenty of photons, no contrast
    d = __import__("json").loads(load_phantom("cho24").to_json())
    d.update(kind="bb-list", bbs=[{"position": [0.0, 500.0, 0.0], "diameter": 2.0}], markers=[])
    d.pop("rings")
    empty = tmp_path / "empty.h5"
    simulate_scan(empty, phantom_from_dict(d), circular_orbit(4, SMALL), FlexModel.preset("linac"),
                  SimulationSettings(i0=1e5, seed=8))
    with pytest.raises(DetectError) as e:
        detect_scan(empty, phantom=load_phantom("cho24"))
    msg = str(e.value)
    assert "no BBs" in msg and "measured noise of" in msg and "no contrast" in msg and "phantom 'cho24'" in msg, msg

"""Phantom files: the documented schema, BB order, pose, and clear errors."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from cbctcal.phantom import MARKER_RING, PHANTOM_DIR, PhantomError, Pose, load_phantom, phantom_from_dict


def test_cho24_layout_and_order():
    ph = load_phantom("cho24")
    assert ph.n_bbs == 25
    lab = ph.bb_labels
    np.testing.assert_array_equal(lab[:12], np.c_[np.zeros(12), np.arange(12)])
    np.testing.assert_array_equal(lab[12:24], np.c_[np.ones(12), np.arange(12)])
    assert tuple(lab[24]) == (MARKER_RING, 0) and ph.is_marker.sum() == 1
    p = ph.bb_positions
    np.testing.assert_allclose(p[:12, 1], -50) and np.testing.assert_allclose(p[12:24, 1], 50)
    np.testing.assert_allclose(np.hypot(p[:24, 0], p[:24, 2]), 50)  # 100 mm ring diameter
    az = np.degrees(np.arctan2(p[:24, 0], p[:24, 2])) % 360
    np.testing.assert_allclose(az[:12], np.arange(12) * 30, atol=1e-9)  # BB j at 30 j deg, +z toward +x
    np.testing.assert_allclose(az[12:], az[:12], atol=1e-9)  # same azimuth on both rings
    np.testing.assert_allclose(ph.bb_diameters[:24], 2.0) and np.isclose(ph.bb_diameters[24], 3.0)
    assert ph.bb_mu == pytest.approx(0.47)
    (outer, inner), = ph.tubes
    assert outer.radius == 60 and inner.radius == 55 and outer.length == 150
    wire, = ph.wires
    assert wire.radius == pytest.approx(0.1) and np.hypot(wire.center[0], wire.center[2]) == pytest.approx(20)


def test_every_bundled_phantom_loads():
    names = sorted(p.stem for p in PHANTOM_DIR.glob("*.json"))
    assert {"cho24", "cho24-nomarker", "example-bblist"} <= set(names)
    for n in names:
        assert load_phantom(n).n_bbs > 0
    assert load_phantom("cho24-nomarker").is_marker.sum() == 0
    bl = load_phantom("example-bblist")
    assert bl.n_bbs == 9 and tuple(bl.bb_labels[3]) == (0, 3)


def test_pose_offset_and_tilt():
    ph = load_phantom("cho24").with_pose(Pose((10, -2, 3), (2, 0, 0)))
    w = ph.world_bbs()
    # rigid: distances preserved, centroid of the ring BBs moved by the offset
    d0 = np.linalg.norm(ph.bb_positions[:, None] - ph.bb_positions[None], axis=-1)
    np.testing.assert_allclose(np.linalg.norm(w[:, None] - w[None], axis=-1), d0, atol=1e-9)
    np.testing.assert_allclose(w[:24].mean(0), [10, -2, 3], atol=1e-9)
    axis = w[12:24].mean(0) - w[:12].mean(0)
    assert np.degrees(np.arccos(axis[1] / np.linalg.norm(axis))) == pytest.approx(2.0)
    # the tube and wire move with it
    assert ph.world_cylinders()[0].center == pytest.approx((10, -2, 3))


@pytest.mark.parametrize("mutate, msg", [
    (lambda d: d.update(schema="other"), "not a cbctcal phantom"),
    (lambda d: d.update(schema_version=9), "not supported"),
    (lambda d: d.update(kind="blob"), "unknown phantom kind"),
    (lambda d: d["rings"].pop("ring_diameter"), "ring_diameter"),
    (lambda d: d["rings"].update(bb_diameter=-1), "positive"),
    (lambda d: d["rings"].update(ring_diameter=1.0), "overlap"),
    (lambda d: d["tubes"][0].update(wall=70), "thinner"),
    (lambda d: d["wires"][0].update(material="unobtainium"), "unknown material"),
    (lambda d: d.update(units="inch"), "mm"),
])
def test_invalid_phantoms_are_refused_clearly(mutate, msg):
    d = json.loads((PHANTOM_DIR / "cho24.json").read_text())
    d = copy.deepcopy(d)
    mutate(d)
    with pytest.raises(PhantomError, match=msg):
        phantom_from_dict(d)


def test_unknown_phantom_name_lists_known():
    with pytest.raises(PhantomError, match="cho24"):
        load_phantom("nonexistent")


@pytest.mark.parametrize("n", [30, 700])  # the dense check (<= 512 BBs) and the k-d tree above it
def test_overlapping_bbs_are_found_by_either_check(n):
    """BBs on a grid 2.5 mm apart (2 mm BBs: no overlap), then one moved onto its neighbour: refused,
    naming the pair, whichever of the two checks the phantom's size picks; touching is not overlap."""
    g = np.arange(n)
    pos = np.stack([(g % 10) * 2.5, (g // 10 % 10) * 2.5, (g // 100) * 2.5], 1).astype(float)
    d = {"schema": "cbctcal-phantom", "schema_version": 1, "name": "grid", "units": "mm", "kind": "bb-list",
         "bb_material": "steel",
         "bbs": [{"position": list(p), "diameter": 2.0, "ring": 0, "index": i} for i, p in enumerate(pos)]}
    assert len(phantom_from_dict(d).bb_positions) == n
    d["bbs"][n - 1]["position"] = list(pos[n - 2] + [1.9, 0, 0])  # 1.9 mm from BB n-2: overlap
    with pytest.raises(PhantomError, match=f"BBs {n - 2} and {n - 1} of the phantom overlap"):
        phantom_from_dict(d)
    d["bbs"][n - 1]["position"] = list(pos[n - 2] + [2.0, 0, 0])  # just touching
    phantom_from_dict(d)

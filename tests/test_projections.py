"""One log-normalisation: detect, reconstruct and the simulator read counts as line integrals alike."""

import numpy as np

from cbctcal.detect import to_line_integral
from cbctcal.geometry import Detector, circular_orbit
from cbctcal.grid import Volume
from cbctcal.projections import MIN_TRANSMISSION, PHOTON_FLOOR, log_normalise
from cbctcal.reconstruct import FDK


def test_no_photon_is_half_a_photon():
    i0 = 1e5
    li = log_normalise([0.0, -3.0, 0.2, 1.0, i0], i0)
    floor = -np.log(PHOTON_FLOOR / i0)
    np.testing.assert_array_equal(li, [floor, floor, floor, -np.log(1.0 / i0), 0.0])
    assert log_normalise(np.ones(3, np.float32), i0, np.float32).dtype == np.float32
    strong = 1e7  # a beam of 1e7 counts: the floor is still half a photon
    assert log_normalise(0.0, strong) == -np.log(PHOTON_FLOOR / strong)


def test_normalised_projections_are_not_floored_at_half_the_beam():
    """Projections normalised to I0 = 1 (a flat-field ratio): a 2 mm steel BB's transmission reads as
    its attenuation, not as half a photon of a one-photon beam; a dead pixel stays finite."""
    t_bb = np.exp(-0.47 * 2.0)  # steel, 2 mm chord
    li = log_normalise([1.0, t_bb, 0.0], 1.0)
    np.testing.assert_allclose(li[:2], [0.0, 0.94], rtol=1e-12)
    assert li[2] == -np.log(MIN_TRANSMISSION)
    np.testing.assert_allclose(log_normalise([t_bb * 1000.0], 1000.0), [0.94], rtol=1e-12)  # weak beam in counts


def test_detect_and_reconstruct_use_the_same_floor():
    i0 = 1e4
    det = Detector(32, 24, 1.0, 1.0)
    orbit = circular_orbit(4, det)
    counts = np.full((4, 24, 32), 0.3 * i0, np.float32)
    counts[:, 10:14, 12:20] = 0.0  # pixels that counted no photon
    np.testing.assert_array_equal(to_line_integral(counts[0], "intensity", i0), log_normalise(counts[0], i0))
    vol = Volume.centred((8, 8, 8), 1.0)
    from_counts = FDK(orbit, vol, kind="intensity", i0=i0).weighted_filtered(0, counts)
    from_li = FDK(orbit, vol, kind="line_integral", i0=None).weighted_filtered(0, log_normalise(counts, i0, np.float32))
    np.testing.assert_array_equal(from_counts, from_li)

"""One log-normalisation: detect, reconstruct and the simulator read counts as line integrals alike."""

import numpy as np

from cbctcal.detect import to_line_integral
from cbctcal.geometry import Detector, circular_orbit
from cbctcal.grid import Volume
from cbctcal.projections import PHOTON_FLOOR, log_normalise
from cbctcal.reconstruct import FDK


def test_no_photon_is_half_a_photon():
    i0 = 1e5
    li = log_normalise([0.0, -3.0, 0.2, 1.0, i0], i0)
    floor = -np.log(PHOTON_FLOOR / i0)
    np.testing.assert_array_equal(li, [floor, floor, floor, -np.log(1.0 / i0), 0.0])
    assert log_normalise(np.ones(3, np.float32), i0, np.float32).dtype == np.float32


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

"""Shared fixtures. itk-rtk is the independent reference; importing it costs ~20 s, so once."""

from __future__ import annotations

import numpy as np
import pytest


@pytest.fixture(scope="session")
def rtk():
    """The itk-rtk module (RTK's Python wrapping); a hard dependency of the test suite."""
    import itk
    from itk import RTK

    return RTK


@pytest.fixture(scope="session")
def itk_mod(rtk):
    import itk

    return itk


def rtk_geometry(rtk, orbit):
    """An RTK ThreeDCircularProjectionGeometry with our orbit's 9 parameters (degrees)."""
    g = rtk.ThreeDCircularProjectionGeometry.New()
    for p in orbit.params:
        d = np.degrees
        g.AddProjection(float(p[0]), float(p[1]), float(d(p[2])), float(p[3]), float(p[4]),
                        float(d(p[5])), float(d(p[6])), float(p[7]), float(p[8]))
    return g

"""Shared fixtures. itk-rtk is the independent reference; importing it costs ~20 s, so once."""

from __future__ import annotations

import numpy as np
import pytest

#: Fixtures whose users are slow: importing itk-rtk costs ~20 s (the tiers: pyproject.toml's markers).
RTK_FIXTURES = {"rtk", "itk_mod"}


def pytest_collection_modifyitems(config, items):
    """Every test that uses itk-rtk (the fixtures above, directly or through another fixture) is
    marked ``slow``, so ``pytest -m "not slow"`` never imports it; plain ``pytest`` runs them all."""
    for item in items:
        if RTK_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.slow)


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


def rtk_fdk(rtk, itk, projections, detector, volume, geometry, *, hann: float = 0.0) -> np.ndarray:
    """RTK's CPU FDK (FDKConeBeamReconstructionFilter) of line integrals (views, rows, cols) with an
    RTK geometry, on our volume grid: the independent reference reconstruction. Detector origin and
    spacing in RTK's sense (the detector coordinate of pixel (0, 0)); no truncation correction."""
    it = itk.Image[itk.F, 3]
    pimg = itk.image_from_array(np.ascontiguousarray(projections, np.float32))
    pimg.SetOrigin([detector.origin_u, detector.origin_v, 0.0])
    pimg.SetSpacing([detector.pitch_u, detector.pitch_v, 1.0])
    src = rtk.ConstantImageSource[it].New()
    src.SetOrigin(list(volume.origin))
    src.SetSpacing(list(volume.spacing))
    src.SetSize([volume.shape[2], volume.shape[1], volume.shape[0]])
    src.SetConstant(0.0)
    f = rtk.FDKConeBeamReconstructionFilter[it].New()
    f.SetInput(0, src.GetOutput())
    f.SetInput(1, pimg)
    f.SetGeometry(geometry)
    f.GetRampFilter().SetTruncationCorrection(0.0)
    f.GetRampFilter().SetHannCutFrequency(hann)
    f.Update()
    return itk.array_from_image(f.GetOutput())


def rtk_zero_projections(rtk, itk, orbit):
    """An RTK projection stack of zeros on the orbit's detector (RTK's origin and spacing), one
    slice per view: what RTK's projectors add their line integrals to."""
    det = orbit.detector
    it = itk.Image[itk.F, 3]
    src = rtk.ConstantImageSource[it].New()
    src.SetOrigin([det.origin_u, det.origin_v, 0.0])
    src.SetSpacing([det.pitch_u, det.pitch_v, 1.0])
    src.SetSize([det.n_u, det.n_v, len(orbit)])
    src.SetConstant(0.0)
    src.Update()
    return src.GetOutput()


def rtk_bb_projections(rtk, itk, orbit, phantom, geometry=None) -> np.ndarray:
    """RTK's analytic projector (RayEllipsoidIntersectionImageFilter, one ray per pixel centre) of
    the phantom's BBs as spheres: line integrals (views, rows, cols), the independent reference."""
    g = rtk_geometry(rtk, orbit) if geometry is None else geometry
    it = itk.Image[itk.F, 3]
    img = rtk_zero_projections(rtk, itk, orbit)
    for c, r in zip(phantom.world_bbs(), phantom.bb_diameters / 2):
        f = rtk.RayEllipsoidIntersectionImageFilter[it, it].New()
        f.SetInput(img)
        f.SetGeometry(g)
        f.SetDensity(phantom.bb_mu)
        f.SetAxis([float(r)] * 3)
        f.SetCenter([float(x) for x in c])
        f.Update()
        img = f.GetOutput()
        img.DisconnectPipeline()
    return itk.array_from_image(img)

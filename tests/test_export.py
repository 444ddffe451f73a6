"""cbctcal export: RTK XML read back by itk-rtk with equal matrices, RTK's FDK with the exported
geometry as sharp as ours, ASTRA cone_vec and TIGRE conventions on known answers, matrices and CSV."""

from __future__ import annotations

import csv
import dataclasses
import json

import numpy as np
import pytest
from click.testing import CliRunner

from cbctcal.cli import main
from cbctcal.export import astra_vectors, euler_zyz, output_paths, rtk_xml, tigre_geometry
from cbctcal.geometry import Detector, circular_orbit, rot_y, rot_z, wrap_angle
from cbctcal.flex import FlexModel, perturb_orbit
from cbctcal.importers import read_rtk_geometry
from cbctcal.phantom import load_phantom

from .conftest import rtk_fdk as rtk_fdk_ref, rtk_geometry
from .interop_util import write_test_flexmap

DET = Detector(96, 64, 0.8, 0.6, origin_u=-30.0, origin_v=-20.5)  # non-square, off-centre, unequal pitch
PTS = np.array([[0.0, 0.0, 0.0], [40.0, -25.0, 10.0], [-30.0, 20.0, -35.0], [10.0, 30.0, 45.0]])


@pytest.fixture(scope="module")
def orbit():
    nominal = circular_orbit(12, DET, lateral_offset=8.0)
    return perturb_orbit(nominal, FlexModel.preset("carm"), seed=5), nominal


@pytest.fixture(scope="module")
def flexmap(tmp_path_factory, orbit):
    p = tmp_path_factory.mktemp("fm") / "flexmap.h5"
    write_test_flexmap(p, *orbit)
    return p


def run(args):
    return CliRunner().invoke(main, args)


# -- RTK ---------------------------------------------------------------------------------------

def read_rtk_xml(rtk, path):
    r = rtk.ThreeDCircularProjectionGeometryXMLFileReader.New()
    r.SetFilename(str(path))
    r.GenerateOutputInformation()
    return r.GetOutputObject()


def test_rtk_xml_read_back_by_itk_rtk_equal_matrices(tmp_path, rtk, itk_mod, orbit, flexmap):
    true, _ = orbit
    out = tmp_path / "geometry.xml"
    r = run(["export", str(flexmap), "--format", "rtk", "-o", str(out), "--json"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.output)["outputs"] == [str(out)]
    g = read_rtk_xml(rtk, out)  # RTK checks each <Matrix> against the parameters (0.001) on reading
    assert len(g.GetGantryAngles()) == len(true)
    ours = true.matrices_mm()
    for i in range(len(true)):
        m = np.array(itk_mod.array_from_matrix(g.GetMatrix(i)))
        assert np.max(np.abs(m - ours[i])) <= 1e-9 * np.max(np.abs(ours[i])), i
    np.testing.assert_allclose(np.array(g.GetSourceOffsetsY()), true.param("source_offset_y"), rtol=1e-12)
    # constant parameters go once at the top, zero ones are omitted (RTK's writer's layout)
    text = rtk_xml(circular_orbit(4, DET))
    assert text.count("<SourceToIsocenterDistance>") == 1 and "<InPlaneAngle>" not in text
    assert text.count("<GantryAngle>") == 4 and text.count("<Matrix>") == 4
    # our own reader gets the parameters back (gantry modulo 360)
    table, mats, _ = read_rtk_geometry(out)
    d = table - np.stack([true.rtk_degrees()[k] for k in true.rtk_degrees()], 1)
    d[:, 2] = (d[:, 2] + 180) % 360 - 180
    assert np.abs(d).max() < 1e-9
    np.testing.assert_allclose(mats, ours, rtol=1e-15, atol=1e-9)


def test_rtk_fdk_with_exported_geometry_is_as_sharp_as_ours(tmp_path, rtk, itk_mod):
    """A wire scanned on a C-arm-like flexing orbit: RTK's FDK with the exported geometry resolves it
    like our FDK with the same geometry, and far better than RTK with the nominal geometry."""
    from cbctcal.grid import Volume
    from cbctcal.reconstruct import fdk_arrays
    from cbctcal.simulate import line_integrals

    det = Detector(256, 96, 0.8, 0.8)
    nominal = circular_orbit(90, det)
    true = perturb_orbit(nominal, FlexModel.preset("carm"), seed=3)
    ph = dataclasses.replace(load_phantom("cho24"), tubes=[])
    li = line_integrals(true, ph).astype(np.float32)
    w = np.array(ph.wires[0].center)
    vol = Volume.centred((40, 5, 40), 0.2, center=(w[0], 0.0, w[2]))
    xml = tmp_path / "true.xml"
    xml.write_text(rtk_xml(true))
    nom_xml = tmp_path / "nominal.xml"
    nom_xml.write_text(rtk_xml(nominal))

    def rtk_fdk(geometry):
        return rtk_fdk_ref(rtk, itk_mod, li, det, vol, geometry)

    def sharpness(rec):
        sl = rec[:, 2, :]
        return sl.max(), int((sl > sl.max() / 2).sum())  # peak, area above half maximum (voxels)

    rec_xml = rtk_fdk(read_rtk_xml(rtk, xml))
    # the XML carries the geometry exactly: same volume as RTK given our parameters directly
    np.testing.assert_allclose(rec_xml, rtk_fdk(rtk_geometry(rtk, true)), rtol=1e-5, atol=1e-6)
    rtk_true = sharpness(rec_xml)
    rtk_nom = sharpness(rtk_fdk(read_rtk_xml(rtk, nom_xml)))
    ours = sharpness(fdk_arrays(li, true, vol))
    # as sharp: the same area above half maximum; peaks within 20 % (RTK's ramp/interpolation differ)
    assert abs(rtk_true[1] - ours[1]) <= max(2, 0.2 * ours[1])
    assert rtk_true[0] == pytest.approx(ours[0], rel=0.2)
    assert rtk_true[0] > 1.5 * rtk_nom[0] and rtk_true[1] < rtk_nom[1]


# -- ASTRA -------------------------------------------------------------------------------------

def test_astra_vectors_known_answer():
    """Gantry 0 and 90 deg, SID 1000, SDD 1500, 0.5 mm pixels, panel shifted 10 mm along u: by hand,
    and ASTRA's own 'cone' -> 'cone_vec' formula (source at (sin a, -cos a, 0) * DSO) for a plain orbit."""
    det = Detector(100, 80, 0.5, 0.5)
    o = circular_orbit(2, det, sdd=1500.0, arc_deg=90.0, lateral_offset=10.0)  # views at 0 and 90 deg
    v = astra_vectors(o)
    expect = np.array([
        [0, -1000, 0, 10, 500, 0, 0.5, 0, 0, 0, 0, 0.5],  # source -Y, detector +Y shifted +X, u = +X, v = +Z
        [1000, 0, 0, -500, 10, 0, 0, 0.5, 0, 0, 0, 0.5],  # source +X
    ], float)
    np.testing.assert_allclose(v, expect, atol=1e-9)
    ang = np.radians([0.0, 30.0, 135.0, 250.0])
    p = np.zeros((4, 9))
    p[:, 0], p[:, 1], p[:, 2] = 1000.0, 1500.0, ang
    from cbctcal.geometry import Orbit

    v2 = astra_vectors(Orbit(p, det))
    dso, dod = 1000.0, 500.0
    ref = np.stack([np.sin(ang) * dso, -np.cos(ang) * dso, 0 * ang, -np.sin(ang) * dod, np.cos(ang) * dod, 0 * ang,
                    np.cos(ang) * 0.5, np.sin(ang) * 0.5, 0 * ang, 0 * ang, 0 * ang, 0 * ang + 0.5], 1)
    np.testing.assert_allclose(v2, ref, atol=1e-9)


def test_astra_vectors_project_points_like_our_matrices(orbit):
    """Ray from the source through a point, intersected with the detector plane (d, u, v): the pixel
    (row, col) ASTRA sees equals ours on a flexing, tilted, offset orbit."""
    true, _ = orbit
    vec = astra_vectors(true)
    a = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # (X, Y, Z) = (x, -z, y)
    pts = PTS @ a.T
    ours = true.project(PTS)
    for i, r in enumerate(vec):
        s, d, u, v = r[0:3], r[3:6], r[6:9], r[9:12]
        for j, x in enumerate(pts):
            # s + t (x - s) = d + a u + b v
            m = np.stack([x - s, -u, -v], 1)
            t, cu, cv = np.linalg.solve(m, d - s)
            col = cu + (DET.n_u - 1) / 2  # ASTRA: d is the detector centre
            row = cv + (DET.n_v - 1) / 2
            np.testing.assert_allclose([col, row], ours[i, j], atol=1e-8)


# -- TIGRE -------------------------------------------------------------------------------------

def tigre_pixel(g, i, x_img):
    """Where TIGRE's cone-beam projector (Siddon, computeDeltas_Siddon) sees an image point: the ray
    from the source through ``x_img`` (TIGRE image coordinates, mm, origin at the image centre)
    meets the detector at pixel (iu, iv). Transcribed from TIGRE's kernel geometry."""
    nv, nu = g["nDetector"]
    dv, du = g["dDetector"]
    dso, dsd = g["DSO"][i], g["DSD"][i]
    off_v, off_u = g["offDetector"][i]
    alpha, theta, psi = g["angles"][i]
    oz, oy, ox = g["offOrigin"][i]
    rzyz = rot_z(alpha) @ rot_y(theta) @ rot_z(psi)

    def world(p):  # system -> image coordinates
        return rzyz @ p - np.array([ox, oy, oz])

    s = world(np.array([dso, 0.0, 0.0]))
    p0 = world(np.array([-(dsd - dso), du * (0 - nu / 2 + 0.5) + off_u, dv * (nv / 2 - 0.5 - 0) + off_v]))
    pu = world(np.array([-(dsd - dso), du * (1 - nu / 2 + 0.5) + off_u, dv * (nv / 2 - 0.5 - 0) + off_v])) - p0
    pv = world(np.array([-(dsd - dso), du * (0 - nu / 2 + 0.5) + off_u, dv * (nv / 2 - 0.5 - 1) + off_v])) - p0
    t, iu, iv = np.linalg.solve(np.stack([x_img - s, -pu, -pv], 1), p0 - s)
    return iu, iv


def test_tigre_geometry_known_answer_and_projection(orbit):
    # an ideal orbit: alpha = gantry, DSO/DSD = SID/SDD, no offsets for a centred panel
    ideal = circular_orbit(8, Detector(64, 48, 0.8, 0.8), sid=1000, sdd=1500, start_deg=10)
    g = tigre_geometry(ideal)
    np.testing.assert_allclose(wrap_angle(g["angles"][:, 0] - ideal.param("gantry")), 0, atol=1e-12)
    np.testing.assert_allclose(g["angles"][:, 1:], 0, atol=1e-12)
    np.testing.assert_allclose(g["offOrigin"], 0, atol=1e-9)
    np.testing.assert_allclose(g["offDetector"], 0, atol=1e-9)
    assert list(g["nDetector"]) == [48, 64] and np.all(g["DSO"] == 1000) and np.all(g["DSD"] == 1500)
    # a flexing orbit: TIGRE sees every point on our pixel, with TIGRE's rows reversed
    true, _ = orbit
    g = tigre_geometry(true)
    x_img = PTS[:, [2, 0, 1]]  # (x, y, z)_tigre = (z, x, y)_ours
    ours = true.project(PTS)
    for i in range(len(true)):
        for j in range(len(PTS)):
            iu, iv = tigre_pixel(g, i, x_img[j])
            np.testing.assert_allclose([iu, DET.n_v - 1 - iv], ours[i, j], atol=1e-7)


def test_euler_zyz_round_trip():
    rng = np.random.default_rng(0)
    a = np.stack([rng.uniform(-np.pi, np.pi, 50), rng.uniform(0.01, np.pi - 0.01, 50), rng.uniform(-np.pi, np.pi, 50)], 1)
    r = rot_z(a[:, 0]) @ rot_y(a[:, 1]) @ rot_z(a[:, 2])
    b = euler_zyz(r)
    np.testing.assert_allclose(rot_z(b[:, 0]) @ rot_y(b[:, 1]) @ rot_z(b[:, 2]), r, atol=1e-12)


def test_tigre_npz_fields_and_units(tmp_path, flexmap, orbit):
    r = run(["export", str(flexmap), "--format", "tigre", "-o", str(tmp_path / "tigre"), "-q"])
    assert r.exit_code == 0, r.output
    z = np.load(tmp_path / "tigre.npz")
    true, _ = orbit
    for k, shape in (("DSO", (12,)), ("DSD", (12,)), ("angles", (12, 3)), ("offOrigin", (12, 3)),
                     ("offDetector", (12, 2)), ("rotDetector", (12, 3)), ("COR", (12,))):
        assert z[k].shape == shape, k
    np.testing.assert_allclose(z["DSO"], true.param("sid"))
    units = json.loads(str(z["units"]))
    assert units["offDetector"] == "mm (v, u)" and units["angles"].startswith("rad")
    assert str(z["mode"]) == "cone" and "rows reversed" in json.loads(str(z["meta"]))["projections"]


# -- matrices and CSV --------------------------------------------------------------------------

def test_matrices_npy_and_text(tmp_path, flexmap, orbit):
    true, _ = orbit
    r = run(["export", str(flexmap), "--format", "matrices", "-o", str(tmp_path / "m.npy"), "-q"])
    assert r.exit_code == 0, r.output
    m = np.load(tmp_path / "m.npy")
    np.testing.assert_allclose(m, true.matrices(), rtol=1e-12, atol=1e-9)
    rows = [list(map(float, ln.split())) for ln in (tmp_path / "m.txt").read_text().splitlines()
            if ln and not ln.startswith("#")]
    np.testing.assert_allclose(np.array(rows).reshape(-1, 3, 4), true.matrices(), rtol=1e-13)
    r = run(["export", str(flexmap), "--format", "matrices", "--matrix-units", "mm", "-o", str(tmp_path / "mm"), "-q"])
    assert r.exit_code == 0
    np.testing.assert_allclose(np.load(tmp_path / "mm.npy"), true.matrices_mm(), rtol=1e-12, atol=1e-9)


def test_csv_parameters_and_physical_quantities(tmp_path, flexmap, orbit):
    true, nominal = orbit
    out = tmp_path / "flexmap.csv"
    assert run(["export", str(flexmap), "--format", "csv", "-o", str(out), "-q"]).exit_code == 0
    with open(out) as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 12
    col = lambda k: np.array([float(r[k]) for r in rows])  # noqa: E731
    deg = true.rtk_degrees()
    for k in ("sid", "sdd", "proj_offset_x", "source_offset_y"):
        np.testing.assert_allclose(col(f"{k}_mm"), deg[k], rtol=1e-9)
    np.testing.assert_allclose(col("gantry_deg"), deg["gantry"], rtol=1e-9, atol=1e-8)
    np.testing.assert_allclose(col("nominal_gantry_deg"), np.degrees(nominal.param("gantry")), atol=1e-8)
    ph = true.physical()
    np.testing.assert_allclose(col("source_z_mm"), ph["source_position"][:, 2], rtol=1e-9)
    np.testing.assert_allclose(col("eta_deg"), np.degrees(ph["eta"]), atol=1e-8)
    np.testing.assert_allclose(col("piercing_u_px"), ph["piercing_u"], rtol=1e-9)
    assert {"residual_rms_px", "flags", "magnification"} <= set(rows[0])


# -- CLI behaviour -----------------------------------------------------------------------------

def test_output_names_and_no_clobbering(tmp_path, flexmap):
    assert output_paths("astra", tmp_path / "a.npy") == [tmp_path / "a.npy", tmp_path / "a.txt"]
    assert output_paths("astra", tmp_path / "a") == [tmp_path / "a.npy", tmp_path / "a.txt"]
    assert output_paths("rtk", tmp_path / "g") == [tmp_path / "g.xml"]
    (tmp_path / "a.txt").write_text("keep")
    r = run(["export", str(flexmap), "--format", "astra", "-o", str(tmp_path / "a")])
    assert r.exit_code == 2 and "exists; use --force" in r.output
    assert not (tmp_path / "a.npy").exists() and (tmp_path / "a.txt").read_text() == "keep"
    assert run(["export", str(flexmap), "--format", "astra", "-o", str(tmp_path / "a"), "--force", "-q"]).exit_code == 0
    assert np.load(tmp_path / "a.npy").shape == (12, 12)
    assert list(tmp_path.glob(".*.tmp")) == []


def test_a_scan_exports_its_nominal_geometry(tmp_path):
    import tifffile

    from cbctcal.importers import GeometrySpec, import_scan

    tif = tmp_path / "p.tif"
    tifffile.imwrite(tif, np.zeros((5, 16, 20), np.float32))
    import_scan([tif], tmp_path / "scan.h5", load_phantom("cho24"),
                GeometrySpec(pitch_u=1.0, pitch_v=1.0, sid=900.0, sdd=1400.0), kind="line_integral")
    r = run(["export", str(tmp_path / "scan.h5"), "--format", "matrices", "-o", str(tmp_path / "m"), "--json"])
    assert r.exit_code == 0 and json.loads(r.output)["what"] == "scan nominal geometry"
    nominal = circular_orbit(5, Detector(20, 16, 1.0, 1.0), sid=900.0, sdd=1400.0)
    np.testing.assert_allclose(np.load(tmp_path / "m.npy"), nominal.matrices(), rtol=1e-12, atol=1e-9)


def test_bad_inputs_are_one_line_errors(tmp_path):
    junk = tmp_path / "junk.h5"
    junk.write_text("not hdf5")
    for path, msg in ((tmp_path / "missing.h5", "no such file"), (junk, "not an HDF5 file")):
        r = run(["export", str(path), "--format", "rtk", "-o", str(tmp_path / "g.xml")])
        assert r.exit_code == 2 and msg in r.output and len(r.output.strip().splitlines()) == 1
    import h5py

    with h5py.File(tmp_path / "other.h5", "w") as f:
        f.attrs["schema"] = "cbctcal-bbs"
    r = run(["export", str(tmp_path / "other.h5"), "--format", "csv", "-o", str(tmp_path / "x.csv")])
    assert r.exit_code == 2 and "export needs a cbctcal-flexmap" in r.output

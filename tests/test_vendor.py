"""cbctcal import of what the machines write (issue 12): Varian .hnd / .hnc / .xim pixels equal
RTK's readers (HndImageIO, HncImageIO, XimImageIO) bit for bit; the nominal geometry from Varian
OBI XML + .hnd headers, TrueBeam/ProBeam Scan.xml + .xim properties and Elekta XVI _Frames.xml
equals RTK's geometry readers' projection matrices to 1e-9; bad files refused in one line.

Test files are written from the formats' published layouts (tests/imager_files.py)."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from cbctcal.cli import main
from cbctcal.errors import CbctcalError
from cbctcal.importers import detect_format, expand_inputs
from cbctcal.io import iter_projections, read_scan_info
from cbctcal.importers import varian

from .imager_files import sample_counts, write_dicom, write_his, write_hnc, write_hnd, write_xim

OBI_XML = """<?xml version="1.0" encoding="utf-8"?>
<Acquisition><Geometry>
  <CalibratedSAD>1000.5</CalibratedSAD><CalibratedSID>1498.2</CalibratedSID>
  <CalibratedDetectorOffsetX>-2.25</CalibratedDetectorOffsetX><CalibratedDetectorOffsetY>1.5</CalibratedDetectorOffsetY>
  <DetectorPosLat>160.0</DetectorPosLat><FanType>{fan}</FanType>
</Geometry></Acquisition>"""
SCAN_XML = """<?xml version="1.0"?>
<Scan><Acquisitions><Acquisition><SAD>1000</SAD><SID>1540.5</SID><Fan>HalfFan</Fan></Acquisition></Acquisitions></Scan>"""
FRAMES_XML = """<?xml version="1.0"?><ProjectionImages><Frames>
<Frame><Seq>1</Seq><GantryAngle>-170.5</GantryAngle><UCentre>1.25</UCentre><VCentre>-0.5</VCentre></Frame>
<Frame><Seq>2</Seq><GantryAngle>-171.75</GantryAngle><UCentre>1.5</UCentre><VCentre>-0.5</VCentre></Frame>
<Frame><Seq>3</Seq><GantryAngle>-173.0</GantryAngle><UCentre>1.0</UCentre><VCentre>0.25</VCentre></Frame>
<Frame><Seq>4</Seq><GantryAngle>-174.25</GantryAngle><UCentre>1.0</UCentre><VCentre>0.25</VCentre></Frame>
</Frames></ProjectionImages>"""  # every frame gives its three values (issue 24: a missing one is refused)


def run(args):
    return CliRunner().invoke(main, args, catch_exceptions=False)


def rtk_read(itk_mod, path) -> tuple[np.ndarray, object]:
    im = itk_mod.imread(str(path))
    return itk_mod.array_from_image(im), im


def rtk_matrices(itk_mod, g) -> np.ndarray:
    return np.array([np.array(itk_mod.array_from_matrix(g.GetMatrix(i))) for i in range(len(g.GetGantryAngles()))])


def projections(path):
    return np.concatenate([b for _, b in iter_projections(path)])


# -- pixels ------------------------------------------------------------------------------------

@pytest.mark.parametrize("shape", [(24, 40), (9, 8), (2, 4), (3, 6)])
def test_varian_pixels_equal_rtk_bit_for_bit(tmp_path, itk_mod, shape):
    img = sample_counts(*shape, seed=shape[0])
    cases = {"a.hnd": (write_hnd, img, varian.read_hnd, varian.open_hnd),
             "a.hnc": (write_hnc, img & 0xFFFF, varian.read_hnc, varian.open_hnc),
             "a.xim": (write_xim, img, varian.read_xim, varian.open_xim)}
    for name, (write, truth, read, open_) in cases.items():
        kw = ({"properties": {"KVSourceRtn": 33.25, "PixelWidth": 0.0392, "PixelHeight": 0.0391}} if name == "a.xim"
              else {"angle": 12.5, "pitch": (0.392, 0.391)})
        p = write(tmp_path / name, truth, **kw)
        ours = read(p)
        theirs, im = rtk_read(itk_mod, p)
        assert ours.shape == theirs.shape == shape
        assert ours.dtype.kind == "u" and np.array_equal(ours.astype(np.int64), theirs.astype(np.int64)), name
        assert np.array_equal(ours.astype(np.int64), truth & 0xFFFFFFFF)
        info = open_(p)
        assert info.pitch == tuple(im.GetSpacing())
        assert info.angle_deg == im["dCTProjectionAngle"]


def test_xim_odd_size_and_every_difference_width(tmp_path, itk_mod):
    """A size whose differences fill the lookup table exactly (no unused code), and a frame with
    1-, 2- and 4-byte differences and wrap-around modulo 2^32."""
    for shape in [(2, 5), (7, 13)]:
        img = sample_counts(*shape, seed=7, hi=1 << 31)
        p = write_xim(tmp_path / f"o{shape[1]}.xim", img)
        assert np.array_equal(varian.read_xim(p).astype(np.int64), rtk_read(itk_mod, p)[0].astype(np.int64))


def test_uncompressed_xim(tmp_path, itk_mod):
    """Uncompressed XIM (2 or 4 bytes per pixel): equal to the image, and to RTK's read of the same
    image compressed (RTK 2.7's XimImageIO decodes every XIM as compressed, so it cannot read these)."""
    img = sample_counts(12, 16, seed=3)
    ref = rtk_read(itk_mod, write_xim(tmp_path / "c.xim", img & 0xFFFF))[0]
    for bpp in (2, 4):
        p = write_xim(tmp_path / f"u{bpp}.xim", img & 0xFFFF, compressed=False, bpp=bpp)
        a = varian.read_xim(p)
        assert a.dtype == np.dtype(f"<u{bpp}") and np.array_equal(a.astype(np.int64), ref.astype(np.int64))


def test_format_auto_by_extension_and_magic(tmp_path):
    img = sample_counts(4, 8)
    write_hnd(tmp_path / "f1.hnd", img)
    write_hnc(tmp_path / "f2.HNC", img & 0xFFFF)
    x = write_xim(tmp_path / "noext", img)
    assert detect_format(tmp_path / "f1.hnd", "auto") == "hnd"
    assert detect_format(tmp_path / "f2.HNC", "auto") == "hnc"
    assert detect_format(x, "auto") == "xim"
    d = tmp_path / "hnd"
    d.mkdir()
    for k in (10, 2, 1):
        write_hnd(d / f"Proj_{k:d}.hnd", img)
    assert [p.name for p in expand_inputs([d])] == ["Proj_1.hnd", "Proj_2.hnd", "Proj_10.hnd"]


# -- import and geometry -------------------------------------------------------------------------

def _hnd_scan(tmp_path, angles, fan="FullFan", ext="hnd"):
    d = tmp_path / "obi"
    d.mkdir()
    write, mod = (write_hnd, 1 << 20) if ext == "hnd" else (write_hnc, 1 << 16)
    for k, a in enumerate(angles):
        write(d / f"Proj_{k:05d}.{ext}", sample_counts(24, 40, seed=k, hi=60000) % mod, angle=a)
    xml = tmp_path / "ImgParameters.xml"
    xml.write_text(OBI_XML.format(fan=fan))
    return d, xml


@pytest.mark.parametrize("fan, ext", [("FullFan", "hnd"), ("HalfFan", "hnc")])
def test_varian_obi_import_equals_rtk(tmp_path, rtk, itk_mod, fan, ext):
    angles = [178.5, 179.75, -179.0, -177.75, -176.5]  # ccw across +-180
    d, xml = _hnd_scan(tmp_path, angles, fan, ext)
    out = tmp_path / "s.h5"
    r = run(["import", str(d), "--phantom", "cho24", "--varian-xml", str(xml), "--i0", "1e6", "-o", str(out), "-q"])
    assert r.exit_code == 0, r.output
    files = sorted(str(p) for p in d.iterdir())
    g = rtk.VarianObiGeometryReader.New()
    g.SetXMLFileName(str(xml))
    g.SetProjectionsFileNames(files)
    g.UpdateOutputData()
    info = read_scan_info(out)
    np.testing.assert_allclose(info.nominal.matrices_mm(), rtk_matrices(itk_mod, g.GetGeometry()), rtol=0, atol=1e-9)
    det = info.nominal.detector
    first = rtk_read(itk_mod, files[0])[1]
    assert (det.pitch_u, det.pitch_v) == tuple(first.GetSpacing())
    assert (det.origin_u, det.origin_v) == pytest.approx(tuple(first.GetOrigin()), abs=1e-12)
    rtk_pix = np.stack([rtk_read(itk_mod, f)[0] for f in files]).astype(np.float32)
    np.testing.assert_array_equal(projections(out), rtk_pix)  # intensities as read (no dark/flat)
    with h5py.File(out) as f:
        st = json.loads(f["import"].attrs["settings"])
    assert st["input"]["format"] == ext and st["geometry"]["source"].startswith("varian-obi:")
    off = -2.25 + (160.0 if fan == "HalfFan" else 0.0)
    assert st["geometry"]["vendor_offsets_mm"]["u"] == [off] * 5


def test_varian_probeam_import_equals_rtk(tmp_path, rtk, itk_mod):
    d = tmp_path / "Acquisitions"
    d.mkdir()
    files = []
    for k in range(5):
        props = {"KVSourceRtn": 30.0 - 1.5 * k, "KVDetectorLat": -16.0 + 0.01 * k, "KVDetectorLng": 0.02 * k - 0.03,
                 "KVDetectorVrt": -50.0, "PixelWidth": 0.0388, "PixelHeight": 0.0388}
        files.append(str(write_xim(d / f"Proj_{k:05d}.xim", sample_counts(16, 20, seed=k) % (1 << 20),
                                   properties=props)))
    write_xim(d / "Proj_00009.xim", None)  # an empty frame: skipped (RTK's CanReadFile refuses it)
    xml = tmp_path / "Scan.xml"
    xml.write_text(SCAN_XML)
    out = tmp_path / "s.h5"
    r = CliRunner().invoke(main, ["import", str(d), "--phantom", "cho24", "--scan-xml", str(xml), "--i0", "1e6",
                                  "-o", str(out), "-q"])
    assert r.exit_code == 0 and "1 empty frames (0 x 0 XIM) skipped" in r.output, r.output
    g = rtk.VarianProBeamGeometryReader.New()
    g.SetXMLFileName(str(xml))
    g.SetProjectionsFileNames(files)
    g.UpdateOutputData()
    info = read_scan_info(out)
    assert len(info.nominal) == 5
    np.testing.assert_allclose(info.nominal.matrices_mm(), rtk_matrices(itk_mod, g.GetGeometry()), rtol=0, atol=1e-9)
    np.testing.assert_array_equal(projections(out), np.stack([rtk_read(itk_mod, f)[0] for f in files]))
    # flags override single values: SDD and the panel offsets
    out2 = tmp_path / "s2.h5"
    r = run(["import", str(d), "--phantom", "cho24", "--scan-xml", str(xml), "--i0", "1e6", "--sdd", "1500",
             "--detector-offset", "-160", "0", "-o", str(out2), "-q"])
    assert r.exit_code == 0, r.output
    t = read_scan_info(out2).nominal.rtk_degrees()
    assert np.all(t["sdd"] == 1500) and np.all(t["sid"] == 1000) and np.all(t["proj_offset_x"] == -160)
    np.testing.assert_allclose(t["gantry"], info.nominal.rtk_degrees()["gantry"], atol=1e-12)


def test_elekta_xvi_frames_equal_rtk(tmp_path, rtk, itk_mod):
    d = tmp_path / "his"
    d.mkdir()
    for k in range(4):
        write_his(d / f"{k + 1:05d}.his", sample_counts(16, 20, seed=k) & 0xFFFF)
    fx = tmp_path / "_Frames.xml"
    fx.write_text(FRAMES_XML)
    out = tmp_path / "s.h5"
    r = run(["import", str(d), "--phantom", "cho24", "--elekta-frames", str(fx), "--i0", "1e5", "-o", str(out), "-q"])
    assert r.exit_code == 0, r.output
    g = rtk.ElektaXVI5GeometryXMLFileReader.New()
    g.SetFilename(str(fx))
    g.GenerateOutputInformation()
    info = read_scan_info(out)
    np.testing.assert_allclose(info.nominal.matrices_mm(), rtk_matrices(itk_mod, g.GetGeometry()), rtol=0, atol=1e-9)
    first = rtk_read(itk_mod, d / "00001.his")[1]
    assert (info.nominal.detector.pitch_u, info.nominal.detector.pitch_v) == pytest.approx(tuple(first.GetSpacing()))
    his = np.stack([rtk_read(itk_mod, p)[0] for p in sorted(d.iterdir())])  # RTK's HisImageIO, bit for bit
    np.testing.assert_array_equal(projections(out), his.astype(np.float32))
    with h5py.File(out) as f:
        st = json.loads(f["import"].attrs["settings"])
    assert st["geometry"]["vendor_offsets_mm"] == {"u": [-1.25, -1.5, -1.0, -1.0], "v": [0.5, 0.5, -0.25, -0.25]}
    # a frame count that differs from the input: one line, exit 2
    (d / "00005.his").write_bytes((d / "00001.his").read_bytes())
    r = run(["import", str(d), "--phantom", "cho24", "--elekta-frames", str(fx), "--i0", "1e5", "-o",
             str(tmp_path / "bad.h5")])
    assert r.exit_code == 2 and "has 4 frames, the input has 5" in r.output and len(r.output.strip().splitlines()) == 1


def test_angles_going_back_are_refused_naming_the_file(tmp_path):
    d, xml = _hnd_scan(tmp_path, [10.0, 11.0, 12.0, 11.5, 14.0])
    r = run(["import", str(d), "--phantom", "cho24", "--varian-xml", str(xml), "--i0", "1e6", "-o",
             str(tmp_path / "bad.h5")])
    assert r.exit_code == 2 and "goes back at frame 3" in r.output and "Proj_00003.hnd" in r.output
    assert r.output.startswith("cbctcal: error:") and len(r.output.strip().splitlines()) == 1


# -- bad files ---------------------------------------------------------------------------------------

def test_bad_varian_files_refused_in_one_line(tmp_path):
    img = sample_counts(24, 40)
    good = {k: f(tmp_path / f"good.{k}", im) for k, f, im in
            (("hnd", write_hnd, img), ("hnc", write_hnc, img & 0xFFFF), ("xim", write_xim, img))}
    cases = []

    def damaged(name, data, msg):
        p = tmp_path / name
        p.write_bytes(data)
        cases.append((p, msg))

    for k in ("hnd", "hnc"):
        b = good[k].read_bytes()
        damaged(f"trunc.{k}", b[:-200], "truncated")
        h = bytearray(b)
        h[124:128] = (30).to_bytes(4, "little")  # SizeY larger than the file holds
        damaged(f"big.{k}", bytes(h), "truncated or header damaged")
        damaged(f"short.{k}", b[:300], "too short")
    x = good["xim"].read_bytes()
    damaged("magic.xim", b"VMS.XX\0\0" + x[8:], "not a XIM file")
    damaged("trunc.xim", x[:len(x) // 2], "XIM file ends inside")
    h = bytearray(x)
    h[32:36] = (10).to_bytes(4, "little")  # lookup table size
    damaged("lut.xim", bytes(h), "lookup table has 10 bytes")
    base = ["--phantom", "cho24", "--pitch", "0.4", "--sid", "1000", "--sdd", "1500", "--i0", "1e5"]
    for p, msg in cases:
        out = tmp_path / "o.h5"
        r = CliRunner().invoke(main, ["import", str(good[p.suffix[1:]]), str(p), *base, "-o", str(out)])
        assert r.exit_code == 2, (p, r.output)
        assert r.output.startswith("cbctcal: error:") and msg in r.output and p.name in r.output, (p, r.output)
        assert len(r.output.strip().splitlines()) == 1 and not out.exists()
    with pytest.raises(CbctcalError, match="compression code 3"):
        b = bytearray(good["hnd"].read_bytes())
        b[1024] = 0xFF
        (tmp_path / "code3.hnd").write_bytes(bytes(b))
        varian.read_hnd(tmp_path / "code3.hnd")


# -- the vendor's correction against cbctcal's ---------------------------------------------------

def test_compare_with_the_vendors_correction(tmp_path):
    """A flexmap whose nominal orbit holds the vendor's 2-DOF panel offsets: a calibration equal to
    it passes; one that also finds a panel tilt and a source shift the vendor does not model is
    far from it, and a nominal orbit without offsets (not a vendor import) is refused."""
    from cbctcal.geometry import Detector, Orbit, circular_orbit
    from cbctcal.flex import FlexModel, perturb_orbit
    from cbctcal.compare_vendor import compare_with_vendor

    from .interop_util import write_test_flexmap

    det = Detector(64, 48, 0.8, 0.8)
    base = circular_orbit(90, det)
    t = base.rtk_degrees()
    g = np.radians(t["gantry"])
    t["proj_offset_x"] = 1.5 + 0.8 * np.sin(g)  # the vendor's flexmap: panel sag with gantry angle
    t["proj_offset_y"] = -0.4 + 0.6 * np.cos(g)
    vendor = Orbit.from_rtk_degrees(t, det)
    write_test_flexmap(tmp_path / "same.h5", vendor, vendor)
    c = compare_with_vendor(tmp_path / "same.h5")
    assert c.summary.passed, c.summary.failed
    assert c.summary.vendor_correction["u_range_mm"] == pytest.approx(1.6, abs=1e-3)
    more = FlexModel({}).set("theta", offset=0.0, sin=[0.8]).set("source_u", offset=0.0, cos=[0, 1.5])
    write_test_flexmap(tmp_path / "more.h5", perturb_orbit(vendor, more, seed=0), vendor)
    c = compare_with_vendor(tmp_path / "more.h5")
    assert not c.summary.passed and c.summary.verdict == "drift"
    found = {ch.name: ch.value for ch in c.summary.checks}
    assert found["theta"] == pytest.approx(0.8, abs=0.02) and found["source_u"] == pytest.approx(1.5, abs=0.05)
    assert found["detector_u"] < 0.01 and found["detector_v"] < 0.01  # the vendor's 2 DOF: equal
    write_test_flexmap(tmp_path / "plain.h5", base, base)
    with pytest.raises(CbctcalError, match="holds no panel offsets"):
        compare_with_vendor(tmp_path / "plain.h5")


# -- DICOM ---------------------------------------------------------------------------------------

def _dicom(path, frames: np.ndarray, *, spacing=(0.4, 0.39), gantry=None, truncate=0, **extra):
    pytest.importorskip("pydicom")
    if gantry is not None:
        extra = {"GantryAngle": gantry, **extra}
    write_dicom(path, frames, spacing=spacing, **extra)
    if truncate:
        b = path.read_bytes()
        path.write_bytes(b[:-truncate])
    return path


def test_dicom_single_and_multi_frame(tmp_path):
    pydicom = pytest.importorskip("pydicom")
    stack = np.stack([sample_counts(12, 16, seed=k) & 0xFFFF for k in range(4)])
    d = tmp_path / "dcm"
    d.mkdir()
    for k in range(4):
        _dicom(d / f"RI.{k + 1}.dcm", stack[k], gantry=10.0 * k)
    multi = _dicom(tmp_path / "multi", stack)  # no extension: found by its DICM magic
    assert detect_format(multi, "auto") == "dicom"
    for src, n_files in ((d, 4), (multi, 1)):
        out = tmp_path / f"s{n_files}.h5"
        r = run(["import", str(src), "--phantom", "cho24", "--i0", "1e5", "--sid", "1000", "--sdd", "1500", "-o",
                 str(out), "-q"])
        assert r.exit_code == 0, r.output
        got = projections(out)
        assert np.array_equal(got, stack.astype(np.float32))
        ref = pydicom.dcmread(multi).pixel_array  # pydicom's own reading, the reference
        assert np.array_equal(got, ref.astype(np.float32))
        det = read_scan_info(out).nominal.detector
        assert (det.pitch_u, det.pitch_v) == (0.4, 0.39)  # from ImagePlanePixelSpacing
    # rescale slope / intercept are applied
    _dicom(tmp_path / "r.dcm", stack[0], RescaleSlope=2.0, RescaleIntercept=-5.0)
    out = tmp_path / "r.h5"
    assert run(["import", str(tmp_path / "r.dcm"), "--phantom", "cho24", "--i0", "1e6", "--sid", "1000", "--sdd",
                "1500", "-o", str(out), "-q"]).exit_code == 0
    assert np.array_equal(projections(out)[0], (2.0 * stack[0] - 5.0).astype(np.float32))


def test_bad_dicom_refused_in_one_line(tmp_path):
    pytest.importorskip("pydicom")
    img = sample_counts(12, 16) & 0xFFFF
    bad = [(_dicom(tmp_path / "trunc.dcm", img, truncate=40), "truncated"),
           (tmp_path / "nodicm.dcm", "not a DICOM file")]
    (tmp_path / "nodicm.dcm").write_bytes(b"\0" * 200)
    for p, msg in bad:
        r = run(["import", str(p), "--phantom", "cho24", "--i0", "1e5", "--sid", "1000", "--sdd", "1500", "-o",
                 str(tmp_path / "o.h5")])
        assert r.exit_code == 2 and r.output.startswith("cbctcal: error:") and msg in r.output, r.output
        assert p.name in r.output and len(r.output.strip().splitlines()) == 1


def _elekta_scan(tmp_path, n=72, name="xvi"):
    """An Elekta XVI import with the vendor's U/V centre offsets (panel sag with gantry angle)."""
    d = tmp_path / name
    d.mkdir()
    for k in range(n):
        write_his(d / f"{k + 1:05d}.his", sample_counts(16, 20, seed=k) & 0xFFFF)
    g = -180.0 + 360.0 * np.arange(n) / n
    frames = "".join(f"<Frame><Seq>{k + 1}</Seq><GantryAngle>{g[k]:.6f}</GantryAngle><UCentre>"
                     f"{1.5 + 0.8 * np.sin(np.radians(g[k])):.6f}</UCentre><VCentre>"
                     f"{-0.4 + 0.6 * np.cos(np.radians(g[k])):.6f}</VCentre></Frame>" for k in range(n))
    fx = tmp_path / f"{name}_Frames.xml"
    fx.write_text(f'<?xml version="1.0"?><ProjectionImages><Frames>{frames}</Frames></ProjectionImages>')
    out = tmp_path / f"{name}.h5"
    r = run(["import", str(d), "--phantom", "cho24", "--elekta-frames", str(fx), "--i0", "1e5", "-o", str(out), "-q"])
    assert r.exit_code == 0, r.output
    return out, d


def test_compare_vendor_cli(tmp_path):
    """`cbctcal compare SCAN.h5 FLEXMAP.h5 --vendor`: the Elekta U/V offsets kept in the scan file
    against cbctcal's calibration: the table and --json as compare's, exit 0 / 1 / 2 as compare's."""
    from cbctcal.flex import FlexModel, perturb_orbit

    from .interop_util import write_test_flexmap

    scan, _ = _elekta_scan(tmp_path)
    nominal = read_scan_info(scan).nominal
    assert np.ptp(nominal.rtk_degrees()["proj_offset_x"]) == pytest.approx(1.6, abs=1e-3)  # the vendor's correction
    write_test_flexmap(tmp_path / "same.h5", nominal, nominal)
    r = run(["compare", str(scan), str(tmp_path / "same.h5"), "--vendor"])
    assert r.exit_code == 0, r.output
    assert "reprojection_shift" in r.output and "detector_u" in r.output and "verdict: PASS" in r.output
    assert "the vendor's correction: panel offsets" in r.output and "kept in the scan file" in r.output
    more = FlexModel({}).set("theta", offset=0.0, sin=[0.8]).set("source_u", offset=0.0, cos=[0, 1.5])
    write_test_flexmap(tmp_path / "more.h5", perturb_orbit(nominal, more, seed=0), nominal)
    r = run(["compare", str(scan), str(tmp_path / "more.h5"), "--vendor", "--json"])
    assert r.exit_code == 1, r.output
    s = json.loads(r.output)
    assert s["verdict"] == "drift" and s["baseline"]["file"] == str(scan) and s["tonight"]["file"].endswith("more.h5")
    found = {ch["name"]: ch["value"] for ch in s["checks"]}
    assert found["theta"] == pytest.approx(0.8, abs=0.02) and found["source_u"] == pytest.approx(1.5, abs=0.05)
    assert found["detector_u"] < 0.01 and found["detector_v"] < 0.01  # the vendor's 2 DOF: equal
    assert s["vendor_correction"]["v_range_mm"] == pytest.approx(1.2, abs=1e-3)
    # the flexmap's own /nominal as the vendor's correction: the same verdict
    r2 = run(["compare", str(tmp_path / "more.h5"), str(tmp_path / "more.h5"), "--vendor", "--json"])
    assert r2.exit_code == 1 and json.loads(r2.output)["checks"] == s["checks"]
    # refused in one line, exit 2: a scan without the vendor's geometry, a flexmap of another scan
    plain = tmp_path / "plain.h5"
    d = tmp_path / "xvi"
    assert run(["import", str(d), "--phantom", "cho24", "--pitch", "0.4", "--sid", "1000", "--sdd", "1536", "--i0",
                "1e5", "-o", str(plain), "-q"]).exit_code == 0
    other, _ = _elekta_scan(tmp_path, n=60, name="other")
    other_nom = read_scan_info(other).nominal
    write_test_flexmap(tmp_path / "other_fm.h5", other_nom, other_nom)
    for base, fm, msg in ((plain, tmp_path / "same.h5", "not imported with the vendor's geometry"),
                          (scan, tmp_path / "other_fm.h5", "not from one scan")):
        r = CliRunner().invoke(main, ["compare", str(base), str(fm), "--vendor"])
        assert r.exit_code == 2 and r.output.startswith("cbctcal: error:") and msg in r.output, r.output
        assert len(r.output.strip().splitlines()) == 1


def test_bad_scans_refused_naming_the_file(tmp_path):
    """Issue 12 item 4 for the machines' geometry files: a Scan.xml whose scan (arc, velocity,
    frame rate) makes another number of frames than the .xim files hold, and .xim or Elekta
    angles that step back against the scan's direction: one line, exit 2, the file named."""
    d = tmp_path / "Acquisitions"
    d.mkdir()
    for k in range(5):
        props = {"KVSourceRtn": 30.0 - 1.5 * k if k != 3 else 40.0, "KVDetectorLat": -16.0, "KVDetectorLng": 0.0}
        write_xim(d / f"Proj_{k:05d}.xim", sample_counts(16, 20, seed=k) % (1 << 20), properties=props)
    xml = tmp_path / "Scan.xml"
    base = ["import", str(d), "--phantom", "cho24", "--scan-xml", str(xml), "--i0", "1e6", "-o", str(tmp_path / "o.h5")]

    def refused(msg, *names):
        r = run(base)
        assert r.exit_code == 2 and r.output.startswith("cbctcal: error:") and msg in r.output, r.output
        assert len(r.output.strip().splitlines()) == 1 and all(n in r.output for n in names), r.output
        assert not (tmp_path / "o.h5").exists()

    scan = SCAN_XML.replace("<Fan>", "<StartAngle>{a}</StartAngle><StopAngle>{b}</StopAngle><Velocity>6</Velocity>"
                                     "<FrameRate>{r}</FrameRate><Fan>")
    xml.write_text(scan.format(a=180, b=-180, r=1))  # 60 frames
    refused("its scan makes about 60 frames", "Scan.xml", "the input has 5 .xim frames")
    xml.write_text(scan.format(a=0, b=6, r=5))  # 5 frames, as many as the files: on to the angles
    refused("goes back at frame 3", "Proj_00003.xim")
    write_xim(d / "Proj_00003.xim", sample_counts(16, 20, seed=3) % (1 << 20),
              properties={"KVSourceRtn": 25.5, "KVDetectorLat": -16.0, "KVDetectorLng": 0.0})
    assert run(base[:-2] + ["-o", str(tmp_path / "ok.h5"), "-q"]).exit_code == 0
    # Elekta: a _Frames.xml angle stepping back names the frame's file
    h = tmp_path / "his"
    h.mkdir()
    for k in range(4):
        write_his(h / f"{k + 1:05d}.his", sample_counts(16, 20, seed=k) & 0xFFFF)
    fx = tmp_path / "_Frames.xml"
    fx.write_text(FRAMES_XML.replace("-173.0", "-170.0"))
    r = run(["import", str(h), "--phantom", "cho24", "--elekta-frames", str(fx), "--i0", "1e5", "-o",
             str(tmp_path / "e.h5")])
    assert r.exit_code == 2 and "goes back at frame 2" in r.output and "00003.his" in r.output, r.output
    assert len(r.output.strip().splitlines()) == 1


# -- DICOM geometry: the positioner of each frame ----------------------------------------------------

def dicom_standard_positions(primary_deg, secondary_deg, sid, sdd):
    """Source and detector centre of each frame from the DICOM standard's words (PS3.3 C.8.7.5, XA
    Positioner): the primary angle is in the transaxial plane, 0 perpendicular to the patient's
    chest (anterior), +90 at the patient's left (LAO), -90 at the right (RAO); the secondary angle
    tilts the beam out of that plane, +90 toward the head (cranial); the angles give the direction
    of the X-ray beam, source to detector, through the isocentre (the source at SID on the other
    side, the detector centre at SDD - SID). Patient directions in DICOM's LPS frame, then in
    cbctcal's (x, y, z) = (LPS x, LPS z, -LPS y): x left, y head, z anterior (docs/INTEROP.md)."""
    a, b = np.radians(primary_deg), np.radians(secondary_deg)
    anterior, left, head = np.array([0.0, -1, 0]), np.array([1.0, 0, 0]), np.array([0.0, 0, 1])
    d = (np.cos(b)[:, None] * (np.cos(a)[:, None] * anterior + np.sin(a)[:, None] * left)
         + np.sin(b)[:, None] * head)
    lps_to_cbctcal = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])
    d = d @ lps_to_cbctcal.T
    return -np.asarray(sid, float)[:, None] * d, (np.asarray(sdd, float) - sid)[:, None] * d


def _xa(path, frames, **attrs):
    return _dicom(path, frames, Modality="XA", **attrs)


def test_dicom_positioner_geometry(tmp_path):
    """DICOM XA / XRF frames give their own orbit (no geometry flags): classic multi-frame with
    angle increments (relative, or steps with --dicom-increments steps), enhanced per-frame
    functional groups, one file per frame; each frame's source and panel where the standard's
    definitions put them (1e-9 mm)."""
    pytest.importorskip("pydicom")
    from pydicom.dataset import Dataset
    from pydicom.sequence import Sequence

    n = 8
    stack = np.stack([sample_counts(12, 16, seed=k) & 0xFFFF for k in range(n)])
    prim = -100.0 + 25.0 * np.arange(n)  # a rotational run, RAO 100 -> LAO 75
    sec = np.full(n, 10.0)
    base = ["--phantom", "cho24", "--i0", "1e5", "-q"]

    def check(src, out, primary, secondary, sid, sdd, *extra):
        r = run(["import", str(src), *base, "-o", str(out), *extra])
        assert r.exit_code == 0, r.output
        info = read_scan_info(out)
        ph = info.nominal.physical()
        s_ref, d_ref = dicom_standard_positions(primary, secondary, np.full(n, sid), np.full(n, sdd))
        np.testing.assert_allclose(ph["source_position"], s_ref, rtol=0, atol=1e-9)
        np.testing.assert_allclose(ph["detector_center"], d_ref, rtol=0, atol=1e-9)
        assert (info.nominal.detector.pitch_u, info.nominal.detector.pitch_v) == (0.4, 0.39)
        with h5py.File(out) as f:
            st = json.loads(f["import"].attrs["settings"])["geometry"]
        assert st["source"].startswith("dicom:") and "vendor_offsets_mm" not in st
        return st

    # classic XA multi-frame: the increments relative to the positioner angle (the default)
    kw = dict(PositionerMotion="DYNAMIC", PositionerPrimaryAngle=prim[0], PositionerSecondaryAngle=sec[0],
              DistanceSourceToPatient=785.0, DistanceSourceToDetector=1195.0, ImagerPixelSpacing=[0.39, 0.4])
    _xa(tmp_path / "rot.dcm", stack, PositionerPrimaryAngleIncrement=list(prim - prim[0]),
        PositionerSecondaryAngleIncrement=[0.0] * n, **kw)
    st = check(tmp_path / "rot.dcm", tmp_path / "rot.h5", prim, sec, 785.0, 1195.0)
    assert st["increments"] == "relative" and st["primary_angle_deg_range"] == [-100.0, 75.0]
    # the same run written as steps from frame to frame; read relative, it is refused with the hint
    steps = [0.0] + [25.0] * (n - 1)
    _xa(tmp_path / "steps.dcm", stack, PositionerPrimaryAngleIncrement=steps, **kw)
    check(tmp_path / "steps.dcm", tmp_path / "steps.h5", prim, np.full(n, 10.0), 785.0, 1195.0,
          "--dicom-increments", "steps")
    r = run(["import", str(tmp_path / "steps.dcm"), *base, "-o", str(tmp_path / "bad.h5")])
    assert r.exit_code == 2 and "try --dicom-increments steps" in r.output and "steps.dcm" in r.output, r.output
    # enhanced: per-frame Positioner Position Sequence, X-Ray Geometry in the shared groups
    per = []
    sec2 = np.linspace(-20.0, 25.0, n)
    for a, b in zip(prim, sec2):
        pp = Dataset()
        pp.PositionerPrimaryAngle, pp.PositionerSecondaryAngle = float(a), float(b)
        item = Dataset()
        item.PositionerPositionSequence = Sequence([pp])
        per.append(item)
    xg = Dataset()
    xg.DistanceSourceToIsocenter, xg.DistanceSourceToDetector = 750.0, 1200.0
    shared = Dataset()
    shared.XRayGeometrySequence = Sequence([xg])
    _xa(tmp_path / "enh.dcm", stack, PerFrameFunctionalGroupsSequence=Sequence(per),
        SharedFunctionalGroupsSequence=Sequence([shared]), ImagerPixelSpacing=[0.39, 0.4])
    st = check(tmp_path / "enh.dcm", tmp_path / "enh.h5", prim, sec2, 750.0, 1200.0)
    assert st["positioner_from"] == ["per-frame functional groups"]
    # one file per frame; a flag overrides one value (SDD) for every frame
    d = tmp_path / "frames"
    d.mkdir()
    for k in range(n):
        _xa(d / f"XA.{k + 1}.dcm", stack[k], PositionerPrimaryAngle=prim[k], PositionerSecondaryAngle=-5.0,
            DistanceSourceToPatient=800.0, DistanceSourceToDetector=1100.0, ImagerPixelSpacing=[0.39, 0.4])
    check(d, tmp_path / "files.h5", prim, np.full(n, -5.0), 800.0, 1300.0, "--sdd", "1300")
    # no distances in the files and no flag: one line naming the file and the flag
    _xa(tmp_path / "nodist.dcm", stack, PositionerPrimaryAngleIncrement=list(prim - prim[0]),
        PositionerPrimaryAngle=prim[0], ImagerPixelSpacing=[0.39, 0.4])
    r = run(["import", str(tmp_path / "nodist.dcm"), *base, "-o", str(tmp_path / "bad.h5")])
    assert r.exit_code == 2 and "give --sid" in r.output and "nodist.dcm" in r.output, r.output
    assert len(r.output.strip().splitlines()) == 1

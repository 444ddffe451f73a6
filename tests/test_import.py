"""cbctcal import: each format round trip (write a known array, import, compare values and geometry),
dark/flat correction, RTK XML geometry, bad input in one line, and the pipeline on an imported scan."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
import tifffile
from click.testing import CliRunner

from cbctcal.cli import main
from cbctcal.export import rtk_xml
from cbctcal.geometry import Detector, circular_orbit
from cbctcal.flex import FlexModel, perturb_orbit
from cbctcal.errors import CbctcalError
from cbctcal.importers import (
    GeometrySpec, ImportFormatError, ImportOptions, ImportResult, PhantomSpec, RawSpec, import_scan, orbit_from_rtk_xml,
    read_angles_file, read_rtk_geometry,
)
from cbctcal.io import iter_projections, read_scan_info
from cbctcal.phantom import load_phantom
from cbctcal.simulate import line_integrals

DET = Detector(40, 24, 2.0, 2.0)  # cols x rows
N = 6
PH = load_phantom("cho24")


@pytest.fixture(scope="module")
def li():
    """Noise-free line integrals of a small ideal scan (views x rows x cols) and its orbit."""
    orbit = circular_orbit(N, DET)
    return line_integrals(orbit, PH).astype(np.float32), orbit


def geo(**kw):
    base = dict(pitch_u=2.0, pitch_v=2.0, sid=1000.0, sdd=1536.0)
    return GeometrySpec(**{**base, **kw})


def projections(path):
    return np.concatenate([b for _, b in iter_projections(path)])


def run(args):
    return CliRunner().invoke(main, args, catch_exceptions=False)


# -- TIFF ------------------------------------------------------------------------------------

def test_multipage_tiff_line_integrals_round_trip(tmp_path, li):
    data, orbit = li
    tif = tmp_path / "proj.tif"
    tifffile.imwrite(tif, data)
    out = tmp_path / "scan.h5"
    s = import_scan([tif], out, PH, geo(), kind="line_integral")
    assert s.views == N and s.format == "tiff"
    info = read_scan_info(out)
    assert info.kind == "line_integral" and info.i0 is None and info.truth is None
    np.testing.assert_array_equal(projections(out), data)
    assert info.nominal.detector == DET
    np.testing.assert_allclose(info.nominal.params, orbit.params, atol=1e-12)
    assert info.phantom.name == "cho24"
    with h5py.File(out) as f:
        st = json.loads(f["import"].attrs["settings"])
    assert st["input"]["frames"] == N and st["geometry"]["source"] == "flags"


def test_tiff_folder_uint16_with_dark_and_flat(tmp_path, li):
    data, _ = li
    rng = np.random.default_rng(1)
    dark = 100 + rng.integers(0, 20, DET.shape).astype(float)
    gain = 20000 + 5000 * rng.random(DET.shape)  # flat - dark, per pixel
    raw = np.rint(dark + gain * np.exp(-data.astype(float))).astype(np.uint16)
    folder = tmp_path / "proj"
    folder.mkdir()
    for i in range(N):  # natural order: p2 before p10
        tifffile.imwrite(folder / f"p{[0, 1, 2, 10, 11, 12][i]}.tif", raw[i])
    tifffile.imwrite(tmp_path / "dark.tif", np.stack([np.rint(dark)] * 2).astype(np.uint16))
    tifffile.imwrite(tmp_path / "flat.tif", np.rint(dark + gain).astype(np.uint16))
    out = tmp_path / "scan.h5"
    r = run(["import", str(folder), "--phantom", "cho24", "--pitch", "2", "--sid", "1000", "--sdd", "1536",
             "--dark", str(tmp_path / "dark.tif"), "--flat", str(tmp_path / "flat.tif"), "-o", str(out), "--json"])
    assert r.exit_code == 0, r.output
    summary = json.loads(r.output)
    info = read_scan_info(out)
    i0 = np.median(np.rint(dark + gain) - np.rint(dark))
    assert info.kind == "intensity" and info.i0 == pytest.approx(i0) and summary["i0"] == pytest.approx(i0)
    expect = i0 * np.exp(-data)
    got = projections(out)
    assert np.abs(got / expect - 1).max() < 2e-3  # uint16 rounding of raw, dark and flat
    # line integrals recovered
    assert np.abs(-np.log(got / info.i0) - data).max() < 2e-3


def test_flips_and_explicit_angles(tmp_path, li):
    data, _ = li
    tif = tmp_path / "p.tif"
    tifffile.imwrite(tif, data)
    ang = tmp_path / "angles.txt"
    ang.write_text("# gantry angles\n" + "\n".join(str(a) for a in [5, 65, 125, 185, 245, 305]) + "\n")
    out = tmp_path / "scan.h5"
    import_scan([tif], out, PH, geo(angles_file=str(ang), origin=(-30.0, -20.0), detector_offset=(12.0, -3.0)),
                kind="line_integral", flip_rows=True)
    info = read_scan_info(out)
    np.testing.assert_array_equal(projections(out), data[:, ::-1, :])
    np.testing.assert_allclose(np.degrees(info.nominal.param("gantry")), [5, 65, 125, 185, 245, 305])
    np.testing.assert_allclose(info.nominal.param("proj_offset_x"), 12.0)
    np.testing.assert_allclose(info.nominal.param("proj_offset_y"), -3.0)
    assert (info.nominal.detector.origin_u, info.nominal.detector.origin_v) == (-30.0, -20.0)


def test_cw_direction_start_and_step(tmp_path, li):
    data, _ = li
    tif = tmp_path / "p.tif"
    tifffile.imwrite(tif, data)
    out = tmp_path / "scan.h5"
    import_scan([tif], out, PH, geo(start_deg=90.0, step_deg=2.0, direction=-1), kind="line_integral")
    np.testing.assert_allclose(np.degrees(read_scan_info(out).nominal.param("gantry")), 90 - 2.0 * np.arange(N))


# -- raw -------------------------------------------------------------------------------------

def test_raw_big_endian_float32_with_header_two_files(tmp_path, li):
    data, _ = li
    files = []
    for k, part in enumerate((data[:2], data[2:])):
        p = tmp_path / f"part{k}.raw"
        p.write_bytes(b"H" * 512 + part.astype(">f4").tobytes())
        files.append(p)
    out = tmp_path / "scan.h5"
    s = import_scan(files, out, PH, geo(), raw=RawSpec(DET.n_v, DET.n_u, "float32", "big", 512), kind="line_integral")
    assert s.files == 2 and s.views == N
    np.testing.assert_array_equal(projections(out), data)


def test_raw_with_a_header_before_every_frame(tmp_path, li):
    """File header, then each frame after a 64-byte header of its own (a time stamp, say)."""
    data, _ = li
    p = tmp_path / "scan.raw"
    body = b"".join(k.to_bytes(8, "little") * 8 + frame.astype("<f4").tobytes() for k, frame in enumerate(data))
    p.write_bytes(b"F" * 100 + body)
    out = tmp_path / "scan.h5"
    r = run(["import", str(p), "--phantom", "cho24", "--raw-shape", str(DET.n_v), str(DET.n_u), "--raw-dtype",
             "float32", "--raw-header", "100", "--raw-frame-header", "64", "--kind", "line-integral", "--pitch", "2",
             "--sid", "1000", "--sdd", "1536", "-o", str(out), "-q"])
    assert r.exit_code == 0, r.output
    assert read_scan_info(out).n_views == N
    np.testing.assert_array_equal(projections(out), data.astype(np.float32))
    # read without the per-frame header, the size does not add up: refused, one line, no file
    r = run(["import", str(p), "--phantom", "cho24", "--raw-shape", str(DET.n_v), str(DET.n_u), "--raw-dtype",
             "float32", "--raw-header", "100", "--kind", "line-integral", "--pitch", "2", "--sid", "1000", "--sdd",
             "1536", "-o", str(tmp_path / "bad.h5")])
    assert r.exit_code == 2 and "--raw-frame-header" in r.output and len(r.output.strip().splitlines()) == 1
    assert not (tmp_path / "bad.h5").exists()


def test_import_reports_progress(tmp_path, li, monkeypatch):
    """The library says the total once the inputs are open, then each chunk; the CLI draws a bar
    on a terminal (and nothing in a pipe, as every other test here runs)."""
    import io

    from cbctcal.cli.common import progress_bar

    data, _ = li
    tif = tmp_path / "p.tif"
    tifffile.imwrite(tif, data)
    calls = []
    import_scan([tif], tmp_path / "scan.h5", PH, geo(), kind="line_integral", chunk=4,
                progress=lambda n, total=None: calls.append((n, total)))
    assert calls[0] == (0, N) and sum(n for n, _ in calls) == N and all(t is None for _, t in calls[1:])

    class Tty(io.StringIO):
        def isatty(self):
            return True

    err = Tty()
    monkeypatch.setattr("sys.stderr", err)
    with progress_bar(None, "import", False) as adv:
        adv(0, total=N)
        adv(N)
    assert "import" in err.getvalue() and f"{N}/{N}" in err.getvalue()
    quiet = Tty()
    monkeypatch.setattr("sys.stderr", quiet)
    with progress_bar(None, "import", True) as adv:
        adv(0, total=N)
    assert quiet.getvalue() == ""


def test_raw_uint16_little_endian_intensity_with_i0(tmp_path, li):
    data, _ = li
    counts = np.rint(5e4 * np.exp(-data)).astype("<u2")
    p = tmp_path / "scan.bin"
    p.write_bytes(counts.tobytes())
    out = tmp_path / "scan.h5"
    r = run(["import", str(p), "--phantom", "cho24", "--raw-shape", str(DET.n_v), str(DET.n_u), "--i0", "5e4",
             "--pitch", "2", "--sid", "1000", "--sdd", "1536", "-o", str(out), "-q"])
    assert r.exit_code == 0, r.output
    info = read_scan_info(out)
    assert info.i0 == 5e4 and info.n_views == N
    np.testing.assert_array_equal(projections(out), counts.astype(np.float32))


def test_raw_of_the_wrong_size_is_refused_in_one_line(tmp_path, li):
    data, _ = li
    p = tmp_path / "scan.raw"
    p.write_bytes(data.astype("<f4").tobytes() + b"x")
    out = tmp_path / "scan.h5"
    r = CliRunner().invoke(main, ["import", str(p), "--phantom", "cho24", "--raw-shape", str(DET.n_v), str(DET.n_u),
                                  "--raw-dtype", "float32", "--kind", "line-integral", "--pitch", "2", "--sid",
                                  "1000", "--sdd", "1536", "-o", str(out)])
    assert r.exit_code == 2
    assert "is not a 0-byte header plus whole frames (24 x 40 float32" in r.output
    assert len(r.output.strip().splitlines()) == 1 and "Traceback" not in r.output
    assert not out.exists()
    with pytest.raises(ImportFormatError, match="needs --raw-shape"):
        import_scan([p], out, PH, geo(), kind="line_integral")


# -- HIS -------------------------------------------------------------------------------------

def his_bytes(frames: np.ndarray, *, marker=0x7000, header_size=68, image_header=32, type_code=4,
              file_size=None) -> bytes:
    """A HIS file: 68-byte file header, image header, uint16 frames (rows x cols)."""
    n, rows, cols = frames.shape
    body = frames.astype("<u2").tobytes()
    total = 68 + image_header + len(body)
    h = bytearray(68)
    h[0:2] = marker.to_bytes(2, "little")
    h[2:4] = header_size.to_bytes(2, "little")
    h[4:6] = (100).to_bytes(2, "little")
    h[6:10] = (total if file_size is None else file_size).to_bytes(4, "little")
    h[10:12] = image_header.to_bytes(2, "little")
    # RTK's HisImageIO: columns = BRY - ULY + 1, rows = BRX - ULX + 1
    for off, v in ((12, 1), (14, 1), (16, rows), (18, cols), (20, n), (22, 0), (32, type_code)):
        h[off:off + 2] = int(v).to_bytes(2, "little")
    h[24:32] = np.float64(66666.0).tobytes()
    return bytes(h) + b"\0" * image_header + body


def test_his_multiframe_and_single_frame_files(tmp_path, li):
    data, _ = li
    counts = np.rint(3e4 * np.exp(-data)).astype(np.uint16)
    (tmp_path / "a.his").write_bytes(his_bytes(counts[:4]))
    (tmp_path / "b.his").write_bytes(his_bytes(counts[4:5]))
    (tmp_path / "c.his").write_bytes(his_bytes(counts[5:6]))
    (tmp_path / "flat.his").write_bytes(his_bytes(np.full((3, DET.n_v, DET.n_u), 3e4, np.uint16)))
    out = tmp_path / "scan.h5"
    s = import_scan([tmp_path / "a.his", tmp_path / "b.his", tmp_path / "c.his"], out, PH, geo(),
                    flat=[tmp_path / "flat.his"])
    assert s.format == "his" and s.views == N and s.i0 == 3e4
    assert (read_scan_info(out).nominal.detector.n_u, read_scan_info(out).nominal.detector.n_v) == (DET.n_u, DET.n_v)
    np.testing.assert_allclose(projections(out), counts.astype(np.float32), rtol=1e-6)
    with h5py.File(out) as f:
        hdr = json.loads(f["import"].attrs["settings"])["input"]["header"]
    assert hdr["image_header_size"] == 32 and hdr["integration_time_us"] == 66666.0


@pytest.mark.parametrize("kw, msg", [
    (dict(marker=0x1234), "not a HIS file (file type marker 0x1234"),
    (dict(header_size=100), "unsupported HIS header size 100"),
    (dict(type_code=16), "HIS pixel type code 16 is not supported"),
])
def test_bad_his_headers_are_refused(tmp_path, kw, msg):
    p = tmp_path / "x.his"
    p.write_bytes(his_bytes(np.zeros((2, 8, 10), np.uint16), **kw))
    with pytest.raises(ImportFormatError, match=msg.replace("(", r"\(")):
        import_scan([p], tmp_path / "s.h5", PH, geo())


def test_truncated_his_is_refused(tmp_path):
    p = tmp_path / "x.his"
    p.write_bytes(his_bytes(np.zeros((2, 8, 10), np.uint16))[:-7])
    with pytest.raises(ImportFormatError, match="file truncated or damaged"):
        import_scan([p], tmp_path / "s.h5", PH, geo())


# -- RTK geometry ------------------------------------------------------------------------------

def test_rtk_xml_geometry_with_origin_and_spacing(tmp_path, li):
    data, _ = li
    true = perturb_orbit(circular_orbit(N, Detector(DET.n_u, DET.n_v, 2.0, 2.0, -41.0, -22.0), lateral_offset=5.0),
                         FlexModel.preset("carm"), seed=2)
    xml = tmp_path / "g.xml"
    xml.write_text(rtk_xml(true))
    tif = tmp_path / "p.tif"
    tifffile.imwrite(tif, data)
    out = tmp_path / "scan.h5"
    s = import_scan([tif], out, PH, GeometrySpec(pitch_u=2.0, pitch_v=2.0, origin=(-41.0, -22.0), rtk_xml=str(xml)),
                    kind="line_integral")
    assert s.geometry.startswith("rtk-xml:")
    nom = read_scan_info(out).nominal
    np.testing.assert_allclose(nom.matrices(), true.matrices(), rtol=1e-12, atol=1e-9)
    # without --origin the detector is centred on detector coordinate (0, 0)
    orbit, _ = orbit_from_rtk_xml(xml, Detector(DET.n_u, DET.n_v, 2.0, 2.0))
    assert orbit.detector.origin_u == pytest.approx(-39.0)


def test_rtk_xml_globals_persist_and_matrix_is_checked(tmp_path):
    xml = tmp_path / "g.xml"
    xml.write_text("""<?xml version="1.0"?>
<!DOCTYPE RTKGEOMETRY>
<RTKThreeDCircularGeometry version="3">
  <SourceToIsocenterDistance>1000</SourceToIsocenterDistance>
  <SourceToDetectorDistance>1500</SourceToDetectorDistance>
  <CollimationUInf>40</CollimationUInf>
  <Projection><GantryAngle>0</GantryAngle><ProjectionOffsetX>3</ProjectionOffsetX></Projection>
  <Projection><GantryAngle>90</GantryAngle></Projection>
  <Projection><GantryAngle>180</GantryAngle><sourcetoisocenterdistance>990</sourcetoisocenterdistance></Projection>
</RTKThreeDCircularGeometry>
""")
    table, mats, notes = read_rtk_geometry(xml)
    np.testing.assert_allclose(table[:, 0], [1000, 1000, 990])  # SID: global, then per projection
    np.testing.assert_allclose(table[:, 3], [3, 3, 3])  # a per-projection value stays in force (RTK reader)
    np.testing.assert_allclose(table[:, 2], [0, 90, 180])
    assert np.isnan(mats).all() and notes["ignored_elements"] == ["CollimationUInf"]
    bad = xml.read_text().replace("<GantryAngle>90</GantryAngle>", "<GantryAngle>90</GantryAngle><Matrix>"
                                  + " ".join(["1"] * 12) + "</Matrix>")
    xml.write_text(bad)
    with pytest.raises(ImportFormatError, match="projection 1's <Matrix> does not match its parameters"):
        orbit_from_rtk_xml(xml, DET)


@pytest.mark.parametrize("text, msg", [
    ("<RTKThreeDCircularGeometry version='3'><Projection>", "not well-formed XML"),
    ("<Other version='3'/>", "root element is <Other>"),
    ("<RTKThreeDCircularGeometry version='1'/>", "version '1' not supported"),
    ("<RTKThreeDCircularGeometry version='3'><SourceToIsocenterDistance>abc</SourceToIsocenterDistance>"
     "<Projection/></RTKThreeDCircularGeometry>", "holds 'abc', not a number"),
    ("<RTKThreeDCircularGeometry version='3'><SourceToIsocenterDistance>1000</SourceToIsocenterDistance>"
     "<Projection/></RTKThreeDCircularGeometry>", "parallel beam"),
    ("<RTKThreeDCircularGeometry version='3'/>", "holds no <Projection>"),
    ("<RTKThreeDCircularGeometry version='3'><RadiusCylindricalDetector>500</RadiusCylindricalDetector>"
     "<Projection/></RTKThreeDCircularGeometry>", "cylindrical detectors"),
])
def test_bad_rtk_xml_is_one_readable_error(tmp_path, text, msg):
    xml = tmp_path / "g.xml"
    xml.write_text(text)
    with pytest.raises(ImportFormatError, match=msg):
        orbit_from_rtk_xml(xml, DET)


def test_rtk_xml_written_by_rtk_itself(tmp_path, rtk, li):
    """A geometry file written by RTK's own XML writer imports to RTK's matrices."""
    import itk

    data, _ = li
    g = rtk.ThreeDCircularProjectionGeometry.New()
    for i in range(N):
        g.AddProjection(1000.0, 1536.0, 60.0 * i + 7.0, 2.5, -1.0, 0.3, -0.2, 0.7, 0.4)
    xml = tmp_path / "rtk.xml"
    w = rtk.ThreeDCircularProjectionGeometryXMLFileWriter.New()
    w.SetFilename(str(xml))
    w.SetObject(g)
    w.WriteFile()
    orbit, notes = orbit_from_rtk_xml(xml, DET)
    assert notes["projections_with_matrix"] == N
    for i in range(N):
        np.testing.assert_allclose(orbit.matrices_mm()[i], np.array(itk.array_from_matrix(g.GetMatrix(i))),
                                   rtol=1e-9, atol=1e-9)


# -- errors ------------------------------------------------------------------------------------

def test_bad_inputs_are_one_line_errors(tmp_path, li):
    data, _ = li
    bad_tif = tmp_path / "bad.tif"
    bad_tif.write_bytes(b"II*\x00" + b"\x07" * 50)
    rgb = tmp_path / "rgb.tif"
    tifffile.imwrite(rgb, np.zeros((8, 8, 3), np.uint8), photometric="rgb")
    good = tmp_path / "good.tif"
    tifffile.imwrite(good, data)
    other = tmp_path / "other.tif"
    tifffile.imwrite(other, data[:, :10, :])
    base = ["--phantom", "cho24", "--pitch", "2", "--sid", "1000", "--sdd", "1536", "-o", str(tmp_path / "o.h5")]
    cases = [
        ([str(tmp_path / "missing.tif")], "no such file"),
        ([str(bad_tif)], "not a readable TIFF file"),
        ([str(rgb)], "must be 2-D greyscale"),
        ([str(good), str(other)], "frames differ in size"),
        ([str(good), "--kind", "line-integral", "--flat", str(good)], "dark and flat fields apply to intensities"),
        ([str(good)], "give --i0 or a --flat"),
        ([str(good), "--i0", "1", "--flat", str(other)], "flat field is 10 x 40"),
        ([str(good), "--kind", "line-integral", "--angles", str(tmp_path / "nope.txt")], "angles file"),
        ([str(good), "--kind", "line-integral", "--rtk-geometry", str(good)], "--rtk-geometry gives the whole orbit"),
        ([str(tmp_path)], "folder holds no"),
    ]
    (tmp_path / "empty").mkdir()
    cases[-1] = ([str(tmp_path / "empty")], "folder holds no")
    for extra, msg in cases:
        r = CliRunner().invoke(main, ["import", *extra, *base])
        assert r.exit_code == 2, (extra, r.output)
        assert msg in r.output, (msg, r.output)
        assert len(r.output.strip().splitlines()) == 1 and "Traceback" not in r.output
    assert not (tmp_path / "o.h5").exists()


def test_truncated_multipage_tiff_is_refused_not_shortened(tmp_path, li):
    data, _ = li
    tif = tmp_path / "p.tif"
    tifffile.imwrite(tif, data)
    full = tif.read_bytes()
    for cut in (len(full) // 2, len(full) - 100):
        tif.write_bytes(full[:cut])
        r = CliRunner().invoke(main, ["import", str(tif), "--phantom", "cho24", "--kind", "line-integral", "--pitch",
                                      "2", "--sid", "1000", "--sdd", "1536", "-o", str(tmp_path / "o.h5")])
        assert r.exit_code == 2 and ("damaged TIFF" in r.output or "truncated" in r.output), r.output
        assert len(r.output.strip().splitlines()) == 1
    assert not (tmp_path / "o.h5").exists()


def test_angles_file_errors(tmp_path):
    p = tmp_path / "a.txt"
    p.write_text("0, 10\n20 x\n")
    with pytest.raises(ImportFormatError, match="line 2: 'x' is not a number"):
        read_angles_file(p)
    p.write_text("0 10 20\n")
    with pytest.raises(ImportFormatError, match="gives 3 angles for 6 projections"):
        geo(angles_file=str(p)).build(6, 4, 4)


def test_existing_output_is_not_clobbered(tmp_path, li):
    data, _ = li
    tif = tmp_path / "p.tif"
    tifffile.imwrite(tif, data)
    out = tmp_path / "scan.h5"
    out.write_text("keep")
    args = ["import", str(tif), "--phantom", "cho24", "--kind", "line-integral", "--pitch", "2", "--sid", "1000",
            "--sdd", "1536", "-o", str(out), "-q"]
    r = CliRunner().invoke(main, args)
    assert r.exit_code == 2 and "exists; use --force" in r.output and out.read_text() == "keep"
    assert CliRunner().invoke(main, args + ["--force"]).exit_code == 0
    assert read_scan_info(out).n_views == N


# -- the options' rules, in the library (cbctcal.importers.ImportOptions) ----------------------

def opts(tmp_path, **kw):
    """ImportOptions.from_options of a TIFF in tmp_path with flags geometry, ``kw`` overriding."""
    tif = tmp_path / "p.tif"
    if not tif.exists():
        tifffile.imwrite(tif, np.zeros((3, 8, 8), np.float32), photometric="minisblack")
    base = dict(files=[tif], output=tmp_path / "o.h5", phantom="cho24", pitch=2.0, sid=1000.0, sdd=1536.0)
    return ImportOptions.from_options(**{**base, **kw})


def refused(tmp_path, error, text, **kw):
    with pytest.raises(CbctcalError) as e:
        opts(tmp_path, **kw)
    assert type(e.value) is error and str(e.value) == text, (type(e.value), str(e.value))


RTK_WHOLE = "--rtk-geometry gives the whole orbit; drop --sid/--sdd/--start/--step/--angles/--detector-offset"
ONE_FILE = "give one geometry file: --rtk-geometry, --varian-xml, --scan-xml or --elekta-frames"
VENDOR_ANGLES = "--start/--step: the vendor's files give each frame's angle; override them with --angles FILE"


@pytest.mark.parametrize("extra", [dict(sid=1000.0), dict(sdd=1536.0), dict(angles_file="a.txt"), dict(step_deg=1.0),
                                   dict(start_deg=5.0), dict(detector_offset=(1.0, 0.0))])
def test_rtk_geometry_gives_the_whole_orbit(tmp_path, extra):
    refused(tmp_path, CbctcalError, RTK_WHOLE, **{"sid": None, "sdd": None, **extra, "rtk_geometry": "g.xml"})


def test_rtk_geometry_takes_a_zero_detector_offset_and_start(tmp_path):
    o = opts(tmp_path, sid=None, sdd=None, rtk_geometry="g.xml", detector_offset=(0.0, 0.0), start_deg=0.0)
    assert o.geometry.rtk_xml == "g.xml" and o.geometry.override_offset


@pytest.mark.parametrize("files", [dict(varian_xml="v.xml", scan_xml="s.xml"), dict(scan_xml="s.xml",
                                   elekta_frames="f.xml"), dict(rtk_geometry="g.xml", elekta_frames="f.xml")])
def test_one_geometry_file(tmp_path, files):
    refused(tmp_path, CbctcalError, ONE_FILE, sid=None, sdd=None, **files)


@pytest.mark.parametrize("extra", [dict(start_deg=10.0), dict(step_deg=1.0)])
def test_vendor_files_give_the_angles(tmp_path, extra):
    refused(tmp_path, CbctcalError, VENDOR_ANGLES, scan_xml="s.xml", **extra)
    o = opts(tmp_path, scan_xml="s.xml", angles_file="a.txt")  # --angles overrides them
    assert (o.geometry.vendor, o.geometry.vendor_xml, o.geometry.angles_file) == ("varian-probeam", "s.xml", "a.txt")


@pytest.mark.parametrize("lag, error, text", [
    ("abc", ImportFormatError, "--lag 'abc': give the coefficients as numbers a1[,a2...], e.g. 0.03,0.01"),
    ("0.5,0.6", ImportFormatError, None),
    ("-0.01", ImportFormatError, "--lag coefficients must be finite and >= 0, got -0.01"),
    ([0.001] * 65, ImportFormatError, "--lag takes 1 to 64 coefficients a1,a2,..., got 65"),
])
def test_lag_is_parsed_and_checked(tmp_path, lag, error, text):
    with pytest.raises(error) as e:
        opts(tmp_path, lag=lag)
    assert text is None or str(e.value) == text
    assert opts(tmp_path, lag="0.05, 0.02").corrections.lag == (0.05, 0.02)
    assert opts(tmp_path, lag=[0.05]).corrections.lag == (0.05,) and opts(tmp_path).corrections.lag is None


def test_raw_options_are_for_raw_files_only(tmp_path):
    tif = tmp_path / "p.tif"
    text = (f"--raw-shape, --raw-header: for raw files only, and {tif} is TIFF (its frame size and header come from "
            "the file; drop the option, or give --format raw)")
    refused(tmp_path, CbctcalError, text, raw_shape=(8, 8), raw_header=16)
    refused(tmp_path, CbctcalError, text.replace("--raw-shape, --raw-header", "--raw-frame-header"),
            raw_frame_header=4)
    o = opts(tmp_path, fmt="raw", raw_shape=(8, 8), raw_dtype="float32", raw_endian="big", raw_header=16)
    assert o.raw == RawSpec(8, 8, "float32", "big", 16, 0) and opts(tmp_path).raw is None


def test_the_output_is_checked_before_any_work(tmp_path):
    from cbctcal.io import FormatError

    (tmp_path / "o.h5").write_text("keep")
    refused(tmp_path, FormatError, f"{tmp_path / 'o.h5'} exists; use --force to overwrite it")
    assert opts(tmp_path, force=True).force
    with pytest.raises(FormatError, match="is the input"):
        opts(tmp_path, output=tmp_path / "p.tif", force=True)


def test_the_options_build_the_import(tmp_path):
    o = opts(tmp_path, kind="line-integral", direction="cw", origin=[-3.0, 4.0], phantom_tilt=(0.0, 0.0, 5.0),
             dark=[tmp_path / "d.tif"], lag=None, flip_cols=True)
    g = o.geometry
    assert (g.pitch_u, g.pitch_v, g.origin, g.sid, g.sdd, g.direction) == (2.0, 2.0, (-3.0, 4.0), 1000.0, 1536.0, -1)
    assert g.detector_offset == (0.0, 0.0) and not g.override_offset and g.vendor is None
    assert opts(tmp_path, pitch_v=1.5).geometry.pitch_v == 1.5
    c = o.corrections
    assert (c.kind, c.dark, c.flat, c.flip_rows, c.flip_cols) == ("line_integral", (tmp_path / "d.tif",), (), False, True)
    assert o.phantom == PhantomSpec(name="cho24", tilt_deg=(0.0, 0.0, 5.0))
    ph = o.phantom.load()
    assert ph.pose.tilt_deg == (0.0, 0.0, 5.0) and ph.pose.offset == PH.pose.offset
    with pytest.raises(TypeError):
        GeometrySpec(2.0, 2.0)  # keywords only


def test_run_returns_the_result_the_json_prints(tmp_path, li):
    data, _ = li
    tifffile.imwrite(tmp_path / "p.tif", data)
    res = opts(tmp_path, kind="line-integral").run()
    assert isinstance(res, ImportResult) and res.views == N and res.detector.cols == DET.n_u
    d = res.to_dict()
    assert list(d) == ["output", "views", "files", "format", "detector", "kind", "i0", "gantry_deg", "geometry",
                       "phantom", "value_range", "warnings"]
    assert d["detector"] == {"cols": 40, "rows": 24, "pitch_mm": [2.0, 2.0], "origin_mm": [-39.0, -23.0]}
    r = run(["import", str(tmp_path / "p.tif"), "--phantom", "cho24", "--kind", "line-integral", "--pitch", "2",
             "--sid", "1000", "--sdd", "1536", "-o", str(tmp_path / "o.h5"), "--force", "--json"])
    js = json.loads(r.output)
    assert js.pop("cbctcal_version") and js == d


# -- the imported scan works downstream --------------------------------------------------------

@pytest.mark.slow
def test_imported_scan_runs_detect_calibrate_reconstruct(tmp_path):
    """A simulated scan exported to TIFF and imported again gives the same detections, a calibration
    close to the truth and a reconstruction: detect, calibrate and reconstruct are unchanged."""
    from cbctcal.calibrate import calibrate_file
    from cbctcal.detect import detect_scan
    from cbctcal.io import write_bbs
    from cbctcal.grid import Volume
    from cbctcal.reconstruct import reconstruct_to_file
    from cbctcal.simulate import SimulationSettings, simulate_scan

    det = Detector(160, 160, 1.6, 1.6)
    nominal = circular_orbit(16, det)
    sim = tmp_path / "sim.h5"
    simulate_scan(sim, PH, nominal, FlexModel.preset("linac"), SimulationSettings(i0=1e5, seed=3, ss_sphere=4),
                  command="test")
    counts = projections(sim)
    tif = tmp_path / "proj.tif"
    tifffile.imwrite(tif, counts)
    scan = tmp_path / "scan.h5"
    import_scan([tif], scan, PH, GeometrySpec(pitch_u=1.6, pitch_v=1.6, sid=1000.0, sdd=1536.0), i0=1e5)
    det_sim, _ = detect_scan(read_scan_info(sim))
    det_imp, info = detect_scan(read_scan_info(scan))
    np.testing.assert_array_equal(det_imp.status, det_sim.status)
    np.testing.assert_allclose(det_imp.uv, det_sim.uv, atol=1e-9)
    write_bbs(tmp_path / "bbs.h5", det_imp, info)
    res = calibrate_file(tmp_path / "bbs.h5", tmp_path / "fm.h5").calibration
    truth = read_scan_info(sim).truth
    err = res.orbit.project(PH.world_bbs()) - truth.bb_uv
    assert np.sqrt(np.nanmean(err ** 2)) < 0.3  # px: the imported scan calibrates
    s = reconstruct_to_file(scan, tmp_path / "vol.h5", geometry=str(tmp_path / "fm.h5"),
                            volume=Volume.centred((24, 24, 24), 5.0))
    assert s.views == 16 and s.value_range_per_mm[1] > 0.01

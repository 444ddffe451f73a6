"""Issue 24 (hardening, round 2), the import side: items 1, 5, 6, 7, 10, 11 (import), 14, 15, 16.

Each test writes the vendor files itself (tests/imager_files.py) and asserts what ``cbctcal import``
now does: exit 2 with exactly one ``cbctcal: error:`` line (nothing written), or exit 0 with the
right answer and only ``cbctcal: warning:`` lines. Where a message says what RTK does, a slow test
checks it with itk-rtk itself. Item 14 runs the command in a subprocess: Python's own warnings only
reach a real stderr (under pytest they are caught)."""

from __future__ import annotations

import json
import subprocess
import sys
import warnings
from pathlib import Path

import h5py
import numpy as np
import pytest
import tifffile
from click.testing import CliRunner

from cbctcal.cli import main
from cbctcal.errors import CbctcalError
from cbctcal.importers import expand_inputs
from cbctcal.io import FormatError, iter_projections, read_scan_info
from cbctcal.validate import (
    LENGTH_MAX_MM, LINE_INTEGRAL_MAX, MAX_XML_BYTES, MAX_XML_DEPTH, ValidationError, check_orbit_values, load_xml,
)
from cbctcal.importers import varian

from .imager_files import sample_counts, write_dicom, write_his, write_hnc, write_hnd, write_xim

ROOT = Path(__file__).resolve().parents[1]
PHANTOM = ["--phantom", "cho24", "-q"]
FLAGS = ["--pitch", "0.4", "--sid", "1000", "--sdd", "1500"]
OBI_XML = ('<?xml version="1.0" encoding="utf-8"?><Acquisition><Geometry><CalibratedSAD>{sad}</CalibratedSAD>'
           '<CalibratedSID>{sdd}</CalibratedSID><CalibratedDetectorOffsetX>{offx}</CalibratedDetectorOffsetX>'
           '<CalibratedDetectorOffsetY>1.5</CalibratedDetectorOffsetY><DetectorPosLat>148</DetectorPosLat>'
           '<FanType>{fan}</FanType></Geometry></Acquisition>')
SCAN_XML = ('<?xml version="1.0"?><Scan><Acquisitions><Acquisition><SAD>1000</SAD><SID>1540</SID><Fan>{fan}</Fan>'
            '</Acquisition></Acquisitions></Scan>')


def run(*args):
    """The CLI in-process; stderr apart."""
    return CliRunner().invoke(main, [str(a) for a in args])


def one_error(r, *needles) -> str:
    """Exit 2, exactly one ``cbctcal: error:`` line and nothing else on stderr, no traceback; the
    needles in it. Returns the line."""
    assert r.exit_code == 2, (r.exit_code, r.output, r.exception)
    assert r.exception is None or isinstance(r.exception, SystemExit), repr(r.exception)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("cbctcal: error: "), r.stderr
    for n in needles:
        assert n in lines[0], (n, lines[0])
    return lines[0]


def ok(r) -> list[str]:
    """Exit 0; stderr only cbctcal's warning lines, which are returned."""
    assert r.exit_code == 0, (r.exit_code, r.output, r.exception)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert all(ln.startswith("cbctcal: warning: ") for ln in lines), r.stderr
    return lines


def cli(*args) -> subprocess.CompletedProcess:
    """The CLI in a subprocess: stderr exactly as a user sees it (Python's warnings included)."""
    return subprocess.run([sys.executable, "-m", "cbctcal", *map(str, args)], capture_output=True, text=True,
                          cwd=ROOT, timeout=300)


def projections(path) -> np.ndarray:
    return np.concatenate([b for _, b in iter_projections(path)])


def obi_scan(d: Path, *, fan="FullFan", sad=1000.0, sdd=1500.0, offx=-2.0, angles=(0.0, 10.0, 20.0, 30.0), pitch=(0.388, 0.388),
             shape=(24, 40)):
    """Varian OBI .hnd frames and their XML file."""
    d.mkdir()
    for k, a in enumerate(angles):
        write_hnd(d / f"Proj_{k:05d}.hnd", sample_counts(*shape, seed=k, hi=60000) % (1 << 20), angle=a, pitch=pitch)
    x = d.parent / f"{d.name}.xml"
    x.write_text(OBI_XML.format(sad=sad, sdd=sdd, offx=offx, fan=fan))
    return d, x


def xim_scan(d: Path, n=4):
    d.mkdir()
    for k in range(n):
        write_xim(d / f"Proj_{k:05d}.xim", sample_counts(16, 20, seed=k) % (1 << 20),
                  properties={"KVSourceRtn": 30.0 - 1.5 * k, "KVDetectorLat": -16.0, "KVDetectorLng": 0.0})
    return d


def his_scan(d: Path, n=4):
    d.mkdir()
    for k in range(n):
        write_his(d / f"{k + 1:05d}.his", sample_counts(16, 20, seed=k) & 0xFFFF)
    return d


def frame(seq, angle, u=1.0, v=0.5, *, angle_tag="GantryAngle", u_tag="UCentre", v_tag="VCentre"):
    parts = [f"<Seq>{seq}</Seq>", f"<{angle_tag}>{angle}</{angle_tag}>" if angle_tag else "",
             f"<{u_tag}>{u}</{u_tag}>" if u_tag else "", f"<{v_tag}>{v}</{v_tag}>" if v_tag else ""]
    return "<Frame>" + "".join(parts) + "</Frame>"


def frames_xml(path: Path, frames: str, wrap: int = 0) -> Path:
    path.write_text('<?xml version="1.0"?>' + "<a>" * wrap + "<ProjectionImages><Frames>" + frames
                    + "</Frames></ProjectionImages>" + "</a>" * wrap)
    return path


def rtk_xml(path: Path, sid=1000.0, sdd=1500.0, n=3, wrap: int = 0) -> Path:
    proj = "".join(f"<Projection><GantryAngle>{10 * k}</GantryAngle></Projection>" for k in range(n))
    inner = f"<SourceToIsocenterDistance>{sid}</SourceToIsocenterDistance>" \
            f"<SourceToDetectorDistance>{sdd}</SourceToDetectorDistance>" + "<a>" * wrap + "</a>" * wrap + proj
    path.write_text(f'<?xml version="1.0"?><RTKThreeDCircularGeometry version="3">{inner}</RTKThreeDCircularGeometry>')
    return path


def tiff_stack(path: Path, n=3, values=None) -> Path:
    a = (sample_counts(16, 20) & 0xFFFF).astype(np.uint16)[None].repeat(n, 0) if values is None else values
    tifffile.imwrite(path, a, photometric="minisblack")
    return path


# -- item 1: XML of any depth and size is one line -------------------------------------------------

def _deep_case(tmp_path: Path, kind: str, depth: int):
    """(import arguments, the XML file) with the XML ``kind`` nested ``depth`` deep."""
    deep = "<a>" * depth + "</a>" * depth
    if kind == "elekta":
        x = frames_xml(tmp_path / "_Frames.xml", "".join(frame(k + 1, 10 * k) for k in range(4)), wrap=depth)
        return [his_scan(tmp_path / "his"), "--elekta-frames", x, "--i0", "1e5"], x
    if kind == "obi":
        d, x = obi_scan(tmp_path / "obi")
        x.write_text(x.read_text().replace("</Geometry>", deep + "</Geometry>"))
        return [d, "--varian-xml", x, "--i0", "1e6"], x
    if kind == "scan":
        x = tmp_path / "Scan.xml"
        x.write_text(SCAN_XML.format(fan="HalfFan").replace("</Acquisition>", deep + "</Acquisition>"))
        return [xim_scan(tmp_path / "acq"), "--scan-xml", x, "--i0", "1e6"], x
    x = rtk_xml(tmp_path / "g.xml", wrap=depth)
    return [tiff_stack(tmp_path / "t.tif"), "--pitch", "0.4", "--rtk-geometry", x, "--i0", "1e5"], x


@pytest.mark.parametrize("kind", ["elekta", "obi", "scan", "rtk"])
def test_xml_nested_5000_deep_is_one_line(tmp_path, kind):
    """_Frames.xml nested 5 000 deep was a RecursionError traceback (the recursive end-order walk);
    every XML file cbctcal reads is now parsed with bounded depth: one line naming the file."""
    args, x = _deep_case(tmp_path, kind, 5000)
    out = tmp_path / "o.h5"
    one_error(run("import", *args, *PHANTOM, "-o", out), str(x), f"nested deeper than {MAX_XML_DEPTH} levels")
    assert not out.exists()
    shallow = tmp_path / "shallow"
    shallow.mkdir()
    args, x = _deep_case(shallow, kind, 10)
    if kind == "rtk":  # an RTK file's unknown element <a> is refused by name, as before
        one_error(run("import", *args, *PHANTOM, "-o", out), "unknown element <a>")
    else:  # 10 deep (and elements the readers do not look at) is fine
        ok(run("import", *args, *PHANTOM, "-o", out))


def test_xml_size_entities_and_element_count_are_bounded(tmp_path):
    """Bounded size (a file larger than any geometry file), no entity declarations (the billion
    laughs), bounded element count; the library's limits, and the CLI's one line for each."""
    his = his_scan(tmp_path / "his")
    big = tmp_path / "big_Frames.xml"
    with open(big, "w") as f:
        f.write('<?xml version="1.0"?><ProjectionImages><Frames>')
        f.write("<!-- padding -->" * (MAX_XML_BYTES // 16 + 1))
        f.write("</Frames></ProjectionImages>")
    one_error(run("import", his, "--elekta-frames", big, "--i0", "1e5", *PHANTOM, "-o", tmp_path / "o.h5"),
              str(big), "larger than any Elekta _Frames.xml")
    laughs = tmp_path / "laughs_Frames.xml"
    ents = "".join(f'<!ENTITY l{k} "{"&l%d;" % (k - 1) * 10 if k else "ha"}">' for k in range(10))
    laughs.write_text(f'<?xml version="1.0"?><!DOCTYPE P [{ents}]><P><Frame><GantryAngle>&l9;</GantryAngle></Frame></P>')
    one_error(run("import", his, "--elekta-frames", laughs, "--i0", "1e5", *PHANTOM, "-o", tmp_path / "o.h5"),
              str(laughs), "<!ENTITY")
    many = tmp_path / "many.xml"
    many.write_text("<r>" + "<e/>" * 5000 + "</r>")
    with pytest.raises(ValidationError, match="more than 1000 elements"):
        load_xml(many, "test file", max_elements=1000)
    assert len(load_xml(many, "test file")) == 5000
    with pytest.raises(ValidationError, match="at most"):
        load_xml(many, "test file", max_bytes=100)
    # RTK writes a DOCTYPE without entities: still read
    rtk = tmp_path / "rtk.xml"
    rtk.write_text('<?xml version="1.0"?>\n<!DOCTYPE RTKGEOMETRY>\n<RTKThreeDCircularGeometry version="3"/>')
    assert load_xml(rtk, "RTK geometry").tag == "RTKThreeDCircularGeometry"


# -- item 5: a folder of several formats -------------------------------------------------------------

MIXES = {"6 HND, 1 TIFF": ["hnd"] * 6 + ["tif"], "2 HND, 1 XIM": ["hnd", "hnd", "xim"],
         "2 HIS, 1 DICOM": ["his", "his", "dcm"], "1 XIM, 1 DICOM": ["xim", "dcm"], "2 HND, 1 HNC": ["hnd", "hnd", "hnc"]}


def _mixed_folder(d: Path, kinds) -> Path:
    d.mkdir()
    img = sample_counts(24, 40, hi=60000) % (1 << 20)
    for k, e in enumerate(kinds):
        p = d / f"p{k}.{e}"
        if e == "hnd":
            write_hnd(p, img, angle=10.0 * k)
        elif e == "hnc":
            write_hnc(p, img & 0xFFFF, angle=10.0 * k)
        elif e == "xim":
            write_xim(p, img, properties={"KVSourceRtn": 10.0 * k})
        elif e == "his":
            write_his(p, img & 0xFFFF)
        elif e == "dcm":
            pytest.importorskip("pydicom")
            write_dicom(p, img & 0xFFFF)
        else:
            tifffile.imwrite(p, (img & 0xFFFF).astype(np.uint16))
    return d


@pytest.mark.parametrize("counts", list(MIXES))
def test_folder_of_several_formats_is_refused_naming_the_counts(tmp_path, counts):
    """6 .hnd + 1 .tif (and hnd + xim, his + dcm, xim + dcm, hnd + hnc) imported one format's
    subset without a word; now refused, the counts per format named; --format takes one."""
    d = _mixed_folder(tmp_path / "mix", MIXES[counts])
    out = tmp_path / "o.h5"
    one_error(run("import", d, *FLAGS, "--i0", "1e5", *PHANTOM, "-o", out), str(d), f"2 formats ({counts})",
              "--format")
    assert not out.exists()
    fmt = {"HND": "hnd", "HIS": "his", "XIM": "xim"}[counts.split()[1].rstrip(",")]
    ok(run("import", d, "--format", fmt, *FLAGS, "--i0", "1e5", *PHANTOM, "-o", out))
    assert len(read_scan_info(out).nominal) == int(counts.split()[0])


def test_files_of_several_formats_given_one_by_one_are_refused(tmp_path):
    d = _mixed_folder(tmp_path / "mix", ["hnd", "hnd", "tif"])
    with pytest.raises(CbctcalError, match=r"holds projections of 2 formats \(2 HND, 1 TIFF\)"):
        expand_inputs([d])
    files = sorted(d.iterdir())
    one_error(run("import", *files, *FLAGS, "--i0", "1e5", *PHANTOM, "-o", tmp_path / "o.h5"),
              "2 formats (2 HND (p0.hnd, ...), 1 TIFF (p2.tif))")


# -- item 6: a compressed .hnd renamed .hnc ---------------------------------------------------------

def test_compressed_hnd_named_hnc_is_refused(tmp_path):
    """Read as uncompressed pixels (a garbage frame) before; the layout says which it is."""
    img = np.random.default_rng(0).integers(0, 1 << 30, (24, 40))  # 4-byte differences: larger than the .hnc
    hnd = write_hnd(tmp_path / "a.hnd", img)
    named = tmp_path / "a.hnc"
    named.write_bytes(hnd.read_bytes())
    assert named.stat().st_size > 512 + 2 * img.size  # (so the size alone did not refuse it)
    out = tmp_path / "o.h5"
    one_error(run("import", named, *FLAGS, "--i0", "1e9", *PHANTOM, "-o", out), str(named),
              "named .hnc", "laid out as a compressed .hnd", "--format hnd")
    assert not out.exists()
    ok(run("import", named, "--format", "hnd", *FLAGS, "--i0", "1e9", *PHANTOM, "-o", out))
    assert np.array_equal(projections(out)[0], img.astype(np.float32))
    # the other way: an uncompressed .hnc named .hnd
    hnc = write_hnc(tmp_path / "b.hnc", sample_counts(24, 40) & 0xFFFF)
    named = tmp_path / "b.hnd"
    named.write_bytes(hnc.read_bytes())
    with pytest.raises(CbctcalError, match="laid out as an uncompressed .hnc"):
        varian.open_hnd(named)
    # a true .hnc with bytes after its pixels is still an .hnc (recorded, as before)
    extra = tmp_path / "c.hnc"
    extra.write_bytes(hnc.read_bytes() + b"\0" * 16)
    assert varian.open_hnc(extra).meta["trailing_bytes"] == 16


# -- item 7: a misspelt or missing frame element, unknown fan values ----------------------------------

def test_elekta_frame_with_a_misspelt_or_missing_element_is_refused(tmp_path):
    """<GantryAngel> in one frame gave it the previous frame's angle (150 -> 120 deg read as 150);
    a frame must now give GantryAngle, UCentre and VCentre, and a near miss is named."""
    his = his_scan(tmp_path / "his")
    x = tmp_path / "_Frames.xml"
    base = ["import", his, "--elekta-frames", x, "--i0", "1e5", *PHANTOM, "-o", tmp_path / "o.h5"]
    frames_xml(x, frame(1, 150) + frame(2, 120, angle_tag="GantryAngel") + frame(3, 90) + frame(4, 60))
    one_error(run(*base), str(x), "<Frame> 2 (Seq 2)", "<GantryAngel>", "did you mean <GantryAngle>?")
    frames_xml(x, frame(1, 150) + frame(2, 120) + frame(3, 90, u_tag=None) + frame(4, 60))
    one_error(run(*base), "<Frame> 3 (Seq 3) gives no <UCentre>", "previous frame's value")
    frames_xml(x, frame(1, 150) + frame(2, 120, v_tag="VCenter") + frame(3, 90) + frame(4, 60))
    one_error(run(*base), "<VCenter>", "did you mean <VCentre>?")
    # RTK's spellings of anonymised files are accepted; the angles are each frame's own
    frames_xml(x, frame(1, 150, angle_tag="antryAngle") + frame(2, 120, angle_tag="Gantryngle", u_tag="Uentre")
               + frame(3, 90, v_tag="Ventre") + frame(4, 60, angle_tag="Angle"))
    ok(run(*base))
    g = read_scan_info(tmp_path / "o.h5").nominal.rtk_degrees()["gantry"]
    np.testing.assert_allclose(g, [150, 120, 90, 60])


def test_unknown_fan_values_are_refused(tmp_path):
    """OBI FanType 'QuarterFan' and Scan.xml Fan 'Wide' were read as full fan: refused."""
    d, x = obi_scan(tmp_path / "obi", fan="QuarterFan")
    one_error(run("import", d, "--varian-xml", x, "--i0", "1e6", *PHANTOM, "-o", tmp_path / "o.h5"),
              str(x), "<FanType> holds 'QuarterFan'", "HalfFan, FullFan")
    acq = xim_scan(tmp_path / "acq")
    sx = tmp_path / "Scan.xml"
    sx.write_text(SCAN_XML.format(fan="Wide"))
    one_error(run("import", acq, "--scan-xml", sx, "--i0", "1e6", *PHANTOM, "-o", tmp_path / "o.h5"),
              str(sx), "<Fan> holds 'Wide'")
    for fan in ("FullFan", "halffan"):  # case-insensitive, as RTK compares it
        sx.write_text(SCAN_XML.format(fan=fan))
        ok(run("import", acq, "--scan-xml", sx, "--i0", "1e6", *PHANTOM, "-o", tmp_path / f"{fan}.h5"))


def test_half_fan_with_white_space_is_read_as_half_fan_with_a_warning(tmp_path):
    """<FanType> HalfFan\\n</FanType>: cbctcal read a half fan (148 mm from RTK's full fan) without
    a word; it still reads a half fan (the file means it) and says that RTK reads a full fan."""
    d, x = obi_scan(tmp_path / "obi", fan=" HalfFan\n")
    out = tmp_path / "o.h5"
    warns = ok(run("import", d, "--varian-xml", x, "--i0", "1e6", *PHANTOM, "-o", out))
    assert len(warns) == 1 and "read as HalfFan" in warns[0] and "RTK's VarianObiGeometryReader" in warns[0]
    assert "full fan (-2 mm, 148 mm apart)" in warns[0], warns[0]
    t = read_scan_info(out).nominal.rtk_degrees()
    np.testing.assert_allclose(t["proj_offset_x"], -2.0 + 148.0)


def test_rtk_reads_a_white_space_fan_as_full_fan(tmp_path, rtk):
    """What the warning says RTK does, checked with RTK's reader (and the plain HalfFan agrees)."""
    for fan, want in ((" HalfFan\n", -2.0), ("HalfFan", 146.0), ("QuarterFan", -2.0)):
        d, x = obi_scan(tmp_path / f"obi{len(fan)}{fan.strip()}", fan=fan)
        g = rtk.VarianObiGeometryReader.New()
        g.SetXMLFileName(str(x))
        g.SetProjectionsFileNames([str(p) for p in sorted(d.iterdir())])
        g.UpdateOutputData()
        assert list(g.GetGeometry().GetProjectionOffsetsX()) == [want] * 4, fan


def test_rtk_keeps_the_previous_angle_of_a_misspelt_frame(tmp_path, rtk):
    x = frames_xml(tmp_path / "_Frames.xml", frame(1, 150) + frame(2, 120, angle_tag="GantryAngel"))
    g = rtk.ElektaXVI5GeometryXMLFileReader.New()
    g.SetFilename(str(x))
    g.GenerateOutputInformation()
    np.testing.assert_allclose(np.degrees(list(g.GetGeometry().GetGantryAngles())), [150, 150])


# -- item 10: the header values every later command refuses -------------------------------------------

def _case10(tmp_path: Path, case: str):
    if case == "pitch inf":
        d, x = obi_scan(tmp_path / "obi", pitch=(float("inf"),) * 2)
    elif case == "pitch 1e30":
        d, x = obi_scan(tmp_path / "obi", pitch=(1e30, 1e30))
    elif case == "SID 1e300":
        d, x = obi_scan(tmp_path / "obi", sad=1e300, sdd=1e301)  # (SID < SDD: not refused before)
    elif case == "offset 1e9":
        d, x = obi_scan(tmp_path / "obi", offx=1e9)
    elif case == "angles 1e12":
        d, x = obi_scan(tmp_path / "obi", angles=[1e12 + k for k in range(4)])
    elif case == "UCentre 1e9":
        x = frames_xml(tmp_path / "_Frames.xml", "".join(frame(k + 1, 10 * k, u=1e9) for k in range(4)))
        return [his_scan(tmp_path / "his"), "--elekta-frames", x, "--i0", "1e5"]
    elif case == "RTK SDD < SID":
        return [tiff_stack(tmp_path / "t.tif"), "--pitch", "0.4", "--rtk-geometry", rtk_xml(tmp_path / "g.xml", 1500,
                                                                                              1000), "--i0", "1e5"]
    else:  # RTK SID 1e300
        return [tiff_stack(tmp_path / "t.tif"), "--pitch", "0.4", "--rtk-geometry", rtk_xml(tmp_path / "g.xml", 1e300,
                                                                                              1500), "--i0", "1e5"]
    return [d, "--varian-xml", x, "--i0", "1e6"]


CASES10 = {"pitch inf": ["pixel pitch u", "got inf", "frames' headers"],
           "pitch 1e30": ["pixel pitch u", "<= 1000, got 1e+30"],
           "SID 1e300": ["frame 0 (Proj_00000.hnd)", "SID is 1e+300 mm", "outside (0, 100000] mm"],
           "offset 1e9": ["frame 0 (Proj_00000.hnd)", "panel offset x is 1e+09 mm", "beyond the +-100000 mm"],
           "angles 1e12": ["frame 0 (Proj_00000.hnd)", "gantry angle is 1e+12 deg"],
           "UCentre 1e9": ["frame 0 (00001.his)", "panel offset x is -1e+09 mm"],
           "RTK SDD < SID": ["projection 0", "need 0 < SID < SDD", "SID 1500 mm, SDD 1000 mm"],
           "RTK SID 1e300": ["projection 0", "SID is 1e+300 mm"]}


@pytest.mark.parametrize("case", list(CASES10))
def test_import_refuses_what_every_later_command_refuses(tmp_path, case):
    """Header and geometry-file values the readers of a scan refuse (pitch inf or 1e30, SID 1e300,
    panel offset 1e9, angles 1e12, UCentre 1e9) and RTK XML with SDD < SID were imported (exit 0)
    into a scan no later command reads; import now applies the readers' own limits."""
    out = tmp_path / "o.h5"
    one_error(run("import", *_case10(tmp_path, case), *PHANTOM, "-o", out), *CASES10[case])
    assert not out.exists()


def test_import_and_the_readers_share_one_validation(tmp_path):
    """The limits import applies are the ones a scan's reader applies (one function): a scan file
    edited past them is refused in the same words."""
    d, x = obi_scan(tmp_path / "obi")
    out = tmp_path / "o.h5"
    ok(run("import", d, "--varian-xml", x, "--i0", "1e6", *PHANTOM, "-o", out))
    with h5py.File(out, "r+") as f:
        f["geometry/proj_offset_x"][2] = 1e9
    with pytest.raises(FormatError, match=r"view 2: /geometry/proj_offset_x is 1e\+09 mm, beyond the \+-100000 mm"):
        read_scan_info(out)
    with pytest.raises(ValidationError, match="need 0 < SID < SDD"):
        check_orbit_values({"sid": [1000.0], "sdd": [900.0]}, "t", sdd_beyond_sid=True)
    check_orbit_values({"sid": [LENGTH_MAX_MM - 1], "sdd": [LENGTH_MAX_MM]}, "t", sdd_beyond_sid=True)


def test_flat_field_i0_beyond_what_a_scan_holds_is_refused(tmp_path):
    """I0 from a flat field whose values pass any panel's (DICOM RescaleSlope 1e20): refused at
    import as the scan's reader would refuse its i0."""
    pytest.importorskip("pydicom")
    img = sample_counts(12, 16) & 0xFFFF
    write_dicom(tmp_path / "p.dcm", img)
    write_dicom(tmp_path / "flat.dcm", np.full_like(img, 40000), RescaleSlope=1e20, RescaleIntercept=0.0)
    one_error(run("import", tmp_path / "p.dcm", "--flat", tmp_path / "flat.dcm", "--sid", "1000", "--sdd", "1500",
                  *PHANTOM, "-o", tmp_path / "o.h5"), "I0 (the flat field's median counts", "got 4e+24")


# -- item 11: line integrals no line integral can be ------------------------------------------------

def test_counts_imported_as_line_integrals_are_refused(tmp_path):
    """Raw counts (values in the thousands) were imported with --kind line-integral at exit 0."""
    li = ["--kind", "line-integral", *FLAGS, *PHANTOM]
    counts = tiff_stack(tmp_path / "counts.tif")
    one_error(run("import", counts, *li, "-o", tmp_path / "o.h5"), "projection 0 (counts.tif)",
              "is no line integral", "--kind intensity")
    neg = tiff_stack(tmp_path / "neg.tif", values=np.full((3, 16, 20), -3.0, np.float32))  # I = 20 x I0
    one_error(run("import", neg, *li, "-o", tmp_path / "o.h5"), "median value -3", "brighter than e x the bare beam")
    assert not (tmp_path / "o.h5").exists()
    good = np.random.default_rng(1).uniform(0, 4, (3, 16, 20)).astype(np.float32)
    ok(run("import", tiff_stack(tmp_path / "good.tif", values=good), *li, "-o", tmp_path / "good.h5"))
    hot = good.copy()
    hot[0, :2, :] = 5000.0  # a few hot rows: a warning, not a refusal
    warns = ok(run("import", tiff_stack(tmp_path / "hot.tif", values=hot), *li, "-o", tmp_path / "hot.h5"))
    assert any("40 line-integral pixels" in w and f"{LINE_INTEGRAL_MAX:.3g}]" in w for w in warns), warns


# -- item 14: nothing on stderr but cbctcal's own lines ------------------------------------------------

def test_no_python_warnings_before_the_error_line(tmp_path):
    """An .hnd angle of inf (a RuntimeWarning from the angle checks), a DICOM RescaleSlope of 1e300
    (an overflow in the correction), pydicom's warning for NumberOfFrames 0 (at exit 0): stderr
    now holds cbctcal's lines only (a real process: Python's warnings included)."""
    d, x = obi_scan(tmp_path / "obi", angles=[0.0, 10.0, float("inf"), 30.0])
    r = cli("import", d, "--varian-xml", x, "--i0", "1e6", *PHANTOM, "-o", tmp_path / "a.h5")
    assert r.returncode == 2 and r.stderr.splitlines() == [
        f"cbctcal: error: varian-obi geometry ({x}): frame 2 (Proj_00002.hnd): the gantry angle is inf, not a finite "
        "number"], r.stderr
    pytest.importorskip("pydicom")
    img = sample_counts(12, 16) & 0xFFFF
    write_dicom(tmp_path / "slope.dcm", img, RescaleSlope=1e300, RescaleIntercept=0.0)
    r = cli("import", tmp_path / "slope.dcm", "--sid", "1000", "--sdd", "1500", "--i0", "1e6", *PHANTOM,
            "-o", tmp_path / "b.h5")
    assert r.returncode == 2 and len(r.stderr.splitlines()) == 1, r.stderr
    assert r.stderr.startswith("cbctcal: error: ") and "RescaleSlope 1e+300" in r.stderr and "float32" in r.stderr
    write_dicom(tmp_path / "nf0.dcm", img, NumberOfFrames=0)
    r = cli("import", tmp_path / "nf0.dcm", "--sid", "1000", "--sdd", "1500", "--i0", "1e6", *PHANTOM,
            "-o", tmp_path / "c.h5")
    assert r.returncode == 0 and r.stderr.splitlines() == [
        "cbctcal: warning: nf0.dcm: NumberOfFrames 0 (invalid: at least 1); its pixel data is one frame, read as one "
        "(as pydicom reads it)"], r.stderr
    assert np.array_equal(projections(tmp_path / "c.h5")[0], img.astype(np.float32))


def test_dicom_frame_count_zero_with_more_data_is_refused(tmp_path):
    pytest.importorskip("pydicom")
    stack = np.stack([sample_counts(12, 16, seed=k) & 0xFFFF for k in range(3)])
    write_dicom(tmp_path / "nf0.dcm", stack, NumberOfFrames=0)
    one_error(run("import", tmp_path / "nf0.dcm", "--sid", "1000", "--sdd", "1500", "--i0", "1e6", *PHANTOM,
                  "-o", tmp_path / "o.h5"), "NumberOfFrames 0", "1152 bytes of pixel data, not one 12 x 16 frame")


def test_readers_raise_no_python_warnings(tmp_path):
    """In-process (the library): the same inputs raise no Python warning at all."""
    pytest.importorskip("pydicom")
    d, x = obi_scan(tmp_path / "obi", angles=[0.0, 10.0, float("inf"), 30.0])
    img = sample_counts(12, 16) & 0xFFFF
    write_dicom(tmp_path / "slope.dcm", img, RescaleSlope=1e300, RescaleIntercept=0.0)
    write_dicom(tmp_path / "nf0.dcm", img, NumberOfFrames=0)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        one_error(run("import", d, "--varian-xml", x, "--i0", "1e6", *PHANTOM, "-o", tmp_path / "a.h5"))
        one_error(run("import", tmp_path / "slope.dcm", "--sid", "1000", "--sdd", "1500", "--i0", "1e6", *PHANTOM,
                      "-o", tmp_path / "b.h5"))
        ok(run("import", tmp_path / "nf0.dcm", "--sid", "1000", "--sdd", "1500", "--i0", "1e6", *PHANTOM,
               "-o", tmp_path / "c.h5"))
    assert not caught, [f"{w.category.__name__}: {w.message}" for w in caught]


# -- item 15: what is true of RTK and an empty .xim -----------------------------------------------------

def test_empty_xim_warning_says_what_rtk_does(tmp_path):
    """The warning said 'as RTK's geometry reader skips them'; RTK 2.7 cannot read such a file."""
    acq = xim_scan(tmp_path / "acq")
    write_xim(acq / "Proj_00009.xim", None)
    sx = tmp_path / "Scan.xml"
    sx.write_text(SCAN_XML.format(fan="HalfFan"))
    warns = ok(run("import", acq, "--scan-xml", sx, "--i0", "1e6", *PHANTOM, "-o", tmp_path / "o.h5"))
    assert warns == ["cbctcal: warning: 1 empty frames (0 x 0 XIM) skipped: Proj_00009.xim; RTK 2.7 cannot read such "
                     "a file at all (its XimImageIO refuses a 0 x 0 image, and its ProBeam geometry reader then fails "
                     "on the whole list): leave them out of the file list to read the scan with RTK"], warns
    assert len(read_scan_info(tmp_path / "o.h5").nominal) == 4


def test_rtk_cannot_read_an_empty_xim(tmp_path, rtk, itk_mod):
    """The warning's claim, checked: RTK's XimImageIO refuses the file, and its ProBeam geometry
    reader fails on a list that holds it (and reads the list without it)."""
    acq = xim_scan(tmp_path / "acq")
    empty = write_xim(acq / "Proj_00009.xim", None)
    assert not rtk.XimImageIO.New().CanReadFile(str(empty))
    assert rtk.XimImageIO.New().CanReadFile(str(acq / "Proj_00000.xim"))
    with pytest.raises(RuntimeError):
        itk_mod.imread(str(empty))
    sx = tmp_path / "Scan.xml"
    sx.write_text(SCAN_XML.format(fan="HalfFan"))
    files = [str(p) for p in sorted(acq.iterdir())]
    for names, fails in ((files, True), ([f for f in files if f != str(empty)], False)):
        g = rtk.VarianProBeamGeometryReader.New()
        g.SetXMLFileName(str(sx))
        g.SetProjectionsFileNames(names)
        if fails:
            with pytest.raises(RuntimeError, match="Could not create IO object"):
                g.UpdateOutputData()
        else:
            g.UpdateOutputData()
            assert len(g.GetGeometry().GetGantryAngles()) == 4


# -- item 16: .hnd sizes RTK decodes whole; .his bytes after the frames ---------------------------------

def test_hnd_one_more_than_a_multiple_of_four_is_read(tmp_path):
    """397 x 302 ((rows - 1) x cols = 119 497 = 4 x 29 874 + 1) was refused as 'RTK leaves the last
    pixels undefined'; its lookup table codes every difference: read, every pixel right."""
    img = sample_counts(302, 397, seed=3)
    p = write_hnd(tmp_path / "Proj_00000.hnd", img, angle=0.0)
    assert (396 * 302) % 4 != 1 and (301 * 397) % 4 == 1
    assert np.array_equal(varian.read_hnd(p).astype(np.int64), img & 0xFFFFFFFF)
    out = tmp_path / "o.h5"
    ok(run("import", p, *FLAGS, "--i0", "1e9", *PHANTOM, "-o", out))
    assert projections(out).shape == (1, 302, 397)
    # remainders 2 and 3 leave pixels the table does not code: still refused, saying why
    for nx, ny, r in ((5, 3, 2), (3, 2, 3)):
        q = write_hnd(tmp_path / f"r{r}.hnd", sample_counts(ny, nx))
        with pytest.raises(CbctcalError, match=f"is {r} more than a multiple of 4"):
            varian.open_hnd(q)
    # the last difference is used: a file that lacks any of its bytes is truncated
    b = p.read_bytes()
    (tmp_path / "short.hnd").write_bytes(b[:-1])
    with pytest.raises(CbctcalError, match="truncated"):
        varian.open_hnd(tmp_path / "short.hnd")


def test_rtk_decodes_remainder_one_whole_and_not_two(tmp_path, itk_mod):
    for nx, ny, whole in ((397, 302, True), (9, 2, True), (5, 3, False), (7, 3, False)):
        img = sample_counts(ny, nx, seed=1)
        p = write_hnd(tmp_path / f"{nx}x{ny}.hnd", img)
        theirs = itk_mod.array_from_image(itk_mod.imread(str(p))).astype(np.int64)
        assert np.array_equal(theirs, img & 0xFFFFFFFF) == whole, (nx, ny)
        if whole:
            assert np.array_equal(varian.read_hnd(p).astype(np.int64), theirs)


def test_his_with_bytes_after_its_frames_is_read_with_a_warning(tmp_path):
    """Refused as 'truncated or damaged' before; RTK reads the header's frames: so does cbctcal,
    and says so (and when the bytes are whole frames, that the frame count may be short)."""
    img = sample_counts(16, 20) & 0xFFFF
    odd = write_his(tmp_path / "odd.his", img, extra=b"\1" * 7)
    whole = write_his(tmp_path / "whole.his", img, extra=bytes(2 * img.size))
    out = tmp_path / "o.h5"
    warns = ok(run("import", odd, *FLAGS, "--i0", "1e5", *PHANTOM, "-o", out))
    assert warns == ["cbctcal: warning: odd.his has 7 bytes after its 1 frame(s), read as its header says (as RTK's "
                     "HisImageIO reads it)"], warns
    assert np.array_equal(projections(out)[0], img.astype(np.float32))
    warns = ok(run("import", whole, *FLAGS, "--i0", "1e5", *PHANTOM, "-o", tmp_path / "w.h5"))
    assert "1 more whole frame(s) of 16 x 20: is its frame count (1) right?" in warns[0], warns
    d = tmp_path / "many"
    d.mkdir()
    for k in range(3):
        write_his(d / f"{k}.his", img, extra=b"\0" * 4)
    warns = ok(run("import", d, *FLAGS, "--i0", "1e5", *PHANTOM, "-o", tmp_path / "m.h5"))
    assert len(warns) == 1 and "0.his has 4 bytes" in warns[0] and "(and 2 more file(s) alike)" in warns[0], warns
    short = tmp_path / "short.his"
    short.write_bytes(odd.read_bytes()[:-20])
    one_error(run("import", short, *FLAGS, "--i0", "1e5", *PHANTOM, "-o", tmp_path / "s.h5"), "truncated")
    with h5py.File(out) as f:
        assert json.loads(f["import"].attrs["settings"])["input"]["header"]["trailing_bytes"] == 7


def test_rtk_reads_the_frames_of_a_his_with_bytes_after_them(tmp_path, itk_mod):
    img = sample_counts(16, 20, seed=2) & 0xFFFF
    for extra in (b"\1" * 7, bytes(2 * img.size)):
        p = write_his(tmp_path / f"t{len(extra)}.his", img, extra=extra)
        theirs = itk_mod.array_from_image(itk_mod.imread(str(p)))
        assert np.array_equal(theirs.reshape(img.shape), img)

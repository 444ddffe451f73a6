"""Benchmark of `cbctcal detect` against the simulator's truth (issue 3).

1. Accuracy of isolated BBs: bias and RMS (px) of the detected centres against /truth/bb_uv, for
   I0 in {1e4, 1e5, 1e6, noise-free}, default geometry (512^2 at 0.8 mm, SID 1000, SDD 1536),
   linac flexmap, 36 views.
2. Labels over full 360-view scans: "linac", "carm", and the phantom 10 mm off the isocentre and
   tilted 2 deg; wrong labels must be 0. Also merged/dropped counts and the detection time
   (issue 22: 360 projections of 512^2 in at most 10 s).
3. Stress (issue 15, "How it is measured"): a sampled design over panel in-plane rotation, phantom
   tilt about x and z, offset, turn about its axis, magnification, flexmap, full and 200 deg scans
   (any start, cw and ccw), I0 and blur, every level of every factor present. Detection is told
   only the phantom file (``detect --phantom cho24``), never the pose. Some cells are rendered by
   itk-rtk's analytic projector (``tests/rtk_render.py``, 3 x 3 rays per pixel) and brought in
   through ``cbctcal import`` from TIFF, as a user's scan. Per cell: views usable against the views
   that can be used (from the truth: ``camera.rule.view_rule`` on the BBs that are unmerged and
   wholly on the panel), wrong labels, centre error against the true projection, and end to end
   (detect -> calibrate refine) the held-out FOV-grid reprojection against the true orbit
   (``calib.orbit.accuracy``, as bench_calibrate). Then the speed line: detect on 360 x 512^2
   beside a named baseline measured in the same run (issue 22: <= 10 s wall), and a mirrored helix
   (360 x 512^2, columns flipped) refused within 2 x the unflipped scan's detect, same run.

Run: .venv/bin/python bench/bench_detect.py [--views-labels 360] [--views-accuracy 36] [--no-stress]
     .venv/bin/python bench/bench_detect.py --stress [--cells 60] [--rtk-cells 6] [--only 0,12] [--no-speed]
Section 3 with its defaults (60 cells, 6 by RTK) took 11 min of cells plus 1-1.5 min for the speed and mirrored lines on
the shared 2-core machine (load average 5-7), 17 min at load 10. Exit status 1 if a requirement is
not met.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cbctcal.detect import detect_scan
from cbctcal.geometry import Detector, circular_orbit
from cbctcal.flex import FlexModel
from cbctcal.measured import BB_FOUND, BB_MERGED, BB_MISSING, BB_OUTSIDE, BB_REJECTED
from cbctcal.phantom import Pose, load_phantom
from cbctcal.simulate import SimulationSettings, simulate_scan

DET = Detector(512, 512, 0.8, 0.8)


def wrong_label_mask(uv, status, truth, tol: float = 1.0) -> np.ndarray:
    """(N, M) found BBs whose centre is nearer another BB's true projection than its own, or farther
    than ``tol`` px from its own."""
    found = status == BB_FOUND
    d = np.linalg.norm(uv[:, :, None] - truth[:, None], axis=-1)
    own = np.einsum("njj->nj", d)
    other = np.where(np.eye(truth.shape[1], dtype=bool)[None], np.inf, d).min(2)
    return found & ((own > tol) | (other < own))


def wrong_labels(uv, status, truth, tol: float = 1.0) -> int:
    return int(wrong_label_mask(uv, status, truth, tol).sum())


def simulate(path, n, flex="linac", i0=1e5, noise=True, pose=None, seed=0):
    ph = load_phantom("cho24")
    if pose is not None:
        ph = ph.with_pose(pose)
    simulate_scan(path, ph, circular_orbit(n, DET), FlexModel.preset(flex),
                  SimulationSettings(i0=i0, noise=noise, seed=seed))
    return path


# ---------------------------------------------------------------------------------------------
# 3. Stress (issue 15): a sampled design, detection told only the phantom file
# ---------------------------------------------------------------------------------------------

REPO = Path(__file__).resolve().parents[1]
STRESS_SDD = 1536.0  # mm; the magnification sets the SID
#: Factor levels (issue 15). rot: the panel's in-plane rotation (deg), a flexmap eta offset the
#: nominal geometry does not know; tilt_x, tilt_z (deg) and spin (deg, about the phantom's own axis)
#: and offset (mm, on each of the axes drawn for the cell) place the phantom; mag = SDD / SID.
LEVELS: dict[str, tuple] = {
    "rot": (0.0, 3.0, 10.0, 45.0, 90.0, 180.0),
    "tilt_x": (0.0, 3.0, 6.0, 10.0),
    "tilt_z": (0.0, 3.0, 6.0, 10.0),
    "offset": (0.0, 15.0, 30.0),
    "spin": (0.0, 11.0, 15.0, 29.0),
    "mag": (1.2, 1.5, 2.5, 4.0),
    "flex": ("linac", "carm", "carmx3"),
    "arc": (360.0, 200.0),
    "i0": (1e4, 1e5),
    "blur": (0.0, 1.0),
    "panel": (320, 384, 448, 512),
}
#: The panel sees this much at the isocentre (the tube's length; the rings and their BBs span 104 mm).
FIELD_MM = 150.0
VIEWS = {360.0: 72, 200.0: 60}
#: Targets per cell (issue 15).
USABLE_FRACTION, CENTRE_RMS_PX, HELD_OUT_PX, WRONG_TOL_PX = 0.98, 0.03, 0.05, 2.0


@dataclass(frozen=True)
class Cell:
    index: int
    rot: float
    tilt_x: float
    tilt_z: float
    offset: tuple[float, float, float]
    spin: float
    mag: float
    flex: str
    arc: float
    start: float
    direction: int
    i0: float
    blur: float
    panel: int
    rtk: bool
    seed: int

    @property
    def offset_level(self) -> float:
        return float(np.max(np.abs(self.offset)))

    def level(self, factor: str):
        return self.offset_level if factor == "offset" else getattr(self, factor)

    def scan_text(self) -> str:
        return f"{self.arc:.0f} {'ccw' if self.direction > 0 else 'cw'}@{self.start:.0f}"

    def flexmap(self) -> FlexModel:
        f = FlexModel.preset("carm").scaled(3.0) if self.flex == "carmx3" else FlexModel.preset(self.flex)
        eta = f.channels["eta"].offset if "eta" in f.channels else 0.0
        return f.set("eta", offset=eta + self.rot)


def stress_design(n: int, n_rtk: int, seed: int = 15) -> list[Cell]:
    """``n`` cells; each factor's levels are spread evenly over the cells in a random order (every
    level present once ``n`` >= its number of levels). Cell 0 is a C-arm 200 deg short scan of a
    tilted (6 deg about x, 3 about z), off-centre (15 mm), turned (11 deg) phantom, rendered by RTK;
    ``n_rtk`` cells spread over the design are RTK-rendered."""
    rng = np.random.default_rng(seed)
    cols = {}
    for k, lev in LEVELS.items():
        idx = np.resize(np.arange(len(lev)), n)
        rng.shuffle(idx)
        cols[k] = idx
    for k, j in {"flex": 1, "arc": 1, "tilt_x": 2, "tilt_z": 1, "offset": 1, "spin": 1}.items():
        pos = np.flatnonzero(cols[k] == j)
        if pos.size:
            cols[k][[0, pos[0]]] = cols[k][[pos[0], 0]]
        else:
            cols[k][0] = j
    rtk = set(np.unique(np.round(np.linspace(0, n - 1, min(n_rtk, n))).astype(int)).tolist()) if n_rtk > 0 else set()
    cells = []
    for i in range(n):
        v = {k: LEVELS[k][cols[k][i]] for k in LEVELS}
        start = float(rng.integers(0, 360))
        direction = int(rng.choice([1, -1]))
        for _ in range(20):  # offset axes drawn again while less than a quarter of the views can be used
            signs = np.zeros(3)
            while not signs.any():
                signs = rng.choice([-1.0, 0.0, 1.0], 3)
            if i == 0:
                signs = np.array([1.0, 0.0, -1.0])
            c = Cell(i, v["rot"], v["tilt_x"], v["tilt_z"], tuple(float(x) + 0.0 for x in v["offset"] * signs),
                     v["spin"], v["mag"], v["flex"], v["arc"], start, direction, v["i0"], v["blur"],
                     int(v["panel"]), i in rtk, 1000 + i)
            if truth_usable(*cell_scene(c)[2:])[0].mean() >= 0.25:
                break
        cells.append(c)
    return cells


def cell_scene(cell: Cell):
    """(nominal orbit, flexmap, true orbit, phantom as placed, phantom as drawn) of a cell."""
    from cbctcal.flex import perturb_orbit
    from tests.rtk_render import pose_about_axis

    pitch = cell.mag * FIELD_MM / cell.panel
    det = Detector(cell.panel, cell.panel, pitch, pitch)
    nominal = circular_orbit(VIEWS[cell.arc], det, sid=STRESS_SDD / cell.mag, sdd=STRESS_SDD, arc_deg=cell.arc,
                             start_deg=cell.start, direction=cell.direction)
    flex = cell.flexmap()
    drawing = load_phantom("cho24")
    placed = drawing.with_pose(pose_about_axis(cell.offset, cell.tilt_x, cell.tilt_z, cell.spin))
    return nominal, flex, perturb_orbit(nominal, flex, cell.seed), placed, drawing


def truth_usable(orbit, placed, drawing, merge_gap: float | None = None):
    """From the truth: (N,) views that can be used and (N, M) BBs unmerged and wholly on the panel
    (:func:`cbctcal.detect.usable_from_truth`), counted by ``camera.rule.view_rule`` of the drawing's
    layout, the rule calibrate applies; ``merge_gap`` px (default detect's own)."""
    from cbctcal.camera.rule import view_rule
    from cbctcal.detect import DetectSettings, usable_from_truth

    s = DetectSettings() if merge_gap is None else DetectSettings(merge_gap=merge_gap)
    rule = view_rule(drawing.bb_labels, drawing.bb_positions)
    return usable_from_truth(orbit, placed.world_bbs(), placed.bb_diameters, rule, drawing.bb_labels, s)


def run_cell(cell: Cell, tmp: Path) -> dict:
    """Render (cbctcal simulate, or RTK + ``cbctcal import``), detect with the phantom file only,
    calibrate (refine), score against the truth. Returns the row."""
    from cbctcal.errors import CbctcalError
    from tests.rtk_render import read_truth, render_rtk_scan

    t0 = time.perf_counter()
    nominal, flex, true, placed, drawing = cell_scene(cell)
    if cell.rtk:
        scan = render_rtk_scan(tmp / f"cell{cell.index:02d}", true, nominal, placed, rays=3, i0=cell.i0,
                               seed=cell.seed, blur_px=cell.blur)
        bb_uv = read_truth(scan).bb_uv
    else:
        scan = tmp / f"cell{cell.index:02d}.h5"
        simulate_scan(scan, placed, nominal, flex, SimulationSettings(i0=cell.i0, blur_sigma_px=cell.blur,
                                                                      seed=cell.seed), force=True)
        bb_uv = true.project(placed.world_bbs())
    t1 = time.perf_counter()
    can, _ = truth_usable(true, placed, drawing)
    row = {"cell": cell.index, "src": "rtk" if cell.rtk else "sim", "views": len(nominal), "can": int(can.sum()),
           "ok": None, "wrong": None, "rms": None, "bias": None, "held": None, "error": "",
           "render_s": t1 - t0}
    try:
        det_, info = detect_scan(scan, phantom=load_phantom("cho24"))  # the file only, as for a real scan
    except CbctcalError as e:
        row["error"] = f"detect: {e}"
        row["ok"], row["wrong"] = 0, 0
        row["detect_s"] = time.perf_counter() - t1
        return row
    t2 = time.perf_counter()
    row["detect_s"] = t2 - t1
    wrong = wrong_label_mask(det_.uv, det_.status, bb_uv, WRONG_TOL_PX)
    right = (det_.status == BB_FOUND) & ~wrong
    e = (det_.uv - bb_uv)[right]
    row.update(ok=int(det_.view_ok.sum()), ok_and_can=int((det_.view_ok & can).sum()), wrong=int(wrong.sum()),
               found=int(right.sum()))
    if e.size:
        row["rms"] = float(np.sqrt(np.mean(e ** 2)))
        row["bias"] = float(np.abs(e.mean(0)).max())
    held_out(row, det_, info, drawing, true)
    row["calibrate_s"] = time.perf_counter() - t2
    return row


def held_out(row: dict, det, info, drawing, true) -> None:
    """calibrate refine of the detections (the phantom as drawn) and its held-out FOV-grid
    reprojection RMS against the true orbit into ``row["held"]`` (px), or the error into
    ``row["error"]``."""
    from cbctcal.calibrate import calibrate
    from cbctcal.errors import CbctcalError

    try:
        res = calibrate(det.uv, det.sigma, det.labels, drawing.world_bbs(), info.nominal, method="refine",
                        view_ok=det.view_ok, phantom=drawing, truth_orbit=true)
        row["held"] = float(res.accuracy.reprojection_px.rms)
    except CbctcalError as e:
        row["error"] = f"calibrate: {e}"


def judge(cell: Cell, row: dict) -> list[str]:
    """The targets a cell misses: U usable, W wrong labels, C centre RMS (I0 1e5), H held-out, E error."""
    miss = []
    if row["can"] and (row["ok"] or 0) < USABLE_FRACTION * row["can"]:
        miss.append("U")
    if row["wrong"]:
        miss.append("W")
    if cell.i0 >= 1e5 and not (row["rms"] is not None and row["rms"] <= CENTRE_RMS_PX):
        miss.append("C")
    if not (row["held"] is not None and row["held"] <= HELD_OUT_PX):
        miss.append("H")
    if row["error"]:
        miss.append("E")
    return miss


def _f(x, fmt):
    return "-" if x is None else format(x, fmt)


#: The speed line's targets (issue 22): detect of 360 x 512^2 in at most this many seconds wall, and a
#: mirrored helix refused in at most this many times the unflipped scan's detect.
SPEED_TARGET_S, MIRROR_TARGET_X = 10.0, 2.0


def speed_line(tmp: Path) -> bool:
    """detect on 360 x 512^2 (linac, I0 1e5, the phantom file only) against a named baseline
    measured in the same run: reading every frame and one 2-D Gaussian filter (sigma 2 px) of it.
    Then :func:`mirror_line`. True when both meet their targets."""
    from scipy import ndimage

    from cbctcal.io import iter_projections

    p = simulate(tmp / "speed.h5", 360, seed=13)
    t0 = time.perf_counter()
    for _, block in iter_projections(p):
        for frame in block:
            ndimage.gaussian_filter(frame, 2.0)
    base = time.perf_counter() - t0
    t0, c0 = time.perf_counter(), time.process_time()
    det_, _ = detect_scan(p, phantom=load_phantom("cho24"))
    dt, dc = time.perf_counter() - t0, time.process_time() - c0
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    ok = dt <= SPEED_TARGET_S
    print(f"speed: detect of 360 x 512^2 (linac, I0 1e5): {dt:.1f} s wall ({dc:.1f} s CPU), "
          f"{int(det_.view_ok.sum())}/360 views ok; baseline 'read + gaussian_filter(sigma 2) of every frame' "
          f"{base:.1f} s (detect = {dt / base:.1f} x baseline); load average {load:.1f}, {os.cpu_count()} CPUs -> "
          f"{'ok' if ok else 'SLOW'} (target <= {SPEED_TARGET_S:g} s)", flush=True)
    p.unlink()
    return mirror_line(tmp) and ok


def mirror_line(tmp: Path) -> bool:
    """A chiral phantom read out mirrored (the helix, example-bblist; 360 x 512^2, linac, I0 1e5,
    columns flipped) aligns in no view and is refused with the flip hint: the refusal's time against
    the unflipped scan's detect, measured in the same run (target <= ``MIRROR_TARGET_X`` x)."""
    import shutil

    import h5py

    from cbctcal.detect import MirroredPanelError

    ph = load_phantom("example-bblist")
    p = tmp / "helix.h5"
    simulate_scan(p, ph, circular_orbit(360, DET), FlexModel.preset("linac"), SimulationSettings(i0=1e5, seed=14))
    m = tmp / "helix_mirrored.h5"
    shutil.copyfile(p, m)
    with h5py.File(m, "a") as f:
        d = f["projections"]
        for a in range(0, d.shape[0], 16):
            d[a:a + 16] = d[a:a + 16][:, :, ::-1]
    t0, c0 = time.perf_counter(), time.process_time()
    det_, _ = detect_scan(p, phantom=ph)
    dt, dc = time.perf_counter() - t0, time.process_time() - c0
    t0, c0 = time.perf_counter(), time.process_time()
    why = "not refused"
    try:
        detect_scan(m, phantom=ph)
    except MirroredPanelError as e:
        why = "refused: " + str(e).split("(")[-1].rstrip(")")
    except Exception as e:  # noqa: BLE001 - any other outcome is a failure of the line, said as it is
        why = f"{type(e).__name__}: {e}"
    dm, dmc = time.perf_counter() - t0, time.process_time() - c0
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    ratio = dm / dt
    ok = why.startswith("refused") and ratio <= MIRROR_TARGET_X
    print(f"mirrored: the helix (chiral) on 360 x 512^2 with its columns flipped: {why}, in {dm:.1f} s wall "
          f"({dmc:.1f} s CPU) against {dt:.1f} s wall ({dc:.1f} s CPU; {int(det_.view_ok.sum())}/360 views ok) for the "
          f"unflipped scan's detect = {ratio:.2f} x; load average {load:.1f} -> "
          f"{'ok' if ok else 'SLOW' if why.startswith('refused') else 'FAIL'} (target <= {MIRROR_TARGET_X:g} x)",
          flush=True)
    p.unlink()
    m.unlink()
    return ok


def _source_version() -> str:
    """The package version and, in a git checkout, the commit (and whether cbctcal/ has local edits)."""
    import subprocess

    import cbctcal

    root = Path(cbctcal.__file__).resolve().parents[1]
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--", "cbctcal"],
                               capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        head, dirty = "", ""
    return f"{cbctcal.__version__}" + (f" at {head}{' + local edits' if dirty else ''}" if head else f" from {root}")


def stress_section(n_cells: int, n_rtk: int, *, only: str | None = None, speed: bool = True,
                   keep: Path | None = None) -> int:
    if str(REPO) not in sys.path:
        sys.path.insert(0, str(REPO))  # tests/rtk_render.py: the RTK renderer
    cells = stress_design(n_cells, n_rtk)
    if only:
        pick = {int(x) for x in only.split(",")}
        cells = [c for c in cells if c.index in pick]
    missing = {k: [v for v in lev if not any(c.level(k) == v for c in cells)] for k, lev in LEVELS.items()}
    missing = {k: v for k, v in missing.items() if v}
    print(f"3. Stress (issue 15), cbctcal {_source_version()}: {len(cells)} cells of a sampled design over {n_cells}; "
          f"{sum(c.rtk for c in cells)} rendered by itk-rtk (3 x 3 rays per pixel, tube as quadrics) and imported "
          f"from TIFF with `cbctcal import`, the rest by `cbctcal simulate`.\n"
          f"   Views: {VIEWS[360.0]} over 360 deg, {VIEWS[200.0]} over 200 deg; square panels "
          f"{'/'.join(map(str, LEVELS['panel']))} px, pitch = mag x {FIELD_MM:g} mm / px; SDD {STRESS_SDD:g} mm, "
          f"SID = SDD / mag. Detect is told only the phantom file (cho24), never the pose; calibrate refine.\n"
          f"   Targets: usable >= {USABLE_FRACTION:.0%} of 'can' (views with view_rule's BBs unmerged and wholly on "
          f"the panel, from the truth), 0 wrong labels (> {WRONG_TOL_PX:g} px from its own projection or nearer "
          f"another's), centre RMS <= {CENTRE_RMS_PX} px at I0 1e5 (per coordinate, correctly labelled BBs, not "
          f"bias-corrected; |bias| = largest mean error of u, v), held-out FOV-grid reprojection <= {HELD_OUT_PX} px.")
    if missing:
        print(f"   NOTE: levels absent from these cells: {missing}")
    hdr = (f"{'cell':>4} {'src':>3} {'flex':>6} {'scan':>11} {'mag':>4} {'px':>3} {'rot':>4} {'tx':>3} {'tz':>3} "
           f"{'offset mm':>11} {'spin':>4} {'I0':>5} {'blur':>4} | {'ok/can':>7} {'wrong':>5} {'rms':>6} "
           f"{'|bias|':>6} {'held':>6} {'s':>5} | result")
    print(hdr)
    rows, t_all = [], time.perf_counter()
    with tempfile.TemporaryDirectory() as tmpd:
        tmp = keep if keep is not None else Path(tmpd)
        tmp.mkdir(parents=True, exist_ok=True)
        for c in cells:
            row = run_cell(c, tmp)
            miss = judge(c, row)
            row["miss"] = miss
            rows.append((c, row))
            off = ",".join(f"{x:g}" for x in c.offset)
            secs = row["render_s"] + row["detect_s"] + row.get("calibrate_s", 0.0)
            print(f"{c.index:>4} {row['src']:>3} {c.flex:>6} {c.scan_text():>11} {c.mag:>4g} {c.panel:>3} "
                  f"{c.rot:>4g} {c.tilt_x:>3g} {c.tilt_z:>3g} {off:>11} {c.spin:>4g} {c.i0:>5.0e} {c.blur:>4g} | "
                  f"{row['ok']:>3}/{row['can']:<3} {row['wrong']:>5} {_f(row['rms'], '6.4f'):>6} "
                  f"{_f(row['bias'], '6.4f'):>6} {_f(row['held'], '6.4f'):>6} {secs:>5.0f} | "
                  f"{'ok' if not miss else 'FAIL ' + ''.join(miss)}", flush=True)
            if row["error"]:
                print(f"{'':>4} {row['error'][:160]}")
            if keep is None:
                for f in tmp.glob(f"cell{c.index:02d}*"):
                    if f.is_dir():
                        for g in f.iterdir():
                            g.unlink()
                        f.rmdir()
                    else:
                        f.unlink()
        n_fail = sum(bool(r["miss"]) for _, r in rows)
        print(f"stress: {len(rows) - n_fail}/{len(rows)} cells meet every target "
              f"(U usable, W wrong labels, C centre RMS, H held-out, E error); "
              f"{time.perf_counter() - t_all:.0f} s for the cells.")
        print("passed / cells, per factor level:")
        for k, lev in LEVELS.items():
            parts = []
            for v in lev:
                sel = [r for c, r in rows if c.level(k) == v]
                if sel:
                    parts.append(f"{v:g}: {sum(not r['miss'] for r in sel)}/{len(sel)}" if not isinstance(v, str)
                                 else f"{v}: {sum(not r['miss'] for r in sel)}/{len(sel)}")
            print(f"  {k:>6}  " + "   ".join(parts))
        sel = [r for c, r in rows if c.rtk]
        if sel:
            print(f"  {'rtk':>6}  {sum(not r['miss'] for r in sel)}/{len(sel)} of the RTK-rendered cells")
        if keep is not None:
            import json
            from dataclasses import asdict

            (keep / "stress.json").write_text(json.dumps([{**asdict(c), **r} for c, r in rows], indent=1, default=float))
        speed_ok = speed_line(tmp) if speed else True
    ok = n_fail == 0 and speed_ok
    print("stress: all targets met" if ok else "stress: TARGETS NOT MET")
    return 0 if ok else 1


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views-accuracy", type=int, default=36)
    ap.add_argument("--views-labels", type=int, default=360)
    ap.add_argument("--stress", action="store_true", help="run only section 3 (the stress design and the speed line)")
    ap.add_argument("--no-stress", action="store_true", help="skip section 3")
    ap.add_argument("--cells", type=int, default=60, help="stress: cells in the sampled design (>= 6 covers every level)")
    ap.add_argument("--rtk-cells", type=int, default=6, help="stress: cells rendered by itk-rtk and imported from TIFF")
    ap.add_argument("--only", type=str, default=None, help="stress: run these cell numbers only, e.g. 0,10,23")
    ap.add_argument("--no-speed", action="store_true", help="stress: skip the 360 x 512^2 speed line")
    ap.add_argument("--keep", type=Path, default=None, help="stress: keep the scans and a JSON of the table here")
    a = ap.parse_args()
    if a.stress:
        return stress_section(a.cells, a.rtk_cells, only=a.only, speed=not a.no_speed, keep=a.keep)
    ok = True
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        print(f"1. Accuracy of isolated BBs (default geometry, linac, {a.views_accuracy} views; px)")
        hdr = f"{'I0':>10} {'found':>6} {'bias u':>8} {'bias v':>8} {'RMS u':>7} {'RMS v':>7} {'max':>6} " \
              f"{'sigma':>7} {'z std':>6} {'wrong':>5}  limit"
        print(hdr)
        for i0, noise in ((1e4, True), (1e5, True), (1e6, True), (1e5, False)):
            p = simulate(tmp / f"acc_{i0:g}_{noise}.h5", a.views_accuracy, i0=i0, noise=noise, seed=11)
            det, info = detect_scan(p)
            f = det.status == BB_FOUND
            e = (det.uv - info.truth.bb_uv)[f]
            bias, rms = e.mean(0), np.sqrt((e ** 2).mean(0))
            z = (e / det.sigma[f][:, None]).std()
            w = wrong_labels(det.uv, det.status, info.truth.bb_uv)
            lim_rms = 0.1 if i0 < 5e4 else 0.03
            lim_bias = 0.02
            passed = np.all(np.abs(bias) <= lim_bias) and np.all(rms <= lim_rms) and w == 0
            ok &= bool(passed)
            name = f"{i0:.0e}" if noise else "noise-free"
            print(f"{name:>10} {f.sum():>6} {bias[0]:>8.4f} {bias[1]:>8.4f} {rms[0]:>7.4f} {rms[1]:>7.4f} "
                  f"{np.abs(e).max():>6.3f} {np.median(det.sigma[f]):>7.4f} {z:>6.2f} {w:>5}  "
                  f"|bias|<={lim_bias} RMS<={lim_rms} {'ok' if passed else 'FAIL'}")
        print(f"\n2. Labels over {a.views_labels}-view scans (512^2, I0 = 1e5)")
        print(f"{'scan':>22} {'found':>6} {'merged':>6} {'missing':>7} {'outside':>7} {'rejected':>8} "
              f"{'views ok':>8} {'labelling':>22} {'wrong':>5} {'RMS':>6} {'detect s':>8}")
        cases = (("linac", "linac", None), ("carm", "carm", None),
                 ("offset 10mm + tilt 2deg", "linac", Pose((10.0, 0.0, 0.0), (2.0, 0.0, 0.0))))
        for name, flex, pose in cases:
            p = simulate(tmp / f"lab_{flex}_{pose is not None}.h5", a.views_labels, flex=flex, pose=pose, seed=12)
            t0, c0 = time.perf_counter(), time.process_time()
            det, info = detect_scan(p)
            dt, dc = time.perf_counter() - t0, time.process_time() - c0
            st = det.status
            w = wrong_labels(det.uv, st, info.truth.bb_uv)
            f = st == BB_FOUND
            rms = float(np.sqrt(np.mean((det.uv - info.truth.bb_uv)[f] ** 2)))
            ok &= w == 0
            print(f"{name:>22} {f.sum():>6} {np.sum(st == BB_MERGED):>6} {np.sum(st == BB_MISSING):>7} "
                  f"{np.sum(st == BB_OUTSIDE):>7} {np.sum(st == BB_REJECTED):>8} "
                  f"{int(det.view_ok.sum()):>4}/{len(st):<3} {det.labelling:>22} {w:>5} {rms:>6.4f} {dt:>8.1f}")
            if det.notes["rejections"]:
                print(f"{'':>22} rejections/fallbacks: {det.notes['rejections']}")
            if a.views_labels >= 300 and flex == "linac" and pose is None:
                speed_ok = dt <= 10.0
                load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
                print(f"{'':>22} speed: {len(st)} projections of 512^2 in {dt:.1f} s wall, {dc:.1f} s CPU "
                      f"(one thread; load average {load:.1f}) - {'ok' if speed_ok else 'SLOW'} (limit 10 s wall)")
    if not a.no_stress:
        print()
        ok &= stress_section(a.cells, a.rtk_cells, keep=a.keep) == 0
    print("\nall requirements met" if ok else "\nSOME REQUIREMENTS NOT MET")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())

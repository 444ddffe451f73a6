"""Benchmark of issue 22: labels, pose and usable views on every marker placement and dose, on scans
rendered by itk-rtk and brought in through ``cbctcal import``, detection told the layout only.

Cells (default geometry: 512^2 at 0.8 mm, SID 1000, SDD 1536, linac flexmap, 60 views over 360 deg,
itk-rtk's ray-ellipsoid and quadric projectors with 3 x 3 rays per pixel, Poisson counts; see
``tests/rtk_render.py``):

* ``mid``: the marker on the phantom's mid-plane (y = 0, azimuth 75 deg: a half-turn about its radius
  maps the whole layout onto itself), the panel rotated in its plane by 0/5/90/180 deg (a flexmap eta
  offset the nominal geometry does not know) and the phantom turned about its axis by 0/17/45/90 deg,
  10 mm off the isocentre;
* ``dose``: cho24 turned 90 deg and 30 mm off the isocentre at I0 3e3, 5e3, 1e4 photons per pixel;
* ``tilt``: cho24 tilted 3 deg about x (the rings pass edge-on through the source at two gantry
  angles);
* ``cho24``: today's layout, panel 5 deg, turned 17 deg (the control).

Per cell: views usable against the views the truth says can be used (``camera.rule.view_rule`` on the
BBs unmerged and wholly on the panel), wrong labels (a found BB nearer another BB's true projection
than its own or > 2 px from it) modulo the layout's true symmetries (one relabelling for the whole
scan), the reported pose against the truth's (the true sources' circle, read in the same frame
definition; modulo the same symmetries), the held-out FOV-grid reprojection RMS of calibrate refine
against the true orbit, and detect's time. Targets (issue 22): 0 wrong labels and the pose within
0.1 deg / 0.5 mm in every cell; >= 98 % of usable views at I0 >= 5e3, >= 90 % at 3e3; held-out
<= 0.05 px; the tilt cell >= 58/60 views usable.

Run: .venv/bin/python bench/bench_labels.py [--only mid,dose] [--views 60] [--keep DIR]
Exit status 1 if a target is not met.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # tests/rtk_render.py
sys.path.insert(0, str(REPO / "bench"))

from bench_detect import held_out, truth_usable, wrong_label_mask  # noqa: E402

from cbctcal.detect import PhantomModel, detect_scan, summarise  # noqa: E402
from cbctcal.errors import CbctcalError  # noqa: E402
from cbctcal.geometry import Detector, circular_orbit, wrap_angle  # noqa: E402
from cbctcal.flex import FlexModel, perturb_orbit  # noqa: E402
from cbctcal.measured import BB_FOUND  # noqa: E402
from cbctcal.phantom import load_phantom, phantom_from_dict  # noqa: E402

DET = Detector(512, 512, 0.8, 0.8)
WRONG_TOL_PX, POSE_DEG, POSE_MM, HELD_PX = 2.0, 0.1, 0.5, 0.05


@dataclass(frozen=True)
class Cell:
    name: str
    group: str
    layout: str  # "midplane" or a phantom name
    rot: float = 0.0
    turn: float = 0.0
    offset: tuple = (10.0, 0.0, 0.0)
    tilt_x: float = 0.0
    i0: float = 1e5
    seed: int = 0

    def usable_target(self) -> float:
        return 0.90 if self.i0 < 5e3 else 0.98


CELLS = [
    Cell("mid rot 0 turn 0", "mid", "midplane", 0.0, 0.0, seed=1),
    Cell("mid rot 5 turn 17", "mid", "midplane", 5.0, 17.0, seed=2),
    Cell("mid rot 90 turn 45", "mid", "midplane", 90.0, 45.0, seed=3),
    Cell("mid rot 180 turn 90", "mid", "midplane", 180.0, 90.0, seed=4),
    Cell("mid rot 5 turn 90", "mid", "midplane", 5.0, 90.0, seed=5),
    Cell("mid rot 90 turn 17", "mid", "midplane", 90.0, 17.0, seed=6),
    Cell("dose I0 3e3", "dose", "cho24", 0.0, 90.0, (30.0, 0.0, 0.0), i0=3e3, seed=7),
    Cell("dose I0 5e3", "dose", "cho24", 0.0, 90.0, (30.0, 0.0, 0.0), i0=5e3, seed=8),
    Cell("dose I0 1e4", "dose", "cho24", 0.0, 90.0, (30.0, 0.0, 0.0), i0=1e4, seed=9),
    Cell("tilt 3 about x", "tilt", "cho24", 0.0, 0.0, (0.0, 0.0, 0.0), tilt_x=3.0, seed=10),
    Cell("cho24 rot 5 turn 17", "cho24", "cho24", 5.0, 17.0, seed=11),
]


def midplane_phantom():
    """cho24 with its marker on the mid-plane: y = 0, azimuth 75 deg (a multiple of 15)."""
    d = json.loads(load_phantom("cho24").to_json())
    d["name"] = "cho24-midplane"
    d["markers"] = [{"azimuth_deg": 75.0, "radius": 50.0, "y": 0.0, "diameter": 3.0}]
    return phantom_from_dict(d)


def true_poses(model: PhantomModel, true, placed_pose, g) -> list[tuple]:
    """The pose a perfect detection reports, one per symmetry of all BBs: the true sources put in the
    layout's frame (``R^T (s - t)``), moved by the symmetry, through detect's own axis fit."""
    from cbctcal.detect.axis import fit_axis, pose_from_axis

    R, t = placed_pose.rotation, np.asarray(placed_pose.offset, float)
    c = (true.source_positions() - t) @ R  # rows: R^T (s - t)
    out = []
    for sy in model.sym_full:
        S = model.world_transform(sy)
        fit = fit_axis(c @ S[:3, :3].T + S[:3, 3], g)
        if fit is not None:
            off, ang = pose_from_axis(model, fit)
            out.append((sy, off, np.degrees(ang)))
    return out


def run_cell(cell: Cell, n_views: int, tmp: Path) -> dict:
    from tests.rtk_render import pose_about_axis, read_truth, render_rtk_scan

    drawing = midplane_phantom() if cell.layout == "midplane" else load_phantom(cell.layout)
    pfile = tmp / f"{drawing.name}.json"
    pfile.write_text(drawing.to_json())
    nominal = circular_orbit(n_views, DET)
    flex = FlexModel.preset("linac")
    flex = flex.set("eta", offset=flex.channels["eta"].offset + cell.rot)
    true = perturb_orbit(nominal, flex, cell.seed)
    pose = pose_about_axis(cell.offset, cell.tilt_x, 0.0, cell.turn)
    placed = drawing.with_pose(pose)
    t0 = time.perf_counter()
    scan = render_rtk_scan(tmp / cell.name.replace(" ", "_"), true, nominal, placed, rays=3, i0=cell.i0,
                           seed=cell.seed, phantom_arg=str(pfile))
    bb_uv = read_truth(scan).bb_uv
    t1 = time.perf_counter()
    can, _ = truth_usable(true, placed, drawing)
    row = {"cell": cell.name, "can": int(can.sum()), "ok": 0, "wrong": None, "pose_deg": None, "pose_mm": None,
           "held": None, "warnings": [], "error": "", "render_s": t1 - t0}
    try:
        det, info = detect_scan(scan, phantom=load_phantom(pfile))  # the layout only, as a user has it
    except CbctcalError as e:
        row.update(error=f"detect: {e}", detect_s=time.perf_counter() - t1)
        return row
    row["detect_s"] = time.perf_counter() - t1
    model = PhantomModel.from_phantom(drawing)
    # wrong labels modulo the layout's true symmetries: the best single relabelling of the truth
    wrongs = []
    for sy in model.sym_full:
        tr = np.empty_like(bb_uv)
        tr[:, sy.perm] = bb_uv
        wrongs.append(int(wrong_label_mask(det.uv, det.status, tr, WRONG_TOL_PX).sum()))
    row.update(ok=int((det.view_ok & can).sum()), ok_all=int(det.view_ok.sum()), wrong=min(wrongs),
               found=int((det.status == BB_FOUND).sum()), warnings=summarise(det).warnings,
               labelling=det.labelling, ambiguity=model.ambiguity)
    if det.pose is not None:
        g = np.unwrap(nominal.source_gantry_angles())
        got = np.array([det.pose["tilt_x_deg"], det.pose["turn_deg"], det.pose["tilt_z_deg"]])
        best = None
        for _, off, ang in true_poses(model, true, pose, g):
            da = float(np.max(np.abs(np.degrees(wrap_angle(np.radians(got - ang))))))
            dm = float(np.max(np.abs(np.array(det.pose["offset_mm"]) - off)))
            if best is None or da < best[0]:
                best = (da, dm)
        if best is not None:
            row["pose_deg"], row["pose_mm"] = best
    held_out(row, det, info, drawing, true)
    return row


def judge(cell: Cell, row: dict, n_views: int) -> list[str]:
    miss = []
    if row["error"]:
        miss.append("E")
    if row["can"] and row["ok"] < cell.usable_target() * row["can"]:
        miss.append("U")
    if cell.group == "tilt" and row["ok"] < n_views - 2:
        miss.append("T")
    if row["wrong"] is None or row["wrong"] > 0:
        miss.append("W")
    if row["pose_deg"] is None or row["pose_deg"] > POSE_DEG or row["pose_mm"] > POSE_MM:
        miss.append("P")
    if row["held"] is None or row["held"] > HELD_PX:
        miss.append("H")
    return miss


def _f(x, fmt):
    return "-" if x is None else format(x, fmt)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", default="", help="groups to run (mid, dose, tilt, cho24), comma-separated")
    ap.add_argument("--views", type=int, default=60)
    ap.add_argument("--keep", type=Path, default=None, help="keep the scans and a JSON of the rows here")
    a = ap.parse_args()
    groups = {g for g in a.only.split(",") if g}
    unknown = groups - {c.group for c in CELLS}
    if unknown:
        ap.error(f"unknown groups {sorted(unknown)}")
    cells = [c for c in CELLS if not groups or c.group in groups]
    print(f"issue 22 cells: {len(cells)}, {a.views} views of 512^2 at 0.8 mm, linac flexmap, rendered by itk-rtk "
          "(3 x 3 rays per pixel, Poisson) and imported; detect told the layout only.\n"
          f"targets: 0 wrong labels, pose within {POSE_DEG} deg / {POSE_MM} mm (modulo the layout's symmetries), "
          f"usable >= 98 % of 'can' (90 % at I0 < 5e3), held-out <= {HELD_PX} px, tilt cell >= {a.views - 2}/{a.views}")
    print(f"{'cell':<22} {'I0':>5} | {'ok/can':>7} {'wrong':>5} {'pose deg':>8} {'pose mm':>7} {'held px':>7} "
          f"{'detect s':>8} | result")
    rows, n_fail = [], 0
    with tempfile.TemporaryDirectory() as tmpd:
        tmp = a.keep or Path(tmpd)
        tmp.mkdir(parents=True, exist_ok=True)
        for c in cells:
            row = run_cell(c, a.views, tmp)
            miss = judge(c, row, a.views)
            n_fail += bool(miss)
            rows.append({**row, "miss": miss})
            print(f"{c.name:<22} {c.i0:>5.0e} | {row['ok']:>3}/{row['can']:<3} {_f(row['wrong'], 'd'):>5} "
                  f"{_f(row['pose_deg'], '8.3f')} {_f(row['pose_mm'], '7.3f')} {_f(row['held'], '7.4f')} "
                  f"{row.get('detect_s', 0):>8.1f} | {'ok' if not miss else 'FAIL ' + ''.join(miss)}", flush=True)
            for w in row["warnings"]:
                print(f"{'':<22} warning: {w[:200]}")
            if row["error"]:
                print(f"{'':<22} {row['error'][:200]}")
        if a.keep:
            (a.keep / "labels.json").write_text(json.dumps(rows, indent=1, default=float))
    print(f"{len(cells) - n_fail}/{len(cells)} cells meet every target (E error, U usable, T tilt 58/60, W wrong "
          "labels, P pose, H held-out)")
    return 1 if n_fail else 0


if __name__ == "__main__":
    sys.exit(main())

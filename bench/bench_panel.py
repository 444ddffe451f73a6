"""Benchmark of a flat panel's artefacts: itk-rtk-rendered linac scans put through tests/flatpanel.py's
panel and imported with ``cbctcal import --dark --flat`` as a user would (docs/PANEL.md).

One scene, rendered once by itk-rtk (tests/rtk_render.py: 3 x 3 rays per pixel, the tube as quadrics):
512^2 at 0.8 mm, SID 1000, SDD 1536, the linac flexmap preset (its per-view jitter zeroed unless
``--jitter``), cho24 10 mm / 5 mm off the isocentre (x / z) and turned 17 deg about its axis; ``--views`` views over 360 deg. Per family, the ideal
transmission goes through a :class:`tests.flatpanel.Panel` (Poisson noise at I0 3e4 in every row, each
family alone on top; the same seed in every row), the frames, 16 darks and 16 flats are written as
uint16 TIFFs and imported with ``--dark --flat`` (I0 = median(flat - dark)), ``detect_scan`` is told
the layout only (``load_phantom("cho24")``), then ``calibrate`` refine and smooth (as
bench/bench_compare.py's ``scan()``), scored against the true orbit.

Per row: usable views (detect's view_ok), filled views (smooth's coverage; refine's in brackets),
the held-out FOV-grid reprojection RMS (px, ``calib.orbit.accuracy``) of refine and smooth, smooth's
gain (refine / smooth), refine's cost over the noise-only row (refine / noise-only refine - 1), and the centres of the correctly labelled found BBs against the truth's
projections: bias (mean of found - true, u and v, px) and RMS (px, per coordinate); under each row the
per-BB error that repeats over the views and the RMS of (found - true) / the stated sigma (1 when the
stated errors are honest).

Targets (the issue): smooth's gain >= 2.7 with noise alone, >= 2.2 for each family, >= 2.0 with all
of them; the dead lines (row "dead lines") cost refine <= 10 % over the noise-only scan and fill no view; |bias| <= 0.003
px per axis in each family. With ``cbctcal import --lag`` (when import has it) the lag rows are also
imported lag-corrected ("... corr"; the lag as import models it, "fir", and as an exponential tail,
"iir"), and with ``--defect-map`` the defects row once more with the panel's true dead/hot mask
("defects + map"); without them those rows are skipped and said so. The measured defect map import
makes from the darks and flats is on in every row (import's own behaviour).

The true orbit is the linac preset without its per-view jitter (bench/bench_compare.py's
``machine()``): jitter is true geometry a smooth orbit cannot follow, so with it (``--jitter``)
smooth's gain with noise alone is ~1.5 at 180 views, without it ~2.7, the issue's reference value.

Run: .venv/bin/python bench/bench_panel.py [--views 180] [--only noise,lag] [--jitter] [--keep DIR] [--json FILE]
     [--centres centroid|model] [--lag auto|off] [--scatter auto|off]
Detect runs as a flat panel's user is told to run it (README): ``--lag auto`` (the lag measured from the
scan's ghosts, ``DetectSettings(lag="auto")``, corrected when significant), ``--scatter auto`` (scatter's
slope along the phantom axis measured and removed when significant) and ``--centres model`` (the panel's
PSF and its form estimated from the scan, every shadow fitted with the sphere's blurred projection) are
the bench's defaults; each row prints what detect measured and did. The whole bench takes ~36 min on 2
cores (~2 min a row, most of it the model's fits); ``--centres centroid`` (~4 min) and ``--lag off
--scatter off`` measure detect without them (docs/PANEL.md has each).
Exit status 1 if a target is missed.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # tests/flatpanel.py, tests/rtk_render.py
sys.path.insert(0, str(REPO / "bench"))

from bench_detect import wrong_label_mask  # noqa: E402

from cbctcal.calibrate import calibrate  # noqa: E402
from cbctcal.detect import detect_scan  # noqa: E402
from cbctcal.detect.psf import ModelCentres  # noqa: E402
from cbctcal.detect.settings import CENTRE_MODES, LAG_MODES, SCATTER_MODES, DetectSettings  # noqa: E402
from cbctcal.errors import CbctcalError  # noqa: E402
from cbctcal.geometry import Detector, circular_orbit
from cbctcal.flex import FlexModel, perturb_orbit
from cbctcal.measured import BB_FOUND  # noqa: E402
from cbctcal.phantom import load_phantom  # noqa: E402

DET = Detector(512, 512, 0.8, 0.8)
I0 = 3e4
OFFSET, TURN = (10.0, 0.0, 5.0), 17.0
GAIN_NOISE, GAIN_FAMILY, GAIN_ALL = 2.7, 2.2, 2.0
DEAD_COST, BIAS_PX = 0.10, 0.003
SLOW_WINDOW = 15  # views: the per-BB error's moving mean (what an orbit-smooth fit cannot average)
WRONG_TOL_PX = 2.0


@dataclass(frozen=True)
class Row:
    name: str
    group: str  # noise, gain, dead, defects, lag, scatter, blur, tube, all
    panel: dict
    lag_correct: bool = False
    defect_map: bool = False

    def gain_target(self) -> float:
        return {"noise": GAIN_NOISE, "all": GAIN_ALL}.get(self.group, GAIN_FAMILY)


def rows() -> list[Row]:
    from tests.flatpanel import DEFECT_FAMILY, GAIN_FAMILY as GAIN_PANEL

    allp = {**GAIN_PANEL, **DEFECT_FAMILY, "lag": 0.03, "spr": 0.4, "blur_px": 0.75, "tube_rms": 0.02, "bowtie": 1.0}
    return [
        Row("noise I0 3e4", "noise", {}),
        Row("gain+dark+elec", "gain", dict(GAIN_PANEL)),
        Row("dead lines", "dead", {"dead_cols": DEFECT_FAMILY["dead_cols"], "dead_rows": DEFECT_FAMILY["dead_rows"]}),
        Row("hot pixels", "defects", {"hot_pixels": DEFECT_FAMILY["hot_pixels"]}),
        Row("defects", "defects", dict(DEFECT_FAMILY)),
        Row("defects + map", "defects", dict(DEFECT_FAMILY), defect_map=True),
        Row("lag 3 %", "lag", {"lag": 0.03}),
        Row("lag 3 % corr", "lag", {"lag": 0.03}, lag_correct=True),
        Row("lag 3 % iir", "lag", {"lag": 0.03, "lag_model": "iir"}),
        Row("lag 3 % iir corr", "lag", {"lag": 0.03, "lag_model": "iir"}, lag_correct=True),
        Row("scatter SPR 0.3", "scatter", {"spr": 0.3}),
        Row("scatter SPR 0.5", "scatter", {"spr": 0.5}),
        Row("blur 0.5 px", "blur", {"blur_px": 0.5}),
        Row("blur 1.0 px", "blur", {"blur_px": 1.0}),
        Row("tube 2 %", "tube", {"tube_rms": 0.02}),
        Row("all + bowtie", "all", allp),
        Row("all + bowtie corr", "all", allp, lag_correct=True),
    ]


def flexmap(jitter: bool = True) -> FlexModel:
    """The linac preset; without ``jitter`` its per-view random jitter is zeroed (one smooth orbit,
    as bench/bench_compare.py's ``machine()``)."""
    base = FlexModel.preset("linac")
    if jitter:
        return base
    return FlexModel({k: type(c)(**{**c.to_dict(), "jitter": 0.0}) for k, c in base.channels.items()}, name="linac")


def scene(n_views: int, seed: int = 3, jitter: bool = True):
    from tests.rtk_render import pose_about_axis

    nominal = circular_orbit(n_views, DET)
    true = perturb_orbit(nominal, flexmap(jitter), seed)
    drawing = load_phantom("cho24")
    placed = drawing.with_pose(pose_about_axis(OFFSET, 0.0, 0.0, TURN))
    return nominal, true, placed, drawing


def per_bb_bias(err: np.ndarray, good: np.ndarray, window: int = SLOW_WINDOW) -> dict:
    """The centres' error that repeats from view to view, per BB: ``bb_bias_rms`` the RMS over BBs of
    each BB's mean error over the views (px per coordinate), and ``slow_rms`` the RMS of each BB's
    error averaged over ``window`` consecutive views (circularly; what an orbit-smooth fit cannot
    average away), each beside what white noise of the centres' RMS alone would give
    (``bb_bias_noise``, ``slow_noise``)."""
    e = np.where(good[..., None], err, np.nan)  # (N, M, 2)
    n_ok = good.sum(0)
    per_bb = np.nanmean(e, axis=0)[n_ok > 0]
    rms = float(np.sqrt(np.nanmean(e ** 2)))
    k = np.ones(window)

    def moving_sum(a):  # over views (axis 0), circularly
        return np.apply_along_axis(lambda x: np.convolve(np.concatenate([x[-window:], x, x[:window]]), k,
                                                         "same")[window:-window], 0, a)

    num = np.stack([moving_sum(np.nan_to_num(e[..., c])) for c in range(2)], -1)
    cnt = moving_sum(good.astype(float))
    slow = np.where(cnt[..., None] >= window // 2, num / np.maximum(cnt[..., None], 1), np.nan)
    return {"bb_bias_rms": float(np.sqrt(np.mean(per_bb ** 2))),
            "bb_bias_noise": float(rms / np.sqrt(np.mean(n_ok[n_ok > 0]))),
            "slow_rms": float(np.sqrt(np.nanmean(slow ** 2))), "slow_noise": float(rms / np.sqrt(window))}


def run_row(row: Row, prim: np.ndarray, nominal, true, placed, drawing, tmp: Path, centres: str = "centroid",
            lag: str = "off", scatter: str = "off") -> dict:
    from tests.flatpanel import Panel, import_panel_scan
    from cbctcal.io import read_scan_info
    from tests.rtk_render import read_truth

    out = {"row": row.name, "group": row.group, "error": "", "usable": None, "filled": None, "filled_refine": None,
           "refine": None, "smooth": None, "gain": None, "bias_u": None, "bias_v": None, "rms": None, "found": 0,
           "wrong": None, "defects": {}, "cost": None}
    t0 = time.perf_counter()
    panel = Panel(i0=I0, seed=1, **row.panel)
    d = tmp / row.name.replace(" ", "_").replace("%", "pc").replace("+", "_")
    try:
        ps = import_panel_scan(d, iter(prim), panel, nominal, phantom_arg="cho24", true_orbit=true, phantom=placed,
                               lag_correct=row.lag_correct, defect_map=row.defect_map)
    except RuntimeError as e:
        out["error"] = f"import: {e}"[:300]
        return out
    out["import_s"] = time.perf_counter() - t0
    out["defects"] = dict(getattr(read_scan_info(ps.scan), "defect_counts", {}) or {})
    bb_uv = read_truth(ps.scan).bb_uv
    t1 = time.perf_counter()
    try:
        det, info = detect_scan(ps.scan, phantom=load_phantom("cho24"),  # the layout only
                                settings=DetectSettings(centres=centres, lag=lag, scatter=scatter))
    except CbctcalError as e:
        out["error"] = f"detect: {e}"[:300]
        return out
    out["detect_s"] = time.perf_counter() - t1
    out["lag_estimated"] = det.notes.get("lag_estimated")
    out["scatter_estimated"] = det.notes.get("scatter_estimated")
    out["centres"] = det.notes.get("centres")
    out["usable"] = int(det.view_ok.sum())
    wrong = wrong_label_mask(det.uv, det.status, bb_uv, WRONG_TOL_PX)
    good = (det.status == BB_FOUND) & ~wrong
    e = (det.uv - bb_uv)[good]
    out.update(wrong=int(wrong.sum()), found=int(good.sum()))
    if len(e):
        out.update(bias_u=float(e[:, 0].mean()), bias_v=float(e[:, 1].mean()), rms=float(np.sqrt(np.mean(e ** 2))))
        out.update(per_bb_bias(det.uv - bb_uv, good))
        out["pull"] = float(np.sqrt(np.mean((e / det.sigma[good][:, None]) ** 2)))  # residual / stated sigma
    t2 = time.perf_counter()
    for m in ("refine", "smooth"):
        try:
            r = calibrate(det.uv, det.sigma, det.labels, drawing.world_bbs(), info.nominal, method=m,
                          view_ok=det.view_ok, phantom=drawing, truth_orbit=true)
        except CbctcalError as ex:
            out["error"] = f"calibrate {m}: {ex}"[:300]
            continue
        out[m] = float(r.accuracy.reprojection_px.rms)
        out["filled" if m == "smooth" else "filled_refine"] = int(r.coverage().views_filled)
    out["calibrate_s"] = time.perf_counter() - t2
    if out["refine"] is not None and out["smooth"]:
        out["gain"] = out["refine"] / out["smooth"]
    for f in (ps.frames, ps.dark, ps.flat, ps.scan):
        f.unlink(missing_ok=True)
    return out


def judge(row: Row, r: dict, noise_refine: float | None) -> list[str]:
    """Missed targets: E error, G gain, D dead lines' cost, F filled views (defects), B bias."""
    miss = []
    if r["error"]:
        miss.append("E")
    if r["gain"] is None or r["gain"] < row.gain_target():
        miss.append("G")
    if row.group == "dead":
        if r["refine"] is None or noise_refine is None or r["refine"] > (1 + DEAD_COST) * noise_refine:
            miss.append("D")
        if r["filled"] is None or r["filled"] > 0 or (r["filled_refine"] or 0) > 0:
            miss.append("F")
    if r["bias_u"] is None or max(abs(r["bias_u"]), abs(r["bias_v"])) > BIAS_PX:
        miss.append("B")
    return miss


def _f(x, fmt):
    return "-" if x is None else format(x, fmt)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, default=180, help="views over 360 deg (90 to 180)")
    ap.add_argument("--rays", type=int, default=3, help="rays per pixel side in the render")
    ap.add_argument("--only", default="", help="groups to run (noise, gain, dead, defects, lag, scatter, blur, tube, all); "
                                               "noise is always run (the reference)")
    ap.add_argument("--keep", type=Path, default=None, help="keep the TIFFs' folders (scans deleted) here")
    ap.add_argument("--json", type=Path, default=None, help="write the rows as JSON here")
    ap.add_argument("--jitter", action="store_true",
                    help="keep the linac preset's per-view jitter (smooth cannot follow it: it caps the gain at ~1.5)")
    ap.add_argument("--centres", choices=CENTRE_MODES, default="model",
                    help="detect's BB centres (model: the panel's PSF and a sloped background, the default; "
                         "centroid: the windowed centroid, ~9x faster)")
    ap.add_argument("--lag", choices=LAG_MODES, default="auto",
                    help="detect's lag (auto: measured from the scan's ghosts, corrected when significant)")
    ap.add_argument("--scatter", choices=SCATTER_MODES, default="auto",
                    help="detect's scatter slope along the phantom axis (auto: measured from the tube's background, "
                         "removed when significant)")
    a = ap.parse_args(argv)
    from tests.flatpanel import import_options, render_primary

    groups = {g for g in a.only.split(",") if g}
    todo = [r for r in rows() if not groups or r.group in groups | {"noise"}]
    has_lag = "--lag" in import_options()
    has_defect_map = "--defect-map" in import_options()
    t_start = time.perf_counter()
    nominal, true, placed, drawing = scene(a.views, jitter=a.jitter)
    print(f"flat panel artefacts: {a.views} views of 512^2 at 0.8 mm, SID 1000, SDD 1536, linac flexmap "
          f"({'with its per-view jitter' if a.jitter else 'without its per-view jitter'}), cho24 at "
          f"{OFFSET} mm turned {TURN:g} deg; itk-rtk ({a.rays} x {a.rays} rays per pixel) through tests/flatpanel.py, "
          f"uint16 TIFFs (16 darks, 16 flats) imported with `cbctcal import --dark --flat`; detect ({a.centres} centres, lag {a.lag}, scatter {a.scatter}) told the layout "
          f"only; calibrate refine and smooth; I0 {I0:g} Poisson in every row, seed 1.\n"
          f"targets: smooth's gain >= {GAIN_NOISE} (noise), >= {GAIN_FAMILY} (each family), >= {GAIN_ALL} (all); "
          f"dead lines: refine <= {1 + DEAD_COST:.2f} x noise-only, 0 filled views; |bias| <= {BIAS_PX} px per axis.\n"
          f"cbctcal import --lag: {'present, the corr rows pass --lag a' if has_lag else 'ABSENT, the corr rows are skipped'}"
          f"; --defect-map: {'present, the + map row passes the true dead/hot mask' if has_defect_map else 'ABSENT, the + map row is skipped'}."
          f"  load average {os.getloadavg()[0]:.1f}, {os.cpu_count()} CPUs", flush=True)
    t0 = time.perf_counter()
    prim = np.stack(list(render_primary(true, placed, rays=a.rays))).astype(np.float32)
    print(f"render: {a.views} views in {time.perf_counter() - t0:.0f} s (itk-rtk, once for every row)", flush=True)
    print(f"{'row':<18} | {'usable':>7} {'filled':>6} | {'refine':>7} {'smooth':>7} {'gain':>5} {'cost':>6} | {'bias u':>7} "
          f"{'bias v':>7} {'RMS':>6} {'wrong':>5} | {'s':>4} | result")
    results, n_fail, noise_refine = [], 0, None
    with tempfile.TemporaryDirectory() as tmpd:
        tmp = a.keep or Path(tmpd)
        for row in todo:
            if row.lag_correct and not has_lag:
                print(f"{row.name:<18} | skipped: `cbctcal import` has no --lag yet")
                continue
            if row.defect_map and not has_defect_map:
                print(f"{row.name:<18} | skipped: `cbctcal import` has no --defect-map yet")
                continue
            t0 = time.perf_counter()
            r = run_row(row, prim, nominal, true, placed, drawing, tmp, a.centres, a.lag, a.scatter)
            if row.group == "noise":
                noise_refine = r["refine"]
            if r["refine"] is not None and noise_refine:
                r["cost"] = r["refine"] / noise_refine - 1
            miss = judge(row, r, noise_refine)
            n_fail += bool(miss)
            r["miss"], r["s"] = miss, time.perf_counter() - t0
            results.append(r)
            filled = f"{_f(r['filled'], 'd')}({_f(r['filled_refine'], 'd')})"
            print(f"{row.name:<18} | {_f(r['usable'], 'd'):>3}/{a.views:<3} {filled:>6} | {_f(r['refine'], '7.4f')} "
                  f"{_f(r['smooth'], '7.4f')} {_f(r['gain'], '5.2f')} {_f(r['cost'] and 100 * r['cost'], '+5.0f')}% | "
                  f"{_f(r['bias_u'], '+7.4f')} "
                  f"{_f(r['bias_v'], '+7.4f')} {_f(r['rms'], '6.4f')} {_f(r['wrong'], 'd'):>5} | {r['s']:>4.0f} | "
                  f"{'ok' if not miss else 'MISS ' + ''.join(miss)} (gain >= {row.gain_target()})", flush=True)
            if r["error"]:
                print(f"{'':<18}   {r['error'][:240]}")
            if r.get("bb_bias_rms") is not None:
                print(f"{'':<18}   per BB: mean error RMS {r['bb_bias_rms']:.4f} px (noise alone "
                      f"{r['bb_bias_noise']:.4f}), over {SLOW_WINDOW} views {r['slow_rms']:.4f} px (noise alone "
                      f"{r['slow_noise']:.4f}); residual / stated sigma RMS {r['pull']:.2f}")
            le = r.get("lag_estimated")
            if le:
                a_txt = "not measured" if le["a"] is None else f"a = {100 * le['a']:.3f} % +/- {100 * le['sigma']:.3f} %"
                print(f"{'':<18}   detect's lag: {a_txt}, {'corrected' if le['applied'] else 'not corrected'} "
                      f"({le['why'][:150]})")
            ce = r.get("centres")
            if ce:
                print(f"{'':<18}   detect's {ModelCentres.from_fields(ce).line()}")
            se = r.get("scatter_estimated")
            if se:
                sl = ", ".join(f"ring {x['ring']} {1e4 * x['slope']:+.3f} +/- {1e4 * x['sigma']:.3f}" for x in se["rings"])
                print(f"{'':<18}   detect's scatter slope (1e-4/px): {sl or 'not measured'}, "
                      f"{'removed' if se['applied'] else 'not removed'} ({se['why'][:150]})")
            if r["defects"].get("total"):
                print(f"{'':<18}   import's defect map: " + ", ".join(f"{k} {v}" for k, v in r["defects"].items()))
    if a.json:
        a.json.write_text(json.dumps(results, indent=1, default=float))
    print(f"{len(results) - n_fail}/{len(results)} rows meet every target (E error, G smooth's gain, D dead lines' "
          f"cost over noise-only refine, F filled views, B centres' bias); wall {time.perf_counter() - t_start:.0f} s")
    return 1 if n_fail else 0


if __name__ == "__main__":
    sys.exit(main())

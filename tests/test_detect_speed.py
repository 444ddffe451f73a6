"""Detection's compiled centroid (issue 22, item 4): the same numbers as the numpy statement of it, and
a chiral phantom read out mirrored refused within twice the unflipped scan's detect."""

from __future__ import annotations

import math
import time

import h5py
import numpy as np
import pytest

from cbctcal.detect import MirroredPanelError, detect_scan
from cbctcal.detect.centres import _iso_direction, _psum, measure_shadow
from cbctcal.geometry import Detector, circular_orbit, wrap_angle
from cbctcal.flex import FlexModel
from cbctcal.phantom import load_phantom
from cbctcal.simulate import SimulationSettings, simulate_scan


# -- the numpy statement of detect.centres.measure_shadow and _iso_direction (before they were compiled) ----

def _measure_numpy(T, L, p0, r, margin, others, other_r, i0_var, floor, taper=0.0):
    n_v, n_u = T.shape
    R = r + margin
    if np.all(np.isfinite(p0)):
        edge = min(p0[0] + 0.5, p0[1] + 0.5, n_u - 0.5 - p0[0], n_v - 0.5 - p0[1]) - 0.25
        if R + 0.5 * taper > edge:
            taper = min(taper, max(0.0, 2.0 * (edge - (r + 0.5))))
            R = min(R, edge - 0.5 * taper)
    r_out = R + 0.5 * taper
    ann_in = r_out + 0.5
    ann_out = ann_in + 1.5

    def cut(q):
        return min(q[0] - r_out, q[1] - r_out) < -0.5 or q[0] + r_out > n_u - 0.5 or q[1] + r_out > n_v - 0.5

    def window(d2):
        if taper <= 0:
            return (d2 < R * R).astype(float)
        x = np.clip((r_out - np.sqrt(d2)) / taper, 0.0, 1.0)
        return 0.5 - 0.5 * np.cos(np.pi * x)

    bad = (np.array(p0, float), 0.0, np.nan, np.inf, np.inf, False, np.inf)
    if not np.all(np.isfinite(p0)) or not math.isfinite(r) or R < r + 0.5:
        return bad
    h = int(math.ceil(ann_out + 1.5))
    cu, cv = int(round(p0[0])), int(round(p0[1]))
    if cut(p0):
        return bad
    u0, u1, v0, v1 = max(0, cu - h), min(n_u, cu + h + 1), max(0, cv - h), min(n_v, cv + h + 1)
    t = T[v0:v1, u0:u1]
    uu = np.arange(u0, u1, dtype=float)[None, :]
    vv = np.arange(v0, v1, dtype=float)[:, None]
    excl = np.zeros(t.shape, bool)
    if len(others):
        o = np.asarray(others, float)
        keep = (np.abs(o[:, 0] - cu) < h + other_r + 2) & (np.abs(o[:, 1] - cv) < h + other_r + 2)
        for (ou, ov), rr in zip(o[keep], np.asarray(other_r, float)[keep]):
            excl |= (uu - ou) ** 2 + (vv - ov) ** 2 < (rr + 1.0) ** 2
    p = np.array(p0, float)
    bg = None
    for it in range(8):
        d2 = (uu - p[0]) ** 2 + (vv - p[1]) ** 2
        win = window(d2)
        ann = (d2 >= ann_in * ann_in) & (d2 < ann_out * ann_out) & ~excl
        if ann.sum() < 8 or (win > 0).sum() < 4:
            return bad
        if bg is None or it >= 2:
            bg = float(np.median(t[ann]))
        w = (t - bg) * win
        sw = w.sum()
        if not sw > 0:
            return bad
        new = np.array([(w * uu).sum() / sw, (w * vv).sum() / sw])
        step = math.hypot(*(new - p))
        p = new
        if cut(p):
            return bad
        if math.hypot(*(p - p0)) > 1.5:
            return p, float(sw), np.nan, np.inf, float(math.hypot(*(p - p0))), True, np.inf
        if step < 1e-4 and it >= 2:
            break
    d2 = (uu - p[0]) ** 2 + (vv - p[1]) ** 2
    win = window(d2)
    ann = (d2 >= ann_in * ann_in) & (d2 < ann_out * ann_out) & ~excl
    resid = t[ann] - bg
    ann_max = float(resid.max()) if resid.size else np.inf
    Lp = L[v0:v1, u0:u1]
    if i0_var is not None:
        var = np.exp(np.clip(Lp, -50, 50)) * i0_var
    else:
        s_bg = 1.4826 * float(np.median(np.abs(resid - np.median(resid))))
        var = s_bg ** 2 * np.exp(np.clip(Lp - float(np.median(Lp[ann])), 0, 20))
    du, dv = (uu - p[0]) * win, (vv - p[1]) * win
    su = math.sqrt(float((var * du * du).sum())) / sw
    sv = math.sqrt(float((var * dv * dv).sum())) / sw
    sig = math.sqrt(0.5 * (su * su + sv * sv) + floor * floor)
    ann_rms = float(np.sqrt(np.mean(resid ** 2))) if resid.size else np.inf
    return p, float(sw), sig, ann_max, float(math.hypot(*(p - p0))), True, ann_rms


def _iso_numpy(L, p, r, margin, axis_angle, others, other_r, min_step=0.02, min_turn=np.radians(5.0)):
    n_v, n_u = L.shape
    r1, r2 = r + margin + 1.5, r + margin + 5.0
    h = int(math.ceil(r2)) + 1
    cu, cv = int(round(p[0])), int(round(p[1]))
    u0, u1, v0, v1 = max(0, cu - h), min(n_u, cu + h + 1), max(0, cv - h), min(n_v, cv + h + 1)
    vv, uu = np.mgrid[v0:v1, u0:u1]
    du, dv = uu - p[0], vv - p[1]
    d2 = du * du + dv * dv
    ring = (d2 >= r1 * r1) & (d2 < r2 * r2)
    for (ou, ov), rr in zip(np.asarray(others, float).reshape(-1, 2), np.asarray(other_r, float).reshape(-1)):
        if abs(ou - p[0]) > 1e-9 or abs(ov - p[1]) > 1e-9:
            ring &= (uu - ou) ** 2 + (vv - ov) ** 2 >= (rr + 2.0) ** 2
    if ring.sum() < 20:
        return None
    A = np.stack([np.ones(ring.sum()), du[ring], dv[ring]], 1)
    (_, gu, gv), *_ = np.linalg.lstsq(A, L[v0:v1, u0:u1][ring], rcond=None)
    if abs(gu * math.sin(axis_angle) + gv * math.cos(axis_angle)) * 2 * r2 < min_step:
        return None
    iso = math.atan2(-gv, gu)
    if abs(float(wrap_angle(2 * (iso - axis_angle)))) < 2 * min_turn:
        return None
    return iso


def _frame(rng, n=96, k=14):
    """A noisy frame with ``k`` sphere shadows (radius 2-4 px), a ramp and a ridge; the shadows' centres."""
    vv, uu = np.mgrid[0:n, 0:n].astype(float)
    L = 0.02 * uu + 0.5 * np.exp(-((uu - 0.6 * n) / 3.0) ** 2) + rng.normal(0, 0.01, (n, n))
    c = rng.uniform(-1.0, n, (k, 2))  # some on or past the edge
    rad = rng.uniform(2.0, 4.0, k)
    for (u, v), r in zip(c, rad):
        L += 0.9 * np.sqrt(np.clip(1 - ((uu - u) ** 2 + (vv - v) ** 2) / r ** 2, 0, None))
    return L, c, rad


def test_pairwise_sum_is_numpys():
    rng = np.random.default_rng(1)
    for n in list(range(1, 300)) + [361, 529, 1023, 1681, 4099]:
        a = rng.normal(size=n) * 10.0 ** rng.uniform(-3, 3, n)
        assert _psum(a, 0, n) == a.sum(), n
    b = rng.normal(size=(19, 19))
    assert _psum(b.ravel(), 0, b.size) == b.sum()


@pytest.mark.parametrize("taper", [0.0, 1.0])
@pytest.mark.parametrize("i0_var", [None, 1e-5])
def test_compiled_centroid_is_the_numpy_one(taper, i0_var):
    """Centres, integrals and annulus figures to the bit; the uncertainty to rounding (numpy's exp
    and the C library's differ in the last bit)."""
    rng = np.random.default_rng(int(taper * 10 + (i0_var is None)))
    n_cases = 0
    for _ in range(6):
        L, c, rad = _frame(rng)
        T = L - np.median(L)
        for j in range(len(c)):
            others, other_r = np.delete(c, j, 0), np.delete(rad, j)
            p0 = c[j] + rng.normal(0, 0.4, 2)
            a = _measure_numpy(T, L, p0, rad[j], 1.0, others, other_r, i0_var, 0.004, taper)
            b = measure_shadow(T, L, p0, rad[j], 1.0, others, other_r, i0_var, 0.004, taper)
            assert b.ok == a[5]
            assert np.array_equal(b.uv, a[0]) and b.integral == a[1]
            assert b.annulus_max == a[3] and b.annulus_rms == a[6]
            assert b.moved == pytest.approx(a[4], rel=1e-14, abs=1e-15)
            assert (math.isnan(b.sigma) and math.isnan(a[2])) or b.sigma == pytest.approx(a[2], rel=1e-12)
            n_cases += a[5] and math.isfinite(a[2])
    assert n_cases > 20  # most windows measured, some cut by the edge or drifting


def test_compiled_ring_gives_the_numpy_iso_direction():
    rng = np.random.default_rng(5)
    n_dir = 0
    for _ in range(6):
        L, c, rad = _frame(rng)
        for j in range(len(c)):
            args = (L, c[j], rad[j], 1.5, rng.uniform(-np.pi, np.pi), np.delete(c, j, 0), np.delete(rad, j))
            a, b = _iso_numpy(*args), _iso_direction(*args)
            assert a == b
            n_dir += a is not None
    assert n_dir > 5


@pytest.mark.slow
def test_a_mirrored_helix_is_refused_within_twice_the_detect_time(tmp_path):
    """The helix (chiral) read out mirrored aligns in no view: the scouts are tried mirrored before the
    sweep would start every view pose-free (it took 6 x the unflipped detect; the issue saw 691 s
    against 18 s). Process CPU time, so that the machine's load does not decide."""
    ph = load_phantom("example-bblist")
    p = tmp_path / "helix.h5"
    simulate_scan(p, ph, circular_orbit(48, Detector(384, 384, 1.0, 1.0)), FlexModel.preset("linac"),
                  SimulationSettings(i0=1e5, seed=21))
    m = tmp_path / "mirrored.h5"
    m.write_bytes(p.read_bytes())
    with h5py.File(m, "a") as f:
        f["projections"][...] = f["projections"][()][:, :, ::-1]
    detect_scan(p, phantom=ph)  # warm (compiled code loaded, imports)
    c0 = time.process_time()
    det, _ = detect_scan(p, phantom=ph)
    t_plain = time.process_time() - c0
    assert det.view_ok.sum() >= 46
    c0 = time.process_time()
    with pytest.raises(MirroredPanelError, match="mirrored"):
        detect_scan(m, phantom=ph)
    t_mirror = time.process_time() - c0
    assert t_mirror <= 2.0 * t_plain, (t_mirror, t_plain)

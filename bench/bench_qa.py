"""Trust in the QA measure: wire FWHM and MTF on ideal-orbit reconstructions against their prediction.

Noise-free scans of the cho24 wire (tube removed, so nothing but the wire; BBs are off this panel)
on an ideal orbit, default geometry (360 views, 0.8 mm pixels, SID 1000, SDD 1536; 48 rows are
enough for a wire parallel to the axis), reconstructed by FDK at several voxel sizes, blurs and
windows, measured by ``cbctcal.qa.measure_wire`` and compared with ``qa.predict_wire_measurement``
(the same fit on the predicted image: pixel aperture, sampled blur, periodic ramp and window,
linear interpolation, voxel sampling; docs/QA.md). Prints measured / predicted per case, and for the
MTF also the crossings of the predicted transfer function ``H`` itself (no image, no LSF).
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from cbctcal import qa
from cbctcal.geometry import Detector, circular_orbit
from cbctcal.phantom import load_phantom
from cbctcal.grid import Volume
from cbctcal.reconstruct import fdk_arrays
from cbctcal.simulate import SimulationSettings, render_chunks


def main() -> None:
    ph = dataclasses.replace(load_phantom("cho24"), tubes=[])
    orbit = circular_orbit(360, Detector(512, 48, 0.8, 0.8))
    wire = qa.world_wire(ph)
    s = qa.QASettings(search_radius=1.0)
    print("| blur (px) | window | voxel (mm) | FWHM measured | predicted | ratio | MTF50 meas. / pred. / H | "
          "MTF10 meas. / pred. / H (lp/mm) |")
    print("|---|---|---|---|---|---|---|---|")
    freq = np.linspace(0, 3, 3001)
    worst = 0.0
    t0 = time.perf_counter()
    for blur, window in ((0.0, "ram-lak"), (0.5, "ram-lak"), (1.0, "ram-lak"), (0.0, "hann")):
        st = SimulationSettings(noise=False, kind="line_integral", blur_sigma_px=blur)
        li = np.concatenate([b for _, b in render_chunks(orbit, ph, st, chunk=60)])
        h = qa.predicted_transfer(orbit, wire.center, freq, blur_px=blur, window=window)  # the system's MTF
        h50, h10 = qa.mtf_crossing(freq, h, 0.5), qa.mtf_crossing(freq, h, 0.1)
        for vox, phase in ((0.05, 0.0), (0.1, 0.0), (0.2, 0.0), (0.52, 0.0), (0.52, 0.5)):
            n = 2 * int(6.5 / vox) + 1  # odd: a voxel near the wire's centre, unless shifted by ``phase`` voxels
            c = (wire.center[0] + 0.013 + phase * vox, 0.0, wire.center[2] - 0.021 + phase * vox)
            g = Volume.centred((n, 3, n), (vox, 2.0, vox), c)
            m = qa.measure_wire(fdk_arrays(li, orbit, g, window=window), g, wire, settings=s)
            p = qa.predict_wire_measurement(orbit, wire, g, blur_px=blur, window=window, settings=s)
            fm, fp = m.stats("fwhm")["mean"], p.stats("fwhm")["mean"]
            if np.isfinite(fm / fp):
                worst = max(worst, abs(fm / fp - 1))
            vx = f"{vox:g}" + (" (wire between voxels)" if phase else "")
            print(f"| {blur:g} | {window} | {vx} | {fm:.4f} | {fp:.4f} | {fm / fp:.4f} | "
                  f"{m.mtf50:.3f} / {p.mtf50:.3f} / {h50:.3f} | {m.mtf10:.3f} / {p.mtf10:.3f} / {h10:.3f} |", flush=True)
    print(f"\nlargest |measured / predicted - 1| of the FWHM: {100 * worst:.2f} %  ({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()

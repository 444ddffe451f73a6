"""Calibration methods (``cbctcal calibrate``): see ``docs/CALIBRATE.md``. The camera maths they share
with detection (the DLT, the view rule, single-view refinement, the Jacobian) is :mod:`cbctcal.camera`'s.

* :mod:`.methods` - the registry of calibration methods (what each needs, how it fits, its options).
* :mod:`.common` - checked inputs, per-view result containers, flags.
* :mod:`.cho` - closed-form two-ring solution (Cho et al. 2005, projective route).
* :mod:`.dlt` - the DLT start: each view's normalised DLT projected onto the 9-parameter model.
* :mod:`.refine` - per-view Fisher information.
* :mod:`.smooth` - joint orbit: Fourier series in gantry angle, order by cross-validation, steps.
* :mod:`.singlebb` - Fahrig & Holdsworth 2000 comparator (detector shifts from one BB).
* :mod:`.phase` - the BB centres' sub-pixel phase bias, measured from the fits' residuals and removed.
* :mod:`.bundle` - joint bundle adjustment of every view and the BB positions (phantom self-calibration).
* :mod:`.refinement` - ``--refine-phantom``: the joint fit after the per-view fits, the drawing test's decision.
* :mod:`.orbit` - orbit summary, rigid alignment, accuracy against truth, Cramer-Rao bound.
"""

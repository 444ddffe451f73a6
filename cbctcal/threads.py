"""Threads of the numerical libraries: numpy's BLAS held to one thread where many small calls would
wait for a core on every call (calibration's solves and norms)."""

from __future__ import annotations

from contextlib import contextmanager

import numpy as np

__all__ = ["single_threaded_blas"]


@contextmanager
def single_threaded_blas():
    """Run the block with numpy's BLAS on one thread (restored afterwards), via ``threadpoolctl``.

    Calibration makes many small BLAS calls (LSMR's ~4e4 vector norms in the joint adjustment,
    9x9 and ~160x160 solves elsewhere). On a shared, oversubscribed machine OpenBLAS's worker
    threads wait for a core on every call: measured here at load average ~3 on 2 cores, the norm
    of a 15000-vector took 8 ms on 2 threads and 8 us on 1. Only numpy's BLAS is limited
    (:func:`_numpy_blas_paths`: the one its wheel ships, else the shared one it links, as in conda
    or a system package); a BLAS another wheel ships (scipy's own) keeps its threads. Does nothing
    where numpy's BLAS is not one threadpoolctl knows (Apple's Accelerate).
    """
    from threadpoolctl import ThreadpoolController

    ctl = ThreadpoolController()
    with ctl.select(filepath=_numpy_blas_paths(ctl)).limit(limits=1):
        yield


def _numpy_blas_paths(ctl) -> list[str]:
    """The file paths of the loaded BLAS libraries numpy uses, whatever its layout: those of numpy's
    own folders (a wheel's ``numpy.libs`` beside the package on Linux and Windows, ``numpy/.dylibs``
    on macOS); where there are none, numpy links a shared BLAS (conda, a system package, a build
    from source): every BLAS outside the installed packages' folders (not one another wheel ships,
    such as ``scipy.libs``)."""
    import os
    import site
    import sysconfig

    def inside(path: str, folder: str) -> bool:
        return os.path.realpath(path).startswith(os.path.realpath(folder) + os.sep)

    blas = [c.filepath for c in ctl.lib_controllers if c.user_api == "blas"]
    here = os.path.dirname(np.__file__)
    own = [p for p in blas if inside(p, os.path.join(here, os.pardir, "numpy.libs")) or inside(p, here)]
    if own:
        return own
    paths = sysconfig.get_paths()
    packages = {paths["purelib"], paths["platlib"], *site.getsitepackages()}
    if site.ENABLE_USER_SITE:
        packages.add(site.getusersitepackages())
    return [p for p in blas if not any(inside(p, d) for d in packages)]

"""The voxel grid of a reconstruction, beside the geometry it is reconstructed in: what the
reconstructor fills and what qa measures on (docs/RECONSTRUCT.md, docs/QA.md).

Layout follows ITK/RTK: an array indexed ``[k, j, i]`` for world ``(x, y, z) = origin + (i, j, k) *
spacing`` (mm); the rotation axis is y, so an axial slice is ``volume[:, j, :]``. Its own module
(numpy only), so that a grid is had without importing the numba reconstructor.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import CbctcalError


class ReconstructionError(CbctcalError):
    """A reconstruction request that cannot be honoured (geometry/scan mismatch, bad volume)."""


@dataclass(frozen=True)
class Volume:
    """A voxel grid: ``shape`` (nz, ny, nx) array order, ``spacing`` and ``origin`` (x, y, z) mm.

    ``origin`` is the world position of the centre of voxel [0, 0, 0].
    """

    shape: tuple[int, int, int]
    spacing: tuple[float, float, float]
    origin: tuple[float, float, float]

    def __post_init__(self):
        if len(self.shape) != 3 or min(self.shape) < 1:
            raise ReconstructionError(f"volume size must be 3 positive integers, got {self.shape}")
        if not all(np.isfinite(self.spacing)) or min(self.spacing) <= 0:
            raise ReconstructionError(f"voxel size must be positive and finite, got {self.spacing}")
        if not all(np.isfinite(self.origin)):
            raise ReconstructionError(f"volume origin must be finite, got {self.origin} (a centre or voxel size of inf/NaN?)")

    @classmethod
    def centred(cls, size_xyz, voxel_mm, center=(0.0, 0.0, 0.0)) -> "Volume":
        """The grid of ``size_xyz`` voxels centred on ``center``.

        Parameters
        ----------
        size_xyz : sequence of 3 int
            Voxels along x, y, z (note: the reverse of ``shape``'s array order).
        voxel_mm : float or sequence of 3 float
            Voxel size in mm: one value for cubic voxels, or (x, y, z).
        center : sequence of 3 float
            World position (mm) of the grid's centre; default the isocentre (0, 0, 0).

        Returns
        -------
        Volume
            ``shape`` (nz, ny, nx), ``spacing`` (x, y, z) mm and the ``origin`` that puts the
            middle of the grid on ``center``.

        Raises
        ------
        ReconstructionError
            A size that is not positive, a voxel size that is not positive and finite, or a
            non-finite centre.
        """
        nx, ny, nz = (int(s) for s in size_xyz)
        vs = tuple(float(v) for v in (voxel_mm if np.ndim(voxel_mm) else (voxel_mm,) * 3))
        origin = tuple(float(c) - (n - 1) / 2.0 * v for c, n, v in zip(center, (nx, ny, nz), vs))
        return cls((nz, ny, nx), vs, origin)

    @property
    def n_voxels(self) -> int:
        return int(np.prod(self.shape))

    def axis(self, i: int) -> np.ndarray:
        """World coordinates (mm) along x (0), y (1) or z (2).

        Parameters
        ----------
        i : int
            The axis: 0 for x, 1 for y, 2 for z.

        Returns
        -------
        ndarray
            The voxel centres' world coordinate (mm) along that axis, ``shape[2 - i]`` values.
        """
        n = self.shape[2 - i]
        return self.origin[i] + self.spacing[i] * np.arange(n)

    def world_to_index(self, pts) -> np.ndarray:
        """(M, 3) world mm -> (M, 3) fractional indices (i, j, k) along (x, y, z).

        Parameters
        ----------
        pts : array_like, (M, 3)
            World points (x, y, z), mm.

        Returns
        -------
        ndarray, (M, 3)
            Fractional voxel indices (i, j, k); integers are voxel centres.
        """
        return (np.asarray(pts, float) - np.asarray(self.origin)) / np.asarray(self.spacing)

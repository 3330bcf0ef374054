"""The CT grid's frame: where a model's CT voxels sit in the model's coordinates.

A model's positions are in the file's frame p (LPS for DICOM, NIfTI and
NRRD; index x spacing for .npz/.h5 volumes: docs/schema.md). Its label
volumes (`/tissue/labels`, `/labels/volume`) are on the CT grid, whose
index-aligned millimetres q = (i sx, j sy, k sz) (x, y, z order; voxel
(k, j, i)'s centre) map to p = R q + t, R a rotation. The model's root
attributes say which: `ct_affine` (index (k, j, i, 1) -> p), else
`spacing_mm` (z, y, x) and `origin_mm`. Both surface springs' rays and the
volumetric model read the labels through it, and so does the profile's CT
outline.
"""
from __future__ import annotations

from typing import Any, Mapping

import numpy as np

__all__ = ["CTFrame"]


class CTFrame:
    """Index-aligned millimetres q = (ix sx, iy sy, iz sz) and the file's coordinates p = R q + t.

    Args:
        spacing_zyx: the voxel size (z, y, x) in mm (used without an affine).
        affine: 4x4 index (k, j, i, 1) -> p (the model's `ct_affine`), or None.
        origin_xyz: p of voxel (0, 0, 0) without an affine (default 0).
    """

    def __init__(self, spacing_zyx, affine=None, origin_xyz=None):
        spacing_zyx = np.asarray(spacing_zyx, dtype=float)
        if affine is not None:
            a = np.asarray(affine, dtype=float).reshape(4, 4)
            cols = a[:3, [2, 1, 0]]                         # index axes x, y, z
            self.spacing = np.linalg.norm(cols, axis=0)
            self.rotation = cols / self.spacing
            self.translation = a[:3, 3].copy()
        else:
            self.spacing = spacing_zyx[::-1].copy()
            self.rotation = np.eye(3)
            self.translation = np.zeros(3) if origin_xyz is None else np.asarray(origin_xyz, dtype=float)

    @classmethod
    def from_attrs(cls, attrs: Mapping[str, Any]) -> CTFrame:
        """The frame of a model's root attributes (`spacing_mm`, `ct_affine`, `origin_mm`)."""
        return cls(attrs["spacing_mm"], attrs.get("ct_affine"), attrs.get("origin_mm"))

    def to_grid(self, p):
        """File-frame points p (n, 3) -> index-aligned mm q (n, 3)."""
        return (np.asarray(p, dtype=float) - self.translation) @ self.rotation

    def from_grid(self, q):
        """Index-aligned mm q (n, 3) -> file-frame points p (n, 3)."""
        return np.asarray(q, dtype=float) @ self.rotation.T + self.translation

    def voxel_index(self, p):
        """The CT voxel (k, j, i) nearest each file-frame point (n, 3), int64; not clipped to the grid."""
        return np.rint(self.to_grid(p) / self.spacing).astype(np.int64)[:, ::-1]

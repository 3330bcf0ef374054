"""Label volumes (segmentations, e.g. exported from 3D Slicer) on the CT grid.

A label map names the bone segments: voxel value N > 0 belongs to segment N,
0 to none. It must lie on the CT's own grid (same shape and geometry); it is
brought into the internal frame with the CT's reorientation, stored in
model.h5 and used to give each bone attachment point the label of the
labelled voxel nearest to it (attachment points sit on the bone's surface,
where a voxel may fall just outside the segmentation).
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage

from facepetsc.errors import InputError

# An attachment point takes the label of the nearest labelled voxel within this many voxels.
REACH_VOXELS = 2.0


class LabelError(InputError):
    """A label map that does not fit the CT."""


def check_labels(values, path) -> np.ndarray:
    """The label map as uint16, refusing non-integer, negative or huge values."""
    arr = np.asarray(values)
    if arr.ndim != 3:
        raise LabelError(f"{path}: a label map must be 3-D, got shape {arr.shape}")
    if arr.dtype.kind == "f":
        if not np.all(np.isfinite(arr)) or np.any(arr != np.round(arr)):
            raise LabelError(f"{path}: label values must be whole numbers")
    elif arr.dtype.kind not in "iub":
        raise LabelError(f"{path}: label map has non-numeric dtype {arr.dtype}")
    if arr.size and (arr.min() < 0 or arr.max() > 65535):
        raise LabelError(f"{path}: label values must lie in 0..65535, got {arr.min()}..{arr.max()}")
    if not np.any(arr):
        raise LabelError(f"{path}: label map holds no label (all voxels 0)")
    return arr.astype(np.uint16)


def place_on_grid(labels, label_affine, ct_affine, ct_shape, path):
    """A label map on a sub-grid of the CT (same spacing and directions, the origin a whole number of
    voxels away: 3D Slicer's cropped exports) placed on the CT's grid; None when the grids differ."""
    la, ca = np.asarray(label_affine, float), np.asarray(ct_affine, float)
    if not np.allclose(la[:3, :3], ca[:3, :3], atol=1e-4):
        return None
    start = np.linalg.solve(ca[:3, :3], la[:3, 3] - ca[:3, 3])
    if np.abs(start - np.rint(start)).max() > 1e-3:
        return None
    start = np.rint(start).astype(int)
    stop = start + np.array(labels.shape)
    lo, hi = np.maximum(start, 0), np.minimum(stop, ct_shape)
    out = np.zeros(ct_shape, labels.dtype)
    if np.any(hi <= lo):
        raise LabelError(f"{path}: the label map lies outside the CT")
    src = tuple(slice(a - s, b - s) for a, b, s in zip(lo, hi, start))
    inner = labels[src]
    if np.count_nonzero(inner) != np.count_nonzero(labels):
        raise LabelError(f"{path}: labelled voxels lie outside the CT")
    out[tuple(slice(a, b) for a, b in zip(lo, hi))] = inner
    return out


def label_points(labels, spacing, points_mm, reach_voxels=REACH_VOXELS) -> np.ndarray:
    """Label (n,) of each internal-mm point: the nearest labelled voxel within reach, else 0."""
    p = np.asarray(points_mm, float).reshape(-1, 3)
    out = np.zeros(len(p), np.uint16)
    ok = np.all(np.isfinite(p), axis=1)
    if not ok.any():
        return out
    sz, sy, sx = (float(s) for s in spacing)
    idx = np.rint(np.stack([p[ok, 2] / sz, p[ok, 1] / sy, p[ok, 0] / sx], axis=1)).astype(int)
    shape = np.array(labels.shape)
    pad = int(np.ceil(reach_voxels)) + 1
    lo = np.clip(idx.min(axis=0) - pad, 0, shape - 1)
    hi = np.clip(idx.max(axis=0) + pad + 1, 1, shape)
    box = labels[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
    if not np.any(box):
        return out
    # distance (voxels, anisotropic in mm) to the nearest labelled voxel, and its index
    dist, near = ndimage.distance_transform_edt(box == 0, sampling=(sz, sy, sx), return_indices=True)
    local = np.clip(idx - lo, 0, np.array(box.shape) - 1)
    inside = np.all((idx >= 0) & (idx < shape), axis=1)
    k, j, i = local.T
    reach_mm = reach_voxels * max(sz, sy, sx)
    hit = inside & (dist[k, j, i] <= reach_mm)
    nk, nj, ni = near[0][k, j, i], near[1][k, j, i], near[2][k, j, i]
    vals = np.where(hit, box[nk, nj, ni], 0)
    out[np.flatnonzero(ok)] = vals
    return out

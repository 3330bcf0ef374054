"""Test helper: the phantom written as scanners and research tools write CT.

The phantom's array is in the pipeline's internal frame (z from the head
towards the neck, y from the face backwards, x towards the patient's right).
PHANTOM_ORIGIN puts its first voxel somewhere in LPS, as a scanner would.
A variant is the same anatomy stored with the array axes permuted and
flipped (a different slice direction, slice order or in-plane orientation);
its affine is the phantom's affine composed with that index map, so every
variant describes the same voxels at the same patient positions.
"""
import numpy as np

# float32-exact, so NIfTI's single-precision geometry holds it exactly
PHANTOM_ORIGIN = (-75.5, -179.0, -158.25)

# name -> (order, flips): variant axis a holds internal axis order[a], reversed if a in flips
VARIANTS = {
    "axial feet-to-head HFS (usual DICOM order)": ((0, 1, 2), (0, 2)),
    "axial head-to-feet HFS": ((0, 1, 2), (2,)),
    "axial FFS": ((0, 1, 2), (0,)),
    "axial prone (HFP)": ((0, 1, 2), (1,)),
    "axial rows along x": ((0, 2, 1), (0, 1)),
    "coronal": ((1, 0, 2), (2,)),
    "coronal reversed": ((1, 0, 2), (0, 1)),
    "sagittal": ((2, 0, 1), (0,)),
    "RAS canonical (NIfTI)": ((0, 1, 2), (0, 1)),
    "LPS canonical (ITK)": ((0, 1, 2), (0, 2)),
    "internal": ((0, 1, 2), ()),
}


def phantom_affine(spacing, origin=PHANTOM_ORIGIN):
    """4x4 internal index (k, j, i, 1) -> LPS mm: k towards the feet, j posterior, i to the right.

    Written out here rather than taken from the code under test."""
    sz, sy, sx = (float(s) for s in spacing)
    a = np.array([[0.0, 0.0, -sx, 0.0], [0.0, sy, 0.0, 0.0], [-sz, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
    a[:3, 3] = origin
    return a


def variant(vol, affine, order, flips):
    """(array, affine) of the same anatomy stored with permuted/flipped axes."""
    out = np.transpose(vol, order)
    if flips:
        out = np.flip(out, flips)
    m = np.zeros((4, 4))
    m[3, 3] = 1.0
    for a, src in enumerate(order):
        if a in flips:
            m[src, a] = -1.0
            m[src, 3] = out.shape[a] - 1
        else:
            m[src, a] = 1.0
    return np.ascontiguousarray(out), np.asarray(affine, float) @ m


def shuffled_names(n, seed=0):
    """File names without extension in an order unrelated to the slices."""
    rng = np.random.default_rng(seed)
    return [f"IM{v:05d}" for v in rng.permutation(n) * 7 + 11]


def to_lps(points, affine_internal, spacing):
    """Internal mm points (x, y, z) -> LPS through the phantom's affine (an independent route)."""
    p = np.asarray(points, float)
    sz, sy, sx = spacing
    idx = np.stack([p[..., 2] / sz, p[..., 1] / sy, p[..., 0] / sx, np.ones(p.shape[:-1])], axis=-1)
    return (idx @ np.asarray(affine_internal).T)[..., :3]

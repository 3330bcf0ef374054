"""Texture maps over the (u, v) parameter domain: boundary conditions, stiffness.

The one convention (docs/outputs.md), shared by whoever paints a map and by
`facepetsc simulate` which reads it:

- The image covers the (u, v) bounding box of `/mesh/uv` of the model:
  uv_min = uv.min(axis=0), uv_max = uv.max(axis=0).
- Column 0 is min u, the last column max u (u grows to the right).
- **Row 0 is min v**, the last row max v. v = z grows towards the neck, so
  the top of the head is at the top of the image: the face unrolled, upright.
- The box's edges are the outer edges of the border pixels: a point maps to
  the pixel that contains it, col = floor((u − u_min)/(u_max − u_min)·W),
  clipped to [0, W−1] (the max edge belongs to the last pixel); same for rows.
- Boundary-condition map (RGB): red = non-rigid (free), blue = rigid. A pixel
  is non-rigid when its red value exceeds its blue value; anything else
  (blue, black, white, grey) is rigid, so unpainted areas stay rigid.
"""
import os

import cv2
import numpy as np

from .errors import InputError
from .schema import atomic_write_bytes


def _box(uv_min, uv_max):
    lo = np.asarray(uv_min, dtype=float).reshape(2)
    hi = np.asarray(uv_max, dtype=float).reshape(2)
    if not np.all(np.isfinite(lo)) or not np.all(np.isfinite(hi)) or np.any(hi <= lo):
        raise InputError(f"(u, v) box {lo.tolist()} .. {hi.tolist()} is empty or not finite")
    return lo, hi


def uv_to_pixel(uv, uv_min, uv_max, shape):
    """(row, col) integer arrays of the pixels holding the points `uv` (n, 2).

    shape: the image shape (H, W[, channels])."""
    uv = np.asarray(uv, dtype=float)
    lo, hi = _box(uv_min, uv_max)
    h, w = int(shape[0]), int(shape[1])
    t = (uv - lo) / (hi - lo)
    col = np.clip(np.floor(t[..., 0] * w), 0, w - 1).astype(np.int64)
    row = np.clip(np.floor(t[..., 1] * h), 0, h - 1).astype(np.int64)
    return row, col


def pixel_to_uv(row, col, uv_min, uv_max, shape):
    """(u, v) of pixel centres: the inverse of uv_to_pixel on pixel centres."""
    lo, hi = _box(uv_min, uv_max)
    h, w = int(shape[0]), int(shape[1])
    u = lo[0] + (np.asarray(col, dtype=float) + 0.5) / w * (hi[0] - lo[0])
    v = lo[1] + (np.asarray(row, dtype=float) + 0.5) / h * (hi[1] - lo[1])
    return np.stack([u, v], axis=-1)


def read_rgb(path):
    """An image file as an (H, W, 3) uint8 RGB array (alpha dropped)."""
    path = os.fspath(path)
    if not os.path.exists(path):
        raise InputError(f"{path}: no such image")
    img = cv2.imread(path, cv2.IMREAD_COLOR)      # BGR
    if img is None:
        raise InputError(f"{path}: not a readable image")
    return img[..., ::-1].copy()


def sample(image, uv, uv_min, uv_max):
    """Image values at the points `uv` (nearest pixel, the convention above)."""
    image = np.asarray(image)
    row, col = uv_to_pixel(uv, uv_min, uv_max, image.shape)
    return image[row, col]


def free_from_rgb(image, uv, uv_min=None, uv_max=None):
    """Boolean per vertex: True (non-rigid) where the map is red (R > B).

    uv_min/uv_max default to the bounding box of `uv` itself, i.e. the mesh's."""
    uv = np.asarray(uv, dtype=float)
    uv_min = uv.min(axis=0) if uv_min is None else uv_min
    uv_max = uv.max(axis=0) if uv_max is None else uv_max
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] < 3:
        raise InputError(f"boundary-condition map must be an RGB image, got shape {image.shape}")
    rgb = sample(image[..., :3].astype(np.int32), uv, uv_min, uv_max)
    return rgb[:, 0] > rgb[:, 2]


def relief_shading(skin, triangles):
    """Per-vertex value in [0, 1]: how squarely the skin faces away from the
    head's vertical axis (1 = like a cylinder, darker on the nose's flanks,
    round the eyes and under the chin) - landmarks to paint by."""
    skin = np.asarray(skin, dtype=float)
    tri = np.asarray(triangles, dtype=np.int64)
    p = skin[tri]
    fn = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])         # area-weighted face normals
    vn = np.zeros_like(skin)
    for k in range(3):
        np.add.at(vn, tri[:, k], fn)
    vn /= np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-30)
    radial = skin.copy()
    radial[:, :2] -= skin[:, :2].mean(axis=0)
    radial[:, 2] = 0.0
    radial /= np.maximum(np.linalg.norm(radial, axis=1, keepdims=True), 1e-30)
    # the triangles' orientation (outward or inward) does not matter
    return np.clip(np.abs(np.sum(vn * radial, axis=1)), 0.0, 1.0)


def bc_template(uv, triangles, free, shape, skin=None, levels=32):
    """An RGB (H, W, 3) map of a vertex mask, ready to be painted over:
    triangles with a free vertex red, the rest blue, and each vertex's own
    pixel in its own colour, so free_from_rgb(bc_template(...)) gives `free`
    back (as long as no two vertices of different kinds share a pixel).

    skin: (nv, 3) vertex positions; when given, the red and blue are shaded by
    relief_shading (still pure red or blue hues, so R > B keeps its meaning)."""
    uv = np.asarray(uv, dtype=float)
    tri = np.asarray(triangles, dtype=np.int64)
    free = np.asarray(free, dtype=bool)
    h, w = int(shape[0]), int(shape[1])
    lo, hi = uv.min(axis=0), uv.max(axis=0)
    # continuous pixel coordinates (cv2 wants x = col, y = row), fixed point 4 bits
    t = (uv - lo) / (hi - lo)
    xy = np.stack([t[:, 0] * w - 0.5, t[:, 1] * h - 0.5], axis=1)
    pts = np.round(xy * 16).astype(np.int32)[tri]            # (nt, 3, 2)
    if skin is None:
        shade_v = np.ones(len(uv))
    else:
        shade_v = relief_shading(skin, tri) ** 3           # more contrast near 1
    # brightness 100..255 in `levels` steps, one fillPoly per (colour, level)
    level_v = np.round(shade_v * (levels - 1)).astype(int)
    level_t = np.round(shade_v[tri].mean(axis=1) * (levels - 1)).astype(int)

    def value(level):
        return int(round(100 + 155 * level / max(levels - 1, 1)))

    img = np.zeros((h, w, 3), np.uint8)
    img[..., 2] = 255 if skin is None else value(levels // 2)
    red = free[tri].any(axis=1)
    for is_red in (False, True):
        for level in np.unique(level_t[red == is_red]):
            sel = (red == is_red) & (level_t == level)
            colour = (value(level), 0, 0) if is_red else (0, 0, value(level))
            cv2.fillPoly(img, list(pts[sel]), colour, lineType=cv2.LINE_8, shift=4)
    row, col = uv_to_pixel(uv, lo, hi, img.shape)
    vals = np.array([value(k) for k in range(levels)], np.uint8)[level_v]
    img[row[~free], col[~free]] = np.stack([0 * vals, 0 * vals, vals], axis=1)[~free]
    img[row[free], col[free]] = np.stack([vals, 0 * vals, 0 * vals], axis=1)[free]
    return img


def write_rgb(path, image):
    """Write an RGB uint8 image (PNG by the name's extension), atomically."""
    path = os.fspath(path)
    ext = os.path.splitext(path)[1] or ".png"
    ok, buf = cv2.imencode(ext, np.ascontiguousarray(np.asarray(image)[..., ::-1]))
    if not ok:
        raise InputError(f"{path}: cannot encode an image as {ext}")
    atomic_write_bytes(path, buf.tobytes())

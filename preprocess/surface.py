"""Skin and skull range maps r(theta, z) by outside-in rays (DESIGN.md §2.1).

1. Body mask: HU > air threshold, a per-slice morphological opening (removes
   thin structures: head-rest cushion, sheets, hair, metal streaks in air),
   then the largest 3-D connected component. The head rest touches the head
   on the shipped CT, so the opening is what cuts it off.
2. Per axial slice, Canny edges (OpenCV) on a soft-tissue window; an edge
   counts only inside the (1-pixel dilated) body mask; the mask's own border
   is a fallback edge so a gap in Canny's edges cannot let a ray through.
3. Rays at angular step dtheta from the cylinder axis; the skin is the first
   counted edge met coming from outside, refined to sub-voxel precision where
   bilinearly interpolated HU crosses the air threshold next to that edge.
   The skull is the first crossing of the bone threshold further in.
4. Spikes (Canny gaps, metal streaks) are removed by a local median
   (low-pass) filter of the range map: values further than `spike_mm` from
   the local median are replaced by it.
"""
import cv2
import numpy as np
from scipy import ndimage as ndi

from facepetsc.errors import InputError


class SurfaceError(InputError):
    pass


def body_mask(hu, spacing, air_threshold=-400.0, opening_mm=3.0, reconstruct=False):
    """Largest connected component of the opened tissue mask, (z, y, x) bool."""
    sy, sx = float(spacing[1]), float(spacing[2])
    ry = max(1, int(round(opening_mm / sy)))
    rx = max(1, int(round(opening_mm / sx)))
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * rx + 1, 2 * ry + 1))
    mask = np.empty(hu.shape, dtype=bool)
    for k in range(hu.shape[0]):
        m = (hu[k] > air_threshold).astype(np.uint8)
        mask[k] = cv2.morphologyEx(m, cv2.MORPH_OPEN, kernel).astype(bool)
    lab, n = ndi.label(mask)
    if n == 0:
        raise SurfaceError(f"no tissue above {air_threshold:g} HU: is the intensity offset right?")
    sizes = np.bincount(lab.ravel())
    sizes[0] = 0
    core = lab == np.argmax(sizes)
    if not reconstruct:
        return core
    # give back thin parts of the body next to the core (nasal walls, ears,
    # nostrils' rims) that the opening removed: tissue within the opening
    # radius (+1 px) of the core. Structures further out (head rest, sheets,
    # streaks) stay out.
    kd = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * rx + 3, 2 * ry + 3))
    for k in range(hu.shape[0]):
        if core[k].any():
            near = cv2.dilate(core[k].astype(np.uint8), kd).astype(bool)
            core[k] = near & (hu[k] > air_threshold)
    return core


def axis_from_mask(mask, spacing):
    """Cylinder axis (x, y) mm: mean of the per-slice mask centroids."""
    area = mask.sum(axis=(1, 2)).astype(float)
    ys, xs = np.arange(mask.shape[1]), np.arange(mask.shape[2])
    cy = (mask.sum(axis=2) * ys).sum(1)
    cx = (mask.sum(axis=1) * xs).sum(1)
    ok = area > 0
    return np.array([cx[ok].sum() / area[ok].sum() * spacing[2], cy[ok].sum() / area[ok].sum() * spacing[1]])


def _edge_maps(hu_slice, mask_slice, window, canny):
    lo, hi = window
    img = np.clip((hu_slice - lo) * (255.0 / (hi - lo)), 0, 255).astype(np.uint8)
    edges = cv2.Canny(img, canny[0], canny[1], L2gradient=True) > 0
    m8 = mask_slice.astype(np.uint8)
    k3 = np.ones((3, 3), np.uint8)
    dil = cv2.dilate(m8, k3).astype(bool)
    border = mask_slice & ~cv2.erode(m8, k3).astype(bool)
    return (edges & dil) | border


def _bilinear(img, x, y):
    """Bilinear sample of a 2-D array at pixel coordinates (x col, y row)."""
    return ndi.map_coordinates(img, [y, x], order=1, mode="nearest")


def _refine(img, axis_px, cos, sin, r_out, r_in, thr, n=9):
    """First crossing of `thr` going from r_out to r_in (radius in pixels), linear."""
    t = np.linspace(0.0, 1.0, n)
    r = r_out[:, None] + (r_in - r_out)[:, None] * t[None, :]
    vals = _bilinear(img, axis_px[0] + r * cos[:, None], axis_px[1] + r * sin[:, None]).reshape(r.shape)
    above = vals > thr
    k = np.argmax(above, axis=1)
    has = above[np.arange(len(k)), k]
    k = np.maximum(k, 1)
    rows = np.arange(len(k))
    v0, v1 = vals[rows, k - 1], vals[rows, k]
    frac = np.clip((thr - v0) / np.where(v1 != v0, v1 - v0, 1.0), 0.0, 1.0)
    res = r[rows, k - 1] + frac * (r[rows, k] - r[rows, k - 1])
    res[~has | (vals[:, 0] > thr)] = np.nan
    return res


def range_maps(hu, mask, spacing, axis_xy, theta, air_threshold=-400.0, bone_threshold=300.0,
               max_bone_depth=40.0, window=(-1000.0, 500.0), canny=(40, 120), slices=None):
    """Skin and skull range maps (nz, ntheta) in mm along rays from axis_xy.

    Returns (skin, skull, skin_raw_px_hits) where skull is NaN where no bone
    is met within max_bone_depth of the skin. Requires isotropic in-plane
    spacing (rays are traced in pixels).
    """
    sy, sx = float(spacing[1]), float(spacing[2])
    if abs(sy - sx) > 1e-6 * max(sx, sy):
        raise SurfaceError(f"in-plane spacing must be square for the ray tracer, got {sy} x {sx} mm")
    nz, ny, nx = hu.shape
    slices = np.arange(nz) if slices is None else np.asarray(slices)
    ax_px = np.array([axis_xy[0] / sx, axis_xy[1] / sy])
    corners = np.array([[0, 0], [nx - 1, 0], [0, ny - 1], [nx - 1, ny - 1]], float)
    rmax = float(np.max(np.hypot(*(corners - ax_px).T)))
    step = 0.5
    rs = np.arange(rmax, 0.0, -step)            # outside in, pixels
    cos, sin = np.cos(theta), np.sin(theta)
    X = ax_px[0] + cos[:, None] * rs[None, :]
    Y = ax_px[1] + sin[:, None] * rs[None, :]
    inside = (X >= 0) & (X <= nx - 1) & (Y >= 0) & (Y <= ny - 1)
    flat = (np.clip(np.rint(Y), 0, ny - 1).astype(np.int64) * nx + np.clip(np.rint(X), 0, nx - 1).astype(np.int64))
    nt = len(theta)
    skin = np.full((len(slices), nt), np.nan)
    skull = np.full((len(slices), nt), np.nan)
    depth_px = max_bone_depth / sx
    rows = np.arange(nt)
    for i, k in enumerate(slices):
        hits = _edge_maps(hu[k], mask[k], window, canny).ravel()[flat] & inside
        has = hits.any(axis=1)
        if not has.any():
            continue
        j = np.argmax(hits, axis=1)
        r0 = rs[j]
        img = hu[k]
        # sub-voxel: air-threshold crossing within +-2 px of the edge pixel
        rr = _refine(img, ax_px, cos, sin, r0 + 2.0, np.maximum(r0 - 2.0, 0.0), air_threshold, n=33)
        rr = np.where(np.isfinite(rr), rr, r0)
        rr[~has] = np.nan
        skin[i] = rr * sx
        # skull: first sample above the bone threshold inward from the skin
        vals = img.ravel()[flat]
        inward = (rs[None, :] < rr[:, None]) & (rs[None, :] > rr[:, None] - depth_px)
        bone = (vals > bone_threshold) & inward & inside
        hb = bone.any(axis=1) & has
        jb = np.argmax(bone, axis=1)
        rb = _refine(img, ax_px, cos, sin, rs[np.maximum(jb - 1, 0)] + step, rs[jb] - step, bone_threshold, n=9)
        rb[~hb] = np.nan
        skull[i] = rb * sx
    return skin, skull


def despike(r, spike_mm=2.0, size=(3, 9), passes=6):
    """Replace spikes of the range map by the local median along z.

    A spike is a value further than spike_mm from BOTH its median along theta
    (size[1] rays, wrapping) and its median along z (size[0] slices): narrow
    in both directions, as Canny gaps and metal streaks are. Features that
    are narrow in theta but continuous in z (the nose, the ears) survive.
    """
    r = r.copy()
    nanmask = ~np.isfinite(r)
    pad = size[1] // 2
    replaced = np.zeros(r.shape, bool)
    fillv = np.nanmedian(r) if np.isfinite(r).any() else 0.0
    for _ in range(passes):
        fill = np.where(nanmask, fillv, r)
        padded = np.concatenate([fill[:, -pad:], fill, fill[:, :pad]], axis=1) if pad else fill
        med_t = ndi.median_filter(padded, size=(1, size[1]), mode="nearest")[:, pad:pad + r.shape[1]]
        med_z = ndi.median_filter(fill, size=(size[0], 1), mode="nearest")
        spikes = (np.abs(fill - med_t) > spike_mm) & (np.abs(fill - med_z) > spike_mm) & ~nanmask
        replaced |= spikes
        r[spikes] = med_z[spikes]
        if not spikes.any():
            break
    return r, replaced


def face_z_range(skin, z, theta, face_theta, sector_deg=25.0, up_mm=None, down_mm=None, neck_drop_mm=25.0,
                 up_ratio=0.8):
    """Automatic chin-to-forehead z-range (indices into z) from the frontal profile.

    The nose tip is the slice whose frontal sector reaches furthest from the
    axis; the chin is the last slice before the frontal profile falls for good
    more than `neck_drop_mm` below the nose tip (the neck); the forehead lies
    `up_ratio` times as far above the nose tip as the chin lies below it,
    clipped to the scan. Assumes z grows towards the neck (as in the shipped
    CT); otherwise give the z-range.
    """
    d = np.angle(np.exp(1j * (theta - face_theta)))
    sector = np.abs(d) <= np.radians(sector_deg)
    with np.errstate(all='ignore'):
        fin = np.where(sector[None, :] & np.isfinite(skin), skin, -np.inf)
        prof = fin.max(axis=1)
    valid = np.isfinite(prof)
    if valid.sum() < 3:
        raise SurfaceError("face z-range: too few slices with skin in the face direction; give --z-range")
    p = np.where(valid, prof, -np.inf)
    nose = int(np.argmax(p))
    dz = abs(z[1] - z[0]) if len(z) > 1 else 1.0
    if down_mm is None:
        # neck: the first slice below the nose from which the frontal profile
        # stays more than `neck_drop_mm` below the nose tip; chin: the slice before
        below = p[nose:]
        low = below < p[nose] - neck_drop_mm
        stays = np.flip(np.logical_and.accumulate(np.flip(low)))
        first = np.flatnonzero(stays)
        chin = nose + (first[0] - 1 if len(first) else len(below) - 1)
        down_mm = (chin - nose) * dz + dz
    if up_mm is None:
        up_mm = up_ratio * down_mm
    lo = max(0, nose - int(round(up_mm / dz)))
    hi = min(len(z) - 1, nose + int(round(down_mm / dz)))
    return lo, hi, nose

"""Skin and skull range maps r(theta, z) by outside-in rays (DESIGN.md §2.1).

1. Body mask: HU > air threshold, a per-slice morphological opening (removes
   thin structures: head-rest cushion, sheets, hair, metal streaks in air),
   then the largest 3-D connected component. The head rest touches the head
   on the shipped CT, so the opening is what cuts it off. On the face side
   the thin tissue the opening erased (nasal walls, nostrils) is given back.
2. Per axial slice, Canny edges (OpenCV) on a soft-tissue window; an edge
   counts only inside the (1-pixel dilated) body mask and only where the
   air threshold is crossed within 2 px; the mask's own border is a fallback
   edge so a gap in Canny's edges cannot let a ray through.
3. Rays at angular step dtheta from the cylinder axis; the skin is the first
   counted edge met coming from outside, refined to sub-voxel precision where
   bilinearly interpolated HU crosses the air threshold next to that edge.
   The skull is the first crossing of the bone threshold further in.
4. Spikes (Canny gaps, wires) are removed by a local median (low-pass)
   filter of the range map (`despike`), real see-through holes restored
   (`restore_holes`); in metal slices, streak-corrupted rays are replaced by
   interpolation from clean ones (`streak_rays`, `streak_repair`).
"""
import cv2
import numpy as np
from scipy import ndimage as ndi

from facepetsc.errors import InputError
from facepetsc.log import progress


class SurfaceError(InputError):
    pass


def metal_slices(hu, metal_hu=2000.0, min_voxels=20):
    """Slices holding metal (>= min_voxels voxels above metal_hu): bool (nz,).

    Dental metal saturates the scanner (the shipped CT clips at raw 3272,
    2248 HU) and throws streaks across the slice, in air as well as tissue.
    """
    return (hu > metal_hu).sum(axis=(1, 2)) >= min_voxels


def body_mask(hu, spacing, air_threshold=-400.0, opening_mm=3.0, face_theta=None, reconstruct_mm=30.0):
    """Body mask (z, y, x) bool: the opened core, given back its thin parts in front.

    core: per-slice opening with a disk of `opening_mm`, then the largest 3-D
    component (this cuts the head rest, sheets and hair off the head, but it
    also erases thin tissue: nasal walls, the nostrils' rims, the columella).
    If `face_theta` is given (the direction the face looks, radians in the
    x-y plane), the thin parts are given back on the face side only: the
    3-D component of the core in core | (tissue in front of the line through
    the core's axis perpendicular to face_theta, within `reconstruct_mm` of
    the core in its slice). A ray from the axis lies wholly on one side of
    that line, so rays towards the face see the unopened tissue and rays
    towards the back (head rest, cushion) only the opened core.
    """
    sy, sx = float(spacing[1]), float(spacing[2])
    ry = max(1, int(round(opening_mm / sy)))
    rx = max(1, int(round(opening_mm / sx)))
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * rx + 1, 2 * ry + 1))
    tissue = hu > air_threshold
    mask = np.empty(hu.shape, dtype=bool)
    for k in range(hu.shape[0]):
        mask[k] = cv2.morphologyEx(tissue[k].view(np.uint8), cv2.MORPH_OPEN, kernel).astype(bool)
    lab, n = ndi.label(mask)
    if n == 0:
        raise SurfaceError(f"no tissue above {air_threshold:g} HU: is the intensity offset right?")
    sizes = np.bincount(lab.ravel())
    sizes[0] = 0
    core = lab == np.argmax(sizes)
    del lab, mask
    if face_theta is None or not reconstruct_mm:
        return core
    ax = axis_from_mask(core, spacing)
    ny, nx = hu.shape[1:]
    front = ((np.arange(nx) * sx - ax[0])[None, :] * np.cos(face_theta)
             + (np.arange(ny) * sy - ax[1])[:, None] * np.sin(face_theta)) > 0
    grow = core.copy()
    for k in range(hu.shape[0]):
        if not core[k].any():
            continue
        near = cv2.distanceTransform((~core[k]).view(np.uint8), cv2.DIST_L2, 5) * sx <= reconstruct_mm
        grow[k] |= tissue[k] & front & near
    lab, _ = ndi.label(grow)
    keep = np.unique(lab[core])
    keep = keep[keep > 0]
    return np.isin(lab, keep) if len(keep) > 1 else lab == keep[0]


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
    # bilinear weights of the ray samples, the same for every slice
    xc, yc = np.clip(X, 0, nx - 1), np.clip(Y, 0, ny - 1)
    x0 = np.minimum(np.floor(xc), nx - 2).astype(np.int64)
    y0 = np.minimum(np.floor(yc), ny - 2).astype(np.int64)
    fx, fy = (xc - x0).astype(np.float32), (yc - y0).astype(np.float32)
    b00 = y0 * nx + x0
    win = int(round(2.0 / step))                  # crossing within +-2 px of the edge
    for i, k in progress(list(enumerate(slices)), desc="range maps (slices)"):
        img = hu[k]
        flat_img = img.ravel()
        lin = ((flat_img[b00] * (1 - fx) + flat_img[b00 + 1] * fx) * (1 - fy)
               + (flat_img[b00 + nx] * (1 - fx) + flat_img[b00 + nx + 1] * fx) * fy)
        # an edge counts as skin only where the (bilinear) HU crosses the air
        # threshold near it: edges of sub-threshold haze (partial volume of
        # sub-voxel walls, hair) are passed, as the range scanner would.
        above = (lin > air_threshold) & inside
        cross = above.copy()
        cross[:, 1:] &= ~above[:, :-1]
        near = ndi.maximum_filter1d(cross.view(np.uint8), 2 * win + 1, axis=1).astype(bool)
        edges = _edge_maps(img, mask[k], window, canny).ravel()[flat] & inside
        hits = edges & near
        has = edges.any(axis=1)
        if not has.any():
            continue
        # a ray with no such edge falls back to its first edge
        hits = np.where(hits.any(axis=1)[:, None], hits, edges)
        j = np.argmax(hits, axis=1)
        r0 = rs[j]
        # sub-voxel: air-threshold crossing within +-2 px of the edge pixel
        rr = _refine(img, ax_px, cos, sin, r0 + 2.0, np.maximum(r0 - 2.0, 0.0), air_threshold, n=33)
        rr = np.where(np.isfinite(rr), rr, r0)
        rr[~has] = np.nan
        skin[i] = rr * sx
        # skull: first sample above the bone threshold inward from the skin
        vals = flat_img[flat]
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


def _wrap_median(r, size):
    pad = size[1] // 2
    padded = np.concatenate([r[:, -pad:], r, r[:, :pad]], axis=1) if pad else r
    return ndi.median_filter(padded, size=size, mode="nearest")[:, pad:pad + r.shape[1]]


def streak_rays(hu, spacing, axis_xy, theta, slices, r, air_threshold, metal_hu, inner_mm=8.0, outer_mm=15.0):
    """Rays whose skin hit is corrupted by metal streaks: bool (len(slices), ntheta).

    Skin is smooth soft tissue: from the hit `inner_mm` inwards the HU stays
    between the air threshold and `metal_hu`, and the air `outer_mm` outside
    it stays below the air threshold. A streak (bright beams in the air,
    dark bands and saturated spots in the tissue) breaks one of these.
    """
    sx = float(spacing[2])
    t = np.arange(-outer_mm, inner_mm + 1e-9, 0.5 * sx)          # > 0: inwards
    inner, outer = t > 0.75 * sx, t < -0.75 * sx
    out = np.zeros(r.shape, bool)
    cos, sin = np.cos(theta)[:, None], np.sin(theta)[:, None]
    for i, k in enumerate(slices):
        ok = np.isfinite(r[i])
        R = np.where(ok, r[i], 0.0)[:, None] - t[None, :]
        X = axis_xy[0] / sx + cos * R / sx
        Y = axis_xy[1] / float(spacing[1]) + sin * R / sx
        v = ndi.map_coordinates(hu[k], [Y, X], order=1, mode="nearest")
        out[i] = ok & (((v[:, inner] > metal_hu) | (v[:, inner] < air_threshold)).any(axis=1)
                       | (v[:, outer] > air_threshold).any(axis=1))
    return out


def inpaint(r, bad, iters=400):
    """Harmonic fill of r at `bad` from the other values (theta wraps, z by edge copies)."""
    r = r.copy()
    if not bad.any():
        return r
    r[bad] = _wrap_median(np.where(bad, np.nanmedian(r[~bad]), r), (3, 9))[bad]
    for _ in range(iters):
        p = np.concatenate([r[:1], r, r[-1:]], axis=0)
        avg = 0.25 * (p[:-2] + p[2:] + np.roll(r, 1, axis=1) + np.roll(r, -1, axis=1))
        r[bad] = avg[bad]
    return r


def streak_repair(r, bad, rows, spike_mm=2.0, size=(3, 9), rounds=12):
    """Metal-streak slices: replace corrupted rays by interpolation from clean ones.

    `bad`: rays found corrupted (streak_rays), `rows` (bool) the metal
    slices. The corrupted values are filled harmonically from their clean
    neighbours in (theta, z); values of metal rows then still further than
    spike_mm from their (size) local median are taken as corrupted too and
    the fill repeated (`rounds`). Streak wedges span several slices and tens
    of rays, so a median filter alone keeps them. Returns (r, replaced).
    """
    rows = np.asarray(rows, bool)
    nan = ~np.isfinite(r)
    bad = bad & rows[:, None] & ~nan
    if not rows.any() or nan.all():
        return r.copy(), np.zeros(r.shape, bool)
    work = np.where(nan, np.nanmedian(r), r)          # rows without skin (outside the body) stay NaN
    idx = np.flatnonzero(rows)                         # work on the block of metal rows and a clean margin
    lo, hi = max(idx[0] - size[0], 0), min(idx[-1] + size[0] + 1, len(r))
    blk, brows, bnan = work[lo:hi], rows[lo:hi, None], nan[lo:hi]
    bbad = bad[lo:hi].copy()
    for _ in range(rounds):
        out = inpaint(blk, bbad)
        more = (np.abs(out - _wrap_median(out, size)) > spike_mm) & brows & ~bbad & ~bnan
        if not more.any():
            break
        bbad |= more
    res = work.copy()
    res[lo:hi] = out
    res[nan] = np.nan
    replaced = np.zeros(r.shape, bool)
    replaced[lo:hi] = bbad
    return res, replaced


def restore_holes(hu, spacing, axis_xy, theta, slices, raw, filt, air_threshold, keep_rows=None, step_px=0.25):
    """Give back the filtered values that are real see-through holes.

    A value the spike filter moved outwards (raw < filtered) is a real hole
    (a nostril seen end-on, the mouth slit) if the ray from the filtered
    radius in to the raw one runs through air only (bilinear HU below the air
    threshold): then the raw value is kept. Only in rows with keep_rows True
    (not in metal slices, where dark streaks look like air). Returns the map
    and the bool map of restored values.
    """
    sx = float(spacing[2])
    cand = np.isfinite(raw) & np.isfinite(filt) & (raw < filt - 1e-9)
    if keep_rows is not None:
        cand &= np.asarray(keep_rows, bool)[:, None]
    out = filt.copy()
    restored = np.zeros(filt.shape, bool)
    if not cand.any():
        return out, restored
    ii, jj = np.nonzero(cand)
    r0, r1 = filt[ii, jj] / sx, raw[ii, jj] / sx + 0.5        # stop half a pixel before the tissue crossing
    m = max(2, int(np.ceil(np.max(r0 - r1) / step_px)) + 1)
    t = np.linspace(0.0, 1.0, m)
    rr = r0[:, None] + (np.minimum(r1, r0) - r0)[:, None] * t[None, :]
    X = axis_xy[0] / sx + np.cos(theta[jj])[:, None] * rr
    Y = axis_xy[1] / float(spacing[1]) + np.sin(theta[jj])[:, None] * rr
    Z = np.broadcast_to(np.asarray(slices)[ii][:, None], X.shape).astype(float)
    v = ndi.map_coordinates(hu, [Z.ravel(), Y.ravel(), X.ravel()], order=1, mode="nearest").reshape(X.shape)
    air = (v < air_threshold).all(axis=1)
    out[ii[air], jj[air]] = raw[ii[air], jj[air]]
    restored[ii[air], jj[air]] = True
    return out, restored


def face_z_range(skin, z, theta, face_theta, sector_deg=25.0, up_mm=None, down_mm=None, neck_drop_mm=25.0,
                 up_ratio=0.8):
    """Automatic chin-to-forehead z-range (indices into z) from the frontal profile.

    The nose tip is the slice whose frontal sector reaches furthest from the
    axis; the chin is the last slice before the frontal profile falls for good
    more than `neck_drop_mm` below the nose tip (the neck); the forehead lies
    `up_ratio` times as far above the nose tip as the chin lies below it,
    clipped to the scan. z grows towards the neck: the internal frame
    (orientation.py) every input is read into.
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


def fan_range_map(hu, mask, spacing, chart, theta, v, air_threshold=-400.0, step_mm=0.25, rmax=None):
    """Skin range (len(v), len(theta)) mm along the capsule chart's fanned rays (facepetsc/chart.py).

    The rays below the chin are not in one slice: each is sampled in 3-D from
    outside in (trilinear HU, the body mask at the nearest voxel); the skin is
    the first sample inside the (1-voxel dilated) body mask above the air
    threshold, refined linearly between it and the sample before. NaN where a
    ray meets no skin, or where the sample before the hit is outside the scan
    (the hit would be the scan's cut, not skin).
    """
    sz, sy, sx = (float(s) for s in spacing)
    nz, ny, nx = hu.shape
    if rmax is None:
        rmax = float(np.hypot(nx * sx, ny * sy))
    ts = np.arange(rmax, 0.0, -step_mm)                        # outside in
    T, V = np.meshgrid(np.asarray(theta, float), np.asarray(v, float))
    o, d = chart.rays(T, V)
    grow = ndi.binary_dilation(mask, iterations=1).view(np.uint8)
    out = np.full(T.shape, np.nan)
    flat_o, flat_d = o.reshape(-1, 3), d.reshape(-1, 3)
    # each ray is sampled only where it is in the scan (a box, so one run of samples), and
    # block by block from outside in until it meets skin: the same samples and answer as
    # sampling all of ts, about 5x fewer (the scan's corners and the head's inside are skipped)
    first, last = _samples_in_box(flat_o, flat_d, ts, step_mm, (nx - 1) * sx, (ny - 1) * sy, (nz - 1) * sz)
    bounds = np.array([nz - 1, ny - 1, nx - 1], float)
    res = out.reshape(-1)
    pos = first.copy()                   # the next sample to look at, per ray
    prev_val = np.full(len(flat_o), -1000.0)
    prev_inside = np.zeros(len(flat_o), dtype=bool)
    todo = np.flatnonzero(first <= last)
    block = 64
    while len(todo):
        k = pos[todo, None] + np.arange(block)                                    # (rays, block)
        valid = k <= last[todo, None]
        kk = np.minimum(k, len(ts) - 1)
        P = flat_o[todo, None, :] + ts[kk][..., None] * flat_d[todo, None, :]
        idx = [P[..., 2] / sz, P[..., 1] / sy, P[..., 0] / sx]
        inside = valid & np.all([(c >= 0) & (c <= b) for c, b in zip(idx, bounds)], axis=0)
        val = ndi.map_coordinates(hu, idx, order=1, mode="constant", cval=-1000.0)
        m = ndi.map_coordinates(grow, idx, order=0, mode="constant", cval=0).astype(bool)
        hit = (val > air_threshold) & m & inside
        found = hit.any(axis=1)
        j = np.argmax(hit, axis=1)
        rows = np.arange(len(todo))
        # the sample before the hit: in this block, or the last one of the previous block
        before_val = np.where(j > 0, val[rows, np.maximum(j - 1, 0)], prev_val[todo])
        before_in = np.where(j > 0, inside[rows, np.maximum(j - 1, 0)], prev_inside[todo])
        jg = k[rows, j]                                                            # global sample index
        ok = found & (jg > 0) & before_in
        v0, v1 = before_val, val[rows, j]
        frac = np.clip((air_threshold - v0) / np.where(v1 != v0, v1 - v0, 1.0), 0.0, 1.0)
        jp = np.maximum(jg - 1, 0)
        r = ts[jp] + frac * (ts[jg] - ts[jp])
        done = found | (k[:, -1] >= last[todo])
        res[todo[found]] = np.where(ok, r, np.nan)[found]
        prev_val[todo], prev_inside[todo] = val[:, -1], inside[:, -1]
        pos[todo] += block
        todo = todo[~done]
    return out


def _samples_in_box(origin, direction, ts, step_mm, xmax, ymax, zmax):
    """Per ray o + t d (t = ts, decreasing by step_mm), the first and last sample index that can lie in
    [0, xmax] x [0, ymax] x [0, zmax] (one sample of margin each way: the caller tests each sample
    exactly); first > last for a ray that misses the box."""
    lo = np.full(len(origin), -np.inf)
    hi = np.full(len(origin), np.inf)
    for axis, top in enumerate((xmax, ymax, zmax)):
        o, dd = origin[:, axis], direction[:, axis]
        with np.errstate(divide="ignore", invalid="ignore"):
            t0, t1 = (0.0 - o) / dd, (top - o) / dd
        along = dd != 0
        lo = np.where(along, np.maximum(lo, np.minimum(t0, t1)), np.where((o >= 0) & (o <= top), lo, np.inf))
        hi = np.where(along, np.minimum(hi, np.maximum(t0, t1)), np.where((o >= 0) & (o <= top), hi, -np.inf))
    # ts[i] = ts[0] - i step: t <= hi from i >= (ts[0] - hi) / step, t >= lo up to i <= (ts[0] - lo) / step
    with np.errstate(invalid="ignore"):
        first = np.floor((ts[0] - np.minimum(hi, ts[0])) / step_mm) - 1
        last = np.ceil((ts[0] - np.maximum(lo, ts[-1])) / step_mm) + 1
    first = np.where(np.isfinite(first), np.maximum(first, 0), len(ts)).astype(np.int64)
    last = np.where(np.isfinite(last) & (hi >= lo), np.minimum(last, len(ts) - 1), -1).astype(np.int64)
    return first, last

"""Skull attachment points and springs with CT-integrated stiffness (DESIGN.md §2.3).

All functions are vectorised over vertices / springs (chunks bound memory).
CT coordinates: point (x, y, z) mm <-> voxel (z/sz, y/sy, x/sx).
"""
import numpy as np
from scipy import ndimage as ndi

from facepetsc.mesh import edges

from .tissue import inverse_stiffness


def vertex_normals(vertices, triangles, axis_xy):
    """Area-weighted vertex normals, oriented outward (away from the cylinder axis)."""
    p = vertices[triangles]
    fn = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])          # |fn| = 2 area
    n = np.zeros_like(vertices)
    for m in range(3):
        np.add.at(n, triangles[:, m], fn)
    radial = vertices.copy()
    radial[:, 0] -= axis_xy[0]
    radial[:, 1] -= axis_xy[1]
    radial[:, 2] = 0.0
    if np.sum(np.einsum("ij,ij->i", n, radial)) < 0:
        n = -n
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return n / np.maximum(norm, 1e-300)


def sample(volume, spacing, pts, order=1):
    """Trilinear (order=1) or nearest (0) samples of volume at CT points (..., 3)."""
    shp = pts.shape[:-1]
    q = pts.reshape(-1, 3)
    coords = [q[:, 2] / spacing[0], q[:, 1] / spacing[1], q[:, 0] / spacing[2]]
    return ndi.map_coordinates(volume, coords, order=order, mode="nearest").reshape(shp)


def trace_to_bone(hu, spacing, start, direction, bone_threshold, max_length, step=None, chunk=20000):
    """March from `start` along unit `direction` until HU crosses bone_threshold.

    Returns (points (n, 3), hit (n,) bool, length (n,)): the crossing, refined
    linearly between the two samples around it; a miss gives the point at
    max_length. Step defaults to half the smallest voxel size.
    """
    step = step or 0.5 * float(np.min(spacing))
    ts = np.arange(step, max_length + 0.5 * step, step)
    n = len(start)
    out_t = np.full(n, max_length)
    hit = np.zeros(n, bool)
    for a in range(0, n, chunk):
        s, d = start[a:a + chunk], direction[a:a + chunk]
        pts = s[:, None, :] + ts[None, :, None] * d[:, None, :]
        vals = sample(hu, spacing, pts)
        above = vals > bone_threshold
        k = np.argmax(above, axis=1)
        h = above[np.arange(len(k)), k]
        rows = np.arange(len(k))
        v1 = vals[rows, k]
        v0 = np.where(k > 0, vals[rows, np.maximum(k - 1, 0)], sample(hu, spacing, s))
        t0 = np.where(k > 0, ts[np.maximum(k - 1, 0)], 0.0)
        frac = np.clip((bone_threshold - v0) / np.where(v1 != v0, v1 - v0, 1.0), 0.0, 1.0)
        t = t0 + frac * (ts[k] - t0)
        out_t[a:a + chunk] = np.where(h, t, max_length)
        hit[a:a + chunk] = h
    return start + out_t[:, None] * direction, hit, out_t


def series_stiffness(hu, spacing, p0, p1, thresholds, stiffness_table, step=None, chunk=16000):
    """Length-weighted harmonic mean stiffness of segments p0 -> p1 through the CT.

    HU is sampled (trilinear) at points no further apart than `step` (default
    a quarter of the smallest voxel; segments are processed in chunks of
    similar length, each with its own number of sub-intervals) and taken as linear between samples; the
    length each class occupies on a sub-interval is then exact for that linear
    profile (interval overlap with the class's HU range). 1/c = (1/l) ∫ dx / c:
    air is left out of the integral (nostrils, mouth, partial volume at the
    skin), bone counts as rigid (1/c = 0). A segment with no soft tissue (only air and bone) gives 0.
    """
    step = step or 0.25 * float(np.min(spacing))
    thr = np.asarray(thresholds, float)
    inv = inverse_stiffness(stiffness_table)              # per class; air NaN
    counted = np.isfinite(inv).astype(float)
    inv0 = np.where(counted > 0, inv, 0.0)
    L = np.linalg.norm(p1 - p0, axis=1)
    order = np.argsort(L, kind="stable")      # chunks of similar length: each its own number of sub-intervals
    out = np.zeros(len(p0))
    for a in range(0, len(p0), chunk):
        idx = order[a:a + chunk]
        s, e, Lc = p0[idx], p1[idx], L[idx]
        nseg = max(1, int(np.ceil(Lc.max() / step)))
        t = np.linspace(0.0, 1.0, nseg + 1)
        pts = s[:, None, :] + t[None, :, None] * (e - s)[:, None, :]
        v = sample(hu, spacing, pts)
        # HU is linear on each sub-interval, so the length-weighted sum over
        # the classes it crosses is (G(vb) - G(va)) / (vb - va) per unit
        # length, with G(x) = integral of the class's 1/c up to HU x
        # (piecewise linear, kinks at the thresholds); likewise T for the
        # length of tissue (every class but air).
        xs = np.r_[min(v.min(), thr[0]) - 1.0, thr, max(v.max(), thr[-1]) + 1.0]
        G = np.r_[0.0, np.cumsum(inv0 * np.diff(xs))]
        T = np.r_[0.0, np.cumsum(counted * np.diff(xs))]
        gv, tv = np.interp(v, xs, G), np.interp(v, xs, T)
        dv = v[:, 1:] - v[:, :-1]
        flat = np.abs(dv) < 1e-9
        cls = np.searchsorted(thr, v[:, :-1], side="right")
        safe = np.where(flat, 1.0, dv)
        g = np.where(flat, inv0[cls], (gv[:, 1:] - gv[:, :-1]) / safe)
        tt = np.where(flat, counted[cls], (tv[:, 1:] - tv[:, :-1]) / safe)
        seglen = Lc / nseg
        tissue_len = tt.sum(1) * seglen
        integral = g.sum(1) * seglen
        with np.errstate(divide="ignore", invalid="ignore"):
            c = np.where((tissue_len > 0) & (integral > 0), tissue_len / integral, 0.0)
        out[idx] = c
    return out


def build_springs(hu, spacing, skin, skull, hit, triangles, thresholds, stiffness_table, step=None):
    """Main (i -> i, the first nv) and strut (i -> neighbour j) springs; stiffness 0 for a miss."""
    ev, _ = edges(triangles)
    nv = len(skin)
    main_i = np.arange(nv)
    si = np.concatenate([main_i, ev[:, 0], ev[:, 1]])
    sj = np.concatenate([main_i, ev[:, 1], ev[:, 0]])
    stiff = np.zeros(len(si))
    ok = hit[sj]                              # a spring to a missed skull point has stiffness 0
    stiff[ok] = series_stiffness(hu, spacing, skin[si[ok]], skull[sj[ok]], thresholds, stiffness_table, step=step)
    return {"skin_vertex": si.astype(np.int64), "skull_vertex": sj.astype(np.int64), "stiffness": stiff}

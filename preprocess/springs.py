"""Springs from the skin to its bone attachments, with CT-integrated stiffness
(DESIGN.md 2.3, 2.7). The attachments themselves come from preprocess/bone.py.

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


def series_stiffness(hu, spacing, p0, p1, thresholds, stiffness_table, step=None, chunk=16000,
                     return_length=False):
    """Series stiffness of springs p0 -> p1 through the soft tissue up to the bone entry.

    1/c = (1/l_soft) int_soft dx / c(x): the integral runs from p0 to the
    first bone entry (the spring ends where bone starts: nothing beyond it
    counts), air is left out of the integral and of l_soft (nostrils, mouth,
    partial volume at the skin). HU is sampled (trilinear) at points no
    further apart than `step` (default a quarter of the smallest voxel;
    springs are processed in chunks of similar length, each with its own
    number of sub-intervals) and taken as linear between samples: the length
    each class occupies on a sub-interval is exact for that profile. A spring
    with no soft tissue before the bone gives 0. With return_length, also the
    distance from p0 to the bone entry (to p1 when no bone is met).
    """
    step = step or 0.25 * float(np.min(spacing))
    thr = np.asarray(thresholds, float)
    inv = inverse_stiffness(stiffness_table)                 # per class; air NaN, bone 0
    counted = (np.isfinite(inv) & (inv > 0)).astype(float)   # soft tissue: neither air nor bone
    inv0 = np.where(counted > 0, inv, 0.0)
    L = np.linalg.norm(p1 - p0, axis=1)
    order = np.argsort(L, kind="stable")
    out = np.zeros(len(p0))
    length = L.copy()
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
        # (piecewise linear, kinks at the thresholds, flat in air and bone);
        # likewise T for the length of soft tissue.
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
        # the sub-interval that enters bone counts up to the crossing (G and T
        # are flat above the bone threshold), every later one not at all
        bone = v > thr[-1]
        hit = bone.any(axis=1)
        first = np.where(hit, np.argmax(bone, axis=1), nseg + 1)
        keep = np.arange(nseg)[None, :] < first[:, None]
        seglen = Lc / nseg
        tissue_len = (tt * keep).sum(1) * seglen
        integral = (g * keep).sum(1) * seglen
        rows = np.arange(len(idx))
        before = np.clip(first - 1, 0, nseg)
        va, vb = v[rows, before], v[rows, np.minimum(first, nseg)]
        with np.errstate(divide="ignore", invalid="ignore"):
            c = np.where((tissue_len > 0) & (integral > 0), tissue_len / integral, 0.0)
            frac = np.clip((thr[-1] - va) / np.where(vb != va, vb - va, 1.0), 0.0, 1.0)
        out[idx] = c
        length[idx] = np.where(hit, np.where(first > 0, before + frac, 0.0) * seglen, Lc)
    return (out, length) if return_length else out


def build_springs(hu, spacing, skin, attachment, hit, triangles, thresholds, stiffness_table, step=None):
    """Main (i -> attachment i, the first nv) and strut (i -> attachment of mesh
    neighbour j) springs. Stiffness: the soft-tissue series stiffness up to the
    bone entry, 0 for a spring to a missed attachment; length: skin to bone
    entry along the spring (mm)."""
    ev, _ = edges(triangles)
    nv = len(skin)
    main_i = np.arange(nv)
    si = np.concatenate([main_i, ev[:, 0], ev[:, 1]])
    sj = np.concatenate([main_i, ev[:, 1], ev[:, 0]])
    stiff = np.zeros(len(si))
    length = np.linalg.norm(skin[si] - attachment[sj], axis=1)
    ok = hit[sj]                              # a spring to a missed attachment has stiffness 0
    stiff[ok], length[ok] = series_stiffness(hu, spacing, skin[si[ok]], attachment[sj[ok]], thresholds,
                                             stiffness_table, step=step, return_length=True)
    return {"skin_vertex": si.astype(np.int64), "skull_vertex": sj.astype(np.int64), "stiffness": stiff,
            "length": length}

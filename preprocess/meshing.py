"""Adaptive (u, v) mesh of the skin range map (DESIGN.md §2.2).

Thinning by error-driven refinement, vectorised: start from a coarse subset of
the full-resolution grid nodes, Delaunay-triangulate it in (u, v) (scipy), and
measure the deviation of the piecewise-linear mesh from every full-resolution
grid point (3-D distance between the mesh interpolated at the node's (u, v)
and the node's surface point: an upper bound of the geometric distance). Each
triangle whose worst node deviates more than the threshold gets that node;
repeat until the threshold (or the triangle budget) is met. The result is the
coarsest mesh of this greedy family that meets the threshold, never coarser.

Delaunay of grid points can put zero-area triangles on the straight domain
border (collinear points); they are dropped, which leaves a valid planar
triangulation whose border is the rectangle's. Unused points are compacted.
"""
import numpy as np
from scipy.spatial import Delaunay, cKDTree

from facepetsc.errors import InputError
from facepetsc.mesh import check_planar_mesh, min_angles_deg, signed_areas


class MeshingError(InputError):
    pass


def _triangulate(uv):
    tri = Delaunay(uv, qhull_options="Qbb Qc Qz Q12")
    s = tri.simplices.astype(np.int64)
    area = signed_areas(uv, s)
    p = uv[s]
    longest2 = np.max([np.sum((p[:, (m + 1) % 3] - p[:, m]) ** 2, axis=1) for m in range(3)], axis=0)
    keep = np.abs(area) > 1e-9 * longest2
    s = s[keep]
    flip = area[keep] < 0
    s[flip] = s[flip][:, [0, 2, 1]]
    return s


def _locate(uv_sel, tris, uv_all):
    """Triangle and barycentric coordinates of every full-res node in the mesh."""
    # rebuild a Delaunay-like locator over the kept triangles: use the triangles' own
    # affine maps after a point location by scipy on the same point set.
    d = Delaunay(uv_sel, qhull_options="Qbb Qc Qz Q12")
    t = d.find_simplex(uv_all, tol=1e-9)
    # map scipy simplex -> our (filtered, re-oriented) triangle by sorted vertex triple
    key_all = np.sort(d.simplices, axis=1)
    key_ours = np.sort(tris, axis=1)
    nv = len(uv_sel)
    code_all = (key_all[:, 0] * nv + key_all[:, 1]) * nv + key_all[:, 2]
    code_ours = (key_ours[:, 0] * nv + key_ours[:, 1]) * nv + key_ours[:, 2]
    order = np.argsort(code_ours)
    pos = np.searchsorted(code_ours[order], code_all)
    pos = np.clip(pos, 0, len(order) - 1)
    match = code_ours[order][pos] == code_all
    simplex_to_ours = np.where(match, order[pos], -1)
    ours = np.where(t >= 0, simplex_to_ours[np.maximum(t, 0)], -1)
    bad = ours < 0
    if bad.any():
        # nodes in dropped zero-area triangles (on the border) or missed: brute-force
        # among our triangles by nearest centroid in a small candidate set
        cent = uv_sel[tris].mean(axis=1)
        tree = cKDTree(cent)
        _, cand = tree.query(uv_all[bad], k=min(8, len(tris)))
        cand = np.atleast_2d(cand)
        best = cand[:, 0].copy()
        bestv = np.full(len(best), -np.inf)
        for c in range(cand.shape[1]):
            b = _bary(uv_sel, tris[cand[:, c]], uv_all[bad])
            score = b.min(axis=1)
            better = score > bestv
            best[better] = cand[better, c]
            bestv[better] = score[better]
        ours[bad] = best
    bary = _bary(uv_sel, tris[ours], uv_all)
    return ours, bary


def _bary(uv, tri, pts):
    a, b, c = uv[tri[:, 0]], uv[tri[:, 1]], uv[tri[:, 2]]
    v0, v1, v2 = b - a, c - a, pts - a
    den = v0[:, 0] * v1[:, 1] - v1[:, 0] * v0[:, 1]
    l1 = (v2[:, 0] * v1[:, 1] - v1[:, 0] * v2[:, 1]) / den
    l2 = (v0[:, 0] * v2[:, 1] - v2[:, 0] * v0[:, 1]) / den
    return np.stack([1 - l1 - l2, l1, l2], axis=1)


def deviation(uv_all, P_all, sel, tris):
    """3-D deviation of every full-res node from the mesh over the `sel` nodes."""
    ours, bary = _locate(uv_all[sel], tris, uv_all)
    Pm = np.einsum("ni,nij->nj", bary, P_all[sel][tris[ours]])
    return np.linalg.norm(Pm - P_all, axis=1), ours


def adaptive_mesh(U, V, P, max_dev=None, budget=None, coarse=8, max_iter=60):
    """Thin the grid (V rows x U columns) to max_dev (mm) or a triangle budget.

    U (nu,), V (nv,) mm; P (nv, nu, 3) surface points. Returns
    (uv (n, 2), triangles (m, 3) CCW, grid_index (n,) into the flattened grid,
    info dict with deviation_rms_mm, deviation_max_mm, min_angle_deg, target).
    """
    if max_dev is None and budget is None:
        raise MeshingError("mesh: give a maximum deviation (mm) or a triangle budget")
    if max_dev is not None and not max_dev > 0:
        raise MeshingError(f"mesh: maximum deviation must be > 0 mm, got {max_dev}")
    nu, nv = len(U), len(V)
    if nu < 2 or nv < 2:
        raise MeshingError(f"mesh: range map too small ({nv} x {nu})")
    full_tris = 2 * (nu - 1) * (nv - 1)
    if budget is not None and budget < 2:
        raise MeshingError(f"mesh: triangle budget must be >= 2, got {budget}")
    UU, VV = np.meshgrid(U, V)
    uv_all = np.stack([UU.ravel(), VV.ravel()], axis=1)
    P_all = P.reshape(-1, 3)
    if not np.all(np.isfinite(P_all)):
        raise MeshingError("mesh: the skin range map has holes (NaN) in the meshed z-range; give a --z-range "
                           "inside the scanned body")
    step = max(1, int(coarse))
    if budget is not None:   # start well below the budget
        step = max(step, int(np.ceil(np.sqrt(6.0 * nu * nv / budget))))
    ju = np.unique(np.r_[np.arange(0, nu, step), nu - 1])
    jv = np.unique(np.r_[np.arange(0, nv, step), nv - 1])
    sel = (jv[:, None] * nu + ju[None, :]).ravel()
    is_sel = np.zeros(len(uv_all), bool)
    is_sel[sel] = True
    for it in range(max_iter):  # noqa: B007 - `it` is reported after the loop
        sel = np.flatnonzero(is_sel)
        tris = _triangulate(uv_all[sel])
        dev, owner = deviation(uv_all, P_all, sel, tris)
        ntri = len(tris)
        if budget is not None and ntri >= budget:
            break
        if budget is None and dev.max() <= max_dev:
            break
        thr = max_dev if budget is None else 0.0
        # worst node per triangle
        order = np.lexsort((dev, owner))
        last = np.r_[np.flatnonzero(np.diff(owner[order])), len(order) - 1]
        cand = order[last]
        cand = cand[(dev[cand] > thr) & ~is_sel[cand]]
        if len(cand) == 0:
            break
        if budget is not None:
            room = max(1, min((budget - ntri) // 2, len(sel) // 3 + 50))
            cand = cand[np.argsort(-dev[cand])][:room]
        is_sel[cand] = True
    sel = np.flatnonzero(is_sel)
    tris = _triangulate(uv_all[sel])
    used = np.zeros(len(sel), bool)
    used[tris.ravel()] = True
    if not used.all():
        remap = np.cumsum(used) - 1
        tris = remap[tris]
        sel = sel[used]
    dev, _ = deviation(uv_all, P_all, sel, tris)
    uv = uv_all[sel]
    check_planar_mesh(uv, tris, what="adaptive skin mesh")
    info = {"deviation_rms_mm": float(np.sqrt(np.mean(dev ** 2))), "deviation_max_mm": float(dev.max()),
            "min_angle_deg": float(min_angles_deg(uv, tris).min()),
            "target": (f"max deviation {max_dev} mm" if budget is None else f"triangle budget {budget}"),
            "full_resolution_triangles": int(full_tris), "iterations": it + 1}
    return uv, tris, sel, info

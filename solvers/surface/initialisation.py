"""Initial C1 DOFs of the skin from its vertices (DESIGN.md 2.5): the seed's
normal-based estimate, a least-squares fit over two-rings, and the exact
derivatives of the range-map surface S(u, v); and their distance from S.
"""
import weakref

import numpy as np
import scipy.sparse as sp

from facepetsc import fem
from facepetsc import mesh as meshlib


def _dofs_from_derivatives(dofmap, values, du_v, dv_v, du_m, dv_m):
    """(ndof, 3) DOF vector from vertex values/derivatives and midpoint derivatives."""
    a = np.empty((dofmap.ndof, 3))
    nv = dofmap.nv
    a[0:3 * nv:3] = values
    a[1:3 * nv:3] = du_v
    a[2:3 * nv:3] = dv_v
    n = dofmap.edge_normals()
    a[3 * nv:] = n[:, 0:1] * du_m + n[:, 1:2] * dv_m
    return a


def init_seed(dofmap, skin, normals, surface):
    """Seed eq. 18-19: directions from the vertex normal (w_u along a_cyl x n,
    w_v along w_u x n), magnitudes from the cylindrical parameterisation."""
    _, du, _ = surface.evaluate(dofmap.points)
    axis = surface.axis
    tu = np.cross(axis, normals)
    tu /= np.linalg.norm(tu, axis=1, keepdims=True)
    tu *= np.sign(np.einsum("ij,ij->i", tu, du))[:, None]
    w_u = tu * np.linalg.norm(du, axis=1, keepdims=True)
    tv = np.cross(w_u, normals)
    tv = tv / (tv @ axis)[:, None]  # v = the height along the axis: w_v's axial component is 1
    ev = dofmap.edge_vertices
    return _dofs_from_derivatives(dofmap, skin, w_u, tv, w_u[ev].mean(axis=1), tv[ev].mean(axis=1))


def init_lsq(dofmap, skin):
    """Least-squares quadratic fit of the skin over each vertex's two-ring in (u, v)."""
    nv = dofmap.nv
    indptr, nbr = meshlib.vertex_neighbours(dofmap.triangles, nv)
    adj = sp.csr_matrix((np.ones(len(nbr)), nbr, indptr), shape=(nv, nv))
    ring2 = ((adj + adj @ adj) > 0).tocsr()
    ring2.setdiag(0)
    ring2.eliminate_zeros()
    counts = np.diff(ring2.indptr)
    rows = np.repeat(np.arange(nv), counts)
    cols = ring2.indices
    d = dofmap.points[cols] - dofmap.points[rows]                      # (m, 2)
    phi = np.stack([d[:, 0], d[:, 1], 0.5 * d[:, 0] ** 2, d[:, 0] * d[:, 1], 0.5 * d[:, 1] ** 2], axis=1)
    h2 = np.bincount(rows, weights=np.sum(d * d, axis=1), minlength=nv) / np.maximum(counts, 1)
    w = 1.0 / (np.sum(d * d, axis=1) + 1e-3 * h2[rows])                # nearer points weigh more
    mtx = np.zeros((nv, 5, 5))
    rhs = np.zeros((nv, 5, 3))
    dx = skin[cols] - skin[rows]
    for p in range(5):
        rhs[:, p] = np.stack([np.bincount(rows, weights=w * phi[:, p] * dx[:, c], minlength=nv) for c in range(3)], 1)
        for q in range(p, 5):
            mtx[:, p, q] = mtx[:, q, p] = np.bincount(rows, weights=w * phi[:, p] * phi[:, q], minlength=nv)
    # tiny Tikhonov term on the curvature keeps boundary fits with few neighbours regular
    scale = np.maximum(np.trace(mtx, axis1=1, axis2=2), 1e-300)
    mtx[:, 2:, 2:] += 1e-10 * scale[:, None, None] * np.eye(3)
    coef = np.linalg.solve(mtx, rhs)                                   # (nv, 5, 3)
    g_u, g_v = coef[:, 0], coef[:, 1]
    huu, huv, hvv = coef[:, 2], coef[:, 3], coef[:, 4]
    ev = dofmap.edge_vertices
    mid = dofmap.edge_midpoints()
    du_m = np.zeros((dofmap.ne, 3))
    dv_m = np.zeros((dofmap.ne, 3))
    for end in range(2):
        i = ev[:, end]
        off = mid - dofmap.points[i]
        du_m += g_u[i] + huu[i] * off[:, 0:1] + huv[i] * off[:, 1:2]
        dv_m += g_v[i] + huv[i] * off[:, 0:1] + hvv[i] * off[:, 1:2]
    return _dofs_from_derivatives(dofmap, skin, g_u, g_v, 0.5 * du_m, 0.5 * dv_m)


def init_range(dofmap, skin, surface):
    """Exact derivatives of the range-map surface S(u, v) at vertices and midpoints."""
    _, du, dv = surface.evaluate(dofmap.points)
    _, du_m, dv_m = surface.evaluate(dofmap.edge_midpoints())
    return _dofs_from_derivatives(dofmap, skin, du, dv, du_m, dv_m)


SAMPLE_LAM = np.array([[1 / 3, 1 / 3, 1 / 3], [2 / 3, 1 / 6, 1 / 6], [1 / 6, 2 / 3, 1 / 6], [1 / 6, 1 / 6, 2 / 3]])
# (dofmap, surface) -> S(u, v) at their sample points: a scene measures its three estimates
# on one mesh and one surface (weak references: the cache never keeps them alive)
_SAMPLES = {}


def _surface_samples(dofmap, surface):
    """S(u, v) at 4 points per triangle (SAMPLE_LAM), (nt * 4, 3), evaluated once per mesh and surface."""
    key = (id(dofmap), id(surface))
    hit = _SAMPLES.get(key)
    if hit is not None and hit[0]() is dofmap and hit[1]() is surface:
        return hit[2]
    uv = np.einsum("qk,ekd->eqd", SAMPLE_LAM, dofmap.points[dofmap.triangles]).reshape(-1, 2)
    p, _, _ = surface.evaluate(uv)
    for k in [k for k, v in _SAMPLES.items() if v[0]() is None or v[1]() is None]:
        del _SAMPLES[k]
    _SAMPLES[key] = (weakref.ref(dofmap), weakref.ref(surface), p)
    return p


def surface_distance(dofmap, a, surface, geometry=None):
    """RMS and max distance (mm) of the FEM surface from S(u, v) at 4 points per triangle."""
    geo = geometry or fem.Geometry(dofmap, "paper")
    val, _, _ = geo.evaluate(a[dofmap.cell_dofs], SAMPLE_LAM, derivatives=False)  # (nt, 4, 3)
    p = _surface_samples(dofmap, surface)
    dist = np.linalg.norm(val.reshape(-1, 3) - p, axis=1)
    return float(np.sqrt(np.mean(dist ** 2))), float(dist.max())

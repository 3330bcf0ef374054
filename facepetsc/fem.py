"""Element matrices, DOF map, interpolation and evaluation on a (u, v) mesh.

Pure NumPy, vectorised over elements. The energy (DESIGN.md 2.4) per triangle

    E(w) = int a11 w_u^2 + a12 w_u w_v + a22 w_v^2
             + b11 w_uu^2 + b12 w_uv^2 + b22 w_vv^2 - 2 f w  dOmega

is a^T K a - 2 a^T F; its minimiser solves K a = F. Element matrices come
from shape-independent reference integrals (element.reference_tensors)
contracted with each triangle's geometry: exact for the rule, and the cost per
triangle does not grow with the number of quadrature points.
"""
import numpy as np

from . import mesh as meshlib
from .element import MIDPOINTS, get_element

PAIRS = [(0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2)]  # symmetric (k, l) of d2N/dl_k dl_l


class DofMap:
    """Global DOFs of a triangulation: 3 per vertex (w, w_u, w_v), 1 per edge (w_n)."""

    def __init__(self, points, triangles):
        self.points = np.asarray(points, dtype=float)
        self.triangles = np.asarray(triangles, dtype=np.int64)
        self.nv = len(self.points)
        self.edge_vertices, self.tri_edges = meshlib.edges(self.triangles)
        self.ne = len(self.edge_vertices)
        self.ndof = 3 * self.nv + self.ne
        self.cell_dofs = np.concatenate(
            [3 * self.triangles[:, :, None] + np.arange(3)[None, None, :]], axis=1).reshape(-1, 9)
        self.cell_dofs = np.concatenate([self.cell_dofs, 3 * self.nv + self.tri_edges], axis=1)

    def vertex_dofs(self, vertices, components=(0, 1, 2)):
        """Global DOFs of `vertices`; components 0 = w, 1 = w_u, 2 = w_v."""
        v = np.asarray(vertices, dtype=np.int64)
        return (3 * v[:, None] + np.asarray(components)[None, :]).ravel()

    def edge_dofs(self, edges):
        return 3 * self.nv + np.asarray(edges, dtype=np.int64)

    def edge_normals(self):
        """Global unit normals: rot+90 of the tangent from lower to higher vertex index."""
        p = self.points[self.edge_vertices]
        t = p[:, 1] - p[:, 0]
        t /= np.linalg.norm(t, axis=1)[:, None]
        return np.stack([-t[:, 1], t[:, 0]], axis=1)

    def edge_midpoints(self):
        return self.points[self.edge_vertices].mean(axis=1)

    def boundary(self):
        """(boundary vertex indices, boundary edge indices)."""
        bedges = meshlib.boundary_edges(self.triangles)
        return np.unique(self.edge_vertices[bedges]), bedges


# entries of D that vanish for both elements: vertex k's rows on the other
# vertices' columns, vertex rows on edge columns, edge rows on other edges
ZERO_BLOCKS = np.ones((12, 12), dtype=bool)
for _k in range(3):
    ZERO_BLOCKS[3 * _k:3 * _k + 3, 3 * _k:3 * _k + 3] = False
ZERO_BLOCKS[9:, :9] = False
ZERO_BLOCKS[[9, 10, 11], [9, 10, 11]] = False


def inverse3(m):
    """Inverses of a stack (..., 3, 3) by the adjugate (no LAPACK call per matrix)."""
    a, b, c = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    d, e, f = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    g, h, i = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    co = np.stack([np.stack([e * i - f * h, c * h - b * i, b * f - c * e], -1),
                   np.stack([f * g - d * i, a * i - c * g, c * d - a * f], -1),
                   np.stack([d * h - e * g, b * g - a * h, a * e - b * d], -1)], -2)
    det = a * co[..., 0, 0] + b * co[..., 1, 0] + c * co[..., 2, 0]
    return co / det[..., None, None]


class Geometry:
    """Per-triangle geometry and nodal basis transform (vectorised over triangles).

    lam_grad (nt, 3, 2): gradients of the barycentric coordinates in (u, v);
    transform (nt, 12, 12): X with Phi = N X, the basis from the spanning set.
    """

    def __init__(self, dofmap, element="paper", cells=None):
        self.element = get_element(element) if isinstance(element, str) else element
        self.cells = np.arange(len(dofmap.triangles)) if cells is None else np.asarray(cells)
        tri = dofmap.triangles[self.cells]
        p = dofmap.points[tri]  # (nt, 3, 2)
        u, v = p[..., 0], p[..., 1]
        b = np.roll(v, -1, axis=1) - np.roll(v, -2, axis=1)  # v_{k+1} - v_{k+2}
        c = np.roll(u, -2, axis=1) - np.roll(u, -1, axis=1)  # u_{k+2} - u_{k+1}
        self.area = 0.5 * (b[:, 0] * c[:, 1] - b[:, 1] * c[:, 0])
        self.lam_grad = np.stack([b, c], axis=2) / (2.0 * self.area)[:, None, None]
        # global normal of each local edge m, from dofmap orientation
        self.normals = dofmap.edge_normals()[dofmap.tri_edges[self.cells]]  # (nt, 3, 2)
        edge_len = np.linalg.norm(np.roll(p, -1, axis=1) - np.roll(p, -2, axis=1), axis=2)
        self.h = edge_len.max(axis=1)
        self.transform = self._transform()

    def functionals(self):
        """D[e, i, j] = L_i(N_j): the 12 DOF functionals on the spanning set."""
        el = self.element
        nt = len(self.area)
        vval, vd1 = el.vertex_span()               # (3, 12), (3, 12, 3)
        md1 = el.midpoint_span()                   # (3, 12, 3)
        g = self.lam_grad                                          # (nt, 3, 2)
        d = np.empty((nt, 12, 12))
        for k in range(3):  # tensordot: one GEMM over all triangles
            grad = np.tensordot(g, vd1[k], axes=([1], [1]))        # (nt, 2, 12)
            d[:, 3 * k] = vval[k]
            d[:, 3 * k + 1] = grad[:, 0]
            d[:, 3 * k + 2] = grad[:, 1]
        for m in range(3):
            grad = np.tensordot(g, md1[m], axes=([1], [1]))        # (nt, 2, 12)
            n = self.normals[:, m]
            d[:, 9 + m] = grad[:, 0] * n[:, 0:1] + grad[:, 1] * n[:, 1:2]
        return d

    def _transform(self):
        d = self.functionals()
        # Both elements' spanning sets make D = [[B, 0], [C, E]]: B block
        # diagonal (3x3 per vertex: a vertex function's value and gradient vanish
        # at the other vertices), E diagonal (an edge function has no slope at the
        # other midpoints and none along its edge). Invert by blocks: 3x3
        # adjugates instead of 12x12 LU (each block's rows carry one scale, so
        # no rescaling is needed); fall back to the full inverse, with the
        # derivative rows scaled by h, if the structure fails.
        b = np.stack([d[:, 3 * k:3 * k + 3, 3 * k:3 * k + 3] for k in range(3)], axis=1)
        tol = 1e-12 * float(np.abs(b).max())
        if np.abs(d[:, ZERO_BLOCKS]).max() > tol:
            scale = np.ones((len(self.area), 12))
            scale[:, [1, 2, 4, 5, 7, 8, 9, 10, 11]] = self.h[:, None]
            return np.linalg.inv(d * scale[:, :, None]) * scale[:, None, :]
        binv = inverse3(b)  # (nt, 3, 3, 3)
        x = np.zeros_like(d)
        for k in range(3):
            x[:, 3 * k:3 * k + 3, 3 * k:3 * k + 3] = binv[:, k]
        einv = 1.0 / d[:, [9, 10, 11], [9, 10, 11]]
        x[:, [9, 10, 11], [9, 10, 11]] = einv
        x[:, 9:, :9] = -einv[:, :, None] * np.matmul(d[:, 9:, :9], x[:, :9, :9])
        return x

    # ------------------------------------------------------------ matrices

    def stiffness(self, alpha, beta, order=None, which=None):
        """Element matrices (nt, 12, 12) for per-triangle alpha, beta (nt, 3);
        `which` restricts to a subset of this Geometry's triangles (alpha and
        beta then have one row per selected triangle)."""
        order = self.element.default_order if order is None else order
        ref = self.element.reference_tensors(order)
        sel = slice(None) if which is None else np.asarray(which)
        g = self.lam_grad[sel]
        area = self.area[sel]
        nt = len(area)
        alpha = np.broadcast_to(np.asarray(alpha, dtype=float), (nt, 3))
        beta = np.broadcast_to(np.asarray(beta, dtype=float), (nt, 3))
        # stretching: sum_ab S_ab g_ka g_lb with S = [[a11, a12/2], [a12/2, a22]]
        s = np.empty((nt, 2, 2))
        s[:, 0, 0], s[:, 1, 1] = alpha[:, 0], alpha[:, 2]
        s[:, 0, 1] = s[:, 1, 0] = 0.5 * alpha[:, 1]
        cg = np.matmul(np.matmul(g, s), g.transpose(0, 2, 1)).reshape(nt, 9)
        k = cg @ ref["grad"].reshape(9, 144)
        # bending: w_ab = sum_p N_p P^ab_p, P^ab_(k,l) = (g_ka g_lb + g_kb g_la)/2 * (2 if k != l)
        pmat = np.empty((nt, 3, 6))  # components uu, uv, vv
        for col, (kk, ll) in enumerate(PAIRS):
            mult = 1.0 if kk == ll else 2.0
            pmat[:, 0, col] = mult * g[:, kk, 0] * g[:, ll, 0]
            pmat[:, 1, col] = mult * 0.5 * (g[:, kk, 0] * g[:, ll, 1] + g[:, kk, 1] * g[:, ll, 0])
            pmat[:, 2, col] = mult * g[:, kk, 1] * g[:, ll, 1]
        ch = np.matmul(pmat.transpose(0, 2, 1) * beta[:, None, :], pmat).reshape(nt, 36)
        k += ch @ ref["hess"].reshape(36, 144)
        k = k.reshape(nt, 12, 12) * area[:, None, None]
        x = self.transform[sel]
        ke = np.matmul(np.matmul(x.transpose(0, 2, 1), k), x)
        return 0.5 * (ke + ke.transpose(0, 2, 1))

    def load(self, f_const=None, f_vertex=None, order=None):
        """Element load vectors (nt, 12, ncomp): int f Phi for a per-triangle
        constant f (nt, ncomp) and/or a per-vertex linear f (nt, 3, ncomp)."""
        order = self.element.default_order if order is None else order
        ref = self.element.reference_tensors(order)
        nt = len(self.area)
        out = 0.0
        if f_const is not None:
            f = np.asarray(f_const, dtype=float).reshape(nt, -1)
            out = out + ref["mass1"][None, :, None] * f[:, None, :]
        if f_vertex is not None:
            f = np.asarray(f_vertex, dtype=float).reshape(nt, 3, -1)
            out = out + np.einsum("kj,ekc->ejc", ref["massl"], f)
        if np.isscalar(out):
            raise ValueError("load needs f_const or f_vertex")
        out = out * self.area[:, None, None]
        return np.matmul(self.transform.transpose(0, 2, 1), out)

    # ------------------------------------------------------------ evaluation

    def evaluate(self, local_dofs, lam, which=None, derivatives=True):
        """Field on each triangle at barycentric points `lam` (n, 3).

        local_dofs (nt, 12[, ncomp]); returns value (nt, n, ncomp),
        gradient (nt, n, 2, ncomp) and Hessian [uu, uv, vv] (nt, n, 3, ncomp)
        (None and None with derivatives=False, which costs a fraction).
        `which` restricts to a subset of this Geometry's triangles."""
        sel = slice(None) if which is None else np.asarray(which)
        a = np.asarray(local_dofs, dtype=float)
        squeeze = a.ndim == 2
        a = a.reshape(a.shape[0], 12, -1)
        val, d1, d2 = self.element.span(lam)
        coef = np.einsum("eij,ejc->eic", self.transform[sel], a)  # spanning-set coefficients
        g = self.lam_grad[sel]
        value = np.einsum("nj,ejc->enc", val, coef)
        if not derivatives:
            return (value[..., 0] if squeeze else value), None, None
        # contract the spanning set with the coefficients first (pairwise: a
        # single four-operand einsum is orders of magnitude slower)
        dk = np.einsum("njk,ejc->enkc", d1, coef, optimize=True)
        grad = np.einsum("enkc,ekd->endc", dk, g, optimize=True)
        dkl = np.einsum("njkl,ejc->enklc", d2, coef, optimize=True)
        hfull = np.einsum("enklc,eka,elb->enabc", dkl, g, g, optimize=True)
        hess = np.stack([hfull[:, :, 0, 0], hfull[:, :, 0, 1], hfull[:, :, 1, 1]], axis=2)
        if squeeze:
            return value[..., 0], grad[..., 0], hess[..., 0]
        return value, grad, hess


def interpolate(dofmap, func):
    """DOF vector of a function: func(uv (n, 2)) -> (value (n,), gradient (n, 2)).

    Vertex DOFs take w, w_u, w_v at the vertices; edge DOFs the derivative
    along the global normal at the edge midpoints."""
    a = np.empty(dofmap.ndof)
    val, grad = func(dofmap.points)
    a[0:3 * dofmap.nv:3] = val
    a[1:3 * dofmap.nv:3] = grad[:, 0]
    a[2:3 * dofmap.nv:3] = grad[:, 1]
    _, mgrad = func(dofmap.edge_midpoints())
    a[3 * dofmap.nv:] = np.einsum("ed,ed->e", mgrad, dofmap.edge_normals())
    return a


def edge_points(nper):
    """Barycentric points strictly inside edge m (opposite vertex m): (3, nper, 3)."""
    t = (np.arange(nper) + 0.5) / nper
    out = np.zeros((3, nper, 3))
    for m in range(3):
        a, b = (m + 1) % 3, (m + 2) % 3
        out[m, :, a] = 1 - t
        out[m, :, b] = t
    return out


__all__ = ["DofMap", "Geometry", "interpolate", "edge_points", "MIDPOINTS"]

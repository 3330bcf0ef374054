"""The 12-DOF C1 triangles: the seed's rational element and Hsieh-Clough-Tocher.

An element is declared by a *spanning set*: 12 functions of the barycentric
coordinates (lambda_0, lambda_1, lambda_2) that span its space, and a
quadrature rule in barycentric coordinates. Both are shape independent. The
nodal basis of a physical triangle follows from the DOF functionals

    w(p_k), w_u(p_k), w_v(p_k)   at the vertices k = 0, 1, 2,
    dw/dn(m_e)                   at the edge midpoints, n the *global* normal,

by inverting the 12 x 12 matrix D[i, j] = L_i(N_j): Phi = N D^{-1}. The seed
builds the same basis by an explicit correction and scaling (DESIGN.md 2.5);
inverting D gives it exactly, and tests check L_i(Phi_j) = delta_ij.

Local DOF order: [w, w_u, w_v] of vertex 0, 1, 2, then w_n of edge 0, 1, 2,
where edge m joins local vertices m+1 and m+2 (it is opposite vertex m).
"""
import functools

import numpy as np

from .errors import InputError

# ---------------------------------------------------------------- polynomials


class BarycentricPoly:
    """Sum of coefficient * l0^a l1^b l2^c; coefficients (nfun, nmono)."""

    def __init__(self, exponents, coeffs):
        self.exponents = np.asarray(exponents, dtype=np.int64).reshape(-1, 3)
        self.coeffs = np.asarray(coeffs, dtype=float).reshape(-1, len(self.exponents))

    def derivatives(self, lam):
        """Values (n, nfun), first (n, nfun, 3) and second (n, nfun, 3, 3) derivatives."""
        lam = np.asarray(lam, dtype=float)
        e = self.exponents
        n, m = len(lam), len(e)

        def powers(shift):
            ex = e - shift
            safe = np.where(ex < 0, 0, ex)
            return np.prod(lam[:, None, :] ** safe[None, :, :], axis=2) * np.all(ex >= 0, axis=1)[None, :]

        mono = powers(np.zeros(3, dtype=np.int64))
        d1 = np.zeros((n, m, 3))
        d2 = np.zeros((n, m, 3, 3))
        unit = np.eye(3, dtype=np.int64)
        for k in range(3):
            d1[:, :, k] = e[:, k] * powers(unit[k])
            for l in range(3):
                factor = e[:, k] * (e[:, l] - (k == l))
                d2[:, :, k, l] = factor * powers(unit[k] + unit[l])
        c = self.coeffs
        return (mono @ c.T,
                np.einsum("nmk,fm->nfk", d1, c),
                np.einsum("nmkl,fm->nfkl", d2, c))



def _stack_polys(functions):
    """One BarycentricPoly for several {(a,b,c): coeff} dicts."""
    exps = sorted({e for f in functions for e in f})
    index = {e: i for i, e in enumerate(exps)}
    coeffs = np.zeros((len(functions), len(exps)))
    for row, f in enumerate(functions):
        for e, c in f.items():
            coeffs[row, index[e]] += c
    return BarycentricPoly(exps, coeffs)



def _mono(idx_pow):
    e = [0, 0, 0]
    for i, p in idx_pow:
        e[i] += p
    return tuple(e)


def quotient_derivatives(num, den):
    """Value, gradient and Hessian (in barycentrics) of num/den, given both's derivatives."""
    p, p1, p2 = num
    q, q1, q2 = den
    f = p / q
    f1 = (p1 - f[..., None] * q1) / q[..., None]
    f2 = (p2 - f1[..., :, None] * q1[..., None, :] - q1[..., :, None] * f1[..., None, :]
          - f[..., None, None] * q2) / q[..., None, None]
    return f, f1, f2


# ---------------------------------------------------------------- quadrature


@functools.lru_cache(maxsize=None)
def gauss_legendre01(n):
    x, w = np.polynomial.legendre.leggauss(n)
    return 0.5 * (x + 1.0), 0.5 * w


def duffy_rule(corners, n):
    """Collapsed Gauss rule on the sub-triangle `corners` (3 barycentric points),
    collapsed at corners[0]; weights are fractions of the parent's area.
    Exact for polynomials of degree 2n - 2 on the sub-triangle."""
    p0, p1, p2 = (np.asarray(c, dtype=float) for c in corners)
    x, w = gauss_legendre01(n)
    xi, eta = np.meshgrid(x, x, indexing="ij")
    wxi, weta = np.meshgrid(w, w, indexing="ij")
    lam = p0 + xi.reshape(-1, 1) * ((1 - eta.reshape(-1, 1)) * (p1 - p0) + eta.reshape(-1, 1) * (p2 - p0))
    # barycentric area of the sub-triangle relative to the parent
    frac = abs(np.linalg.det(np.stack([p0, p1, p2])))
    weights = (wxi * weta * xi).reshape(-1) * 2.0 * frac
    return lam, weights


VERTICES = np.eye(3)
MIDPOINTS = np.array([[0.0, 0.5, 0.5], [0.5, 0.0, 0.5], [0.5, 0.5, 0.0]])  # of edge m (opposite m)
CENTROID = np.full(3, 1.0 / 3.0)


def vertex_star_rule(n):
    """The triangle cut into 6 (centroid, vertex, edge midpoint) pieces, each
    collapsed at its vertex: the seed element's rational terms are singular
    (bounded, direction dependent second derivatives) only at the vertices,
    and a rule collapsed there integrates them at the rate of a smooth function."""
    lams, weights = [], []
    for k in range(3):
        for m in ((k + 1) % 3, (k + 2) % 3):
            lam, w = duffy_rule([VERTICES[k], MIDPOINTS[m], CENTROID], n)
            lams.append(lam)
            weights.append(w)
    return np.concatenate(lams), np.concatenate(weights)


def centroid_split_rule(n):
    """Gauss rule on each of the three sub-triangles (centroid, vertex m+1, vertex m+2);
    returns lam, weights, piece (the index m of the sub-triangle of each point)."""
    lams, weights, pieces = [], [], []
    for m in range(3):
        lam, w = duffy_rule([CENTROID, VERTICES[(m + 1) % 3], VERTICES[(m + 2) % 3]], n)
        lams.append(lam)
        weights.append(w)
        pieces.append(np.full(len(w), m))
    return np.concatenate(lams), np.concatenate(weights), np.concatenate(pieces)


# ---------------------------------------------------------------- elements


class Element:
    """A 12-DOF C1 triangle given by a barycentric spanning set."""

    name = "abstract"
    ndof = 12

    def span(self, lam, piece=None):
        """Spanning functions at barycentric points: (val, d1, d2) with shapes
        (n, 12), (n, 12, 3), (n, 12, 3, 3); derivatives w.r.t. lambda."""
        raise NotImplementedError

    def quadrature(self, order):
        """(lam, weights, piece) of the rule of this `order` (its meaning is per element)."""
        raise NotImplementedError

    def vertex_span(self):
        """Spanning-set values and barycentric gradients at the three vertices."""
        raise NotImplementedError

    def midpoint_span(self):
        """Spanning-set barycentric gradients at the three edge midpoints."""
        val, d1, _ = self.span(MIDPOINTS, piece=np.arange(3))
        return d1

    @functools.lru_cache(maxsize=None)  # noqa: B019 - elements are module-level singletons
    def reference_tensors(self, order):
        """Shape-independent integrals over the reference triangle (weights sum to 1).

        Returns dict with
          mass1   (12,)          sum_q w N_j
          massl   (3, 12)        sum_q w lambda_k N_j (linear loads)
          grad    (3, 3, 12, 12) sum_q w dN_i/dl_k dN_j/dl_l
          hess    (6, 6, 12, 12) sum_q w d2N_i/dl_p d2N_j/dl_p' over the six
                                 symmetric pairs p = (k, l), k <= l
        """
        lam, w, piece = self.quadrature(order)
        val, d1, d2 = self.span(lam, piece)
        kl = [(0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2)]
        h = np.stack([d2[:, :, k, l] for k, l in kl], axis=1)  # (n, 6, 12)
        return {
            "mass1": np.einsum("q,qj->j", w, val),
            "massl": np.einsum("q,qk,qj->kj", w, lam, val),
            "grad": np.einsum("q,qik,qjl->klij", w, d1, d1),
            "hess": np.einsum("q,qpi,qrj->prij", w, h, h),
            "npoints": len(w),
        }

    def __repr__(self):
        return f"<{type(self).__name__} {self.name}>"


class SeedElement(Element):
    """The seed's element: BCIZ cubic base functions plus rational edge functions.

    Vertex r (others by cyclic shift, (r, s, t) = (l_k, l_k+1, l_k+2)):
        r + r^2 s + r^2 t - r s^2 - r t^2,   r^2 s + rst/2,   r^2 t + rst/2
    Edge rs (t = 0, opposite t):  r^2 s^2 t (1 + t) / ((r + t)(s + t)).
    """

    name = "paper"
    default_order = 8  # 384 points: reference integrals converged to 7e-12 (order 24 as reference)

    def __init__(self):
        functions = []
        for k in range(3):
            r, s, t = k, (k + 1) % 3, (k + 2) % 3
            rst = _mono([(0, 1), (1, 1), (2, 1)])
            f1 = {_mono([(r, 1)]): 1.0, _mono([(r, 2), (s, 1)]): 1.0, _mono([(r, 2), (t, 1)]): 1.0,
                  _mono([(r, 1), (s, 2)]): -1.0, _mono([(r, 1), (t, 2)]): -1.0}
            f2 = {_mono([(r, 2), (s, 1)]): 1.0, rst: 0.5}
            f3 = {_mono([(r, 2), (t, 1)]): 1.0, rst: 0.5}
            functions += [f1, f2, f3]
        self.cubic = _stack_polys(functions)
        nums, dens = [], []
        for m in range(3):  # edge m joins a = m+1, b = m+2; opposite vertex o = m
            o, a, b = m, (m + 1) % 3, (m + 2) % 3
            nums.append({_mono([(a, 2), (b, 2), (o, 1)]): 1.0, _mono([(a, 2), (b, 2), (o, 2)]): 1.0})
            dens.append({_mono([(a, 1), (b, 1)]): 1.0, _mono([(a, 1), (o, 1)]): 1.0,
                         _mono([(b, 1), (o, 1)]): 1.0, _mono([(o, 2)]): 1.0})
        self.numer = _stack_polys(nums)
        self.denom = _stack_polys(dens)

    def span(self, lam, piece=None):
        lam = np.atleast_2d(np.asarray(lam, dtype=float))
        # the edge functions are 0/0 at the vertices: evaluate a point there
        # 1e-9 (relative) toward the centroid (the value and gradient limits
        # are continuous, so this changes them by O(1e-9))
        at_vertex = lam.max(axis=1) > 1.0 - 1e-12
        if at_vertex.any():
            lam = lam.copy()
            lam[at_vertex] += 1e-9 * (CENTROID - lam[at_vertex])
        cv, c1, c2 = self.cubic.derivatives(lam)
        rv, r1, r2 = quotient_derivatives(self.numer.derivatives(lam), self.denom.derivatives(lam))
        return (np.concatenate([cv, rv], axis=1), np.concatenate([c1, r1], axis=1),
                np.concatenate([c2, r2], axis=1))

    def vertex_span(self):
        # the edge functions vanish to second order at every vertex (0/0 there:
        # their value and gradient are the limits, 0)
        cv, c1, _ = self.cubic.derivatives(VERTICES)
        return (np.concatenate([cv, np.zeros((3, 3))], axis=1),
                np.concatenate([c1, np.zeros((3, 3, 3))], axis=1))

    def quadrature(self, order):
        lam, w = vertex_star_rule(order)
        return lam, w, np.zeros(len(w), dtype=np.int64)


class HCTElement(Element):
    """Hsieh-Clough-Tocher: C1 piecewise cubics on the centroid split.

    The spanning set is a basis of that 12-dimensional space, computed once as
    the null space of the C1 conditions across the three interior edges.
    Piece m is the sub-triangle (centroid, vertex m+1, vertex m+2), where
    lambda_m is the smallest coordinate.
    """

    name = "hct"
    default_order = 3  # Gauss 3x3 per sub-triangle: exact to degree 4

    def __init__(self):
        exps = [(a, b, 3 - a - b) for a in range(4) for b in range(4 - a)]  # homogeneous cubics
        self.monomials = BarycentricPoly(exps, np.eye(len(exps)))
        nm = len(exps)
        # C1 across interior edge (centroid, vertex k): pieces k+1 and k+2 agree
        # in value and barycentric gradient (tangent to the plane) along it
        rows = []
        ts = np.linspace(0.0, 1.0, 5)
        tangent_basis = np.array([[1.0, -1.0, 0.0], [1.0, 0.0, -1.0]])
        for k in range(3):
            pts = CENTROID + ts[:, None] * (VERTICES[k] - CENTROID)
            val, d1, _ = self.monomials.derivatives(pts)
            pa, pb = (k + 1) % 3, (k + 2) % 3
            for q in range(len(ts)):
                row = np.zeros(3 * nm)
                row[pa * nm:(pa + 1) * nm], row[pb * nm:(pb + 1) * nm] = val[q], -val[q]
                rows.append(row)
                for tdir in tangent_basis:
                    g = d1[q] @ tdir
                    row = np.zeros(3 * nm)
                    row[pa * nm:(pa + 1) * nm], row[pb * nm:(pb + 1) * nm] = g, -g
                    rows.append(row)
        _, sing, vt = np.linalg.svd(np.array(rows))
        rank = int(np.sum(sing > 1e-10 * sing[0]))
        null = vt[rank:]
        if null.shape[0] != 12:
            raise RuntimeError(f"HCT space has dimension {null.shape[0]}, expected 12")
        self.piece_coeffs = null.reshape(12, 3, nm).transpose(1, 0, 2)  # (piece, fun, mono)
        # re-base to the nodal basis of the reference triangle: then on every
        # triangle D is block lower triangular (see fem.Geometry._transform)
        rebase = np.linalg.inv(reference_functionals(self))
        self.piece_coeffs = np.einsum("fg,pfm->pgm", rebase, self.piece_coeffs)

    @staticmethod
    def piece_of(lam):
        return np.argmin(np.asarray(lam), axis=1)

    def span(self, lam, piece=None):
        lam = np.atleast_2d(np.asarray(lam, dtype=float))
        piece = self.piece_of(lam) if piece is None else np.broadcast_to(piece, (len(lam),))
        mv, m1, m2 = self.monomials.derivatives(lam)
        c = self.piece_coeffs[piece]  # (n, 12, nm)
        return (np.einsum("nfm,nm->nf", c, mv), np.einsum("nfm,nmk->nfk", c, m1),
                np.einsum("nfm,nmkl->nfkl", c, m2))

    def vertex_span(self):
        # vertex k lies in pieces k+1 and k+2; take piece k+1
        val, d1, _ = self.span(VERTICES, piece=(np.arange(3) + 1) % 3)
        return val, d1

    def quadrature(self, order):
        return centroid_split_rule(order)


def reference_functionals(element):
    """D[i, j] = L_i(N_j) on the reference triangle (0,0), (1,0), (0,1), edge
    normals pointing outward."""
    grad = np.array([[-1.0, -1.0], [1.0, 0.0], [0.0, 1.0]])  # d lambda_k / d(x, y)
    normals = np.array([[1.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])
    normals[0] /= np.sqrt(2.0)
    vval, vd1 = element.vertex_span()
    md1 = element.midpoint_span()
    d = np.empty((12, 12))
    for k in range(3):
        g = vd1[k] @ grad
        d[3 * k], d[3 * k + 1], d[3 * k + 2] = vval[k], g[:, 0], g[:, 1]
    for m in range(3):
        d[9 + m] = (md1[m] @ grad) @ normals[m]
    return d


ELEMENTS = {"paper": SeedElement, "hct": HCTElement}


@functools.lru_cache(maxsize=None)
def get_element(name):
    """The element called `name` ('paper' or 'hct')."""
    try:
        return ELEMENTS[name]()
    except KeyError:
        raise InputError(f"unknown element {name!r}; choose one of {sorted(ELEMENTS)}") from None

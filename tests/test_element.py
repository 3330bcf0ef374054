"""The 12-DOF C1 elements: DOF functionals, inter-element continuity, quadrature."""
import numpy as np
import pytest

from facepetsc import fem, mesh
from facepetsc.element import CENTROID, VERTICES, centroid_split_rule, duffy_rule, get_element, vertex_star_rule

ELEMENTS = ["paper", "hct"]

TRIANGLES = {
    "random": np.array([[0.1, -0.2], [1.3, 0.25], [0.45, 0.95]]),
    "obtuse": np.array([[0.0, 0.0], [2.0, 0.0], [1.1, 0.15]]),
    "thin": np.array([[0.0, 0.0], [1.0, 0.0], [0.5, 0.01]]),
    "small": np.array([[5.0, 5.0], [5.001, 5.0], [5.0004, 5.0013]]),
}


def independent_functionals(points, element, lam_eps=1e-7):
    """L_i(Phi_j) measured through Geometry.evaluate only: vertex values and
    gradients as limits from inside (Richardson extrapolation from eps and
    2 eps inside; the seed's edge functions are 0/0 at the vertices), normal
    slopes at the midpoints against the global normal computed here."""
    tri = np.array([[0, 1, 2]])
    dm = fem.DofMap(points, tri)
    geo = fem.Geometry(dm, element)
    out = np.empty((12, 12))
    eye = np.eye(12)[None]  # DOF vectors of the 12 basis functions, one per column
    for k in range(3):
        inside = [VERTICES[k] + eps * (CENTROID - VERTICES[k]) for eps in (lam_eps, 2 * lam_eps)]
        val, grad, _ = geo.evaluate(eye, np.array(inside))
        val = 2 * val[0, 0] - val[0, 1]
        grad = 2 * grad[0, 0] - grad[0, 1]
        out[3 * k] = val
        out[3 * k + 1] = grad[0]
        out[3 * k + 2] = grad[1]
    for m in range(3):
        a, b = sorted([(m + 1) % 3, (m + 2) % 3])  # global order = local order here
        t = points[b] - points[a]
        n = np.array([-t[1], t[0]]) / np.linalg.norm(t)
        lam = np.zeros(3)
        lam[a] = lam[b] = 0.5
        _, grad, _ = geo.evaluate(eye, lam[None])
        out[9 + m] = np.einsum("dc,d->c", grad[0, 0], n)
    return out


@pytest.mark.parametrize("element", ELEMENTS)
@pytest.mark.parametrize("shape", sorted(TRIANGLES))
def test_basis_is_dual_to_dof_functionals(element, shape):
    points = TRIANGLES[shape]
    h = np.max(np.linalg.norm(points - np.roll(points, 1, axis=0), axis=1))
    measured = independent_functionals(points, element)
    # derivative functionals of value basis functions are O(1/h): compare scaled
    scale = np.where(np.isin(np.arange(12), [1, 2, 4, 5, 7, 8, 9, 10, 11]), h, 1.0)
    scaled = measured * scale[:, None] / scale[None, :]
    # Richardson from 1e-7 inside leaves O(1e-12 |Hessian|) of the exact vertex limit
    np.testing.assert_allclose(scaled, np.eye(12), atol=1e-6)


def random_mesh(seed=1, n=7):
    """Irregular triangulation of a perturbed grid (interior nodes jittered)."""
    rng = np.random.default_rng(seed)
    x, y = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1.3, n))
    pts = np.stack([x.ravel(), y.ravel()], 1)
    inner = (pts[:, 0] > 0) & (pts[:, 0] < 1) & (pts[:, 1] > 0) & (pts[:, 1] < 1.3)
    pts[inner] += rng.uniform(-0.3, 0.3, (inner.sum(), 2)) * np.array([1 / (n - 1), 1.3 / (n - 1)])
    tris = []
    for j in range(n - 1):
        for i in range(n - 1):
            a, b, c, d = j * n + i, j * n + i + 1, (j + 1) * n + i + 1, (j + 1) * n + i
            if rng.random() < 0.5:
                tris += [[a, b, c], [a, c, d]]
            else:
                tris += [[a, b, d], [b, c, d]]
    return pts, np.array(tris)


@pytest.mark.parametrize("element", ELEMENTS)
def test_value_and_normal_slope_agree_across_edges(element):
    pts, tris = random_mesh()
    dm = fem.DofMap(pts, tris)
    geo = fem.Geometry(dm, element)
    rng = np.random.default_rng(3)
    a = rng.standard_normal(dm.ndof)
    local = a[dm.cell_dofs]
    count = np.bincount(dm.tri_edges.ravel(), minlength=dm.ne)
    interior = np.flatnonzero(count == 2)
    assert len(interior) > 50
    nper = 10
    epts = fem.edge_points(nper)
    normals = dm.edge_normals()
    values = {}  # edge -> list of (value, normal slope) arrays along the edge, by global parameter
    for m in range(3):
        val, grad, _ = geo.evaluate(local, epts[m])
        # physical points, to pair the two sides by position
        p = np.einsum("nk,ekd->end", epts[m], pts[tris])
        for cell in range(len(tris)):
            e = dm.tri_edges[cell, m]
            if count[e] != 2:
                continue
            lo = pts[dm.edge_vertices[e, 0]]
            s = np.linalg.norm(p[cell] - lo, axis=1)
            order = np.argsort(s)
            slope = grad[cell] @ normals[e]
            values.setdefault(e, []).append((val[cell][order], slope[order]))
    scale_v = np.abs(a[0:3 * dm.nv:3]).max()
    scale_s = np.abs(a).max() * 10
    worst_v = worst_s = 0.0
    for sides in values.values():
        assert len(sides) == 2
        (v1, s1), (v2, s2) = sides
        worst_v = max(worst_v, np.abs(v1 - v2).max())
        worst_s = max(worst_s, np.abs(s1 - s2).max())
    assert worst_v < 1e-10 * scale_v
    assert worst_s < 1e-10 * scale_s


def test_quadrature_rules_are_exact():
    """Duffy rules: exact to degree 2n-2; the composite rules integrate monomials exactly."""
    from math import factorial

    def exact(a, b, c):  # int l0^a l1^b l2^c over the triangle / area
        return 2.0 * factorial(a) * factorial(b) * factorial(c) / factorial(a + b + c + 2)

    for rule in (lambda: duffy_rule([VERTICES[0], VERTICES[1], VERTICES[2]], 4),
                 lambda: vertex_star_rule(4), lambda: centroid_split_rule(4)[:2]):
        lam, w = rule()
        assert abs(w.sum() - 1) < 1e-14
        for a in range(4):
            for b in range(4 - a):
                c = 6 - a - b if a + b <= 6 else 0
                c = min(c, 6 - a - b)
                got = np.sum(w * lam[:, 0] ** a * lam[:, 1] ** b * lam[:, 2] ** c)
                assert abs(got - exact(a, b, c)) < 1e-14


def test_seed_element_quadrature_converges():
    """The rational edge functions are not polynomials: the rule's order matters.
    The rule collapsed at the vertices converges fast; the default is converged."""
    el = get_element("paper")
    ref = el.reference_tensors(24)["hess"]
    err = [np.abs(el.reference_tensors(n)["hess"] - ref).max() / np.abs(ref).max() for n in (3, 6, el.default_order)]
    assert err[0] > err[1] > err[2]
    assert err[2] < 1e-8


def test_hct_space_is_c1_piecewise_cubic():
    el = get_element("hct")
    # value and gradient agree between the two pieces at points of each interior edge
    for k in range(3):
        pts = CENTROID + np.linspace(0.1, 0.9, 7)[:, None] * (VERTICES[k] - CENTROID)
        va, ga, _ = el.span(pts, piece=(k + 1) % 3)
        vb, gb, _ = el.span(pts, piece=(k + 2) % 3)
        tang = np.array([[1.0, -1.0, 0.0], [1.0, 0.0, -1.0]]).T
        np.testing.assert_allclose(va, vb, atol=1e-13)
        np.testing.assert_allclose(ga @ tang, gb @ tang, atol=1e-12)


def test_symmetric_mesh_matches_scikit_fem_family():
    pts, tris = mesh.refine_red(*mesh.unit_square_symmetric(), 2)
    assert len(tris) == 4 * 4 ** 2
    area = mesh.check_planar_mesh(pts, tris)
    assert abs(area.sum() - 1.0) < 1e-14
    assert np.any(np.all(np.abs(pts - 0.5) < 1e-15, axis=1))


def test_inverse3_matches_lapack():
    rng = np.random.default_rng(7)
    m = rng.standard_normal((50, 3, 3, 3))
    np.testing.assert_allclose(fem.inverse3(m), np.linalg.inv(m), rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("element", ELEMENTS)
def test_values_alone_equal_the_full_evaluation(element):
    """evaluate(..., derivatives=False) gives the same values as the full
    evaluation (it skips the gradients and Hessians), scalar and vector fields."""
    points, tris = mesh.refine_red(*mesh.unit_square_symmetric(), 1)
    dm = fem.DofMap(points, tris)
    geo = fem.Geometry(dm, element)
    rng = np.random.default_rng(2)
    lam = rng.dirichlet(np.ones(3), size=5)
    for a in (rng.normal(size=dm.ndof), rng.normal(size=(dm.ndof, 3))):
        full, grad, _ = geo.evaluate(a[dm.cell_dofs], lam)
        alone, none_g, none_h = geo.evaluate(a[dm.cell_dofs], lam, derivatives=False)
        assert none_g is None and none_h is None and np.abs(grad).max() > 0
        np.testing.assert_allclose(alone, full, rtol=0, atol=1e-13 * np.abs(full).max())

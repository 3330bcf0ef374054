"""The 8-node hexahedron on a voxel of size (hx, hy, hz): small-strain elasticity.

Nodes are numbered lexicographically, x fastest: node a sits at corner
(a & 1, (a >> 1) & 1, (a >> 2) & 1) of the voxel, so it is also the grid
offset of that node from the voxel's lower corner. Element DOFs are ordered
node-major, 3 a + component (the layout of a PETSc block-3 matrix).

All voxels of a grid share their shape, so the element matrix is
mu_e K_dev + kappa_e K_vol with two 24x24 reference matrices:

- K_dev = int B^T D_dev B, D_dev the deviatoric part of the isotropic
  elasticity tensor for mu = 1 (stress 2 dev(eps)), integrated with 2x2x2
  Gauss points;
- K_vol = int B^T m m^T B, m = (1, 1, 1, 0, 0, 0), the volumetric part for
  kappa = 1 (stress tr(eps) I), integrated with ONE point (selective reduced
  integration). Integrating it fully locks the element as nu -> 1/2;
  full_integration=True gives that element, for comparison.

Voigt order (xx, yy, zz, xy, yz, zx) with engineering shear strains.
"""
import numpy as np

CORNERS = np.array([[a & 1, (a >> 1) & 1, (a >> 2) & 1] for a in range(8)])  # (8, 3) in {0, 1}
VOIGT_M = np.array([1.0, 1.0, 1.0, 0.0, 0.0, 0.0])


def shear_bulk(young, poisson):
    """(mu, kappa) from Young's modulus and Poisson's ratio (arrays broadcast)."""
    young = np.asarray(young, dtype=float)
    poisson = np.asarray(poisson, dtype=float)
    mu = young / (2.0 * (1.0 + poisson))
    kappa = young / (3.0 * (1.0 - 2.0 * poisson))
    return mu, kappa


def lame_lambda(mu, kappa):
    return kappa - 2.0 * mu / 3.0


def gauss_legendre(n):
    """Points in [-1, 1] and weights of the n-point Gauss rule."""
    return np.polynomial.legendre.leggauss(n)


def tensor_rule(n):
    """Reference points (n^3, 3) in [-1, 1]^3 (x fastest) and weights (n^3,)."""
    x, w = gauss_legendre(n)
    pz, py, px = np.meshgrid(x, x, x, indexing="ij")
    wz, wy, wx = np.meshgrid(w, w, w, indexing="ij")
    return np.stack([px.ravel(), py.ravel(), pz.ravel()], axis=1), (wx * wy * wz).ravel()


def shape_values(xi):
    """N_a at reference points xi (q, 3): (q, 8)."""
    s = 2.0 * CORNERS - 1.0                                     # corner signs
    return np.prod(0.5 * (1.0 + xi[:, None, :] * s[None]), axis=2)


def shape_gradients(xi, h):
    """dN_a/dx at reference points xi (q, 3) on a voxel of size h: (q, 8, 3)."""
    h = np.asarray(h, dtype=float)
    s = 2.0 * CORNERS - 1.0
    factors = 0.5 * (1.0 + xi[:, None, :] * s[None])            # (q, 8, 3)
    grad = np.empty(factors.shape)
    for d in range(3):
        others = [e for e in range(3) if e != d]
        grad[..., d] = 0.5 * s[None, :, d] * factors[..., others[0]] * factors[..., others[1]] * 2.0 / h[d]
    return grad


def strain_matrices(grad):
    """B (q, 6, 24) from shape gradients (q, 8, 3), Voigt order with engineering shear."""
    q = grad.shape[0]
    b = np.zeros((q, 6, 8, 3))
    gx, gy, gz = grad[..., 0], grad[..., 1], grad[..., 2]
    b[:, 0, :, 0] = gx
    b[:, 1, :, 1] = gy
    b[:, 2, :, 2] = gz
    b[:, 3, :, 0], b[:, 3, :, 1] = gy, gx
    b[:, 4, :, 1], b[:, 4, :, 2] = gz, gy
    b[:, 5, :, 2], b[:, 5, :, 0] = gx, gz
    return b.reshape(q, 6, 24)


def deviatoric_operator():
    """D_dev for mu = 1: sigma = 2 dev(eps); shear stress = gamma."""
    d = np.zeros((6, 6))
    d[:3, :3] = 2.0 * (np.eye(3) - 1.0 / 3.0)
    d[3:, 3:] = np.eye(3)
    return d


def reference_matrices(h, full_integration=False):
    """(K_dev, K_vol), each (24, 24), for a voxel of size h = (hx, hy, hz)."""
    h = np.asarray(h, dtype=float)
    jac = np.prod(h) / 8.0
    xi, w = tensor_rule(2)
    b = strain_matrices(shape_gradients(xi, h))
    k_dev = np.einsum("q,qia,ij,qjb->ab", w * jac, b, deviatoric_operator(), b)
    if full_integration:
        bv = np.einsum("i,qia->qa", VOIGT_M, b)
        k_vol = np.einsum("q,qa,qb->ab", w * jac, bv, bv)
    else:
        b0 = strain_matrices(shape_gradients(np.zeros((1, 3)), h))[0]
        bv = VOIGT_M @ b0
        k_vol = 8.0 * jac * np.outer(bv, bv)
    return k_dev, k_vol


def element_matrices(k_dev, k_vol, mu, kappa):
    """mu_e K_dev + kappa_e K_vol for every element: (ne, 24, 24), as one (ne, 2) x (2, 576)
    matrix product (BLAS: half the time of the broadcast sum)."""
    coef = np.stack([np.asarray(mu, dtype=float), np.asarray(kappa, dtype=float)], axis=1)
    return (coef @ np.stack([k_dev.ravel(), k_vol.ravel()])).reshape(len(coef), *k_dev.shape)


def load_rule(h, n=3):
    """Quadrature for body-force loads on a voxel of size h.

    Returns offsets (q, 3) of the points from the voxel's lower corner, and
    weighted shape values W (q, 8) = w_q det J N_a(x_q): the element load is
    F_e[a, c] = sum_q W[q, a] f_c(corner + offset_q)."""
    h = np.asarray(h, dtype=float)
    xi, w = tensor_rule(n)
    offsets = 0.5 * (xi + 1.0) * h
    return offsets, (w * np.prod(h) / 8.0)[:, None] * shape_values(xi)


def element_loads(weights, forces):
    """F_e (ne, 24) from W (q, 8) and the force at each element's points (ne, q, 3)."""
    return np.einsum("qa,eqc->eac", weights, forces).reshape(len(forces), 24)


def interpolation_weights(local):
    """Trilinear weights (n, 8) of points at local voxel coordinates in [0, 1]^3 (n, 3)."""
    local = np.asarray(local, dtype=float)
    return np.prod(np.where(CORNERS[None] == 1, local[:, None, :], 1.0 - local[:, None, :]), axis=2)

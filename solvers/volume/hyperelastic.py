"""Total-Lagrangian neo-Hookean elasticity on the voxel grid, solved by Newton (PETSc SNES).

Strain energy (the isochoric-volumetric split near-incompressibility calls for; FElupe's
`ThreeFieldVariation(NeoHooke(mu, bulk))` has exactly this one, the peer of
tests/test_hyperelastic_peer.py):

    Pi(u) = sum_e [ int_e mu/2 (J^(-2/3) tr C - 3) dV + V_e kappa/2 (Jbar_e - 1)^2 ]

with F = I + grad u, C = F^T F, J = det F, and Jbar_e = (1/V_e) int_e J dV the element's
volume ratio (mean dilatation: the u-p-J three-field element with a constant pressure and
dilatation per element, condensed). The isochoric part is integrated with 2x2x2 Gauss
points, the volumetric one exactly (J of a trilinear field has degree 2 along each axis, the
same 2x2x2 rule integrates it). At u = 0 the tangent is mu K_dev + kappa K_vol, the linear
model's selectively reduced element (facepetsc.hex8): on a voxel the mean of div u is its
value at the centre, so nothing locks as nu -> 1/2 for the same reason the linear element
does not.

Newton (SNES newtonls, line search bt by default; a plan step split into load increments
that move no prescribed node more than one voxel; every SNES option un-prefixed, the inner
KSP as the linear model's: CG + GAMG with the rigid-body near null space) with the
consistent tangent. Each load increment starts from a linear predictor: the tangent at the
last converged state solved for the increment of the prescribed values (K_ff du = -K_fp dg),
so no element next to a bone that jumps is inverted before Newton starts. A line-search
pre-check shortens any Newton step that would make J <= 0 at a Gauss point; an increment
whose SNES diverges is halved (up to MAX_CUTS times) from the last converged state; one whose
linear solve fails (an indefinite tangent) is first retried with MINRES, in a budget of its own
(-facepetsc_newton_retry*, docs/volume.md). Element
inversion is never returned: a converged state is checked (J > 0 at every Gauss point of
every element in the equations), and an increment that cannot be cut further fails naming the
worst element's position. Elements whose nodes are all prescribed (tissue between two bones)
are no part of the equations: those the plan inverts are counted and said.

Contact (docs/volume.md). contact=True makes the slip nodes' constraint unilateral,
frictionless: a tissue node on teeth may slide and separate but not go into the bone,
gap = n.(u - g) >= 0 (n the bone's outward normal at the node, g the bone's displacement
there). slit (a node mask) duplicates those nodes: the elements on their +z side (the
larger grid index k) take the copy, those on the -z side keep the node, and the two faces
are in contact, gap = e_z.(u_copy - u_node) >= 0 (node to node, frictionless: the pairs
slide freely along the slit's plane). Both by a penalty on the negative gap, energy
P/2 min(gap, 0)^2 per node, P = -facepetsc_contact_penalty (default CONTACT_PENALTY) times a
typical diagonal entry of the stiffness (the slip penalty's scale); the active set is the
current iterate's, inside Newton (a semi-smooth Newton: the tangent is P n n^T on nodes with
gap < 0). The penetration it leaves is the contact force / P.
"""
import time

import numpy as np
from petsc4py import PETSc
from scipy import ndimage

from facepetsc import hex8
from facepetsc.errors import InputError, NumericalError

from ..log_stages import log_stage
from ..options import KNOB_DEFAULTS, knob
from .elasticity import CHUNK, DEFAULT_RTOL, VoxelElasticity

__all__ = ["VoxelHyperelastic", "element_response", "gauss_rule", "deformation_gradients", "MATERIALS",
           "SNES_RTOL", "MAX_CUTS", "InversionError", "element_strains", "green_strain", "CONTACT_PENALTY",
           "NEWTON_RETRIES", "project_psd"]

MATERIALS = ("linear", "neo-hookean")
# contact penalty, times a typical diagonal entry (as SLIP_PENALTY): the penetration is the
# contact force over it (tests/test_contact.py measures it falling as 1/penalty)
CONTACT_PENALTY = KNOB_DEFAULTS["facepetsc_contact_penalty"]
SLIT_NORMAL = np.array([0.0, 0.0, 1.0])   # the slit's normal: from the node's side to the copy's (grid z)
SNES_RTOL = 1e-8      # Newton: the residual norm down by this from the increment's predictor
SNES_MAX_IT = 25
MAX_CUTS = 6          # an increment is halved at most this often (1/64 of a step)
NEWTON_KSP_MAX_IT = 1000     # the inner KSP's default limit (an indefinite tangent fails fast, the increment is cut)


NEWTON_RETRIES = ("minres", "projected", "none")   # -facepetsc_newton_retry
NEWTON_PREDICTORS = ("linear", "secant")            # -facepetsc_newton_predictor


def _choice_knob(name, choices):
    """A string knob's value, an InputError naming it unless it is one of `choices`."""
    value = knob(name)
    if value not in choices:
        raise InputError(f"-{name} must be one of {', '.join(choices)}, got {value!r}")
    return value


def project_psd(ke):
    """The element tangents' positive semi-definite parts (ne, 24, 24): negative eigenvalues set to 0."""
    w, v = np.linalg.eigh(ke)
    return np.matmul(v * np.maximum(w, 0.0)[:, None, :], v.transpose(0, 2, 1))


class InversionError(NumericalError):
    """An element's J <= 0: where it happened is in the message."""


def gauss_rule(h):
    """Shape gradients (8 points, 8 nodes, 3) and weights w_q det J (8,) of the 2x2x2 rule on a voxel h."""
    h = np.asarray(h, dtype=float)
    xi, w = hex8.tensor_rule(2)
    return hex8.shape_gradients(xi, h), w * np.prod(h) / 8.0


def deformation_gradients(ue, grad):
    """F (ne, q, 3, 3) of element displacements ue (ne, 8, 3) at the points of grad (q, 8, 3)."""
    ne, q = len(ue), len(grad)
    h = ue.transpose(0, 2, 1).reshape(3 * ne, 8) @ grad.transpose(1, 0, 2).reshape(8, 3 * q)   # (e i, q j)
    return h.reshape(ne, 3, q, 3).transpose(0, 2, 1, 3) + np.eye(3)


def det_inv(f):
    """det and inverse of 3x3 matrices (..., 3, 3) by cofactors (NaN inverse where det = 0)."""
    cof = np.empty_like(f)
    for i in range(3):
        for j in range(3):
            r, c = [k for k in range(3) if k != i], [k for k in range(3) if k != j]
            cof[..., i, j] = (-1) ** (i + j) * (f[..., r[0], c[0]] * f[..., r[1], c[1]]
                                                - f[..., r[0], c[1]] * f[..., r[1], c[0]])
    det = np.sum(f[..., 0, :] * cof[..., 0, :], axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = cof.transpose(*range(f.ndim - 2), -1, -2) / det[..., None, None]
    return det, inv


def _times_grad(grad, m):
    """sum_j grad[q, a, j] m[e, q, j, i] for each (e, q, a, i): (e, q, 24)."""
    out = grad[None, :, :, 0, None] * m[:, :, None, 0, :]
    for k in (1, 2):
        out += grad[None, :, :, k, None] * m[:, :, None, k, :]
    return out.reshape(len(m), len(grad), 24)


def element_response(ue, mu, kappa, grad, weights, tangent=True):
    """Internal forces (ne, 24), tangents (ne, 24, 24) or None, J at the Gauss points (ne, q).

    The energy of the module docstring; mu, kappa (ne,). Elements with J <= 0 at a point
    give NaN forces (their energy is not defined): the caller checks J first."""
    mu = np.asarray(mu, dtype=float)[:, None]
    kappa = np.asarray(kappa, dtype=float)
    f = deformation_gradients(ue, grad)                         # (e, q, 3, 3)
    j, finv = det_inv(f)
    with np.errstate(divide="ignore", invalid="ignore"):
        c = np.cbrt(j) ** -2.0                                 # J^(-2/3)
    ne, q = len(ue), len(weights)
    i1 = np.sum(f * f, axis=(2, 3))
    fg = _times_grad(grad, f.transpose(0, 1, 3, 2))            # F grad N_a
    bq = _times_grad(grad, finv)                               # F^-T grad N_a: dJ/du_a = J bq_a
    volume = weights.sum()
    alpha = weights * mu * c                                   # (e, q)
    bvec = np.matmul((weights * j)[:, None, :], bq)[:, 0]      # d(V Jbar)/du (e, 24)
    jbar = j @ weights / volume
    dU = kappa * (jbar - 1.0)                                  # U'(Jbar)
    fe = np.matmul(alpha[:, None, :], fg - i1[..., None] / 3.0 * bq)[:, 0] + dU[:, None] * bvec
    if not tangent:
        return fe, None, j
    beta = weights * dU[:, None] * j                           # (e, q)
    b, fgf = bq, fg

    def outer(coef, x, y):                                    # sum_q coef x_(ai) y_(bk): (e, 24, 24)
        return np.matmul((x * coef[..., None]).transpose(0, 2, 1), y)
    gg = np.einsum("qaj,qbj->qab", grad, grad).reshape(q, 64)
    iso = (alpha @ gg).reshape(ne, 8, 1, 8, 1) * np.eye(3).reshape(1, 1, 3, 1, 3)
    ke = iso.reshape(ne, 24, 24) + outer(2.0 / 9.0 * alpha * i1 + beta, b, b)
    cross = outer(-2.0 / 3.0 * alpha, fgf, b)
    ke += cross + cross.transpose(0, 2, 1)
    swap = outer(alpha * i1 / 3.0 - beta, b, b).reshape(ne, 8, 3, 8, 3)     # x_(ak) x_(bi)
    ke += swap.transpose(0, 1, 4, 3, 2).reshape(ne, 24, 24)
    ke += (kappa / volume)[:, None, None] * bvec[:, :, None] * bvec[:, None, :]
    return fe, ke, j


def green_strain(ue, grad):
    """Mean Green-Lagrange strain E = (C - I)/2 over the Gauss points, (ne, 6) Voigt (xx yy zz xy yz zx,
    tensor components)."""
    return _voigt_green(deformation_gradients(ue, grad))


VOIGT_PAIRS = ((0, 0), (1, 1), (2, 2), (0, 1), (1, 2), (2, 0))   # green_strain's component order


def _voigt_green(f):
    """The mean Green strain of green_strain from the deformation gradients f (ne, q, 3, 3),
    component by component (numpy's batched 3x3 products are slower)."""
    c = np.stack([np.einsum("eqk,eqk->e", f[..., i], f[..., j]) for i, j in VOIGT_PAIRS], axis=1) / f.shape[1]
    return 0.5 * (c - np.array([1.0, 1.0, 1.0, 0.0, 0.0, 0.0]))


def _det3(f):
    """det of 3x3 matrices (..., 3, 3)."""
    return (f[..., 0, 0] * (f[..., 1, 1] * f[..., 2, 2] - f[..., 1, 2] * f[..., 2, 1])
            - f[..., 0, 1] * (f[..., 1, 0] * f[..., 2, 2] - f[..., 1, 2] * f[..., 2, 0])
            + f[..., 0, 2] * (f[..., 1, 0] * f[..., 2, 1] - f[..., 1, 1] * f[..., 2, 0]))


def element_strains(u, element, h):
    """Per voxel of a grid: mean Green strain (nez, ney, nex, 6; element_response's Voigt order) and
    Jbar (nez, ney, nex) of a node field u (nnz, nny, nnx, 3); 0 and 1 where element is False."""
    grad, weights = gauss_rule((h,) * 3 if np.ndim(h) == 0 else h)
    kz, ky, kx = np.nonzero(element)
    strain = np.zeros(element.shape + (6,))
    jbar = np.ones(element.shape)
    for start in range(0, len(kz), CHUNK):
        part = slice(start, start + CHUNK)
        corner = np.stack([kx[part], ky[part], kz[part]], axis=1)[:, None, :] + hex8.CORNERS    # (n, 8, 3) x y z
        ue = u[corner[..., 2], corner[..., 1], corner[..., 0]]
        at = (kz[part], ky[part], kx[part])
        f = deformation_gradients(ue, grad)
        strain[at] = _voigt_green(f)
        jbar[at] = _det3(f) @ weights / weights.sum()
    return strain, jbar


class VoxelHyperelastic(VoxelElasticity):
    """The neo-Hookean voxel model (collective, as VoxelElasticity, whose grid, numbering,
    preallocation, slip penalty and body force it shares). Only the compact layout
    (-pc_type mg is refused).

    solve_path(prescribed, values_at, f0, f1) goes from the converged state at fraction f0
    of the plan to f1, values_at(f) giving the prescribed displacement at any fraction (the
    bone's exact rigid map). `history` lists the increments of the last solve_path, each
    {fraction, reason, iterations, residuals, ksp_iterations}."""

    def __init__(self, young, spacing, origin=(0.0, 0.0, 0.0), poisson=0.45, comm=None, contact=False, slit=None,
                 **kwargs):
        super().__init__(young, spacing, origin, poisson=poisson, comm=comm, **kwargs)
        self.contact = bool(contact)
        self.slit = None if slit is None else np.asarray(slit, dtype=bool)
        if self.slit is not None and self.slit.shape != self.node_shape:
            raise InputError(f"slit nodes: shape {self.slit.shape}, expected {self.node_shape}")
        self.newton_retry = _choice_knob("facepetsc_newton_retry", NEWTON_RETRIES)
        self.retry_after = knob("facepetsc_newton_retry_after")
        if self.retry_after < 0:
            raise InputError(f"-facepetsc_newton_retry_after must be >= 0, got {self.retry_after}")
        self.retry_max_it = knob("facepetsc_newton_retry_max_it")
        self.retry_ksp_max_it = knob("facepetsc_newton_retry_ksp_max_it")
        for name, value in (("facepetsc_newton_retry_max_it", self.retry_max_it),
                            ("facepetsc_newton_retry_ksp_max_it", self.retry_ksp_max_it)):
            if value < 1:
                raise InputError(f"-{name} must be >= 1, got {value}")
        self.predictor = _choice_knob("facepetsc_newton_predictor", NEWTON_PREDICTORS)
        self._tangent = "exact"     # the Jacobian SNES gets: exact, or a retry's (minres, projected)
        self.pmat = None            # minres: the projected tangent, GAMG's matrix
        self.contact_penalty = knob("facepetsc_contact_penalty")
        if not self.contact_penalty > 0.0:
            raise InputError(f"-facepetsc_contact_penalty must be > 0, got {self.contact_penalty:g}")
        self.elem_field_nodes = self.elem_nodes      # elements -> their nodes in the (extended) local field
        self.dup_nodes = np.zeros((0, 3), dtype=np.int64)   # the slit's copies: (k, j, i), all ranks' order
        self.dup_state = np.zeros((0, 3))                  # their last converged displacement
        self._dup_global = None
        self._dup_own = slice(0, 0)
        self._pairs = None
        self.grad, self.weights = gauss_rule(self.spacing)
        self.mu, self.kappa = hex8.shear_bulk(self.elem_young, self.poisson)
        self.state = np.zeros(self.node_shape + (3,))            # the last converged node displacement
        self.snes = None
        self.history = []
        self._load_factor = 1.0    # the body force (set_loads) is the load at the path's end, t = 1
        self._gvec = self.da.createGlobalVec()
        self._lvec = self.da.createLocalVec()

    # ------------------------------------------------------------ fields

    def _local_field(self, x, values_own):
        """Ghosted node displacement (nghost, 3) of the free values x (compact Vec) and the owned
        prescribed values (natural box order); with a slit, the copies' values follow (nghost + ndup, 3)."""
        arr = self._gvec.array.reshape(-1, 3)
        arr[:] = values_own
        xa = x.array.reshape(-1, 3)
        nf = self._nfree_own
        arr[self._free_own] = xa[:nf]
        self.da.globalToLocal(self._gvec, self._lvec)
        local = self._lvec.array.reshape(-1, 3)
        if len(self.dup_nodes):
            return np.concatenate([local, self._gather_dups(xa[nf:])])
        return local

    def _gather_dups(self, own):
        """Every rank's copies' values (its own, (n, 3)) -> all of them in dup_nodes' order."""
        return np.concatenate(self.mpicomm.allgather(np.asarray(own).reshape(-1, 3)))

    def _free_vector(self, u_full):
        """Compact Vec of the free nodes' values of a full node field (nnz, nny, nnx, 3), the copies'
        from dup_state."""
        x = self.mat.createVecRight()
        x.array[:] = np.concatenate([u_full[self.owned_nodes()].reshape(-1, 3)[self._free_own],
                                     self.dup_state[self._dup_own]]).ravel()
        return x

    def _split(self, x):
        """(free nodes' values (n, 3), all copies' values (ndup, 3)) of a compact Vec (collective)."""
        xa = x.array.reshape(-1, 3)
        return xa[:self._nfree_own], self._gather_dups(xa[self._nfree_own:])

    # ------------------------------------------------------------ the slit's copies (VoxelElasticity's hooks)

    def _extra_nodes_own(self, prescribed):
        self._nfree_own = int((~prescribed[self.owned_nodes()]).sum())
        self._dup_global = None if self.slit is None else self.slit & ~prescribed
        self.dup_nodes = np.zeros((0, 3), dtype=np.int64)
        self._dup_own = slice(0, 0)
        self._pairs = None
        self.elem_field_nodes = self.elem_nodes
        if self._dup_global is None:
            return 0
        return int(self._dup_global[self.owned_nodes()].sum())

    def _has_extra_nodes(self):
        return self._dup_global is not None and bool(self._dup_global.any())

    def _attach_extra_nodes(self, counts, first_extra, d_nnz, o_nnz):
        """The copies: numbered after each rank's free nodes (rank by rank, natural order in its box);
        the elements on the +z side of a slit node take its copy."""
        own = self.owned_nodes()
        kk, jj, ii = np.nonzero(self._dup_global[own])
        mine = np.stack([kk + self.zs, jj + self.ys, ii + self.xs], axis=1).astype(np.int64)
        parts = self.mpicomm.allgather((mine, first_extra))
        self.dup_nodes = np.concatenate([p[0] for p in parts]).reshape(-1, 3)
        dup_rows = np.concatenate([p[1] + np.arange(len(p[0])) for p in parts]).astype(np.int64)
        offset = sum(len(p[0]) for p in parts[:self.mpicomm.rank])
        self._dup_own = slice(offset, offset + len(mine))
        nghost = self.gxm * self.gym * self.gzm
        ijk = self.dup_nodes[:, ::-1]                                   # x y z
        inside = np.all((ijk >= [self.gxs, self.gys, self.gzs])
                        & (ijk < [self.gxs + self.gxm, self.gys + self.gym, self.gzs + self.gzm]), axis=1)
        dup_of_ghost = np.full(nghost, -1, dtype=np.int64)
        dup_of_ghost[self.local_index(ijk[inside])] = np.flatnonzero(inside)
        g = dup_of_ghost[self.elem_nodes]                              # (ne, 8)
        take = (g >= 0) & (hex8.CORNERS[:, 2] == 0)[None, :]           # the element above the node in k
        self.elem_field_nodes = np.where(take, nghost + g, self.elem_nodes).astype(PETSc.IntType)
        self.elem_rows = np.where(take, dup_rows[np.maximum(g, 0)], self.elem_rows).astype(PETSc.IntType)
        self.elem_free = np.where(take, dup_rows[np.maximum(g, 0)], self.elem_free).astype(PETSc.IntType)
        # the contact pairs this rank owns: (node's compact position, copy's), global block rows, local field rows
        box_pos = np.flatnonzero(self._dup_global[own].ravel())
        compact = np.cumsum(self._free_own) - 1
        self._pairs = {"node_pos": compact[box_pos], "dup_pos": self._nfree_own + np.arange(len(mine)),
                       "node_row": self._row_own[box_pos].astype(PETSc.IntType),
                       "dup_row": (first_extra + np.arange(len(mine))).astype(PETSc.IntType),
                       "node_local": self.local_index(mine[:, ::-1]),
                       "dup_local": nghost + offset + np.arange(len(mine))}
        self.dup_state = self.state[self.dup_nodes[:, 0], self.dup_nodes[:, 1], self.dup_nodes[:, 2]].copy()
        # preallocation: rows next to the slit may couple to a node and its copy; the copies' own rows
        near = ndimage.binary_dilation(self._dup_global, structure=np.ones((3, 3, 3), bool))[own]
        near = near[self._free_own.reshape(near.shape)]
        nlocal = self.nrows_local // 3
        d_nnz = np.concatenate([d_nnz + 9 * near, np.full(len(mine), 28)])
        o_nnz = np.concatenate([o_nnz + 9 * near, np.full(len(mine), 27)])
        return np.minimum(d_nnz, nlocal), np.minimum(o_nnz, self.nfree // 3 - nlocal)

    def _extra_points_own(self):
        mine = self.dup_nodes[self._dup_own]
        return self.origin + mine[:, ::-1] * self.spacing

    def _used(self):
        if getattr(self, "_used_elements", None) is None:
            self._used_elements = np.flatnonzero(np.any(self.elem_rows >= 0, axis=1))
        return self._used_elements

    # ------------------------------------------------------------ residual and tangent

    def _assemble(self, local, f=None, mat=None, lift=None, project=False):
        """Internal forces at the ghosted field `local` into f (free rows, minus the load, plus the
        slip penalty's force) and the tangent into mat; lift (nghost, 3): f += K_fp lift too;
        project: the element tangents' positive semi-definite parts (project_psd) instead.
        Returns the smallest J at a Gauss point over all ranks (collective)."""
        used = self._used()
        if f is not None:
            f.set(0.0)
        if mat is not None:
            mat.zeroEntries()
        jmin = np.inf
        if lift is not None and len(self.dup_nodes):
            lift = np.concatenate([lift, np.zeros((len(self.dup_nodes), 3))])   # the copies are free
        for start in range(0, len(used), CHUNK):
            part = used[start:start + CHUNK]
            nodes = self.elem_field_nodes[part]
            fe, ke, j = element_response(local[nodes], self.mu[part], self.kappa[part], self.grad, self.weights,
                                         tangent=mat is not None or lift is not None)
            jmin = min(jmin, float(j.min()) if len(j) else np.inf)
            if project and ke is not None and len(ke):
                ke = project_psd(ke)
            if lift is not None:
                fe = fe + np.matmul(ke, lift[nodes].reshape(-1, 24, 1))[..., 0]
            if f is not None:
                self._add_element_vectors(f, fe, part)
            if mat is not None:
                rows = self.elem_rows[part]
                mat.setValuesBlockedRCV(rows, rows, ke.reshape(len(part), -1), addv=PETSc.InsertMode.ADD_VALUES)
        if mat is not None:
            if self.slip_normals is not None and self.contact:
                self._add_contact_tangent(mat)
            elif self.slip_normals is not None:
                mu, kappa = hex8.shear_bulk(self.elem_young, self.poisson)
                self._add_slip_penalty(mat, mu, kappa)
            if self._pairs is not None:
                self._add_pair_tangent(mat, local)
            mat.assemble()
        if f is not None:
            f.assemble()
            f.axpy(-self._load_factor, self.load)
            if self.slip_normals is not None:
                self._add_slip_force(f, local)
            if self._pairs is not None:
                self._add_pair_force(f, local)
        return self.mpicomm.allreduce(jmin, op=_min_op())

    def _contact_scale(self):
        """P of the contact penalty: -facepetsc_contact_penalty x a typical diagonal entry (collective)."""
        if getattr(self, "contact_P", None) is None:
            mu, kappa = hex8.shear_bulk(self.elem_young, self.poisson)
            diag = np.diag(self.k_dev).mean(), np.diag(self.k_vol).mean()
            sums = self.mpicomm.allreduce(np.array([(mu * diag[0] + kappa * diag[1]).sum(), len(mu)]))
            self.contact_P = self.contact_penalty * 8.0 * sums[0] / max(sums[1], 1.0)
        return self.contact_P

    def _slip_gaps(self):
        """(normals (n, 3), gaps n.(u - g) (n,)) of the owned free nodes at the last _local_field (0 off the teeth)."""
        own = self.slip_normals[self.owned_nodes()].reshape(-1, 3)
        n = own[self._free_own]
        u = self._gvec.array.reshape(-1, 3)[self._free_own]
        g = self._slip_target_own[self._free_own]
        return n, np.sum(n * (u - g), axis=1)

    def _add_slip_force(self, f, local):
        """The slip penalty P n (n.(u - g)) of the owned free slip nodes; with contact P n min(n.(u - g), 0)."""
        n, gap = self._slip_gaps()
        if self.contact:
            force = self._contact_scale() * np.minimum(gap, 0.0)[:, None] * n
        else:
            force = self.penalty * gap[:, None] * n
        f.array[:3 * self._nfree_own] += force.ravel()

    def _add_contact_tangent(self, mat):
        """P n n^T on the owned free teeth nodes in contact (gap < 0: the active set of this iterate)."""
        n, gap = self._slip_gaps()
        at = np.flatnonzero((np.linalg.norm(n, axis=1) > 0) & (gap < 0.0))
        rows = self._owned_rows()[np.flatnonzero(self._free_own)[at]].astype(PETSc.IntType)[:, None]
        blocks = self._contact_scale() * n[at, :, None] * n[at, None, :]
        if len(at):      # (petsc4py divides by the count)
            mat.setValuesBlockedRCV(rows, rows, blocks.reshape(len(at), 9), addv=PETSc.InsertMode.ADD_VALUES)

    def _pair_gaps(self, local):
        """Gaps e_z.(u_copy - u_node) of this rank's slit pairs."""
        p = self._pairs
        return (local[p["dup_local"]] - local[p["node_local"]]) @ SLIT_NORMAL

    def _add_pair_force(self, f, local):
        force = self._contact_scale() * np.minimum(self._pair_gaps(local), 0.0)[:, None] * SLIT_NORMAL
        fa = f.array.reshape(-1, 3)
        fa[self._pairs["node_pos"]] -= force
        fa[self._pairs["dup_pos"]] += force

    def _add_pair_tangent(self, mat, local):
        p = self._pairs
        at = np.flatnonzero(self._pair_gaps(local) < 0.0)
        b = self._contact_scale() * np.outer(SLIT_NORMAL, SLIT_NORMAL)
        block = np.block([[b, -b], [-b, b]]).ravel()          # rows and columns (node, copy) x (x, y, z)
        rows = np.stack([p["node_row"][at], p["dup_row"][at]], axis=1).astype(PETSc.IntType)
        if len(at):
            mat.setValuesBlockedRCV(rows, rows, np.tile(block, (len(at), 1)), addv=PETSc.InsertMode.ADD_VALUES)

    def contact_state(self):
        """Per contact node, on every rank (collective): {"teeth": (nodes (n, 3) k j i, gap (n,) mm,
        force (n,) normal contact force, >= 0 pushing the tissue off), "slit": the same for the
        slit's pairs}, at the last converged state; entries are None where there is no such contact."""
        out = {"teeth": None, "slit": None}
        u = self.state
        if self.slip_normals is not None and self.contact:
            nodes = np.argwhere(np.linalg.norm(self.slip_normals, axis=-1) > 0)
            nodes = nodes[~self._prescribed[tuple(nodes.T)]]
            n = self.slip_normals[tuple(nodes.T)]
            gap = np.sum(n * (u[tuple(nodes.T)] - self._slip_target[tuple(nodes.T)]), axis=1)
            out["teeth"] = (nodes, gap, -self._contact_scale() * np.minimum(gap, 0.0))
        if len(self.dup_nodes):
            d = self.dup_nodes
            gap = (self.dup_state - u[d[:, 0], d[:, 1], d[:, 2]]) @ SLIT_NORMAL
            out["slit"] = (d, gap, -self._contact_scale() * np.minimum(gap, 0.0))
        return out

    def _residual(self, snes, x, f):
        local = self._local_field(x, self._values_own)
        jmin = self._assemble(local, f=f)
        self._last_jmin = jmin
        if not jmin > 0.0:
            f.set(np.nan)      # outside the energy's domain: SNES's line search steps back or it diverges

    def _jacobian(self, snes, x, a, p):
        local = self._local_field(x, self._values_own)
        if self._tangent == "minres":          # MINRES on the tangent, GAMG on its projection
            self._assemble(local, mat=a)
            self._assemble(local, mat=p, project=True)
            return
        self._assemble(local, mat=p, project=self._tangent == "projected")
        if a != p:
            a.assemble()

    def _precheck(self, x, y, *args):
        """Shorten the Newton step y (x - y next) until J > 0 at every Gauss point."""
        trial = x.duplicate()
        scale = 1.0
        for _ in range(12):
            trial.waxpy(-scale, y, x)
            if self._jmin(self._local_field(trial, self._values_own)) > 0.0:
                break
            scale *= 0.5
        trial.destroy()
        if scale != 1.0:
            y.scale(scale)
            self._say(f"Newton step shortened to {scale:g} (an element would invert)")
        return scale != 1.0

    def _jmin(self, local):
        used = self._used()
        jmin = np.inf
        for start in range(0, len(used), CHUNK):
            part = used[start:start + CHUNK]
            j = np.linalg.det(deformation_gradients(local[self.elem_field_nodes[part]], self.grad))
            if j.size:
                jmin = min(jmin, float(j.min()))
        return self.mpicomm.allreduce(jmin, op=_min_op())

    # ------------------------------------------------------------ SNES

    def _create_snes(self):
        if PETSc.Options().getString("pc_type", "") == "mg":
            raise InputError("--material neo-hookean solves on the compact layout: -pc_type mg is not supported "
                             "(use GAMG, the default)")
        snes = PETSc.SNES().create(self.comm)
        snes.setType("newtonls")
        self.rvec = self.mat.createVecLeft()
        snes.setFunction(self._residual, self.rvec)
        snes.setJacobian(self._jacobian, self.mat)
        snes.setTolerances(rtol=SNES_RTOL, max_it=SNES_MAX_IT)
        ksp = snes.getKSP()
        ksp.setType("cg")
        ksp.getPC().setType("gamg")
        ksp.setNormType(PETSc.KSP.NormType.UNPRECONDITIONED)
        ksp.setTolerances(rtol=DEFAULT_RTOL, max_it=NEWTON_KSP_MAX_IT)
        snes.setConvergenceHistory(length=SNES_MAX_IT + 1, reset=True)
        # with contact the active set changes the tangent between Newton iterations: GAMG's
        # hierarchy reused from another active set can be indefinite (CG: DIVERGED_INDEFINITE_PC
        # on the shipped CT), so by default it is rebuilt (-pc_gamg_reuse_interpolation overrides)
        opts = PETSc.Options()
        rebuild = (self.contact or self.slit is not None) and not opts.hasName("pc_gamg_reuse_interpolation")
        if rebuild:
            opts.setValue("pc_gamg_reuse_interpolation", "false")
        try:
            snes.setFromOptions()
        finally:
            if rebuild:
                opts.delValue("pc_gamg_reuse_interpolation")
        snes.setLineSearchPreCheck(self._precheck)
        self.snes = snes
        self.ksp = ksp
        self._ksp_type, self._ksp_norm = ksp.getType(), ksp.getNormType()
        return snes

    def solve(self, prescribed, values, slip_values=None):
        """VoxelElasticity.solve's signature: from the converged state to `values` in one
        increment (values linear in the fraction between the two)."""
        start = self.state.copy()
        values = np.asarray(values, dtype=float)
        return self.solve_path(prescribed, lambda t: start + t * (values - start), 0.0, 1.0,
                               None if slip_values is None else (lambda t: start + t * (slip_values - start)))

    def solve_path(self, prescribed, values_at, f0, f1, slip_values_at=None):
        """The converged displacement (nnz, nny, nnx, 3, every rank) at fraction f1, from the
        converged state at f0 (collective); values_at(f): the prescribed nodes' values at
        fraction f (the others ignored). Raises InversionError or NumericalError when no
        increment, however cut, converges to a state with J > 0 everywhere."""
        t0 = time.perf_counter()
        prescribed, changed = self._prescribed_nodes(prescribed)
        if changed:
            with log_stage("facepetsc: assembly"):
                if self.snes is not None:
                    self.snes.destroy()
                    self.snes = None
                if self.pmat is not None:
                    self.pmat.destroy()
                    self.pmat = None
                self._build(prescribed)
                self._used_elements = None
                self._previous = None
                self._check_prescribed_elements(prescribed, values_at, f1)
        snes = self.snes or self._create_snes()
        self.history = []
        self.timings.update(pc_setup_s=0.0, ksp_solve_s=0.0)
        move = np.abs(np.where(prescribed[..., None], values_at(f1) - values_at(f0), 0.0)).max()
        done, cuts = f0, 0
        voxels = knob("facepetsc_increment_voxels")
        if not voxels > 0.0:
            raise InputError(f"-facepetsc_increment_voxels must be > 0, got {voxels:g}")
        step = (f1 - f0) / max(1, int(np.ceil(move / (voxels * self.spacing.min()) - 1e-9)))
        self.iterations = 0
        while done < f1 - 1e-12 * max(abs(f1), 1.0):
            target = min(done + step, f1)
            ok, record = self._increment(snes, prescribed, values_at, slip_values_at, done, target)
            self.history.append(record)
            if (not ok and record["reason"] == "DIVERGED_LINEAR_SOLVE" and self.newton_retry != "none"
                    and cuts >= self.retry_after):
                self._say(f"Newton's linear solve failed towards fraction {target:.4g} (indefinite tangent): "
                          f"increment retried with -facepetsc_newton_retry {self.newton_retry}")
                ok, record = self._increment(snes, prescribed, values_at, slip_values_at, done, target,
                                             tangent=self.newton_retry)
                self.history.append(record)
            if ok:
                done = target
                # a long run's progress (--verbose), not only its failures
                self._say(f"load increment to fraction {target:.4g} converged: {record['iterations']} Newton / "
                          f"{record['ksp_iterations']} KSP iterations, smallest J {record['min_j']:.3f}")
                continue
            cuts += 1
            if cuts > MAX_CUTS:
                self._fail(record, target)
            step *= 0.5
            what = "Newton" if record["tangent"] == "exact" else f"the {record['tangent']} retry"
            self._say(f"{what} diverged ({record['reason']}, {record['iterations']} Newton / "
                      f"{record['ksp_iterations']} KSP iterations) towards fraction {target:.4g}: increment halved to "
                      f"{step:.4g}")
        self.reason = self.history[-1]["reason"] if self.history else "none"
        self.residual = self.history[-1]["residuals"][-1] if self.history else 0.0
        self.timings["solve_total_s"] = time.perf_counter() - t0
        return self.state.copy()

    def _increment(self, snes, prescribed, values_at, slip_values_at, f_from, f_to, tangent="exact"):
        """One load increment f_from -> f_to from self.state: (converged?, record). tangent: exact
        (Newton, CG), or a retry's: minres (MINRES on the tangent, GAMG on its projection) or
        projected (CG on the projection); a retry's predictor uses the projection."""
        self._tangent = tangent
        if tangent != "exact":      # the retry's own budget (-facepetsc_newton_retry_max_it, _ksp_max_it)
            snes_tols, ksp_tols = snes.getTolerances(), self.ksp.getTolerances()
            snes.setTolerances(max_it=self.retry_max_it)
            self.ksp.setTolerances(max_it=self.retry_ksp_max_it)      # the predictor's share; then _retry_budget
            self._budget_used = 0
        try:
            return self._increment_with(snes, prescribed, values_at, slip_values_at, f_from, f_to, tangent)
        finally:
            if tangent != "exact":
                self._tangent = "exact"
                snes.setJacobian(self._jacobian, self.mat, self.mat)
                self.ksp.setType(self._ksp_type)
                self.ksp.setNormType(self._ksp_norm)
                snes.setTolerances(max_it=snes_tols[3])
                self.ksp.setTolerances(max_it=ksp_tols[3])
                snes.setUpdate(None)

    def _increment_with(self, snes, prescribed, values_at, slip_values_at, f_from, f_to, tangent):
        own = self.owned_nodes()
        old = np.where(prescribed[..., None], values_at(f_from), 0.0) if f_from != 0.0 or self.state.any() else None
        new = np.where(prescribed[..., None], values_at(f_to), 0.0)
        start = self.state.copy()
        start[prescribed] = (old if old is not None else start)[prescribed]
        if slip_values_at is not None:
            self._slip_target = np.asarray(slip_values_at(f_to), float)
            self._slip_target_own = self._slip_target[own].reshape(-1, 3)
        self._load_factor = f_to
        ksp = self.ksp
        x, predicted_jmin, predictor = None, -np.inf, "linear"
        guess = self._extrapolated(f_from, f_to) if self.predictor == "secant" and tangent == "exact" else None
        if guess is not None:       # the secant through the last two converged states, at the new bone positions
            guess[prescribed] = new[prescribed]
            self._values_own = new[own].reshape(-1, 3)
            x = self._free_vector(guess)
            predicted_jmin = self._jmin(self._local_field(x, self._values_own))
            predictor, predictor_its = "secant", 0
            if not predicted_jmin > 0.0:        # it would invert an element: the linear predictor instead
                x.destroy()
                x, predictor = None, "linear"
        if x is None:
            x, predictor_its = self._linear_predictor(prescribed, start, new, tangent)
            if tangent != "exact":
                self._budget_used = predictor_its
                snes.setUpdate(self._retry_budget)
            self._values_own = new[own].reshape(-1, 3)
            predicted_jmin = self._jmin(self._local_field(x, self._values_own))
        t1 = time.perf_counter()
        with log_stage("facepetsc: solve"):
            snes.setConvergenceHistory(length=SNES_MAX_IT + 1, reset=True)
            if tangent == "minres":
                if self.pmat is None:
                    self.pmat = self.mat.duplicate()
                    self.pmat.setOption(PETSc.Mat.Option.SYMMETRIC, True)
                    self.pmat.setNearNullSpace(self.mat.getNearNullSpace())
                snes.setJacobian(self._jacobian, self.mat, self.pmat)
                ksp.setType("minres")
                ksp.setNormType(PETSc.KSP.NormType.PRECONDITIONED)
            if predicted_jmin > 0.0:
                try:
                    snes.solve(None, x)
                except PETSc.Error as exc:
                    raise NumericalError(f"the Newton solve failed: PETSc error {exc.ierr}") from None
        self.timings["ksp_solve_s"] += time.perf_counter() - t1
        if predicted_jmin > 0.0:
            reason = snes.getConvergedReason()
            residuals, ksp_its = snes.getConvergenceHistory()
            reason_name, iterations = _snes_reason_name(reason), snes.getIterationNumber()
        else:
            reason, residuals, ksp_its = -1, [], []
            reason_name, iterations = "PREDICTOR_INVERTS", 0
        record = {"fraction": float(f_to), "reason": reason_name, "iterations": iterations,
                  "residuals": [float(r) for r in residuals], "ksp_iterations": int(predictor_its + np.sum(ksp_its)),
                  "min_j": float(predicted_jmin), "tangent": tangent, "predictor": predictor}
        self.iterations += record["ksp_iterations"]
        ok = reason > 0
        if ok:
            local = self._local_field(x, self._values_own)
            record["min_j"] = self._jmin(local)
            ok = record["min_j"] > 0.0
            if ok:
                box = self._values_own.copy()
                box[self._free_own], dups = self._split(x)
                self._previous = (float(f_from), self.state)
                self.state = self.gather_boxes(box)
                self.dup_state = dups
        record["accepted"] = bool(ok)   # a cut increment stays in the history, marked
        self._trial = x if not ok else None
        if ok:
            x.destroy()
        return ok, record

    def _retry_budget(self, snes, its):
        """SNES's update hook in a retry: the next linear solve may take what is left of the
        retry's Krylov iterations (-facepetsc_newton_retry_ksp_max_it, its predictor's counted);
        a solve that reaches that limit ends the retry (DIVERGED_LINEAR_SOLVE)."""
        left = self.retry_ksp_max_it - self._budget_used - snes.getLinearSolveIterations()
        self.ksp.setTolerances(max_it=max(left, 1))

    def _linear_predictor(self, prescribed, start, new, tangent):
        """The tangent at the converged state `start` solved for the increment of the prescribed
        values, K_ff du = -(r_f + K_fp dg): (the free values' Vec, KSP iterations)."""
        own = self.owned_nodes()
        self._values_own = start[own].reshape(-1, 3)
        x = self._free_vector(start)
        dg = np.where(prescribed[..., None], new - start, 0.0)
        ghost = dg[self.gzs:self.gzs + self.gzm, self.gys:self.gys + self.gym,
                   self.gxs:self.gxs + self.gxm].reshape(-1, 3)
        rhs = self.rvec.duplicate()
        t1 = time.perf_counter()
        with log_stage("facepetsc: assembly"):
            local = self._local_field(x, self._values_own)
            self._assemble(local, f=rhs, mat=self.mat, lift=ghost, project=tangent != "exact")
        self.timings["assemble_s"] = time.perf_counter() - t1
        ksp = self.ksp
        ksp.setOperators(self.mat)
        du = x.duplicate()
        t1 = time.perf_counter()
        with log_stage("facepetsc: PC set-up"):
            ksp.setUp()
        self.timings["pc_setup_s"] += time.perf_counter() - t1
        t1 = time.perf_counter()
        with log_stage("facepetsc: solve"):
            ksp.solve(rhs, du)
            x.axpy(-1.0, du)
        self.timings["ksp_solve_s"] += time.perf_counter() - t1
        its = ksp.getIterationNumber()
        rhs.destroy()
        du.destroy()
        return x, its

    def _extrapolated(self, f_from, f_to):
        """The node field at f_to on the secant through the last two converged states (None
        before there are two on this path)."""
        previous = getattr(self, "_previous", None)
        if previous is None or not f_from - previous[0] > 0.0:
            return None
        ratio = (f_to - f_from) / (f_from - previous[0])
        return self.state + ratio * (self.state - previous[1])

    # ------------------------------------------------------------ inversion

    def element_jacobians(self, u_full, elements=None, dups=None):
        """J at the Gauss points (ne, 8) of this rank's elements (all, or `elements`) for a full node field
        (and the slit's copies' values, default dup_state)."""
        ghost = u_full[self.gzs:self.gzs + self.gzm, self.gys:self.gys + self.gym,
                       self.gxs:self.gxs + self.gxm].reshape(-1, 3)
        if len(self.dup_nodes):
            ghost = np.concatenate([ghost, self.dup_state if dups is None else dups])
        idx = np.arange(self.nlocal_elements) if elements is None else elements
        return np.linalg.det(deformation_gradients(ghost[self.elem_field_nodes[idx]], self.grad))

    def _where(self, elements):
        """Centre (x, y, z) mm of this rank's elements."""
        return self.origin + (self.elem_ijk[elements] + 0.5) * self.spacing

    def _worst_element(self, u_full, elements=None, dups=None):
        """(min J, centre) over all ranks of the elements (this rank's list, or all)."""
        idx = np.arange(self.nlocal_elements) if elements is None else np.asarray(elements)
        if len(idx):
            j = self.element_jacobians(u_full, idx, dups).min(axis=1)
            k = int(np.argmin(j))
            mine = (float(j[k]), tuple(self._where(idx[k:k + 1])[0]), int(np.sum(j <= 0.0)))
        else:
            mine = (np.inf, (np.nan,) * 3, 0)
        parts = self.mpicomm.allgather(mine)
        best = min(parts, key=lambda p: p[0])
        return best[0], np.array(best[1]), sum(p[2] for p in parts)

    def _check_prescribed_elements(self, prescribed, values_at, f1):
        """Elements whose 8 nodes are all prescribed (tissue between two bones) follow the bones
        and are no part of the equations; where bones slide past each other (the occlusal
        plane, a cut) the plan may invert them: said, not refused (the bone-bone collision
        check, solvers/collision.py, refuses bone driven into bone)."""
        ghost_pres = prescribed[self.gzs:self.gzs + self.gzm, self.gys:self.gys + self.gym,
                                self.gxs:self.gxs + self.gxm].ravel()
        fixed = np.flatnonzero(np.all(ghost_pres[self.elem_nodes], axis=1))
        self.prescribed_inverted = 0
        if not self.mpicomm.allreduce(len(fixed)):
            return
        jmin, where, count = self._worst_element(np.where(prescribed[..., None], values_at(f1), 0.0), fixed)
        self.prescribed_inverted = count
        if count:
            self._say(f"{count} tissue element(s) between bones, all nodes prescribed, are inverted by the plan "
                      f"(J down to {jmin:.3g} at {np.array2string(where, precision=1)} mm, grid frame); they follow "
                      "the bones and are no part of the equations")

    def _fail(self, record, target):
        where = ""
        if getattr(self, "_trial", None) is not None:
            box = self._values_own.copy()
            box[self._free_own], dups = self._split(self._trial)
            u = self.gather_boxes(box)
            jmin, centre, count = self._worst_element(u, dups=dups)
            if jmin <= 0.0:
                raise InversionError(f"element inversion: {count} element(s) with J <= 0 (J = {jmin:.3g} at x, y, "
                                     f"z = {np.array2string(centre, precision=1)} mm, grid frame) towards "
                                     f"{target:.4g} of the plan, after {MAX_CUTS} cuts of the load increment")
            where = f"; smallest J {jmin:.3g} at {np.array2string(centre, precision=1)} mm"
        raise NumericalError(f"Newton did not converge towards {target:.4g} of the plan after {MAX_CUTS} cuts of "
                             f"the load increment ({record['reason']}{where})")

    def destroy(self):
        for obj in (self.snes, self._gvec, self._lvec, getattr(self, "rvec", None), self.pmat):
            if obj is not None:
                obj.destroy()
        self.snes = None
        super().destroy()


def _min_op():
    from mpi4py import MPI
    return MPI.MIN


_SNES_REASONS = {getattr(PETSc.SNES.ConvergedReason, k): k for k in dir(PETSc.SNES.ConvergedReason)
                 if not k.startswith("_") and isinstance(getattr(PETSc.SNES.ConvergedReason, k), int)}


def _snes_reason_name(reason):
    return _SNES_REASONS.get(reason, str(reason))

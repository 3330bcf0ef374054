"""The surface tied to anisotropic springs: a block-3 system (DESIGN.md 2.7).

A linear spring with axial stiffness k and unit direction s has the tangent
k (s s^T + tau (I - s s^T)): axial plus transverse (tau = transverse /
axial). A spring that ends on a tooth acts only along the tooth surface's
normal n: k n n^T (the tissue slides along the tooth). At skin vertex i the
springs add up to a 3x3 block S_i on the vertex's value DOFs, so x, y and z
no longer decouple:

    (K (x) I_3 + S) d = f,

K the scalar C1 stiffness (one matrix for x, y and z). The block system is
solved by a PETSc KSP (CG by default; options prefix ``spring_``, e.g.
``-spring_ksp_rtol 1e-12 -spring_ksp_monitor``) on a shell matrix,
preconditioned by the scalar system's factorisation of P = K + s_bar,
s_bar_i = trace(S_i) / 3 on the value DOFs: one factorisation serves all
three coordinates, each iteration is one triangular solve with three columns.
For isotropic springs (tau = 1, no teeth) P (x) I_3 is the exact inverse and
CG stops at once; otherwise the iteration count follows the blocks' eigenvalue
spread about s_bar (about 1/tau): 10-15 iterations for tau = 0.35 at the
default tolerance. Building the 3N x 3N matrix and factoring it instead costs
about 6 times the scalar factorisation on the 39k-triangle face (measured:
8.2 s against 1.3 s, one rank).
"""
import numpy as np
from petsc4py import PETSc

from facepetsc.errors import NumericalError

from .assembly import KSP_REASONS

PREFIX = "spring_"
DEFAULT_RTOL = 1e-9
RESIDUAL_TOL = 1e-6


def spring_blocks(direction, stiffness, transverse_ratio, sliding=None, normal=None):
    """Per-spring 3x3 tangents (n, 3, 3): k (s s^T + tau (I - s s^T)), or k n n^T
    for the sliding ones (sliding (n,) bool, normal (n, 3) unit)."""
    s = np.asarray(direction, float)
    ss = np.einsum("ni,nj->nij", s, s)
    tau = np.broadcast_to(np.asarray(transverse_ratio, float), (len(s),))
    blocks = ss + tau[:, None, None] * (np.eye(3) - ss)
    if sliding is not None and np.any(sliding):
        n = np.asarray(normal, float)[sliding]
        blocks[sliding] = np.einsum("ni,nj->nij", n, n)
    return np.asarray(stiffness, float)[:, None, None] * blocks


def vertex_sums(vertex, blocks, loads, nv):
    """Blocks (n, 3, 3) and loads (n, 3) of the springs summed per skin vertex."""
    S = np.stack([np.bincount(vertex, weights=blocks[:, a, b], minlength=nv)
                  for a in range(3) for b in range(3)], axis=1).reshape(nv, 3, 3)
    f = np.stack([np.bincount(vertex, weights=loads[:, c], minlength=nv) for c in range(3)], axis=1)
    return S, f


class _Operator:
    """Shell matrix: y = (P (x) I_3) x + (S - s_bar I) x on the owned rows."""

    def __init__(self, solver):
        self.solver = solver

    def mult(self, mat, x, y):
        y.array[:] = self.solver.apply_operator(x.getArray(readonly=True).reshape(-1, 3)).ravel()


class _Preconditioner:
    """Shell PC: y = (P (x) I_3)^-1 x, three columns through the scalar factor."""

    def __init__(self, solver):
        self.solver = solver

    def apply(self, pc, x, y):
        y.array[:] = self.solver.apply_scalar_inverse(x.getArray(readonly=True).reshape(-1, 3)).ravel()


class BlockSpringSolver:
    """(K (x) I_3 + S) d = f on the free DOFs of a FEMSystem.

    The FEMSystem holds P = K + s_bar (assembled with nodal_stiffness = s_bar on
    the value DOFs); `set_blocks` gives the spring blocks. Vectors are the
    system's owned free rows with three interleaved columns (x, y, z)."""

    def __init__(self, system):
        self.system = system
        n, N = system.nlocal, system.nfree
        self.mat = PETSc.Mat().createPython(((3 * n, 3 * N), (3 * n, 3 * N)), context=_Operator(self),
                                            comm=system.comm)
        self.mat.setUp()
        self.ksp = PETSc.KSP().create(system.comm)
        self.ksp.setOptionsPrefix(PREFIX)
        self.ksp.setOperators(self.mat)
        # a direct scalar solve is a fixed preconditioner (CG); an iterative one is not (FGMRES)
        direct = PETSc.Options().getString("pc_type", "cholesky") in ("cholesky", "lu")
        self.ksp.setType("cg" if direct else "fgmres")
        self.ksp.setTolerances(rtol=DEFAULT_RTOL, atol=0.0, max_it=1000)
        pc = self.ksp.getPC()
        pc.setType("python")
        pc.setPythonContext(_Preconditioner(self))
        self.ksp.setFromOptions()
        self.xv = self.yv = self.rhs_dense = self.sol_dense = None
        self.rows = np.zeros(0, np.int64)
        self.excess = self.blocks = np.zeros((0, 3, 3))
        self.iterations, self.reason = 0, "NOT_SOLVED"

    def set_blocks(self, vertex_blocks, shift):
        """vertex_blocks (nv, 3, 3): the springs' summed tangents; shift (nv,): s_bar in P."""
        sys_ = self.system
        owned = sys_.free_dofs[sys_.rstart:sys_.rend]
        nv = sys_.dofmap.nv
        rows = np.flatnonzero((owned < 3 * nv) & (owned % 3 == 0))
        vert = owned[rows] // 3
        with_springs = np.abs(vertex_blocks[vert]).reshape(len(rows), -1).max(axis=1) > 0
        self.rows, vert = rows[with_springs], vert[with_springs]
        self.blocks = vertex_blocks[vert]
        self.excess = self.blocks - shift[vert][:, None, None] * np.eye(3)

    # ------------------------------------------------------------ the two shells

    def apply_operator(self, X):
        sys_ = self.system
        if self.xv is None:
            self.xv, self.yv = sys_.mat.createVecs()
        Y = np.empty_like(X)
        for c in range(3):
            self.xv.array[:] = X[:, c]
            sys_.mat.mult(self.xv, self.yv)
            Y[:, c] = self.yv.array
        Y[self.rows] += np.einsum("nij,nj->ni", self.excess, X[self.rows])
        return Y

    def apply_scalar_inverse(self, X):
        factor = self._direct_factor()
        if factor is None:  # an iterative scalar solver: its own KSP, column by column
            return self.system.solve(X)
        self.rhs_dense.getDenseArray()[:] = X
        factor.matSolve(self.rhs_dense, self.sol_dense)
        return np.array(self.sol_dense.getDenseArray(), copy=True)

    def _direct_factor(self):
        """The scalar system's Cholesky/LU factor when it is a plain direct solve, else None."""
        sys_ = self.system
        if sys_.ksp is None or not sys_._factored:
            sys_.setup_solver()
            sys_._factored = True
        pc = sys_.ksp.getPC()
        if sys_.ksp.getType() != "preonly" or pc.getType() not in ("cholesky", "lu"):
            return None
        if self.rhs_dense is None:
            self.rhs_dense = PETSc.Mat().createDense(((sys_.nlocal, sys_.nfree), (None, 3)), comm=sys_.comm)
            self.rhs_dense.setUp()
            self.rhs_dense.assemble()
            self.sol_dense = self.rhs_dense.duplicate()
        return pc.getFactorMatrix()

    # ------------------------------------------------------------ solve

    def solve(self, rhs_local):
        """rhs (nlocal, 3) -> solution (nlocal, 3); NumericalError if the iteration fails.

        Initial guess: each spring vertex at its own springs' equilibrium,
        S_i^-1 f_i (exact where all the bone moves as one)."""
        rhs_local = np.asarray(rhs_local, float).reshape(-1, 3)
        b, x = self.mat.createVecs()
        try:
            b.array[:] = rhs_local.ravel()
            guess = np.zeros_like(rhs_local)
            if len(self.rows):
                # pinv: a vertex whose springs all slide along one tooth has a singular block
                guess[self.rows] = np.einsum("nij,nj->ni", np.linalg.pinv(self.blocks, rcond=1e-10),
                                             rhs_local[self.rows])
            x.array[:] = guess.ravel()
            self.ksp.setInitialGuessNonzero(True)
            self.ksp.solve(b, x)
            reason = self.ksp.getConvergedReason()
            self.iterations = self.ksp.getIterationNumber()
            self.reason = KSP_REASONS.get(reason, str(reason))
            if reason < 0:
                raise NumericalError(f"the block-3 spring system did not converge: {self.reason} after "
                                     f"{self.iterations} iterations (-{PREFIX}ksp_type {self.ksp.getType()})")
            out = np.array(x.array, copy=True).reshape(-1, 3)
        finally:
            b.destroy()
            x.destroy()
        self._check_residual(rhs_local, out)
        return out

    def _check_residual(self, rhs, x):
        """CG's test uses the preconditioned residual: check the true one."""
        comm = self.system.mpicomm
        r = rhs - self.apply_operator(x)
        rr, bb = comm.allreduce(np.array([float(np.sum(r * r)), float(np.sum(rhs * rhs))]))
        if not np.isfinite(rr) or (bb > 0 and np.sqrt(rr / bb) > RESIDUAL_TOL):
            raise NumericalError(f"the block-3 spring system left a relative residual of {np.sqrt(rr / bb):.2e}: "
                                 "the system is singular or badly conditioned")

    def destroy(self):
        for obj in (self.ksp, self.mat, self.xv, self.yv, self.rhs_dense, self.sol_dense):
            if obj is not None:
                obj.destroy()
        self.ksp = self.mat = self.xv = self.yv = self.rhs_dense = self.sol_dense = None

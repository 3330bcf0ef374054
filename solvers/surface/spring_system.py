"""The surface tied to anisotropic springs: a block-3 system (DESIGN.md 2.7).

A linear spring with axial stiffness k and unit direction s has the tangent
k (s s^T + tau (I - s s^T)): axial plus transverse (tau = transverse /
axial). A spring that ends on a tooth acts only along the tooth surface's
normal n: k n n^T (the tissue slides along the tooth). At skin vertex i the
springs add up to a 3x3 block S_i on the vertex's value DOFs, so x, y and z
no longer decouple:

    (K (x) I_3 + S) d = f,

K the scalar C1 stiffness (one matrix for x, y and z). The block system is
solved by a PETSc KSP (CG by default; GMRES with the tissue columns, below)
on a shell matrix: the solve that gives
the answer, so it takes the un-prefixed options (``-ksp_rtol 1e-9
-ksp_monitor -ksp_view``; solvers/options.py). It is preconditioned by the
scalar system's factorisation of P = K + s_bar,
s_bar_i = trace(S_i) / 3 on the value DOFs: one factorisation serves all
three coordinates, each iteration is one triangular solve with three columns
(MatMatSolve) and one product with three columns (MatMatMult). For isotropic
springs (tau = 1, no teeth) P (x) I_3 is the exact inverse and CG stops at
once; otherwise the iteration count follows the blocks' eigenvalue spread
about s_bar. The default rtol 1e-5 on the true residual leaves < 1e-3 mm in
the displacement (measured). In a stepped job each step starts from the last
step's answer scaled to the new fraction and, unless
``-facepetsc_spring_reuse_factor false``, keeps the first step's factor.

The scalar solve is nested in the PC and takes the prefix ``scalar_``
(``-scalar_pc_factor_mat_solver_type cholmod``, ``-scalar_ksp_view``): it
solves the scalar C1 system, the one matrix the three coordinates share, and
is named after what it solves rather than how (a factorisation by default, an
iterative KSP when the options say so, then CG becomes FGMRES).

The spectrum's outliers are local (each eigenvector on about ten DOFs, at
vertices whose block is nearly rank one: springs that mostly slide on the
teeth, or all pull along one line) and the surface is stiff against the springs
elsewhere, so no smooth coarse space helps; those vertices do. Their value
DOFs (block's smallest / largest eigenvalue below
``-facepetsc_spring_local_ratio``, default 0.15; 0 turns it off) form a second
level solved exactly, in the
balancing preconditioner

    M = Q + (I - Q A) P^-1 (I - A Q),   Q = Z (Z^T A Z)^-1 Z^T,

Z their unit vectors (three components each): symmetric positive definite,
so CG keeps its guarantees. Measured: the seed's scene 46 of 1444 spring
vertices, 18 -> 11 iterations; the 39k face 480 of 19.7k, 18 -> 14.

With the tissue columns (solvers/surface/tissue_columns.py) the springs pull
towards bone ends moved by a shortening linear in the skin's displacement,
a load L d: the coupled system (K (x) I_3 + S - L) d = f is unsymmetric, L
(a ColumnLoad) is part of the shell operator, and the KSP is GMRES by default,
preconditioned on the right by the same M (its residual is then the true
one), restarted only after COUPLED_RESTART iterations, with the default
-ksp_rtol COUPLED_RTOL (1e-6: at 1e-5 the skin was up to 6.4e-4 mm from a
direct solve of the coupled system, at 1e-6 5e-5 mm; measured,
tests/test_speed_invariants.py's systems). Every option stays PETSc's:
-ksp_type, -ksp_gmres_restart, -ksp_rtol.

Building the 3N x 3N matrix and factoring it instead costs 6-8 times the
scalar factorisation (measured: 8.2 s against 1.3 s on the 39k-triangle face,
0.19-0.33 s against 0.035 s on the seed's scene, one rank).
"""
import numpy as np
import scipy.sparse as sp
from mpi4py import MPI
from petsc4py import PETSc
from scipy.sparse.linalg import splu

from facepetsc.errors import NumericalError

from ..checks import check_converged, check_residual, ksp_reason_name
from ..log_stages import log_stage
from ..options import knob

__all__ = ["BlockSpringSolver", "LocalLevel", "spring_blocks", "vertex_sums", "local_equilibrium", "DEFAULT_RTOL",
           "COUPLED_RTOL", "RESIDUAL_TOL", "COLUMN_ENERGY_LIMIT"]

DEFAULT_RTOL = 1e-5
# with the tissue columns (a coupling operator): the coupled system is less well conditioned (at the
# same rtol 2-4 times the error in the skin, measured), so its default -ksp_rtol is a tenth
COUPLED_RTOL = 1e-6
COUPLED_RESTART = 200
# the block CG's true relative residual passes at this level whatever its rtol (check_residual's at_least)
RESIDUAL_TOL = 1e-6
# the share of the energy the springs and the skin store, x.(P (x) I + S - s_bar I) x, that the tissue
# columns' load supplies, x.L x: x.f = (1 - share) x.B x, so beyond half the answer's energy comes more
# from the columns feeding back on themselves than from the bone's move, and as the share nears 1 the
# coupled system is near singular, its answer an amplified mode, not a prediction. Measured: -0.022 to
# 0.010 on the shipped CT's two plans (7k triangles, k_c 1e-4..5e-3, ray_share 0.75); 0.15 in a unit
# move of the phantom's response basis (a sound answer); 0.96 where a 5 mm plan gave a 155 mm skin move
# (k_c 5e-3, ray_share 0.5). Not caught: 0.17 where the same plan at ray_share 0.75 gave 17 mm.
COLUMN_ENERGY_LIMIT = 0.5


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


def local_equilibrium(blocks, loads):
    """S_i^-1 f_i per block (n, 3, 3), (n, 3); the pseudo-inverse where a block is
    singular (a vertex whose springs all slide along one tooth)."""
    out = np.zeros_like(loads)
    det = np.linalg.det(blocks)
    scale = np.einsum("nii->n", blocks) ** 3
    regular = np.abs(det) > 1e-9 * np.maximum(scale, 1e-300)
    out[regular] = np.linalg.solve(blocks[regular], loads[regular][..., None])[..., 0]
    if not regular.all():
        out[~regular] = np.einsum("nij,nj->ni", np.linalg.pinv(blocks[~regular], rcond=1e-10), loads[~regular])
    return out


class _Operator:
    """Shell matrix: y = (P (x) I_3) x + (S - s_bar I) x on the owned rows."""

    def __init__(self, solver):
        self.solver = solver

    def mult(self, mat, x, y):
        self.solver.apply_operator(x, y)


class _Preconditioner:
    """Shell PC: y = (P (x) I_3)^-1 x, three columns through the scalar factor,
    balanced by the strongly anisotropic vertices (LocalLevel)."""

    def __init__(self, solver):
        self.solver = solver

    def apply(self, pc, x, y):
        self.solver.apply_preconditioner(x, y)

    def view(self, pc, viewer):
        """What -ksp_view prints about this preconditioner, the scalar solve's KSP nested."""
        s = self.solver
        level = s.local
        viewer.printfASCII(f"  the scalar solve of K + trace(S)/3 for x, y and z (options prefix "
                           f"{s.system.options_prefix}){', its factor kept across steps' if s.reuse_factor else ''}\n")
        viewer.printfASCII(f"  second level (-facepetsc_spring_local_ratio {s.local_ratio:g}): "
                           f"{level.m if level is not None else 0} vertices solved exactly\n")
        if s.system.ksp is None:
            viewer.printfASCII("  the scalar solve is set up at the first application\n")
            return
        viewer.pushASCIITab()
        s.system.ksp.view(viewer)
        viewer.popASCIITab()


class BlockSpringSolver:
    """(K (x) I_3 + S) d = f on the free DOFs of a FEMSystem.

    The FEMSystem holds P = K + s_bar (assembled with nodal_stiffness = s_bar on
    the value DOFs); `set_blocks` gives the spring blocks. A rank's part of a
    block vector is its owned free rows, component by component (all x, then
    all y, then all z): the memory of an (nlocal, 3) column-major array, so the
    products with P and its factor take the three columns at once (MatMatMult,
    MatMatSolve) through dense matrices that share that memory."""

    def __init__(self, system, options_prefix="", coupling=None):
        self.system = system
        self.coupling = coupling   # the tissue columns' load (tissue_columns.ColumnLoad), or None
        n, N = system.nlocal, system.nfree
        self.mat = PETSc.Mat().createPython(((3 * n, 3 * N), (3 * n, 3 * N)), context=_Operator(self),
                                            comm=system.comm)
        self.mat.setUp()
        self.ksp = PETSc.KSP().create(system.comm)
        if options_prefix:
            self.ksp.setOptionsPrefix(options_prefix)
        self.ksp.setOperators(self.mat)
        # a direct scalar solve is a fixed preconditioner (CG; GMRES with the columns, whose load
        # makes the operator unsymmetric); an iterative one is not (FGMRES)
        direct = PETSc.Options().getString(system.options_prefix + "pc_type", "cholesky") in ("cholesky", "lu")
        self.ksp.setType(("gmres" if coupling is not None else "cg") if direct else "fgmres")
        if coupling is not None or not direct:
            # preconditioned on the right: GMRES's residual is the true one; restarts only past
            # COUPLED_RESTART (its Krylov vectors are allocated as they are needed)
            self.ksp.setPCSide(PETSc.PC.Side.RIGHT)
            self.ksp.setGMRESRestart(COUPLED_RESTART)
        # stop on the true residual's norm (CG has it at no cost), the one checked after the solve
        self.ksp.setNormType(PETSc.KSP.NormType.UNPRECONDITIONED)
        # CG on an SPD system does not diverge: its residual may grow for a while (dtol off)
        rtol = DEFAULT_RTOL if coupling is None else COUPLED_RTOL
        self.ksp.setTolerances(rtol=rtol, atol=0.0, divtol=1e30, max_it=1000)
        pc = self.ksp.getPC()
        pc.setType("python")
        pc.setPythonContext(_Preconditioner(self))
        self.ksp.setFromOptions()
        # keep the first step's scalar factor for the later steps (CG still solves the
        # current system; only its iteration count can change)
        self.reuse_factor = knob("facepetsc_spring_reuse_factor")
        # the second level's vertices (0: none)
        self.local_ratio = knob("facepetsc_spring_local_ratio")
        self.local = None
        self.factored_once = False
        # (nlocal, 3) column-major buffers and dense matrices on them; the operator's
        # product P X is PETSc's own (MatMatMult reuses it), read through a view
        self.x_columns, self.y_columns = np.zeros((n, 3), order="F"), np.zeros((n, 3), order="F")
        self.x_dense, self.y_dense = (PETSc.Mat().createDense(((n, N), (None, 3)), array=a, comm=system.comm)
                                      for a in (self.x_columns, self.y_columns))
        for m in (self.x_dense, self.y_dense):
            m.assemble()
        self.product = None
        self.rows = np.zeros(0, np.int64)
        self.excess = self.blocks = np.zeros((0, 3, 3))
        self.iterations, self.reason = 0, "NOT_SOLVED"

    def set_blocks(self, vertex_blocks, shift):
        """vertex_blocks (nv, 3, 3): the springs' summed tangents; shift (nv,): s_bar in P."""
        with log_stage("facepetsc: factorisation"):  # the second level's factor
            self._set_blocks(vertex_blocks, shift)

    def _set_blocks(self, vertex_blocks, shift):
        sys_ = self.system
        owned = sys_.free_dofs[sys_.rstart:sys_.rend]
        nv = sys_.dofmap.nv
        rows = np.flatnonzero((owned < 3 * nv) & (owned % 3 == 0))
        vert = owned[rows] // 3
        with_springs = np.abs(vertex_blocks[vert]).reshape(len(rows), -1).max(axis=1) > 0
        self.rows, vert = rows[with_springs], vert[with_springs]
        self.blocks = vertex_blocks[vert]
        self.excess = self.blocks - shift[vert][:, None, None] * np.eye(3)
        if self.coupling is not None:
            self.coupling.set_blocks(vertex_blocks)
        self.local = LocalLevel.build(sys_, self.rows, self.blocks, self.excess, self.local_ratio)

    # ------------------------------------------------------------ the two shells

    @staticmethod
    def as_columns(vec_array):
        """A block vector's local array as an (nlocal, 3) view (component by component)."""
        return vec_array.reshape(3, -1).T

    def apply_operator(self, x, y):
        """y = (P (x) I_3) x + (S - s_bar I) x (PETSc Vecs)."""
        self.x_columns.T[...] = x.getArray(readonly=True).reshape(3, -1)
        if self.product is None:
            self.product = self.system.mat.matMult(self.x_dense)
        else:
            self.system.mat.matMult(self.x_dense, self.product)
        Y = self.product.getDenseArray()
        Y[self.rows] += np.einsum("nij,nj->ni", self.excess, self.x_columns[self.rows])
        if self.coupling is not None:
            self.coupling.subtract(self.x_columns, Y)
        y.array[:] = Y.T.ravel()

    def apply_preconditioner(self, x, y):
        """y = M x (PETSc Vecs): (P (x) I_3)^-1, balanced by the second level if any."""
        self.x_columns.T[...] = x.getArray(readonly=True).reshape(3, -1)
        local = self.local
        if local is None:
            self._scalar_inverse()
        else:
            c = local.solve(local.restrict(self.x_columns))      # Q r = Z c
            local.subtract_product(self.x_columns, c)           # r - A Z c
            self._scalar_inverse()                              # w = P^-1 (r - A Q r)
            local.balance(self.y_columns, c)                    # Z c + w - Q A w
        y.array[:] = self.y_columns.T.ravel()

    def _scalar_inverse(self):
        """y_columns = (P (x) I_3)^-1 x_columns."""
        factor = self._direct_factor()
        if factor is None:  # an iterative scalar solver: its own KSP, column by column
            self.y_columns[...] = self.system.solve(self.x_columns)
        else:
            factor.matSolve(self.x_dense, self.y_dense)

    def factor(self):
        """Factor the scalar system's current matrix now: a resumed run factors what
        the uninterrupted run's first step factored (its later steps keep that factor)."""
        self._direct_factor()

    def _direct_factor(self):
        """The scalar system's Cholesky/LU factor when it is a plain direct solve, else None."""
        sys_ = self.system
        fresh = sys_.ksp is None or not (sys_._factored or (self.reuse_factor and self.factored_once))
        if fresh:
            sys_.setup_solver()
            self.factored_once = True
        sys_._factored = True
        pc = sys_.ksp.getPC()
        if sys_.ksp.getType() != "preonly" or pc.getType() not in ("cholesky", "lu"):
            return None
        if fresh:  # the factor is applied outside KSPSolve: its -scalar_ksp_view here
            sys_.ksp.viewFromOptions("-ksp_view")
        return pc.getFactorMatrix()

    # ------------------------------------------------------------ solve

    def solve(self, rhs_local, guess=None):
        """rhs (nlocal, 3) -> solution (nlocal, 3); NumericalError if the iteration fails.

        Initial guess: `guess` (nlocal, 3) if given, else each spring vertex at its
        own springs' equilibrium, S_i^-1 f_i (exact where all the bone moves as one)."""
        with log_stage("facepetsc: solve"):
            return self._solve(rhs_local, guess)

    def _solve(self, rhs_local, guess):
        rhs_local = np.asarray(rhs_local, float).reshape(-1, 3)
        if guess is None:
            guess = np.zeros_like(rhs_local)
            if len(self.rows):
                guess[self.rows] = local_equilibrium(self.blocks, rhs_local[self.rows])
        x, b = self.mat.createVecs()
        try:
            b.array[:] = rhs_local.T.ravel()
            x.array[:] = np.asarray(guess, float).T.ravel()
            # the guess's energy 1/2 x.Ax - b.x against none's (0): CG minimises it, so a
            # guess with the lower energy starts closer (its residual may well be larger:
            # the springs' equilibrium with flat derivative DOFs); with the tissue columns
            # the springs' energy too (A without L: the residual test refuses the springs'
            # equilibrium, which saves GMRES 3 of 19 iterations on the seed's scene, measured)
            ax = self._springs_product(x)
            if not 0.5 * x.dot(ax) - b.dot(x) < 0.0:
                x.set(0.0)
            ax.destroy()
            self.ksp.setInitialGuessNonzero(True)
            self.ksp.solve(b, x)
            self.iterations = self.ksp.getIterationNumber()
            self.reason = ksp_reason_name(self.ksp.getConvergedReason())
            check_converged(self.ksp, self.what)
            r = self._product(x)
            x_ax = x.dot(r)                    # x.A x
            r.aypx(-1.0, b)  # r = b - A x
            rr, bb = r.norm(), b.norm()
            r.destroy()
            feedback = None
            if self.coupling is not None:      # (x.L x, x.B x), B = A without L: x.L x = x.B x - x.A x
                springs = self._springs_product(x)
                x_bx = x.dot(springs)
                springs.destroy()
                feedback = (x_bx - x_ax, x_bx)
            out = np.array(self.as_columns(x.array), copy=True)
        finally:
            b.destroy()
            x.destroy()
        self._check_residual(rr, bb)
        if feedback is not None:
            self._check_column_feedback(*feedback)
        return out

    def _check_column_feedback(self, column_work, elastic):
        """NumericalError when the columns' load supplies more than COLUMN_ENERGY_LIMIT of the energy
        the springs and the skin store on the answer (both summed over the ranks by the Vec dots)."""
        share = column_work / elastic if elastic > 0.0 else 0.0
        if share > COLUMN_ENERGY_LIMIT:
            raise NumericalError(f"{self.what}: the columns' Poisson shortening feeds back on itself (their load "
                                 f"supplies {share:.0%} of the energy the springs and the skin store, more than "
                                 f"{COLUMN_ENERGY_LIMIT:.0%}): the answer would be an amplified mode, not a "
                                 f"prediction; lower loading.poisson or the springs' stiffness (force_scale)")

    def _product(self, x):
        """A x, a new Vec."""
        y = x.duplicate()
        self.mat.mult(x, y)
        return y

    def _springs_product(self, x):
        """B x, a new Vec: A without the tissue columns' load (A itself without columns)."""
        coupling, self.coupling = self.coupling, None
        try:
            return self._product(x)
        finally:
            self.coupling = coupling

    def _check_residual(self, rr, bb):
        """The true residual ||b - A x|| = rr, ||b|| = bb, held to the tolerance asked for
        (solvers/checks.py check_residual: slack x rtol, here at least RESIDUAL_TOL): CG's
        recursive residual can drift from it, and a preconditioned norm
        (-ksp_norm_type preconditioned) can hide it."""
        check_residual(self.ksp, rr, bb, self.reason, at_least=RESIDUAL_TOL, what=self.what)

    @property
    def what(self):
        """The system's name in a NumericalError."""
        return "the block-3 spring system" + (" with the tissue columns" if self.coupling is not None else "")

    def destroy(self):
        self.local = None
        for obj in (self.ksp, self.mat, self.x_dense, self.y_dense, self.product):
            if obj is not None:
                obj.destroy()
        self.ksp = self.mat = self.x_dense = self.y_dense = self.product = None


class LocalLevel:
    """The second level of the block preconditioner: the value DOFs of the
    spring vertices whose block's smallest/largest eigenvalue ratio is below
    `ratio`, all three components, with Z^T A Z solved exactly (it is small:
    tens to hundreds of vertices, the same on every rank)."""

    def __init__(self, mpicomm, local_rows, excess, columns, coarse, offset):
        self.mpicomm = mpicomm
        self.local_rows = local_rows       # owned rows (positions) of this rank's level DOFs
        self.excess = excess               # their S - s_bar I blocks
        self.columns = columns             # P[owned, J], the level's columns of the scalar matrix
        self.columns_t = columns.T.tocsr()
        self.offset = offset               # where this rank's level DOFs start among all m
        self.coarse = coarse               # factor of Z^T A Z, interleaved (3 j + component)
        self.m = columns.shape[1]

    @classmethod
    def build(cls, system, rows, blocks, excess, ratio):
        """None when no vertex qualifies on any rank (or ratio <= 0)."""
        comm = system.mpicomm
        pick = np.zeros(len(rows), bool)
        if ratio > 0 and len(rows):
            ev = np.linalg.eigvalsh(blocks)
            pick = ev[:, 0] < ratio * np.maximum(ev[:, 2], 1e-300)
        local_rows = rows[pick]
        counts = comm.allgather(len(local_rows))
        if sum(counts) == 0:
            return None
        J = np.concatenate(comm.allgather(system.rstart + local_rows))   # rank order: increasing
        columns = cls._columns(system, J)
        P_JJ = sp.vstack(comm.allgather(columns[local_rows])).tocsr()
        E_J = np.concatenate(comm.allgather(excess[pick]))
        m = len(J)
        block_diag = sp.bsr_matrix((E_J, np.arange(m), np.arange(m + 1)), shape=(3 * m, 3 * m))
        coarse = splu(sp.csc_matrix(sp.kron(P_JJ, sp.identity(3)) + block_diag))
        return cls(comm, local_rows, excess[pick], columns, coarse, int(sum(counts[:comm.rank])))

    @staticmethod
    def _columns(system, J):
        """P[owned, J] (nlocal, m) CSR from the scalar matrix's local rows: one pass over
        their entries (a column slice of scipy's CSR goes through a transpose)."""
        ai, aj, av = system.mat.getValuesCSR()
        where = np.full(system.nfree, -1, np.int64)
        where[J] = np.arange(len(J))
        col = where[aj]
        hit = col >= 0
        rows = np.repeat(np.arange(system.nlocal), np.diff(ai))[hit]
        return sp.csr_matrix((av[hit], (rows, col[hit])), shape=(system.nlocal, len(J)))

    def _own(self):
        return slice(self.offset, self.offset + len(self.local_rows))

    def restrict(self, X):
        """Z^T X: (m, 3) on every rank from the owned rows X (nlocal, 3)."""
        out = np.zeros((self.m, 3))
        out[self._own()] = X[self.local_rows]
        return self._sum(out)

    def solve(self, r):
        """(Z^T A Z)^-1 r, r (m, 3)."""
        return self.coarse.solve(np.ascontiguousarray(r).ravel()).reshape(-1, 3)

    def subtract_product(self, X, c):
        """X -= A Z c on the owned rows (in place)."""
        X -= self.columns @ c
        X[self.local_rows] -= np.einsum("nij,nj->ni", self.excess, c[self._own()])

    def balance(self, Y, c):
        """Y <- Z c + Y - Z (Z^T A Z)^-1 Z^T A Y (in place)."""
        t = self.columns_t @ Y
        t[self._own()] += np.einsum("nij,nj->ni", self.excess, Y[self.local_rows])
        correction = c - self.solve(self._sum(t))
        Y[self.local_rows] += correction[self._own()]

    def _sum(self, a):
        if self.mpicomm.size > 1:
            self.mpicomm.Allreduce(MPI.IN_PLACE, a)
        return a

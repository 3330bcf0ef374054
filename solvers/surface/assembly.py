"""MPI-partitioned assembly of the C1 system into a PETSc Mat, and its solve.

Layout. METIS partitions the triangles that carry at least one free DOF (the
others are never assembled). A free DOF belongs to the lowest partition among
its triangles; DOFs are numbered partition by partition, so each rank owns a
contiguous range. Each rank computes the element matrices of its own triangles
plus the one-triangle halo of other partitions that touch its DOFs: it then
holds whole rows, builds them as CSR (exact preallocation, no off-process
stash) and hands them to PETSc. Re-assembly after a change of some triangles'
coefficients recomputes only those element matrices and rewrites the values
in place: the nonzero pattern never changes.

Every solver choice comes from the PETSc options database (-ksp_type,
-pc_type, -pc_factor_mat_solver_type, -options_file ...) under the system's
options prefix (none when its solve gives the answer; the tissue model's
nested scalar solve takes `scalar_`, solvers/options.py); the default is a
direct Cholesky factorisation with MUMPS.
"""
import time

import numpy as np
import scipy.sparse as sp
from petsc4py import PETSc  # initialised by facepetsc.cli with the command line's PETSc options

from facepetsc import fem
from facepetsc import mesh as meshlib
from facepetsc.errors import InputError, NumericalError

from ..checks import SolveCheck, check_converged, check_solver_options, wants_ksp_output
from ..log_stages import log_stage
from ..mpi import collective, mpi_comm
from .partition import partition_triangles

__all__ = ["FEMSystem", "set_default_solver", "tune_factor"]


def set_default_solver(ksp):
    """Robust direct Cholesky by MUMPS, set on the KSP before its setFromOptions():
    the options database overrides any of it, and is left as the user gave it
    (other solvers in the process, e.g. the volumetric one, see only their options)."""
    ksp.setType("preonly")
    pc = ksp.getPC()
    pc.setType("cholesky")
    pc.setFactorSolverType("mumps")


def tune_factor(ksp):
    """After setFromOptions(): MUMPS with approximate minimum fill (ICNTL(7) = 2, on these
    C1 systems faster than METIS, measured) unless the options say otherwise. MUMPS reads
    it from the options database, under the KSP's prefix, at the symbolic factorisation:
    set there for this KSPSetUp only; returns the option's name when it was added (remove
    it after the set-up), else None."""
    pc = ksp.getPC()
    opts = PETSc.Options()
    name = (ksp.getOptionsPrefix() or "") + "mat_mumps_icntl_7"
    if pc.getType() not in ("cholesky", "lu") or pc.getFactorSolverType() != "mumps" or opts.hasName(name):
        return None
    opts.setValue(name, 2)
    return name


class FEMSystem:
    """K a = F on the free DOFs of one mesh, distributed over a communicator (collective:
    build, assemble and solve it on every rank).

    assemble builds K (again only the changed triangles' element matrices), rhs the
    owned rows of F, solve the free DOFs, full_vector the whole DOF vector.

    Args:
        points: (nv, 2) the (u, v) mesh's vertices; triangles: (nt, 3), counter-clockwise.
        fixed_dofs: global DOF indices that are prescribed (rigid).
        element: 'paper' or 'hct' (facepetsc.element).
        order: the quadrature order (None: the element's default).
        comm: the PETSc or mpi4py communicator (default: PETSc.COMM_WORLD).
        dofmap: the mesh's fem.DofMap when the caller has it (its mesh already checked).
        options_prefix: the KSP's options prefix ('' when this solve gives the answer).
    """

    def __init__(self, points, triangles, fixed_dofs, element="paper", order=None, comm=None, dofmap=None,
                 options_prefix=""):
        self.options_prefix = options_prefix
        with log_stage("facepetsc: set-up"):
            self._set_up(points, triangles, fixed_dofs, element, order, comm, dofmap)

    def _set_up(self, points, triangles, fixed_dofs, element, order, comm, dofmap):
        self.comm, self.mpicomm = mpi_comm(comm)
        self.rank, self.size = self.mpicomm.rank, self.mpicomm.size
        self.order = order
        t0 = time.perf_counter()
        if dofmap is None:  # a caller passing its DofMap has checked the mesh
            meshlib.check_planar_mesh(points, triangles)
            dofmap = fem.DofMap(points, triangles)
        self.dofmap = dm = dofmap
        fixed = np.zeros(dm.ndof, dtype=bool)
        fixed_dofs = np.asarray(fixed_dofs, dtype=np.int64).ravel()
        if fixed_dofs.size and (fixed_dofs.min() < 0 or fixed_dofs.max() >= dm.ndof):
            raise InputError(f"prescribed DOF index outside 0..{dm.ndof - 1}")
        fixed[fixed_dofs] = True
        self.fixed = fixed
        cell_free = ~fixed[dm.cell_dofs]
        self.active = np.flatnonzero(cell_free.any(axis=1))
        self.nfree = int((~fixed).sum())
        if self.nfree == 0:
            raise InputError("no free DOF: every DOF is prescribed, nothing to solve")

        parts = collective(self.mpicomm, self._partition)
        # owner of a free DOF: lowest partition among its active triangles
        owner = np.full(dm.ndof, self.size, dtype=np.int64)
        active_dofs = dm.cell_dofs[self.active]
        touched = np.zeros(dm.ndof, dtype=bool)
        for p in range(self.size - 1, -1, -1):  # lowest partition last: it wins
            touched[:] = False
            touched[active_dofs[parts == p].ravel()] = True
            owner[touched] = p
        owner[fixed] = -1
        free_dofs = np.flatnonzero(~fixed)
        order_ = np.argsort(owner[free_dofs], kind="stable")  # by owner, then DOF (already ascending)
        self.free_dofs = free_dofs[order_]            # global DOF of free index k
        self.free_index = np.full(dm.ndof, -1, dtype=np.int64)
        self.free_index[self.free_dofs] = np.arange(self.nfree)
        self._dof_owner = owner
        counts = np.bincount(owner[self.free_dofs], minlength=self.size)
        self.ranges = np.concatenate([[0], np.cumsum(counts)])
        self.rstart, self.rend = int(self.ranges[self.rank]), int(self.ranges[self.rank + 1])
        self.nlocal = self.rend - self.rstart
        # own triangles + halo: every active triangle touching a DOF this rank owns
        touches = (owner[dm.cell_dofs[self.active]] == self.rank).any(axis=1)
        self.cells = self.active[touches]
        self.geometry = fem.Geometry(dm, element, cells=self.cells)
        el = self.geometry.element
        el.reference_tensors(el.default_order if order is None else order)  # once per process, cached
        self.cell_index = self.free_index[dm.cell_dofs[self.cells]]   # (nc, 12), -1 = fixed
        self._build_pattern()
        self.ke = None
        self._abs_ke = None
        self.nodal_stiffness = None
        self.mat = None
        self.ksp = None
        self.solve_check = None
        self.timings = {"setup_s": time.perf_counter() - t0}

    def _partition(self):
        if self.size == 1:
            return np.zeros(len(self.active), dtype=np.int64)
        parts = None
        if self.rank == 0:
            parts = partition_triangles(self.dofmap.triangles[self.active], self.size)
        return self.mpicomm.bcast(parts, root=0)

    def _build_pattern(self):
        """Preallocation and insertion lists of the owned rows.

        The pattern is counted on entities (vertices, edges: 36 pairs per
        triangle, not 144): all DOFs of an entity share an owner, so a row's
        diagonal/off-diagonal counts are sums over its neighbour entities."""
        dm = self.dofmap
        nent = dm.nv + dm.ne
        cell_ent = np.concatenate([dm.triangles[self.cells], dm.nv + dm.tri_edges[self.cells]], axis=1)
        free_count = np.concatenate([(~self.fixed[:3 * dm.nv]).reshape(-1, 3).sum(axis=1),
                                     (~self.fixed[3 * dm.nv:]).astype(np.int64)])
        # all free DOFs of an entity share an owner; fixed DOFs have owner -1
        ent_owner = np.concatenate([self._dof_owner[:3 * dm.nv].reshape(-1, 3).max(axis=1),
                                    self._dof_owner[3 * dm.nv:]])
        # entity adjacency = pattern of M^T M, M the triangle -> entity incidence
        # (a sparse product in C++, no sort of all 36 pairs per triangle)
        nc = len(cell_ent)
        incidence = sp.csr_matrix((np.ones(6 * nc), cell_ent.ravel(), 6 * np.arange(nc + 1)), shape=(nc, nent))
        adjacency = (incidence.T @ incidence).tocsr()
        adjacency.data[:] = 1.0
        local = ent_owner == self.rank
        d_ent = adjacency @ (free_count * local)
        o_ent = adjacency @ (free_count * ~local)
        row_ent = np.empty(self.nlocal, dtype=np.int64)
        owned = self.free_dofs[self.rstart:self.rend]
        row_ent[:] = np.where(owned < 3 * dm.nv, owned // 3, dm.nv + owned - 3 * dm.nv)
        self.d_nnz = d_ent[row_ent].astype(PETSc.IntType)
        self.o_nnz = o_ent[row_ent].astype(PETSc.IntType)
        # element rows that land in owned rows; fixed columns (-1) PETSc ignores
        idx = self.cell_index
        rows = idx.ravel()
        self._row_keep = np.flatnonzero((rows >= self.rstart) & (rows < self.rend))
        self._rowmap = rows[self._row_keep].astype(PETSc.IntType)
        self._cols = np.repeat(idx, 12, axis=0)[self._row_keep].ravel().astype(PETSc.IntType)
        self._iptr = (12 * np.arange(len(self._row_keep) + 1)).astype(PETSc.IntType)
        self.nnz = int(self.d_nnz.sum() + self.o_nnz.sum())

    # ------------------------------------------------------------ assembly

    def assemble(self, alpha, beta, nodal_stiffness=None, changed_cells=None):
        """Element matrices and the PETSc Mat.

        Args:
            alpha, beta: (nt, 3) per triangle of the whole mesh (or (3,) for all).
            nodal_stiffness: (ndof,) added to the diagonal (springs), or None.
            changed_cells: global triangle indices whose coefficients changed since
                the last call: only their element matrices are recomputed (the rest is
                reused) and the values are rewritten in place; None: all.

        Returns:
            How many element matrices this rank recomputed.
        """
        with log_stage("facepetsc: assembly"):
            return self._assemble(alpha, beta, nodal_stiffness, changed_cells)

    def _assemble(self, alpha, beta, nodal_stiffness=None, changed_cells=None):
        t0 = time.perf_counter()
        nt = len(self.dofmap.triangles)
        alpha = np.broadcast_to(np.asarray(alpha, dtype=float), (nt, 3))
        beta = np.broadcast_to(np.asarray(beta, dtype=float), (nt, 3))
        self.alpha, self.beta = alpha, beta
        if nodal_stiffness is None and not (alpha[self.active].any() or beta[self.active].any()):
            raise NumericalError("alpha = beta = 0 on every free triangle: the surface has no stiffness "
                                 "and K is zero (set alpha or beta > 0)")
        self._abs_ke = None
        if self.ke is None or changed_cells is None:
            self.ke = collective(self.mpicomm, self.geometry.stiffness,
                                 alpha[self.cells], beta[self.cells], self.order)
            recomputed = len(self.cells)
        else:
            where = np.flatnonzero(np.isin(self.cells, np.asarray(changed_cells)))
            recomputed = len(where)
            if recomputed:  # the geometry (and nodal basis) is unchanged: reuse it
                self.ke[where] = self.geometry.stiffness(alpha[self.cells[where]], beta[self.cells[where]],
                                                         self.order, which=where)
        values = self.ke.reshape(-1, 12)[self._row_keep].ravel()
        if not np.all(np.isfinite(values)):
            raise NumericalError("the stiffness matrix has NaN/Inf entries: check alpha, beta and the mesh")
        if self.mat is None:
            self.mat = PETSc.Mat().createAIJ(size=((self.nlocal, self.nfree), (self.nlocal, self.nfree)),
                                             nnz=(self.d_nnz, self.o_nnz), comm=self.comm)
            self.mat.setOption(PETSc.Mat.Option.SYMMETRIC, True)
            # the energy is positive definite once anchored: MUMPS then factors
            # without pivoting (SYM = 1)
            self.mat.setOption(PETSc.Mat.Option.SPD, True)
        else:
            self.mat.zeroEntries()
        self.mat.setValuesIJV(self._iptr, self._cols, values, addv=PETSc.InsertMode.ADD_VALUES,
                              rowmap=self._rowmap)
        if nodal_stiffness is not None:
            ns = self.owned_rows(np.asarray(nodal_stiffness, dtype=float))
            if not np.all(np.isfinite(ns)):
                raise InputError("nodal stiffness contains NaN/Inf")
            rows = np.arange(self.rstart, self.rend, dtype=PETSc.IntType)
            self.mat.setValuesIJV(np.arange(self.nlocal + 1, dtype=PETSc.IntType), rows, ns,
                                  addv=PETSc.InsertMode.ADD_VALUES, rowmap=rows)
        self.nodal_stiffness = nodal_stiffness
        self.mat.assemble()
        # the pattern is fixed from here on: re-assembly must never add a nonzero
        self.mat.setOption(PETSc.Mat.Option.NEW_NONZERO_LOCATION_ERR, True)
        self._factored = False
        self.timings["assemble_s"] = time.perf_counter() - t0
        self.timings["recomputed"] = recomputed
        return recomputed

    def owned_rows(self, global_vector):
        """This rank's slice (in free numbering) of a global (ndof[, ncomp]) vector."""
        return np.asarray(global_vector)[self.free_dofs[self.rstart:self.rend]]

    def rhs(self, prescribed_values=None, f_const=None, f_vertex=None, nodal_load=None, ncomp=1):
        """The right-hand side F_free - K_fr a_fixed.

        Args:
            prescribed_values: (ndof[, ncomp]) values at the fixed DOFs (others ignored), or None.
            f_const: (nt[, ncomp]) a per-triangle load, or None.
            f_vertex: (nv[, ncomp]) a per-vertex load interpolated linearly, or None.
            nodal_load: (ndof[, ncomp]) added as is, or None.
            ncomp: the number of load columns.

        Returns:
            Its owned rows, (nlocal, ncomp).
        """
        dm = self.dofmap
        out = np.zeros((self.nlocal, ncomp))
        if nodal_load is not None:
            out += self.owned_rows(np.asarray(nodal_load, dtype=float).reshape(dm.ndof, -1))
        if f_const is None and f_vertex is None and prescribed_values is None:
            return out  # nodal loads only (the spring models): no element loop
        tri = dm.triangles[self.cells]
        fe = np.zeros((len(self.cells), 12, ncomp))
        if f_const is not None or f_vertex is not None:
            fc = (None if f_const is None
                  else np.asarray(f_const, dtype=float).reshape(len(dm.triangles), -1)[self.cells])
            fv = None if f_vertex is None else np.asarray(f_vertex, dtype=float).reshape(dm.nv, -1)[tri]
            fe = fe + self.geometry.load(fc, fv, self.order)
        if prescribed_values is not None:
            a = np.asarray(prescribed_values, dtype=float).reshape(dm.ndof, -1)
            a_fixed = np.where(self.fixed[:, None], a, 0.0)[dm.cell_dofs[self.cells]]  # (nc, 12, ncomp)
            fe = fe - np.matmul(self.ke, a_fixed)
        idx = self.cell_index.ravel()
        own = (idx >= self.rstart) & (idx < self.rend)
        for c in range(ncomp):
            out[:, c] += np.bincount(idx[own] - self.rstart, weights=fe[..., c].ravel()[own], minlength=self.nlocal)
        return out

    # ------------------------------------------------------------ solve

    def setup_solver(self):
        t0 = time.perf_counter()
        with log_stage("facepetsc: factorisation"):
            if self.ksp is None:
                check_solver_options(self.size, self.options_prefix)
                self.ksp = PETSc.KSP().create(self.comm)
                if self.options_prefix:  # none set: PETSc's messages say "Linear solve", not "Linear  solve"
                    self.ksp.setOptionsPrefix(self.options_prefix)
                self.ksp.setOperators(self.mat)
                set_default_solver(self.ksp)
                try:
                    self.ksp.setFromOptions()
                except PETSc.Error as exc:
                    p = self.options_prefix
                    raise InputError(f"the PETSc solver options were refused (PETSc error {exc.ierr}); "
                                     f"check -{p}ksp_type, -{p}pc_type and their sub-options") from None
            else:
                self.ksp.setOperators(self.mat)
            added = tune_factor(self.ksp)
            try:
                self.ksp.setUp()
            except PETSc.Error as exc:
                raise NumericalError(f"solver set-up failed: {self._setup_failure(exc)}") from None
            finally:
                if added:
                    PETSc.Options().delValue(added)
            self._check_pc()
        self.timings["factor_s"] = time.perf_counter() - t0

    def _setup_failure(self, exc):
        """What a failed KSPSetUp means, as far as PETSc and MUMPS tell."""
        pc, p = self.ksp.getPC(), self.options_prefix
        what = f"PETSc error {exc.ierr} (-{p}ksp_type {self.ksp.getType()} -{p}pc_type {pc.getType()}"
        package = ""
        if pc.getType() in ("cholesky", "lu", "icc", "ilu"):
            try:
                package = pc.getFactorSolverType()
            except PETSc.Error:
                package = PETSc.Options().getAll().get(p + "pc_factor_mat_solver_type", "")
            what += f" -{p}pc_factor_mat_solver_type {package}"
        what += ")"
        if package == "mumps":
            try:
                info = int(pc.getFactorMatrix().getMumpsInfog(1))
            except PETSc.Error:
                info = 0
            causes = {-10: "MUMPS found K numerically singular", -9: "MUMPS ran out of its work space "
                      "(-mat_mumps_icntl_14 raises it)", -8: "MUMPS ran out of its work space", -13: "MUMPS "
                      "could not allocate memory"}
            if info:
                return f"{what}: {causes.get(info, 'MUMPS error')} (INFOG(1) = {info})"
        return (f"{what}; the structure check found every motion held, so the factorisation package "
                "could not handle this matrix (its type, its rank count or its memory)")

    def _check_pc(self):
        pc = self.ksp.getPC()
        try:
            reason = pc.getFailedReason()
        except Exception:  # pragma: no cover
            return
        if reason and int(reason) != 0:
            raise NumericalError(f"preconditioner set-up failed (PC failed reason {reason}): "
                                 "the matrix is singular or not positive definite")

    def solve(self, rhs_local):
        """Solve for each column: one set-up, ncomp solves, then the true-residual check
        (solvers/checks.py; a direct solve refined if needed).

        Args:
            rhs_local: (nlocal, ncomp) the owned rows of the right-hand sides (rhs).

        Returns:
            The free solution's owned rows (nlocal, ncomp); ksp_reasons, ksp_iterations
            and solve_check describe the solve.
        """
        if self.ksp is None or not self._factored:
            self.setup_solver()
            self._factored = True
        t0 = time.perf_counter()
        with log_stage("facepetsc: solve"):
            rhs_local = np.asarray(rhs_local, dtype=float).reshape(self.nlocal, -1)
            # a monitor or viewer asked for: every column through KSPSolve, so it prints
            out = None if wants_ksp_output(self.options_prefix) else self._direct_multi_solve(rhs_local)
            if out is None:
                out = self._ksp_solve_columns(rhs_local)
            p = self.options_prefix
            remedy = f"use the direct default (-{p}ksp_type preonly -{p}pc_type cholesky)"
            self.solve_check = SolveCheck(self.ksp, self.mpicomm, self._abs_matvec, remedy=remedy).verify(
                rhs_local, out, self.ksp_reasons)
        self.timings["solve_s"] = time.perf_counter() - t0
        return out

    def _ksp_solve_columns(self, rhs_local):
        x, b = self.mat.createVecs()
        out = np.empty_like(rhs_local)
        reasons, iterations = [], []
        try:
            for c in range(rhs_local.shape[1]):
                b.array[:] = rhs_local[:, c]
                self.ksp.solve(b, x)
                iterations.append(self.ksp.getIterationNumber())
                reasons.append(check_converged(self.ksp))
                out[:, c] = x.array
        finally:
            x.destroy()
            b.destroy()
        self.ksp_reasons, self.ksp_iterations = reasons, iterations
        return out

    def _abs_matvec(self, x_local):
        """|K| |x| on the owned rows, |K| as the sum of |element matrices| (+ springs):
        the componentwise backward error is then the one of a perturbation of
        each element matrix."""
        if self._abs_ke is None:
            self._abs_ke = np.abs(self.ke)
        ncomp = x_local.shape[1]
        full = np.concatenate(self.mpicomm.allgather(np.abs(x_local)), axis=0)  # free numbering
        idx = self.cell_index
        xe = np.where((idx >= 0)[..., None], full[np.maximum(idx, 0)], 0.0)    # (nc, 12, ncomp)
        ye = np.matmul(self._abs_ke, xe)
        flat = idx.ravel()
        own = (flat >= self.rstart) & (flat < self.rend)
        out = np.zeros((self.nlocal, ncomp))
        for c in range(ncomp):
            out[:, c] = np.bincount(flat[own] - self.rstart, weights=ye[..., c].ravel()[own], minlength=self.nlocal)
        if self.nodal_stiffness is not None:
            out += np.abs(self.owned_rows(np.asarray(self.nodal_stiffness, dtype=float)))[:, None] * np.abs(x_local)
        return out

    def _direct_multi_solve(self, rhs_local):
        """All right-hand sides in one triangular solve of the factor (MatMatSolve)
        when the KSP is a plain direct solve; None otherwise (then: one KSP
        solve per column, with the KSP's own convergence test)."""
        ncomp = rhs_local.shape[1]
        pc = self.ksp.getPC()
        if ncomp < 2 or self.ksp.getType() != "preonly" or pc.getType() not in ("cholesky", "lu"):
            return None
        b = x = None
        try:
            factor = pc.getFactorMatrix()
            b = PETSc.Mat().createDense(((self.nlocal, self.nfree), (None, ncomp)), comm=self.comm)
            b.setUp()
            b.getDenseArray()[:] = rhs_local
            b.assemble()
            x = b.duplicate()
            factor.matSolve(b, x)
            out = np.array(x.getDenseArray(), copy=True)
        except PETSc.Error:  # this factor has no MatMatSolve: solve column by column
            return None
        finally:
            for mat in (b, x):
                if mat is not None:
                    mat.destroy()
        self.ksp_reasons = ["CONVERGED_ITS"] * ncomp  # a direct solve: one application of the factor
        self.ksp_iterations = [1] * ncomp
        return out

    def full_vector(self, free_local, prescribed_values=None):
        """The whole DOF vector on every rank (collective).

        Args:
            free_local: (nlocal[, ncomp]) the owned free rows (solve's answer).
            prescribed_values: (ndof[, ncomp]) the fixed DOFs' values, or None (zero).

        Returns:
            (ndof, ncomp).
        """
        free_local = np.asarray(free_local, dtype=float).reshape(self.nlocal, -1)
        ncomp = free_local.shape[1]
        parts = self.mpicomm.allgather(free_local)
        free_all = np.concatenate(parts, axis=0)
        out = np.zeros((self.dofmap.ndof, ncomp))
        if prescribed_values is not None:
            a = np.asarray(prescribed_values, dtype=float).reshape(self.dofmap.ndof, -1)
            out[self.fixed] = a[self.fixed]
        out[self.free_dofs] = free_all
        return out

    def destroy(self):
        for obj in (self.ksp, self.mat):
            if obj is not None:
                obj.destroy()
        self.ksp = self.mat = None

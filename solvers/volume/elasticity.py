"""Small-strain linear elasticity on a voxel grid, distributed as a PETSc DMDA.

The grid has (nez, ney, nex) voxels of size (hx, hy, hz); its nodes are the
voxel corners, (nez+1, ney+1, nex+1). A voxel with Young's modulus > 0 is an
8-node hexahedron (facepetsc.hex8, selective reduced integration); the others
(air, bone) carry no element. The DMDA (3 DOFs per node, box stencil of width
1) distributes the nodes over the ranks and preallocates the 27-point block
pattern exactly (block size 3). Each rank builds the elements whose lower
corner node it owns, in one product for all of them, and adds them with
MatSetValuesBlockedLocal; the few rows on a neighbour's side travel in
PETSc's stash.

Prescribed nodes (bone, the region's cut faces, nodes touching no element)
are eliminated symmetrically with MatZeroRowsColumns, which also moves their
values into the right-hand side. Slip nodes (tissue on teeth) get their normal
displacement prescribed by a penalty n n^T on their diagonal block, the
tangential part stays free.

Solver: CG + GAMG by default, the six rigid-body modes attached as near null
space; every choice is a PETSc option (-ksp_type, -pc_type, -ksp_rtol, ...,
-options_file solvers/volume-gamg.opts). With -pc_type mg the DMDA gives the
geometric hierarchy (-pc_mg_levels L, Galerkin coarse operators: the voxel
counts must then be divisible by 2^(L-1)). After each solve the converged
reason and the true residual are checked: NumericalError otherwise.

The KSP gives the answer, so it takes the un-prefixed options (-ksp_monitor,
-ksp_view, ...; GAMG's levels take PETSc's own -mg_levels_ and -mg_coarse_,
the grid -da_). The long steps (assembly, the preconditioner's set-up: GAMG's
hierarchy takes 1-2 s at 2 mm, the solve) run in named log stages and are
announced through `announce` (a callable taking one line, or None).
"""
import time

import numpy as np
from petsc4py import PETSc

from facepetsc import hex8
from facepetsc.errors import InputError, NumericalError

from ..checks import SolveCheck, check_converged, ksp_reason_name
from ..log_stages import log_stage
from ..mpi import mpi_comm

__all__ = ["VoxelElasticity", "DEFAULT_RTOL", "SLIP_PENALTY"]

# the Newton model's inner solves (hyperelastic.py, smoothed aggregation), and this model's before:
# the skin within 0.05 mm of rtol 1e-8 with smoothed aggregation (docs/benchmarks.md)
DEFAULT_RTOL = 1e-4
# the linear model's default: its unsmoothed aggregates leave a larger error at the same residual
# (rtol 1e-4: 0.18 mm max from rtol 1e-8 on the 8 mm plan at 2 mm); at 3e-5 it is 0.037 mm, within
# smoothed aggregation's 0.060 at 1e-4 (docs/benchmarks.md)
LINEAR_RTOL = 3e-5
# slip penalty, times a typical diagonal entry: the normal constraint is met to ~1/penalty
# relative. 1e2 moves the shipped CT's skin by < 0.01 mm against 1e4 while CG needs 3x
# fewer iterations (191 against 539 at 4 mm; bonded: 25) -- docs/surgery.md
SLIP_PENALTY = 1e2
CHUNK = 8192            # elements per insertion call (bounds the memory of element matrices)


class VoxelElasticity:
    """K u = f of small-strain elasticity on a voxel grid, distributed as a DMDA; one
    instance per grid and material (collective: build and solve it on every rank).

    Arrays are global (every rank passes the same); each rank reads only its part.
    set_loads gives the body force and slip normals, solve the displacement for a set
    of prescribed nodes (the matrix and preconditioner kept while they stay the same).

    Args:
        young: (nez, ney, nex) Young's modulus per voxel, 0 = no element.
        spacing: (hx, hy, hz) voxel size, mm.
        origin: (x, y, z) coordinates of node (0, 0, 0).
        poisson: Poisson's ratio of every element, in [0, 0.5).
        full_integration: the volumetric part with 2x2x2 Gauss points too (the element
            that locks, for comparison; facepetsc.hex8) instead of one.
        comm: the PETSc or mpi4py communicator (default: PETSc.COMM_WORLD).
        slip_penalty: the slip nodes' normal penalty, times a typical diagonal entry.
    """

    def __init__(self, young, spacing, origin=(0.0, 0.0, 0.0), poisson=0.45, full_integration=False, comm=None,
                 slip_penalty=SLIP_PENALTY):
        self.comm, self.mpicomm = mpi_comm(comm)
        t0 = time.perf_counter()
        young = np.asarray(young, dtype=float)
        if young.ndim != 3 or min(young.shape) < 1:
            raise InputError(f"voxel moduli must be a 3-D array, got shape {young.shape}")
        if not np.all(np.isfinite(young)) or np.any(young < 0):
            raise InputError("voxel Young's moduli must be finite and >= 0")
        if not 0.0 <= poisson < 0.5:
            raise InputError(f"Poisson ratio must be in [0, 0.5), got {poisson}")
        self.spacing = np.asarray(spacing, dtype=float)
        if self.spacing.shape != (3,) or np.any(self.spacing <= 0):
            raise InputError(f"voxel spacing must be 3 positive numbers, got {spacing}")
        self.origin = np.asarray(origin, dtype=float)
        self.poisson = float(poisson)
        self.slip_penalty = float(slip_penalty)
        self.element_shape = young.shape                       # (nez, ney, nex)
        self.node_shape = tuple(n + 1 for n in young.shape)    # (nnz, nny, nnx)
        self.nelements = int(np.count_nonzero(young))
        if self.nelements == 0:
            raise InputError("the voxel grid holds no tissue element")
        nnz, nny, nnx = self.node_shape
        da = PETSc.DMDA().create(dim=3, dof=3, sizes=(nnx, nny, nnz), stencil_width=1,
                                 stencil_type=PETSc.DMDA.StencilType.BOX, comm=self.comm, setup=False)
        da.setFromOptions()
        da.setUp()
        hx, hy, hz = self.spacing
        x0, y0, z0 = self.origin
        da.setUniformCoordinates(x0, x0 + hx * (nnx - 1), y0, y0 + hy * (nny - 1), z0, z0 + hz * (nnz - 1))
        self.da = da
        (self.xs, self.xe), (self.ys, self.ye), (self.zs, self.ze) = da.getRanges()
        (self.gxs, self.gys, self.gzs), (self.gxm, self.gym, self.gzm) = da.getGhostCorners()
        self.k_dev, self.k_vol = hex8.reference_matrices(self.spacing, full_integration)
        self.young_mask = young > 0
        self._local_elements(young)
        self.mat = None
        self.ksp = None
        self._last_answer = None
        self._body_force = self.slip_normals = self._prescribed = None
        self.announce = None
        self.timings = {"setup_s": time.perf_counter() - t0}

    def _say(self, line):
        if self.announce is not None:
            self.announce(line)

    # ------------------------------------------------------------ layout

    def _local_elements(self, young):
        """The elements whose lower corner node this rank owns, and their nodes' local indices."""
        nez, ney, nex = self.element_shape
        x0, y0, z0 = self.xs, self.ys, self.zs
        block = young[z0:min(self.ze, nez), y0:min(self.ye, ney), x0:min(self.xe, nex)]
        kz, ky, kx = np.nonzero(block)
        self.elem_ijk = np.stack([kx + x0, ky + y0, kz + z0], axis=1).astype(np.int64)  # (ne, 3), x y z
        self.elem_young = block[kz, ky, kx]
        corner = self.elem_ijk[:, None, :] + hex8.CORNERS[None]                         # (ne, 8, 3)
        self.elem_nodes = self.local_index(corner).astype(PETSc.IntType)                 # (ne, 8)
        self.nlocal_elements = len(self.elem_young)

    def local_index(self, ijk):
        """Ghosted local node index of global node (i, j, k) (x, y, z order, last axis)."""
        ijk = np.asarray(ijk)
        return ((ijk[..., 2] - self.gzs) * self.gym + (ijk[..., 1] - self.gys)) * self.gxm + (ijk[..., 0] - self.gxs)

    def owned_nodes(self):
        """(k, j, i) slices of the nodes this rank owns, in the global node array."""
        return (slice(self.zs, self.ze), slice(self.ys, self.ye), slice(self.xs, self.xe))

    # ------------------------------------------------------------ assembly

    def set_loads(self, body_force=None, slip_normals=None):
        """The loads of later solves.

        Args:
            body_force: callable (n, 3) points -> (n, 3) force per volume, or None.
            slip_normals: (nnz, nny, nnx, 3) the slip nodes' unit normals, 0 elsewhere, or None.
        """
        self._body_force = body_force
        self.slip_normals = None if slip_normals is None else np.asarray(slip_normals, dtype=float)
        self._prescribed = None

    def _build(self, prescribed):
        """Numbering, matrix and load for this set of prescribed nodes.

        compact layout (default): only free nodes are unknowns, numbered rank by
        rank (each rank's own nodes of the DMDA, natural order inside its box);
        the preallocation is counted exactly on the 27-node stencil.
        grid layout (-pc_type mg): every node of the DMDA is an unknown, the
        DMDA preallocates, prescribed rows and columns are zeroed with a scaled
        identity, so the DM's interpolations give the geometric hierarchy."""
        t0 = time.perf_counter()
        self.destroy_system()
        self.layout = "grid" if PETSc.Options().getString("pc_type", "") == "mg" else "compact"
        own = self.owned_nodes()
        pres_own = prescribed[own]
        self._check_empty_rows(pres_own)
        nown = pres_own.size
        free_own = ~pres_own.ravel()
        if self.layout == "grid":
            counts = self.mpicomm.allgather(nown)
            first = sum(counts[:self.mpicomm.rank])
            row_own = first + np.arange(nown)
            self.nfree = 3 * int(self.mpicomm.allreduce(int(free_own.sum())))
        else:
            nfree_own = int(free_own.sum())
            nextra_own = self._extra_nodes_own(prescribed)
            counts = self.mpicomm.allgather(nfree_own + nextra_own)
            first = sum(counts[:self.mpicomm.rank])
            row_own = np.full(nown, -1, dtype=np.int64)
            row_own[free_own] = first + np.arange(nfree_own)
            self.nfree = 3 * sum(counts)
        self.nrows_local = 3 * (nown if self.layout == "grid" else nfree_own + nextra_own)
        self._row_own, self._free_own = row_own, free_own
        self.row_index = self._ghost_values(row_own)                      # per ghosted node
        free_index = self._ghost_values(np.where(free_own, row_own, -1))
        self.elem_rows = self.row_index[self.elem_nodes].astype(PETSc.IntType)   # (ne, 8)
        self.elem_free = free_index[self.elem_nodes].astype(PETSc.IntType)
        if self.layout == "grid":
            mat = self.da.createMatrix()
        else:
            d_nnz, o_nnz = self._stencil_counts(prescribed)
            if self._has_extra_nodes():
                d_nnz, o_nnz = self._attach_extra_nodes(counts, first + nfree_own, d_nnz, o_nnz)
            mat = PETSc.Mat().createAIJ(size=((self.nrows_local, self.nfree), (self.nrows_local, self.nfree)),
                                        bsize=3, nnz=(np.repeat(3 * d_nnz, 3).astype(PETSc.IntType),
                                                      np.repeat(3 * o_nnz, 3).astype(PETSc.IntType)),
                                        comm=self.comm)
        mat.setOption(PETSc.Mat.Option.SYMMETRIC, True)
        mat.setOption(PETSc.Mat.Option.NEW_NONZERO_ALLOCATION_ERR, not self._has_extra_nodes())
        mu, kappa = hex8.shear_bulk(self.elem_young, self.poisson)
        used = np.flatnonzero(np.any(self.elem_rows >= 0, axis=1))       # elements touching an unknown
        for start in range(0, len(used), CHUNK):
            part = used[start:start + CHUNK]
            ke = hex8.element_matrices(self.k_dev, self.k_vol, mu[part], kappa[part])
            rows = self.elem_rows[part]
            mat.setValuesBlockedRCV(rows, rows, ke.reshape(len(part), -1), addv=PETSc.InsertMode.ADD_VALUES)
        if self.slip_normals is not None:
            self._add_slip_penalty(mat, mu, kappa)
        mat.assemble()
        self.scale = self._mean_diagonal(mat)
        if self.layout == "grid":
            rows = (3 * row_own[~free_own][:, None] + np.arange(3)).ravel()
            mat.zeroRowsColumns(rows.astype(PETSc.IntType), diag=self.scale)
            coords = self.da.getCoordinates()
        else:
            coords = mat.createVecRight()
            coords.setBlockSize(3)
            points = self.origin + np.stack(np.meshgrid(np.arange(self.xs, self.xe), np.arange(self.ys, self.ye),
                                                        np.arange(self.zs, self.ze), indexing="ij"),
                                            axis=-1).transpose(2, 1, 0, 3).reshape(-1, 3) * self.spacing
            coords.array[:] = np.concatenate([points[free_own], self._extra_points_own()]).ravel()
        nullspace = PETSc.NullSpace().createRigidBody(coords)
        mat.setNearNullSpace(nullspace)
        nullspace.destroy()
        if self.layout == "compact":
            coords.destroy()
        self.mat = mat
        self.load = mat.createVecRight()
        self.load.set(0.0)
        if self._body_force is not None:
            self._assemble_body_force(self._body_force)
        self._prescribed = prescribed.copy()
        self.timings["assemble_s"] = time.perf_counter() - t0
        self.timings["elements"] = self.nelements

    # extra unknowns (the nonlinear model's duplicated slit nodes, solvers/volume/hyperelastic.py): none here

    def _extra_nodes_own(self, prescribed):
        """How many extra nodes (3 unknowns each) this rank appends after its free nodes."""
        return 0

    def _has_extra_nodes(self):
        return False

    def _attach_extra_nodes(self, counts, first_extra, d_nnz, o_nnz):
        """Renumber the elements onto the extra nodes; block counts (diagonal, off-diagonal) of all local rows."""
        return d_nnz, o_nnz

    def _extra_points_own(self):
        """Coordinates (n, 3) of this rank's extra nodes (the rigid-body near null space)."""
        return np.zeros((0, 3))

    def _ghost_values(self, owned):
        """Integer per owned node (natural order in the box) -> per ghosted local node."""
        glob = self.da.createGlobalVec()
        glob.array.reshape(-1, 3)[:, 0] = owned
        local = self.da.createLocalVec()
        self.da.globalToLocal(glob, local)
        out = np.rint(local.array.reshape(-1, 3)[:, 0]).astype(np.int64)
        glob.destroy()
        local.destroy()
        return out

    def _stencil_counts(self, prescribed):
        """Exact block counts (diagonal part, off-diagonal part) of the owned free rows.

        Nodes n and n + o (o in {-1, 0, 1}^3) couple when an element holds both:
        along each axis its lower corner is n - 1 or n for o = 0, min(n, n + o) else."""
        solid = np.pad(self.young_mask, 1)
        free = np.pad(~prescribed, 1)
        lo = np.array([self.zs, self.ys, self.xs])
        hi = np.array([self.ze, self.ye, self.xe])
        d_cnt = np.zeros(tuple(hi - lo), dtype=np.int64)
        o_cnt = np.zeros_like(d_cnt)
        for o in np.ndindex(3, 3, 3):
            o = np.array(o) - 1
            coupled = np.zeros(d_cnt.shape, dtype=bool)
            shifts = [(-1, 0) if od == 0 else (min(0, od),) for od in o]
            for sz in shifts[0]:
                for sy in shifts[1]:
                    for sx in shifts[2]:
                        s = np.array([sz, sy, sx])
                        coupled |= solid[tuple(slice(a, b) for a, b in zip(lo + s + 1, hi + s + 1))]
            neighbour_free = free[tuple(slice(a, b) for a, b in zip(lo + o + 1, hi + o + 1))]
            inside = np.ones(d_cnt.shape, dtype=bool)
            for axis in range(3):
                idx = np.arange(lo[axis], hi[axis]) + o[axis]
                ok = (idx >= lo[axis]) & (idx < hi[axis])
                inside &= ok.reshape([-1 if a == axis else 1 for a in range(3)])
            link = coupled & neighbour_free
            d_cnt += link & inside
            o_cnt += link & ~inside
        rows = ~prescribed[self.owned_nodes()]
        return d_cnt[rows], o_cnt[rows]

    def _mean_diagonal(self, mat):
        diag = mat.getDiagonal()
        d = diag.array
        nz = d[d != 0]
        total = self.mpicomm.allreduce(np.array([nz.sum(), len(nz)], dtype=float))
        diag.destroy()
        return total[0] / max(total[1], 1.0)

    def _add_slip_penalty(self, mat, mu, kappa):
        """Penalty P n n^T on each owned free slip node's block; P = slip_penalty x a
        typical diagonal entry (8 mean elements around a node)."""
        diag = np.diag(self.k_dev).mean(), np.diag(self.k_vol).mean()
        sums = self.mpicomm.allreduce(np.array([(mu * diag[0] + kappa * diag[1]).sum(), len(mu)]))
        self.penalty = self.slip_penalty * 8.0 * sums[0] / max(sums[1], 1.0)
        own = self.slip_normals[self.owned_nodes()].reshape(-1, 3)
        at = np.flatnonzero((np.linalg.norm(own, axis=1) > 0) & self._free_own)
        n = own[at]
        rows = (self._owned_rows()[at]).astype(PETSc.IntType)[:, None]
        blocks = self.penalty * n[:, :, None] * n[:, None, :]
        if len(n):       # petsc4py divides by the count: a rank without slip nodes adds nothing
            mat.setValuesBlockedRCV(rows, rows, blocks.reshape(len(n), 9), addv=PETSc.InsertMode.ADD_VALUES)

    def _owned_rows(self):
        box = self.local_index(np.stack(np.meshgrid(np.arange(self.xs, self.xe), np.arange(self.ys, self.ye),
                                                    np.arange(self.zs, self.ze), indexing="ij"),
                                        axis=-1).transpose(2, 1, 0, 3).reshape(-1, 3))
        return self.row_index[box]

    def _add_element_vectors(self, vec, fe, elements):
        """vec[free rows] += element vectors fe (n, 24) of the given elements."""
        rows = self.elem_free[elements]
        vec.setValuesBlocked(rows.ravel(), fe.reshape(-1), addv=PETSc.InsertMode.ADD_VALUES)

    def _assemble_body_force(self, body_force):
        offsets, weights = hex8.load_rule(self.spacing)
        for start in range(0, self.nlocal_elements, CHUNK):
            part = np.arange(start, min(start + CHUNK, self.nlocal_elements))
            corner = self.origin + self.elem_ijk[part] * self.spacing
            points = (corner[:, None, :] + offsets[None]).reshape(-1, 3)
            forces = np.asarray(body_force(points), dtype=float).reshape(len(corner), len(offsets), 3)
            self._add_element_vectors(self.load, hex8.element_loads(weights, forces), part)
        self.load.assemble()

    # ------------------------------------------------------------ solve

    def _prescribed_nodes(self, prescribed):
        """(the prescribed nodes as a bool grid, whether they differ from the assembled system's: a new
        matrix is needed, said in the log); InputError for a grid of the wrong shape."""
        prescribed = np.asarray(prescribed, dtype=bool)
        if prescribed.shape != self.node_shape:
            raise InputError(f"prescribed nodes: shape {prescribed.shape}, expected {self.node_shape}")
        changed = self.mat is None or not np.array_equal(prescribed, self._prescribed)
        if changed:
            self._say(f"assembling {self.nelements} hexahedra, {self.mpicomm.size} rank(s)")
        return prescribed, changed

    def solve(self, prescribed, values, slip_values=None):
        """The displacement for these prescribed nodes (collective). Nodes touching no
        element must be prescribed (their rows are empty). Later solves with the same
        prescribed nodes reuse the matrix and the preconditioner.

        Args:
            prescribed: (nnz, nny, nnx) bool, the nodes whose displacement is given.
            values: (nnz, nny, nnx, 3) those displacements (others ignored).
            slip_values: (nnz, nny, nnx, 3) displacement whose normal component the
                slip nodes take (the slip normals of set_loads), or None.

        Returns:
            The displacement at all nodes (nnz, nny, nnx, 3), on every rank; reason,
            iterations, residual and timings describe the solve.
        """
        t0 = time.perf_counter()
        prescribed, changed = self._prescribed_nodes(prescribed)
        if changed:
            with log_stage("facepetsc: assembly"):
                self._build(prescribed)
        else:
            self.timings["assemble_s"] = 0.0      # the matrix kept: this solve assembled only its load
        with log_stage("facepetsc: assembly"):
            b, vals_own = self._right_hand_side(prescribed, values, slip_values)
        self.timings["bc_s"] = time.perf_counter() - t0
        x = b.duplicate()
        self._solve(self.mat, b, x)
        with log_stage("facepetsc: solve"):
            box = vals_own.copy()
            xarr = x.array.reshape(-1, 3)
            box[self._free_own] = xarr[self._free_own] if self.layout == "grid" else xarr
            b.destroy()
            self._forget_answer()
            self._last_answer = x           # the next solve's guess (_guess)
            out = self.gather_boxes(box)
        self.timings["solve_total_s"] = time.perf_counter() - t0
        return out

    def _right_hand_side(self, prescribed, values, slip_values):
        """The load with the prescribed values lifted and the slip penalty's force: (Vec, owned values)."""
        own = self.owned_nodes()
        values = np.where(prescribed[..., None], np.asarray(values, dtype=float), 0.0)
        b = self.load.copy()
        self._add_lifting(values, b)
        barr = b.array.reshape(-1, 3)
        vals_own = values[own].reshape(-1, 3)
        if slip_values is not None and self.slip_normals is not None:
            n_own = self.slip_normals[own].reshape(-1, 3)
            normal_part = np.sum(n_own * np.asarray(slip_values, dtype=float)[own].reshape(-1, 3), axis=1)
            force = self.penalty * normal_part[:, None] * n_own
            barr += force[self._free_own] if self.layout == "compact" else np.where(self._free_own[:, None], force, 0)
        if self.layout == "grid":
            barr[~self._free_own] = self.scale * vals_own[~self._free_own]
        return b, vals_own

    def _add_lifting(self, values, b):
        """b -= K_fp g for the prescribed values g, element by element (K keeps no
        columns of prescribed nodes)."""
        ghost = values[self.gzs:self.gzs + self.gzm, self.gys:self.gys + self.gym,
                       self.gxs:self.gxs + self.gxm].reshape(-1, 3)
        ge = ghost[self.elem_nodes]                                     # (ne, 8, 3)
        active = np.flatnonzero(np.any(ge != 0.0, axis=(1, 2)) & np.any(self.elem_free >= 0, axis=1))
        mu, kappa = hex8.shear_bulk(self.elem_young[active], self.poisson)
        for start in range(0, len(active), CHUNK):
            part = slice(start, start + CHUNK)
            ke = hex8.element_matrices(self.k_dev, self.k_vol, mu[part], kappa[part])
            fe = -np.matmul(ke, ge[active[part]].reshape(-1, 24, 1))
            self._add_element_vectors(b, fe, active[part])
        b.assemble()

    def gather_boxes(self, box):
        """Every rank's owned box (natural order, (n, 3)) -> (nnz, nny, nnx, 3) on every rank."""
        parts = self.mpicomm.allgather(((self.zs, self.ze, self.ys, self.ye, self.xs, self.xe), box))
        out = np.empty(self.node_shape + (3,))
        for (zs, ze, ys, ye, xs, xe), data in parts:
            out[zs:ze, ys:ye, xs:xe] = data.reshape(ze - zs, ye - ys, xe - xs, 3)
        return out

    def destroy_system(self):
        for obj in (self.mat, getattr(self, "load", None)):
            if obj is not None:
                obj.destroy()
        if self.ksp is not None:
            self.ksp.destroy()
        self.mat = self.load = self.ksp = None
        self._forget_answer()

    def _forget_answer(self):
        if self._last_answer is not None:
            self._last_answer.destroy()
        self._last_answer = None

    def _check_empty_rows(self, pres_own):
        touched = np.zeros(self.gxm * self.gym * self.gzm, dtype=bool)
        touched[self.elem_nodes.ravel()] = True
        local = self.da.createLocalVec()
        local.array[:] = np.repeat(touched.astype(float), 3)
        glob = self.da.createGlobalVec()
        glob.set(0.0)
        self.da.localToGlobal(local, glob, addv=PETSc.InsertMode.ADD_VALUES)
        has_element = glob.array.reshape(-1, 3)[:, 0].reshape(pres_own.shape) > 0
        local.destroy()
        glob.destroy()
        loose = int(self.mpicomm.allreduce(int((~has_element & ~pres_own).sum())))
        if loose:
            raise InputError(f"{loose} free node(s) touch no tissue element: prescribe them")

    def _solve(self, a, b, x):
        t0 = time.perf_counter()
        fresh = self.ksp is None  # a new matrix (the KSP goes with it): the preconditioner is set up again
        with log_stage("facepetsc: PC set-up"):
            if fresh:
                self.ksp = self._create_ksp()
                self._say(f"preconditioner set-up (-pc_type {self.ksp.getPC().getType()}), {self.nfree} DOFs")
            ksp = self.ksp
            ksp.setOperators(a)
            ksp.setInitialGuessNonzero(ksp.getType() != "preonly" and self._guess(a, b, x))
            try:
                ksp.setUp()
            except PETSc.Error as exc:
                raise NumericalError(f"solver set-up failed: PETSc error {exc.ierr}") from None
        self.timings["pc_setup_s"] = time.perf_counter() - t0
        if fresh:
            self._say(f"preconditioner set up in {self.timings['pc_setup_s']:.1f} s; "
                      f"solving (-ksp_type {ksp.getType()})")
        with log_stage("facepetsc: solve"):
            self._ksp_solve(ksp, b, x)

    def _guess(self, a, b, x):
        """A later solve on the same matrix starts from the last answer scaled to the least energy,
        x = (b.x0 / x0.A x0) x0: exact when only the load's size changed (a linear model's next
        load step), never farther from the answer in the energy norm than 0. Returns whether x holds it."""
        last = self._last_answer
        if last is None:            # none yet, or forgotten with the system it solved (destroy_system)
            return False
        product = last.duplicate()
        a.mult(last, product)
        curvature = last.dot(product)
        product.destroy()
        if not curvature > 0.0:
            return False
        last.copy(x)
        x.scale(b.dot(last) / curvature)
        return True

    def _create_ksp(self):
        """CG + GAMG on the true residual, then the options database (un-prefixed: this solve gives the answer).
        GAMG's aggregates are not smoothed (-pc_gamg_agg_nsmooths 0): on the shipped CT at 2 mm
        its set-up is 3x cheaper and 0.3 GB smaller, for more iterations (32 at LINEAR_RTOL
        against smoothed aggregation's 17 at 1e-4, the same error; docs/benchmarks.md)."""
        ksp = PETSc.KSP().create(self.comm)
        ksp.setType("cg")
        ksp.getPC().setType("gamg")
        ksp.getPC().setGAMGSmooths(0)
        ksp.setNormType(PETSc.KSP.NormType.UNPRECONDITIONED)
        ksp.setTolerances(rtol=LINEAR_RTOL, max_it=5000)
        if self.layout == "grid":
            ksp.setDM(self.da)
            ksp.setDMActive(False)  # the DM gives -pc_type mg its hierarchy, not the operators
        ksp.setFromOptions()
        return ksp

    def _ksp_solve(self, ksp, b, x):
        """KSPSolve, then the converged reason and the true residual (solvers/checks.py:
        an iterative KSP held to its rtol, a direct one refined to its backward error)."""
        t1 = time.perf_counter()
        ksp.solve(b, x)
        self.timings["ksp_solve_s"] = time.perf_counter() - t1
        self.iterations = ksp.getIterationNumber()
        self.reason = ksp_reason_name(ksp.getConvergedReason())
        check_converged(ksp)
        x_local = np.array(x.array, copy=True).reshape(-1, 1)
        check = SolveCheck(ksp, self.mpicomm, what="the voxel elasticity")
        self.residual = check.verify(np.array(b.array).reshape(-1, 1), x_local, [self.reason])["relative_residual"][0]
        x.array[:] = x_local[:, 0]

    def destroy(self):
        for obj in (self.ksp, self.mat, getattr(self, "load", None), self.da):
            if obj is not None:
                obj.destroy()
        self.ksp = self.mat = self.load = self.da = None
        self._forget_answer()

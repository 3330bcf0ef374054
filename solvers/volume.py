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
"""
import time

import numpy as np
from petsc4py import PETSc

from facepetsc import hex8
from facepetsc.errors import InputError, NumericalError

from .assembly import KSP_REASONS, mpi_comm

DEFAULT_RTOL = 1e-6
SLIP_PENALTY = 1e4      # times the mean diagonal: normal constraint met to ~1e-4 relative
CHUNK = 8192            # elements per insertion call (bounds the memory of element matrices)


class VoxelElasticity:
    """K u = f on a voxel grid; one instance per grid and material.

    young: (nez, ney, nex) Young's modulus per voxel, 0 = no element;
    spacing: (hx, hy, hz) mm; origin: coordinates of node (0, 0, 0), (x, y, z).
    Arrays are global (every rank passes the same); each rank reads only its part.
    """

    def __init__(self, young, spacing, origin=(0.0, 0.0, 0.0), poisson=0.45, full_integration=False, comm=None):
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
        self._local_elements(young)
        self.mat = None
        self.ksp = None
        self.timings = {"setup_s": time.perf_counter() - t0}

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

    def assemble(self, body_force=None, slip_normals=None):
        """The stiffness matrix and the load vector of a body force.

        body_force: callable (n, 3) points -> (n, 3) force per volume, or None.
        slip_normals: (nnz, nny, nnx, 3) unit normals at slip nodes, 0 elsewhere."""
        t0 = time.perf_counter()
        mu, kappa = hex8.shear_bulk(self.elem_young, self.poisson)
        if self.mat is not None:
            self.mat.destroy()
        self.mat = mat = self.da.createMatrix()
        mat.setOption(PETSc.Mat.Option.SYMMETRIC, True)
        mat.setOption(PETSc.Mat.Option.NEW_NONZERO_ALLOCATION_ERR, True)
        for start in range(0, self.nlocal_elements, CHUNK):
            part = slice(start, start + CHUNK)
            ke = hex8.element_matrices(self.k_dev, self.k_vol, mu[part], kappa[part])
            nodes = self.elem_nodes[part]
            mat.setValuesBlockedLocalRCV(nodes, nodes, ke.reshape(len(nodes), -1), addv=PETSc.InsertMode.ADD_VALUES)
        self.slip_normals = slip_normals
        if slip_normals is not None:
            self._add_slip_penalty(slip_normals)
        mat.assemble()
        self.load = self.da.createGlobalVec()
        self.load.set(0.0)
        if body_force is not None:
            self._assemble_body_force(body_force)
        self.timings["assemble_s"] = time.perf_counter() - t0
        self.timings["elements"] = self.nelements

    def _mean_diagonal(self):
        diag = self.mat.getDiagonal()
        d = diag.array
        nz = d[d != 0]
        total = self.mpicomm.allreduce(np.array([nz.sum(), len(nz)], dtype=float))
        diag.destroy()
        return total[0] / max(total[1], 1.0)

    def _add_slip_penalty(self, normals):
        """Penalty P n n^T on each slip node's own block (rows it owns)."""
        self.mat.assemble()  # flush the element additions: the diagonal is needed for the scale
        self.penalty = SLIP_PENALTY * self._mean_diagonal()
        own = normals[self.owned_nodes()]
        kz, ky, kx = np.nonzero(np.linalg.norm(own, axis=-1) > 0)
        n = own[kz, ky, kx]
        ijk = np.stack([kx + self.xs, ky + self.ys, kz + self.zs], axis=1)
        rows = self.local_index(ijk).astype(PETSc.IntType)[:, None]
        blocks = self.penalty * n[:, :, None] * n[:, None, :]
        self.mat.setValuesBlockedLocalRCV(rows, rows, blocks.reshape(len(n), 9), addv=PETSc.InsertMode.ADD_VALUES)

    def _assemble_body_force(self, body_force):
        offsets, weights = hex8.load_rule(self.spacing)
        local = self.da.createLocalVec()
        local.set(0.0)
        arr = local.array.reshape(-1, 3)
        for start in range(0, self.nlocal_elements, CHUNK):
            part = slice(start, start + CHUNK)
            corner = self.origin + self.elem_ijk[part] * self.spacing
            points = (corner[:, None, :] + offsets[None]).reshape(-1, 3)
            forces = np.asarray(body_force(points), dtype=float).reshape(len(corner), len(offsets), 3)
            fe = hex8.element_loads(weights, forces).reshape(-1, 3)
            nodes = self.elem_nodes[part].ravel()
            for c in range(3):
                arr[:, c] += np.bincount(nodes, weights=fe[:, c], minlength=len(arr))
        self.da.localToGlobal(local, self.load, addv=PETSc.InsertMode.ADD_VALUES)
        local.destroy()

    # ------------------------------------------------------------ solve

    def solve(self, prescribed, values, slip_values=None):
        """Displacement at all nodes (nnz, nny, nnx, 3) on every rank.

        prescribed: (nnz, nny, nnx) bool, nodes whose displacement is given;
        values: (nnz, nny, nnx, 3) those displacements (others ignored);
        slip_values: (nnz, nny, nnx, 3) displacement whose normal component the
        slip nodes take (the assembled slip normals). Nodes touching no element
        must be prescribed (their rows are empty)."""
        t0 = time.perf_counter()
        if self.mat is None:
            self.assemble()
        own = self.owned_nodes()
        pres_own = np.asarray(prescribed, dtype=bool)[own]
        vals_own = np.asarray(values, dtype=float)[own]
        rstart = self.mat.getOwnershipRange()[0]
        rows = (rstart + 3 * np.flatnonzero(pres_own.ravel())[:, None] + np.arange(3)).ravel()
        self._check_empty_rows(pres_own)
        x = self.da.createGlobalVec()
        b = self.load.copy()
        x.array[:] = np.where(pres_own[..., None], vals_own, 0.0).ravel()
        if slip_values is not None and self.slip_normals is not None:
            n_own = self.slip_normals[own]
            normal_part = np.sum(n_own * np.asarray(slip_values, dtype=float)[own], axis=-1, keepdims=True)
            b.array[:] += (self.penalty * normal_part * n_own).ravel()
        a = self.mat.copy()
        scale = self._mean_diagonal()
        a.zeroRowsColumns(rows.astype(PETSc.IntType), diag=scale, x=x, b=b)
        self.timings["bc_s"] = time.perf_counter() - t0
        self.nfree = 3 * int(self.mpicomm.allreduce(int((~pres_own).sum())))
        self._solve(a, b, x)
        a.destroy()
        b.destroy()
        out = self.gather(x)
        x.destroy()
        self.timings["solve_total_s"] = time.perf_counter() - t0
        return out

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
        if self.ksp is None:
            ksp = PETSc.KSP().create(self.comm)
            ksp.setType("cg")
            ksp.getPC().setType("gamg")
            ksp.setNormType(PETSc.KSP.NormType.UNPRECONDITIONED)
            ksp.setTolerances(rtol=DEFAULT_RTOL, max_it=5000)
            ksp.setDM(self.da)
            ksp.setDMActive(False)  # the DM gives -pc_type mg its hierarchy, not the operators
            ksp.setFromOptions()
            self.ksp = ksp
        ksp = self.ksp
        coords = self.da.getCoordinates()
        nullspace = PETSc.NullSpace().createRigidBody(coords)
        a.setNearNullSpace(nullspace)
        ksp.setOperators(a)
        ksp.setInitialGuessNonzero(False)
        try:
            ksp.setUp()
        except PETSc.Error as exc:
            raise NumericalError(f"solver set-up failed: PETSc error {exc.ierr}") from None
        self.timings["pc_setup_s"] = time.perf_counter() - t0
        t1 = time.perf_counter()
        ksp.solve(b, x)
        self.timings["ksp_solve_s"] = time.perf_counter() - t1
        reason = ksp.getConvergedReason()
        self.reason = KSP_REASONS.get(reason, str(reason))
        self.iterations = ksp.getIterationNumber()
        nullspace.destroy()
        if reason < 0:
            raise NumericalError(f"KSP did not converge: {self.reason} after {self.iterations} iterations "
                                 f"(-ksp_type {ksp.getType()} -pc_type {ksp.getPC().getType()})")
        r = b.duplicate()
        a.mult(x, r)
        r.aypx(-1.0, b)
        bnorm = b.norm()
        self.residual = r.norm() / bnorm if bnorm > 0 else r.norm()
        r.destroy()
        rtol = ksp.getTolerances()[0]
        if not np.isfinite(self.residual) or (bnorm > 0 and self.residual > max(10.0 * rtol, 1e-12)):
            raise NumericalError(f"the solve left a true relative residual of {self.residual:.2e} "
                                 f"(-ksp_rtol {rtol:g}): the preconditioner or the system is broken")

    def gather(self, vec):
        """A global DMDA vector as (nnz, nny, nnx, 3) on every rank (natural order)."""
        natural = self.da.createNaturalVec()
        self.da.globalToNatural(vec, natural)
        parts = self.mpicomm.allgather(natural.array.copy())
        natural.destroy()
        return np.concatenate(parts).reshape(*self.node_shape, 3)

    def destroy(self):
        for obj in (self.ksp, self.mat, getattr(self, "load", None), self.da):
            if obj is not None:
                obj.destroy()
        self.ksp = self.mat = self.load = self.da = None

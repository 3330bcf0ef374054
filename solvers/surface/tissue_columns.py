"""The tissue under the skin keeps its volume: a column that is stretched sideways gets shorter.

Soft tissue is nearly incompressible (the volumetric reference takes nu = 0.45).
A layer of depth h under a free skin, stretched along the skin by the areal
strain eps (the relative change of its cross-section), thins by
p h eps, p = nu / (1 - nu): the normal strain of a layer whose free surface
carries no normal stress, -lambda / (lambda + 2 mu) times the areal strain.
Springs, each along its own line, have no such coupling, so without it the
surface model misses the skin drawn inwards where the jaw stretches the tissue
(under the chin after a lower-jaw advance the volumetric model lifts the
cervical point by 1.8 mm, the springs alone by 0.0 mm; docs/surgery.md).

Here each free skin vertex's springs pull the skin towards their bone ends
moved by the column's shortening, delta_i = -p h_i eps_i n_i (n_i the outward
skin normal, h_i the soft length of its main spring, skin to bone):
the load S_i delta_i, S_i the vertex's summed spring tangent. eps_i is the
skin's linearised areal strain (zero for a rigid move: translations exactly,
rotations to first order), averaged over the column's footprint, the
area-weighted mean over the skin within h_i of the vertex: the column
integrates the strain over its depth, and a strain pattern shorter than the
depth reaches only part of it (without the mean the fixed point is unstable
at the mesh's own scale, measured). The load is linear in the answer: the
tissue model solves the coupled system (K (x) I_3 + S - L) d = f in one Krylov
solve, L d = S delta(d) applied as part of the operator (ColumnLoad;
solvers/surface/spring_system.py).
"""
import numpy as np
import scipy.sparse as sp
from mpi4py import MPI
from scipy.spatial import cKDTree

from facepetsc import mesh as meshlib

__all__ = ["areal_strain_operator", "footprint_mean_operator", "TissueColumns", "ColumnLoad"]


def areal_strain_operator(points, triangles):
    """Sparse (nv, 3 nv): d (nv, 3) flattened -> the linearised relative change of the area of
    the triangles around each vertex, sum_t dA_t / sum_t A_t, dA_t/dx_a = (x_b - x_c) x n_t / 2."""
    points = np.asarray(points, float)
    triangles = np.asarray(triangles, np.int64)
    nv = len(points)
    p = points[triangles]
    fn = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    twice = np.linalg.norm(fn, axis=1)
    unit = fn / np.maximum(twice, 1e-300)[:, None]
    area = np.bincount(triangles.ravel(), weights=np.repeat(0.5 * twice, 3), minlength=nv)
    rows, cols, vals = [], [], []
    for m in range(3):
        a, b, c = triangles[:, m], triangles[:, (m + 1) % 3], triangles[:, (m + 2) % 3]
        grad = 0.5 * np.cross(points[b] - points[c], unit)            # dA_t / dx_a, (nt, 3)
        for owner in range(3):                                        # each of the triangle's vertices sums it
            for comp in range(3):
                rows.append(triangles[:, owner])
                cols.append(3 * a + comp)
                vals.append(grad[:, comp])
    G = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(nv, 3 * nv))
    return (sp.diags(1.0 / np.maximum(area, 1e-300)) @ G).tocsr()


def footprint_mean_operator(points, weights, radius, rows):
    """Sparse (len(rows), nv): at each vertex of `rows` the `weights`-weighted mean over the
    vertices within radius[row] of it (itself always included)."""
    points = np.asarray(points, float)
    rows = np.asarray(rows, np.int64)
    radius = np.asarray(radius, float)[rows]
    nv = len(points)
    if len(rows) == 0:
        return sp.csr_matrix((0, nv))
    near = cKDTree(points[rows]).sparse_distance_matrix(cKDTree(points), max(float(radius.max()), 1e-9),
                                                        output_type="coo_matrix")
    keep = near.data <= radius[near.row]
    # zero distances are not stored: each row's own vertex added (presence only, then weighted)
    r = np.concatenate([near.row[keep], np.arange(len(rows))])
    c = np.concatenate([near.col[keep], rows])
    M = sp.csr_matrix((np.ones(len(r)), (r, c)), shape=(len(rows), nv))
    M.sum_duplicates()
    M.data = np.asarray(weights, float)[M.indices]
    return (sp.diags(1.0 / np.maximum(np.asarray(M.sum(axis=1)).ravel(), 1e-300)) @ M).tocsr()


class TissueColumns:
    """The columns of the free skin vertices, built once: at each of `rows` the factor p h_i,
    the outward normal n_i, and the operators of delta_i = -p h_i <eps>_i n_i (the areal strain
    `strain`, its footprint mean `mean`), which ColumnLoad applies in the block operator.

    Args:
        points: (nv, 3) the skin; triangles: (nt, 3); normals: (nv, 3) outward, unit.
        depth: (nv,) h_i, the column's depth (mm; 0: no column); free: (nv,) bool.
        poisson: nu of the soft tissue (p = nu / (1 - nu)).
    """

    def __init__(self, points, triangles, normals, depth, free, poisson):
        self.nv = len(points)
        self.rows = np.flatnonzero(np.asarray(free, bool) & (np.asarray(depth, float) > 0))
        self.factor = poisson / (1.0 - poisson) * np.asarray(depth, float)[self.rows]
        self.normals = np.asarray(normals, float)[self.rows]
        self.strain = areal_strain_operator(points, triangles)
        area = meshlib.vertex_area_weights(points, triangles)
        self.mean = footprint_mean_operator(points, area, depth, self.rows)


class ColumnLoad:
    """The columns' load L d = S_i delta_i(d) on a FEMSystem's owned free rows, for the block
    solver's operator (collective: every apply gathers the skin's value DOFs from every rank).

    Each rank keeps the columns whose vertex's value DOF it owns, and the part of the strain
    operator their footprints read: an apply is one Allgatherv of the owned value rows (3
    columns), two sparse products over this rank's share and a 3x3 block per column. The
    fixed skin's DOFs are zero (the surface model's skin does not move where it is fixed).

    Args:
        columns: the TissueColumns.
        system: the FEMSystem (its free DOF numbering and this rank's owned rows).
    """

    def __init__(self, columns, system):
        self.mpicomm = system.mpicomm
        nv = system.dofmap.nv
        owned = system.free_dofs[system.rstart:system.rend]
        value = np.flatnonzero((owned < 3 * nv) & (owned % 3 == 0))   # owned rows of value DOFs
        self.value_rows = value
        self.value_vertex = owned[value] // 3
        counts = np.array(self.mpicomm.allgather(len(value)), np.int64)
        self.counts3, self.offsets3 = 3 * counts, 3 * np.concatenate([[0], np.cumsum(counts)[:-1]])
        self.all_vertex = np.concatenate(self.mpicomm.allgather(self.value_vertex))
        self.nv = nv
        # this rank's columns: those whose vertex's value DOF it owns (others are fixed or elsewhere)
        row_of_vertex = np.full(nv, -1, np.int64)
        row_of_vertex[self.value_vertex] = value
        at = row_of_vertex[columns.rows]
        mine = np.flatnonzero(at >= 0)
        self.rows = at[mine]                           # owned rows the load goes to
        self.vertex = columns.rows[mine]
        self.factor = columns.factor[mine]
        self.normals = columns.normals[mine]
        mean = columns.mean[mine].tocsc()
        support = np.flatnonzero(np.diff(mean.indptr) > 0)   # the vertices their footprints read
        self.mean = mean[:, support].tocsr()
        self.strain = columns.strain[support].tocsr()
        self.blocks = np.zeros((len(mine), 3, 3))
        self.skin = np.zeros((nv, 3))
        self.sendbuf = np.zeros((len(value), 3))
        self.recvbuf = np.zeros((len(self.all_vertex), 3))

    def set_blocks(self, vertex_blocks):
        """vertex_blocks (nv, 3, 3): this step's summed spring tangents S_i."""
        self.blocks = np.ascontiguousarray(vertex_blocks[self.vertex])

    def skin_displacement(self, x_columns):
        """(nv, 3) the skin's displacement from the owned rows (nlocal, 3), on every rank."""
        self.sendbuf[...] = x_columns[self.value_rows]
        if self.mpicomm.size > 1:
            self.mpicomm.Allgatherv(self.sendbuf, [self.recvbuf, self.counts3, self.offsets3, MPI.DOUBLE])
        else:
            self.recvbuf[...] = self.sendbuf
        self.skin[self.all_vertex] = self.recvbuf
        return self.skin

    def subtract(self, x_columns, y_columns):
        """y -= L x on the owned rows, x and y (nlocal, 3)."""
        d = self.skin_displacement(x_columns)
        if not len(self.rows):
            return
        mean_strain = self.mean @ (self.strain @ d.ravel())
        delta = -(self.factor * mean_strain)[:, None] * self.normals
        y_columns[self.rows] -= np.einsum("nij,nj->ni", self.blocks, delta)

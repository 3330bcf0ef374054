"""Python API: drive the distributed solver without files.

Example (a simply supported unit square plate under uniform load)::

    from facepetsc import mesh
    from solvers.api import solve
    points, tris = mesh.refine_red(*mesh.unit_square_symmetric(), 3)
    dm = fem.DofMap(points, tris)
    bv, _ = dm.boundary()
    a = solve(points, tris, alpha=(0, 0, 0), beta=(1, 2, 1), f_const=1.0,
              prescribed=(dm.vertex_dofs(bv, [0]), 0.0))

Call it on every rank of the communicator (it is collective); every rank
gets the whole DOF vector back.
"""
import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from facepetsc.errors import InputError, NumericalError

from .assembly import FEMSystem, collective
from .partition import dual_graph


def normalise_prescribed(prescribed, ndof, ncomp):
    """(dofs, values) -> (dof index array, full (ndof, ncomp) value array)."""
    values = np.zeros((ndof, ncomp))
    if prescribed is None:
        return np.zeros(0, dtype=np.int64), values
    dofs, vals = prescribed
    dofs = np.asarray(dofs, dtype=np.int64).ravel()
    if dofs.size and (dofs.min() < 0 or dofs.max() >= ndof):
        raise InputError(f"prescribed DOF index outside 0..{ndof - 1}")
    vals = np.asarray(vals, dtype=float)
    if vals.ndim == 0:
        vals = np.full((len(dofs), ncomp), float(vals))
    vals = vals.reshape(len(dofs), -1)
    if vals.shape[1] == 1 and ncomp > 1:
        vals = np.repeat(vals, ncomp, axis=1)
    if vals.shape[1] != ncomp:
        raise InputError(f"prescribed values have {vals.shape[1]} components, the load has {ncomp}")
    if not np.all(np.isfinite(vals)):
        raise InputError("prescribed values contain NaN/Inf")
    values[dofs] = vals
    return dofs, values


def check_anchored(system, nodal_stiffness=None):
    """Raise NumericalError if some connected free region has no rigid value DOF
    and no spring: its energy is translation invariant, K is singular."""
    dm = system.dofmap
    tris = dm.triangles[system.active]
    xadj, adjncy = dual_graph(tris)
    graph = sp.csr_matrix((np.ones(len(adjncy)), adjncy, xadj), shape=(len(tris),) * 2)
    ncomp, labels = connected_components(graph, directed=False)
    anchored_vertex = system.fixed[0:3 * dm.nv:3].copy()
    if nodal_stiffness is not None:
        anchored_vertex |= np.asarray(nodal_stiffness)[0:3 * dm.nv:3] > 0
    anchored = np.zeros(ncomp, dtype=bool)
    np.logical_or.at(anchored, np.repeat(labels, 3), anchored_vertex[tris.ravel()])
    if not anchored.all():
        sizes = np.bincount(labels, minlength=ncomp)[~anchored]
        raise NumericalError(
            f"singular system: {int((~anchored).sum())} free region(s) ({sizes.tolist()} triangles) "
            "have no rigid vertex value (w) and no spring: a translation costs no energy. "
            "Make part of the boundary rigid.")


def solve(points, triangles, alpha, beta, f_const=None, f_vertex=None, prescribed=None,
          element="paper", order=None, nodal_load=None, nodal_stiffness=None, comm=None,
          return_system=False):
    """Minimise the energy of DESIGN.md 2.4 and return the DOF vector.

    points (nv, 2), triangles (nt, 3); alpha, beta (nt, 3) or (3,);
    f_const (nt[, ncomp]) or scalar; f_vertex (nv[, ncomp]); prescribed =
    (dof indices, values) with values scalar, (n,) or (n, ncomp); nodal_load
    and nodal_stiffness (ndof[, ncomp]) / (ndof,). Returns (ndof,) for one
    component, (ndof, ncomp) otherwise, with the prescribed values in place."""
    ncomp = 1
    for arr in (f_const, f_vertex, nodal_load):
        if arr is not None and np.ndim(arr) == 2:
            ncomp = max(ncomp, np.shape(arr)[1])
    nt = len(triangles)
    if f_const is not None and np.ndim(f_const) == 0:
        f_const = np.full((nt, ncomp), float(f_const))
    for name, arr in (("alpha", alpha), ("beta", beta), ("f_const", f_const), ("f_vertex", f_vertex)):
        if arr is not None and not np.all(np.isfinite(np.asarray(arr, dtype=float))):
            raise InputError(f"{name} contains NaN/Inf")
    from facepetsc import mesh as meshlib
    from facepetsc.fem import DofMap
    meshlib.check_planar_mesh(points, triangles)
    dofmap = DofMap(points, triangles)
    dofs, values = normalise_prescribed(prescribed, dofmap.ndof, ncomp)
    system = FEMSystem(points, triangles, dofs, element=element, order=order, comm=comm, dofmap=dofmap)
    check_anchored(system, nodal_stiffness)
    system.assemble(alpha, beta, nodal_stiffness=nodal_stiffness)
    rhs = collective(system.mpicomm, system.rhs, values, f_const, f_vertex, nodal_load, ncomp)
    x = system.solve(rhs)
    full = system.full_vector(x, values)
    if return_system:
        return (full[:, 0] if ncomp == 1 else full), system
    system.destroy()
    return full[:, 0] if ncomp == 1 else full


__all__ = ["solve", "FEMSystem", "NumericalError", "InputError"]

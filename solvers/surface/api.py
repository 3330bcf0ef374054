"""Python API: drive the distributed solver without files.

Example (a simply supported unit square plate under uniform load)::

    from facepetsc import fem, mesh
    from facepetsc.solvers.surface.api import solve
    points, tris = mesh.refine_red(*mesh.unit_square_symmetric(), 3)
    dm = fem.DofMap(points, tris)
    bv, _ = dm.boundary()
    a = solve(points, tris, alpha=(0, 0, 0), beta=(1, 2, 1), f_const=1.0,
              prescribed=(dm.vertex_dofs(bv, [0]), 0.0))

Call it on every rank of the communicator (it is collective); every rank
gets the whole DOF vector back.
"""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from facepetsc import mesh as meshlib
from facepetsc.errors import InputError, NumericalError
from facepetsc.fem import DofMap

from ..mpi import collective
from .assembly import FEMSystem
from .structure import check_anchored, check_structure


def normalise_prescribed(prescribed: tuple | None, ndof: int, ncomp: int) -> tuple[np.ndarray, np.ndarray]:
    """(dofs, values) -> (dof index array, full (ndof, ncomp) value array)."""
    values = np.zeros((ndof, ncomp))
    if prescribed is None:
        return np.zeros(0, dtype=np.int64), values
    dofs, vals = prescribed
    dofs = np.asarray(dofs, dtype=np.int64).ravel()
    if dofs.size and (dofs.min() < 0 or dofs.max() >= ndof):
        raise InputError(f"prescribed DOF index outside 0..{ndof - 1}")
    vals = np.asarray(vals, dtype=float)
    if len(dofs) == 0:
        return dofs, values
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


ArrayLike = Any  # anything np.asarray takes


def solve(points: ArrayLike, triangles: ArrayLike, alpha: ArrayLike, beta: ArrayLike,
          f_const: ArrayLike | float | None = None, f_vertex: ArrayLike | None = None,
          prescribed: tuple[Sequence[int], ArrayLike] | None = None, element: str = "paper",
          order: int | None = None, nodal_load: ArrayLike | None = None,
          nodal_stiffness: ArrayLike | None = None, comm: Any = None,
          return_system: bool = False) -> np.ndarray | tuple[np.ndarray, FEMSystem]:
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
    meshlib.check_planar_mesh(points, triangles)
    dofmap = DofMap(points, triangles)
    dofs, values = normalise_prescribed(prescribed, dofmap.ndof, ncomp)
    system = FEMSystem(points, triangles, dofs, element=element, order=order, comm=comm, dofmap=dofmap)
    check_structure(system, alpha, beta, nodal_stiffness)
    system.assemble(alpha, beta, nodal_stiffness=nodal_stiffness)
    rhs = collective(system.mpicomm, system.rhs, values, f_const, f_vertex, nodal_load, ncomp)
    x = system.solve(rhs)
    full = system.full_vector(x, values)
    if return_system:
        return (full[:, 0] if ncomp == 1 else full), system
    system.destroy()
    return full[:, 0] if ncomp == 1 else full


__all__ = ["solve", "check_anchored", "check_structure", "FEMSystem", "NumericalError", "InputError"]

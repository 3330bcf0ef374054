"""Is the C1 system singular? The motions the surface energy leaves free, before the solve.

Per connected free region the zero-energy motions of the energy (DESIGN.md
2.4) are the affine ones, w = c0 + c1 u + c2 v (bending alone; stretching
removes the tilts, only where alpha > 0); a region is singular when one of
them vanishes on every prescribed DOF and every spring of the region, and
ill-conditioned when one does nearly (the prescribed points almost on a line).
DOFs that only triangles with alpha = beta = 0 touch are free outright. The
message names the motion ("a tilt in any direction about (u, v) = ...").

check_anchored is the quick form of it: a free region with no rigid value
DOF and no spring (a translation costs no energy). After the solve, the
generic check of every solver path (solvers/checks.py, SolveCheck) judges
the residual.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from facepetsc.errors import NumericalError

from .partition import dual_graph

__all__ = ["check_anchored", "check_structure", "unconstrained_motions", "SINGULAR_RATIO", "WEAK_RATIO"]

# a motion the constraints hold only at this relative level counts as free (rounding) ...
SINGULAR_RATIO = 1e-10
# ... and below this one as held too weakly for double precision
WEAK_RATIO = 1e-6


def check_anchored(system, nodal_stiffness=None):
    """Raise NumericalError if some connected free region has no rigid value DOF
    and no spring: its energy is translation invariant, K is singular.

    Args:
        system: the FEMSystem (its DOF map, active triangles and prescribed DOFs).
        nodal_stiffness: (ndof,) springs on the DOFs, or None.
    """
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


def check_structure(system, alpha, beta, nodal_stiffness=None) -> None:
    """NumericalError naming the first motion the energy leaves free or holds too
    weakly, if any: the singular systems a factorisation would still 'solve'.

    Args:
        system: the FEMSystem (its DOF map, active triangles and prescribed DOFs).
        alpha, beta: (nt, 3) per triangle, or (3,) for all.
        nodal_stiffness: (ndof,) springs on the DOFs, or None.
    """
    motions = unconstrained_motions(system.dofmap, system.active, system.fixed, alpha, beta, nodal_stiffness)
    if not motions:
        return
    singular = [text for kind, text in motions if kind == "singular"]
    more = f" ({len(motions) - 1} more)" if len(motions) > 1 else ""
    if singular:
        raise NumericalError(f"singular system: {singular[0]}{more}. Prescribe w at three vertices not on a "
                             "line, clamp part of the boundary, or add stretching (alpha > 0)")
    raise NumericalError(f"ill-conditioned system (not singular): {motions[0][1]}{more}; double precision "
                         "cannot resolve it. Prescribe DOFs that are farther apart")


def unconstrained_motions(dofmap, active, fixed, alpha, beta, nodal_stiffness=None) -> list[tuple[str, str]]:
    """The zero-energy motions of the free DOFs the constraints do not stop.

    Args:
        dofmap: the mesh's fem.DofMap.
        active: the triangles with a free DOF.
        fixed: (ndof,) bool, the prescribed DOFs.
        alpha, beta: (nt, 3) per triangle, or (3,) for all.
        nodal_stiffness: (ndof,) springs on the DOFs, or None.

    Returns:
        A list of (kind, sentence), kind "singular" (free to rounding) or "weak"
        (held at a relative level below WEAK_RATIO); empty when every motion is held.
    """
    nt = len(dofmap.triangles)
    a = np.broadcast_to(np.asarray(alpha, dtype=float), (nt, 3))[active]
    b = np.broadcast_to(np.asarray(beta, dtype=float), (nt, 3))[active]
    held = fixed.copy()
    if nodal_stiffness is not None:
        held |= np.asarray(nodal_stiffness, dtype=float).reshape(dofmap.ndof, -1)[:, 0] > 0
    cell_dofs = dofmap.cell_dofs[active]
    zero = ~(a.any(axis=1) | b.any(axis=1))
    if zero.all():
        return [("singular", "alpha = beta = 0 on every free triangle: the surface has no stiffness "
                             "(set alpha or beta > 0 in the plan's [material])")]
    found = _loose_dofs(dofmap, cell_dofs, zero, held)
    cells = np.flatnonzero(~zero)
    cd, tri, ac = cell_dofs[cells], dofmap.triangles[active][cells], a[cells]
    region = _stiff_regions(dofmap.ndof, cd, fixed)
    nreg = int(region.max()) + 1
    centre, scale = _region_frames(dofmap.points, tri, region, nreg)
    blocks = _constraint_rows(dofmap, cd, held, region, nreg, centre, scale)
    stretch = _tilt_stretching(dofmap.points, tri, ac, region, nreg)
    prescribed_vertices = np.flatnonzero(fixed[0:3 * dofmap.nv:3])
    for k in np.flatnonzero(~_indefinite_regions(ac, b[cells], region, nreg)):
        free = _free_affine_modes(blocks[k], stretch[k])
        if not free:
            continue
        ntri = int((region == k).sum())
        where = (f"free region {k + 1} of {nreg} ({ntri} triangles)" if nreg > 1
                 else f"the free region ({ntri} triangles)")
        level = max(lv for _, lv in free)
        text = _describe_all([c for c, _ in free], centre[k], scale[k], dofmap.points, prescribed_vertices)
        if level <= SINGULAR_RATIO:
            found.append(("singular", f"{text} costs no energy in {where}: no prescribed DOF or spring stops it"))
        else:
            found.append(("weak", f"{text} is held only weakly in {where} (to {level:.0e} of the region's "
                                  "size: the prescribed DOFs nearly allow it)"))
    return found


# ------------------------------------------------------------ the seams of unconstrained_motions


def _loose_dofs(dofmap, cell_dofs, zero, held):
    """[("singular", sentence)] for free DOFs that only zero-stiffness triangles touch, else []."""
    stiff = np.zeros(dofmap.ndof, dtype=bool)
    stiff[cell_dofs[~zero].ravel()] = True
    loose = np.zeros(dofmap.ndof, dtype=bool)
    loose[cell_dofs[zero].ravel()] = True
    loose &= ~stiff & ~held
    if not loose.any():
        return []
    first = int(np.flatnonzero(loose)[0])
    where = f"vertex {first // 3}" if first < 3 * dofmap.nv else f"edge {first - 3 * dofmap.nv}"
    return [("singular", f"{int(loose.sum())} free DOF(s) (the first at {where}) belong only to "
                         f"triangles with alpha = beta = 0: nothing resists them")]


def _stiff_regions(ndof, cd, fixed):
    """Region index (0..) of each stiff triangle (its DOFs cd (n, 12)): triangles
    linked through shared free DOFs (a bipartite graph triangle - DOF)."""
    free_entry = ~fixed[cd]
    nc = len(cd)
    rows = np.repeat(np.arange(nc), 12)[free_entry.ravel()]
    cols = nc + cd.ravel()[free_entry.ravel()]
    n = nc + ndof
    graph = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    return np.unique(labels[:nc], return_inverse=True)[1]


def _indefinite_regions(ac, bc, region, nreg):
    """(nreg,) bool: regions with a triangle whose energy is neither positive definite
    in bending nor in stretching: more zero-energy motions than the affine ones,
    left to the residual check."""
    bend_pd = (bc > 0).all(axis=1)
    stretch_pd = (ac[:, 0] > 0) & (ac[:, 2] > 0) & (4 * ac[:, 0] * ac[:, 2] > ac[:, 1] ** 2)
    return np.bincount(region, weights=~(bend_pd | stretch_pd), minlength=nreg) > 0


def _region_frames(points, tri, region, nreg):
    """Each region's centre (nreg, 2) and size (nreg,) from its triangles' vertices."""
    cnt = np.bincount(region, minlength=nreg) * 3.0
    vertex_region = np.repeat(region, 3)
    centre = np.stack([np.bincount(vertex_region, weights=points[tri.ravel(), k], minlength=nreg)
                       for k in range(2)], axis=1) / cnt[:, None]
    span = points[tri.ravel()] - centre[vertex_region]
    scale = np.sqrt(np.bincount(vertex_region, weights=(span ** 2).sum(axis=1), minlength=nreg) / cnt)
    return centre, np.maximum(scale, 1e-300)


def _constraint_rows(dofmap, cd, held, region, nreg, centre, scale):
    """Per region, the affine modes' values (n, 3) on its held DOFs: one row per
    (region, held DOF) pair."""
    held_entry = held[cd]
    pair_region = np.repeat(region, 12)[held_entry.ravel()]
    pair_dof = cd.ravel()[held_entry.ravel()]
    if len(pair_dof):
        key = np.unique(pair_region * dofmap.ndof + pair_dof)
        pair_region, pair_dof = key // dofmap.ndof, key % dofmap.ndof
    rows = _affine_rows(dofmap, pair_dof, centre[pair_region], scale[pair_region])
    order = np.argsort(pair_region, kind="stable")
    bounds = np.searchsorted(pair_region[order], np.arange(nreg + 1))
    return [rows[order[bounds[k]:bounds[k + 1]]] for k in range(nreg)]


def _affine_rows(dofmap, dofs, centre, scale):
    """Each DOF's value on the affine modes (1, (u-uc)/L, (v-vc)/L), unit rows (n, 3)."""
    nv = dofmap.nv
    rows = np.zeros((len(dofs), 3))
    vertex = dofs < 3 * nv
    comp = dofs % 3
    vid = dofs // 3
    value = vertex & (comp == 0)
    p = dofmap.points[vid[value]]
    rows[value, 0] = 1.0
    rows[value, 1:] = (p - centre[value]) / scale[value, None]
    rows[vertex & (comp == 1), 1] = 1.0
    rows[vertex & (comp == 2), 2] = 1.0
    edge = ~vertex
    rows[edge, 1:] = dofmap.edge_normals()[dofs[edge] - 3 * nv]
    return rows / np.linalg.norm(rows, axis=1)[:, None]


def _tilt_stretching(points, tri, ac, region, nreg):
    """Each region's stretching energy of the affine modes (nreg, 3, 3), per unit
    tilt in the scaled coordinates (zero on the translation)."""
    p = points
    area = np.abs(np.cross(p[tri[:, 1]] - p[tri[:, 0]], p[tri[:, 2]] - p[tri[:, 0]])) / 2
    stretch = np.zeros((nreg, 3, 3))
    for (i, j), col in (((1, 1), 0), ((2, 2), 2), ((1, 2), 1)):
        stretch[:, i, j] = np.bincount(region, weights=area * ac[:, col] / (2 if i != j else 1), minlength=nreg)
    stretch[:, 2, 1] = stretch[:, 1, 2]
    return stretch


def _free_affine_modes(block, stretch):
    """The affine modes (c0, c1, c2) of one region that its constraint rows `block`
    (n, 3) hold at most at WEAK_RATIO and its stretching does not hold, each with
    the relative level it is held at: [(mode (3,), level)]."""
    if len(block):
        _, s, vt = np.linalg.svd(block, full_matrices=False)
        s = np.concatenate([s, np.zeros(3 - len(s))])
        vt = np.concatenate([vt, np.linalg.svd(vt, full_matrices=True)[2][len(vt):]]) if len(vt) < 3 else vt
    else:
        s, vt = np.zeros(3), np.eye(3)
    top = max(s[0], 1.0)
    small = s <= WEAK_RATIO * top
    if not small.any():
        return []
    basis = vt[small].T
    q = basis.T @ stretch @ basis
    qtop = np.trace(stretch)
    mu, w = np.linalg.eigh(q)
    return [(basis @ w[:, j], float(np.linalg.norm(block @ (basis @ w[:, j])) / top) if len(block) else 0.0)
            for j in range(len(mu)) if not (qtop > 0 and mu[j] > 1e-12 * qtop)]


# ------------------------------------------------------------ words


def _snapped(point, scale):
    """A point (u, v) as a message prints it: coordinates at rounding level of the
    region's size are 0.0 (the tolerance that puts a prescribed vertex on the line)."""
    point = np.array(point, dtype=float)
    point[np.abs(point) <= 1e-9 * scale] = 0.0
    return point


def _describe(c, centre, scale, points, prescribed_vertices):
    """Words for the motion w = c0 + c1 (u-uc)/L + c2 (v-vc)/L."""
    c = np.asarray(c, dtype=float)
    c = c / np.abs(c).max()
    if np.hypot(c[1], c[2]) <= 1e-8:
        return "a translation (the same w added everywhere)"
    g = c[1:] / np.hypot(c[1], c[2])
    through = centre - c[0] * scale * c[1:] / (c[1] ** 2 + c[2] ** 2)
    shown = _snapped(through, scale)
    axis = np.array([-g[1], g[0]])
    # rounding-level components are zero (an SVD gives -7e-18 or +7e-18 depending on the BLAS),
    # then one sign for a line: the first non-zero component positive
    axis[np.abs(axis) <= 1e-12] = 0.0
    axis = axis * np.sign(axis[np.flatnonzero(axis)[0]])
    # the z flag: a number that rounds to zero prints without a sign
    text = (f"a tilt about the line through (u, v) = ({shown[0]:z.4g}, {shown[1]:z.4g}) "
            f"along ({axis[0]:z.3f}, {axis[1]:z.3f})")
    if len(prescribed_vertices):
        # the motion vanishes on the line: name the prescribed vertex it turns about when there is one
        d = np.abs((points[prescribed_vertices] - through) @ g)
        on = prescribed_vertices[d <= 1e-9 * scale]
        if len(on) == 1:
            text += f" (through prescribed vertex {int(on[0])})"
    return text


def _describe_all(modes, centre, scale, points, prescribed_vertices):
    """Words for a set of free affine motions (1 to 3 of them)."""
    if len(modes) == 3:
        return "a translation or a tilt in any direction (w = a + b u + c v)"
    if len(modes) == 2:
        m = np.array(modes)
        grad = m[:, 1:]
        if abs(np.linalg.det(grad)) > 1e-8 * np.abs(grad).max() ** 2:
            # both vanish at one point: every tilt about it
            xy = np.linalg.solve(grad, -m[:, 0])
            point = centre + scale * xy
            shown = _snapped(point, scale)
            text = f"a tilt in any direction about (u, v) = ({shown[0]:z.4g}, {shown[1]:z.4g})"
            if len(prescribed_vertices):
                d = np.linalg.norm(points[prescribed_vertices] - point, axis=1)
                near = prescribed_vertices[d <= 1e-9 * scale]
                if len(near):
                    text += f" (prescribed vertex {int(near[0])}, whose w alone is held)"
            return text
        return " and ".join(_describe(c, centre, scale, points, prescribed_vertices) for c in modes)
    return _describe(modes[0], centre, scale, points, prescribed_vertices)

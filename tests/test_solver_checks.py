"""The solver's honesty (issue 12): singular systems refused and named, accurate
solutions of ill-conditioned ones accepted, the true residual checked after
every KSP, solver options named, PETSc's monitors on the direct path."""

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spl
from petsc4py import PETSc
from petsc_testing import boundary_dofs, petsc_options
from scipy.spatial import Delaunay

from facepetsc import fem, mesh
from facepetsc.errors import InputError, NumericalError
from facepetsc.solvers.checks import options_in_effect
from facepetsc.solvers.surface import structure as checks
from facepetsc.solvers.surface.api import solve
from facepetsc.solvers.surface.assembly import FEMSystem
from facepetsc.solvers.surface.structure import unconstrained_motions

ELEMENTS = ["paper", "hct"]


def grid_with_sliver_column(n=8, aspect=1e3):
    """The unit square on an n x n grid plus one column of width h / aspect."""
    h = 1.0 / n
    xs = np.concatenate([np.linspace(0, 1, n + 1), [1 + h / aspect]])
    ys = np.linspace(0, 1, n + 1)
    pts = np.stack([a.ravel() for a in np.meshgrid(xs, ys)], 1)
    nx = len(xs)
    quads = np.array([[j * nx + i, j * nx + i + 1, (j + 1) * nx + i + 1, (j + 1) * nx + i]
                      for j in range(n) for i in range(nx - 1)])
    return pts, np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])


def random_delaunay(seed, n=100):
    """Delaunay triangulation of n random points and the square's corners."""
    rng = np.random.default_rng(seed)
    pts = np.concatenate([rng.random((n, 2)), [[0, 0], [1, 0], [1, 1], [0, 1]]])
    tri = Delaunay(pts).simplices
    flip = mesh.signed_areas(pts, tri) < 0
    tri[flip] = tri[flip][:, ::-1]
    return pts, tri


def strip_with_row(eps, n=32):
    """The strip [0, 1] x [0, 0.1] with a row of vertices at height eps."""
    xs, ys = np.linspace(0, 1, n + 1), np.array([0.0, eps, 0.1])
    pts = np.stack([a.ravel() for a in np.meshgrid(xs, ys)], 1)
    nx = n + 1
    quads = np.array([[j * nx + i, j * nx + i + 1, (j + 1) * nx + i + 1, (j + 1) * nx + i]
                      for j in range(2) for i in range(n)])
    tris = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    # w prescribed at (0, 0), (1, 0) and (0.5, eps): three points all but on a line
    return pts, tris, [0, n, nx + n // 2]


def reference_solution(points, triangles, element, fixed, load=1.0):
    """An independent solve of the same K a = F: SuperLU (scipy) with iterative
    refinement whose residuals are computed in extended precision (np.longdouble),
    so its error is ~1e-16 whatever cond(K) (as long as cond(K) * 1e-16 < 1)."""
    system = FEMSystem(points, triangles, fixed, element=element, comm=PETSc.COMM_SELF)
    system.assemble((0, 0, 0), (1, 2, 1))
    ai, aj, av = system.mat.getValuesCSR()
    k = sp.csr_matrix((av, aj, ai), shape=system.mat.getSize())
    b = system.rhs(None, np.full(len(triangles), load), None, None, 1)[:, 0]
    lu = spl.splu(k.tocsc())
    kl, bl = k.astype(np.longdouble), b.astype(np.longdouble)
    x = lu.solve(b).astype(np.longdouble)
    for _ in range(20):
        x = x + lu.solve(np.asarray(bl - kl @ x, dtype=float))
    full = np.zeros(system.dofmap.ndof)
    full[system.free_dofs] = np.asarray(x, dtype=float)
    system.destroy()
    return full


# ---------------------------------------------------------------- singular systems


@pytest.mark.parametrize("element", ELEMENTS)
@pytest.mark.parametrize("level", [2, 3])
@pytest.mark.parametrize("load", ["uniform", "tilted"])
def test_pure_bending_held_at_one_vertex_is_refused_as_a_tilt(element, level, load):
    """alpha = 0, w prescribed at the centre only: K is singular (tilts cost nothing);
    a factorisation returns a tilted plate (w_max 1.6e-2 .. 214), now refused."""
    pts, tris = mesh.refine_red(*mesh.unit_square_symmetric(), level)
    dm = fem.DofMap(pts, tris)
    centre = int(np.flatnonzero(np.all(np.abs(pts - 0.5) < 1e-12, axis=1))[0])
    f = 1.0 if load == "uniform" else 1 + 1e-8 * pts[tris].mean(axis=1)[:, 0]
    with pytest.raises(NumericalError, match=rf"singular system: a tilt in any direction about \(u, v\) = "
                                             rf"\(0.5, 0.5\) \(prescribed vertex {centre}"):
        solve(pts, tris, (0, 0, 0), (1, 2, 1), f_const=f, prescribed=(dm.vertex_dofs([centre], [0]), 0.0),
              element=element)


def test_the_named_motion_follows_the_constraints():
    """Sensitivity: what is prescribed decides which motion is reported, and
    stretching (alpha > 0) removes the tilts."""
    pts, tris = mesh.refine_red(*mesh.unit_square_symmetric(), 2)
    dm = fem.DofMap(pts, tris)
    bv, _ = dm.boundary()
    left = bv[pts[bv, 0] == 0]

    def motions(alpha, fixed_dofs):
        fixed = np.zeros(dm.ndof, dtype=bool)
        fixed[fixed_dofs] = True
        active = np.flatnonzero((~fixed[dm.cell_dofs]).any(axis=1))
        return [text for _, text in unconstrained_motions(dm, active, fixed, alpha, (1, 2, 1))]

    assert motions((0, 0, 0), dm.vertex_dofs(left, [0])) == [
        "a tilt about the line through (u, v) = (0, 0.5) along (0.000, 1.000) costs no energy in the free "
        f"region ({len(tris)} triangles): no prescribed DOF or spring stops it"]
    assert motions((0, 0, 0), dm.vertex_dofs(left)) == []            # clamped edge: w_u held too
    assert motions((1, 0, 1), dm.vertex_dofs([0], [0])) == []        # stretching resists tilts
    assert "a tilt about the line" in motions((1, 0, 0), dm.vertex_dofs([0], [0]))[0]  # ... only along u
    assert "a translation" in motions((1, 0, 1), [])[0]
    assert "tilt in any direction (w = a + b u + c v)" in motions((0, 0, 0), [])[0]


@pytest.mark.parametrize("rounding", [7e-18, -7e-18, 3e-13, -3e-13, 0.0, -0.0])
def test_a_motion_is_named_the_same_whatever_the_rounding(rounding):
    """A tilt about the line v-axis, with its u-gradient's partner off zero by rounding of
    either sign (as another BLAS gives it): the message reads the same, never `-0.000`."""
    centre, scale = np.array([0.25, 0.5]), 1.0
    for c in ([0.25, 1.0, rounding], [-0.25, -1.0, -rounding]):  # the same line, either sign of the mode
        text = checks._describe(np.array(c), centre, scale, np.zeros((0, 2)), np.array([], dtype=int))
        assert text == "a tilt about the line through (u, v) = (0, 0.5) along (0.000, 1.000)"
    # a point at rounding level of the region's size prints as 0
    assert checks._snapped([rounding * 1e3, 1.0], scale)[0] == 0.0


def test_springs_hold_motions():
    pts, tris = mesh.refine_red(*mesh.unit_square_symmetric(), 2)
    dm = fem.DofMap(pts, tris)
    springs = np.zeros(dm.ndof)
    springs[0:3 * dm.nv:3] = 1e-3
    a = solve(pts, tris, (0, 0, 0), (1, 2, 1), f_const=1.0, nodal_stiffness=springs)
    assert np.all(np.isfinite(a))
    springs[3 * np.arange(1, dm.nv)] = 0.0  # one spring only: tilts about it are free
    with pytest.raises(NumericalError, match="singular system: a tilt in any direction"):
        solve(pts, tris, (0, 0, 0), (1, 2, 1), f_const=1.0, nodal_stiffness=springs)


def test_alpha_beta_zero_is_named():
    pts, tris = mesh.refine_red(*mesh.unit_square_symmetric(), 2)
    dm = fem.DofMap(pts, tris)
    with pytest.raises(NumericalError, match="alpha = beta = 0 on every free triangle"):
        solve(pts, tris, (0, 0, 0), (0, 0, 0), f_const=1.0, prescribed=(boundary_dofs(dm), 0.0))
    # the same through the system alone (no structure check before it): named, not DIVERGED_PCSETUP_FAILED
    system = FEMSystem(pts, tris, boundary_dofs(dm))
    with pytest.raises(NumericalError, match="alpha = beta = 0"):
        system.assemble(0.0, 0.0)
    system.destroy()


def test_triangles_without_stiffness_leave_their_own_dofs_free():
    pts, tris = mesh.refine_red(*mesh.unit_square_symmetric(), 2)
    dm = fem.DofMap(pts, tris)
    beta = np.tile([1.0, 2.0, 1.0], (len(tris), 1))
    centroid = pts[tris].mean(axis=1)
    beta[(centroid[:, 0] < 0.5) & (centroid[:, 1] < 0.5)] = 0.0  # a quarter: its inner DOFs feel nothing
    with pytest.raises(NumericalError, match="belong only to triangles with alpha = beta = 0"):
        solve(pts, tris, (0, 0, 0), beta, f_const=1.0, prescribed=(boundary_dofs(dm), 0.0))


def test_points_almost_on_a_line_are_ill_conditioned_not_singular():
    pts, tris, held = strip_with_row(1e-9)
    dm = fem.DofMap(pts, tris)
    with pytest.raises(NumericalError, match=r"ill-conditioned system \(not singular\): a tilt about the line "
                                             r".* is held only weakly"):
        solve(pts, tris, (0, 0, 0), (1, 2, 1), f_const=1.0, prescribed=(dm.vertex_dofs(held, [0]), 0.0))
    # farther from the line: held, solved
    pts, tris, held = strip_with_row(1e-3)
    dm = fem.DofMap(pts, tris)
    a = solve(pts, tris, (0, 0, 0), (1, 2, 1), f_const=1.0, prescribed=(dm.vertex_dofs(held, [0]), 0.0))
    assert np.all(np.isfinite(a))


# ---------------------------------------------------------------- ill-conditioned, solvable


MESHES = {"sliver-column-1e3": lambda: grid_with_sliver_column(8, 1e3),
          "delaunay-163": lambda: random_delaunay(163), "delaunay-1175": lambda: random_delaunay(1175)}


@pytest.mark.parametrize("element", ELEMENTS)
@pytest.mark.parametrize("name", sorted(MESHES))
def test_ill_conditioned_meshes_are_solved_accurately(name, element, comm):
    """cond(K) 1e13 .. 2e14 (a column of aspect 1e3; Delaunay triangles with
    minimum angles 0.45 and 0.48 degrees): ||r|| / ||b|| of an accurate solution
    reaches 1e-5 there, which the old test (<= 1e-6) refused. Accepted now, on the
    backward error, and accurate against an independent solve."""
    pts, tris = MESHES[name]()
    if name.startswith("delaunay"):
        assert 0.4 < mesh.min_angles_deg(pts, tris).min() < 0.5
    dm = fem.DofMap(pts, tris)
    fixed = boundary_dofs(dm)
    a, system = solve(pts, tris, (0, 0, 0), (1, 2, 1), f_const=1.0, prescribed=(fixed, 0.0), element=element,
                      return_system=True)
    check = system.solve_check
    system.destroy()
    ref = reference_solution(pts, tris, element, fixed)
    # what double precision delivers at these condition numbers (measured: 1e-14 .. 1e-6)
    assert np.abs(a - ref).max() <= 3e-6 * np.abs(ref).max()
    assert max(check["backward_error"]) <= 1e-12


# ---------------------------------------------------------------- the true residual after every KSP


def test_gmres_with_cholesky_on_a_bad_strip_is_refused():
    """Left-preconditioned GMRES tests ||P^-1 r||: on this strip it reports
    CONVERGED_RTOL with ||b - K x|| / ||b|| ~ 1e7. The check runs for every KSP."""
    pts, tris, held = strip_with_row(1e-9)
    dm = fem.DofMap(pts, tris)
    system = FEMSystem(pts, tris, dm.vertex_dofs(held, [0]))
    system.assemble((0, 0, 0), (1, 2, 1))
    rhs = system.rhs(None, np.ones(len(tris)), None, None, 1)
    with petsc_options(ksp_type="gmres", pc_type="cholesky"):
        with pytest.raises(NumericalError, match=r"-ksp_type gmres -pc_type cholesky reported CONVERGED_RTOL, "
                                                 r"but the true residual"):
            system.solve(rhs)
    system.destroy()


def test_an_iterative_solve_that_meets_its_tolerance_is_accepted():
    pts, tris = mesh.refine_red(*mesh.unit_square_symmetric(), 3)
    dm = fem.DofMap(pts, tris)
    direct = solve(pts, tris, (0, 0, 0), (1, 2, 1), f_const=1.0, prescribed=(boundary_dofs(dm), 0.0))
    with petsc_options(ksp_type="cg", pc_type="jacobi", ksp_rtol=1e-10, ksp_max_it=20000):
        a = solve(pts, tris, (0, 0, 0), (1, 2, 1), f_const=1.0, prescribed=(boundary_dofs(dm), 0.0))
    assert np.abs(a - direct).max() <= 1e-6 * np.abs(direct).max()


def test_preonly_with_a_preconditioner_that_is_no_solver_is_refused():
    pts, tris = mesh.refine_red(*mesh.unit_square_symmetric(), 3)
    dm = fem.DofMap(pts, tris)
    with petsc_options(ksp_type="preonly", pc_type="jacobi"):
        with pytest.raises(NumericalError, match="true residual"):
            solve(pts, tris, (0, 0, 0), (1, 2, 1), f_const=1.0, prescribed=(boundary_dofs(dm), 0.0))


# ---------------------------------------------------------------- PETSc options


def test_unknown_solver_types_are_named():
    pts, tris = mesh.refine_red(*mesh.unit_square_symmetric(), 2)
    dm = fem.DofMap(pts, tris)
    for key in ("ksp_type", "pc_type", "pc_factor_mat_solver_type"):
        with petsc_options(**{key: "nonsense"}):
            with pytest.raises(InputError, match=f"-{key} nonsense: not a PETSc"):
                solve(pts, tris, (0, 0, 0), (1, 2, 1), f_const=1.0, prescribed=(boundary_dofs(dm), 0.0))


@pytest.mark.skipif(PETSc.COMM_WORLD.size == 1, reason="CHOLMOD works on one rank")
def test_cholmod_on_several_ranks_says_it_needs_one():
    pts, tris = mesh.refine_red(*mesh.unit_square_symmetric(), 2)
    dm = fem.DofMap(pts, tris)
    with petsc_options(pc_factor_mat_solver_type="cholmod"):
        with pytest.raises(InputError, match="cholmod factors on one rank only"):
            solve(pts, tris, (0, 0, 0), (1, 2, 1), f_const=1.0, prescribed=(boundary_dofs(dm), 0.0))


def test_monitors_print_on_the_direct_path(capfd):
    """-ksp_converged_reason and -ksp_monitor go through KSPSolve even with several right-hand sides."""
    pts, tris = mesh.refine_red(*mesh.unit_square_symmetric(), 2)
    dm = fem.DofMap(pts, tris)
    capfd.readouterr()
    with petsc_options(ksp_converged_reason="", ksp_monitor=""):
        a = solve(pts, tris, (0, 0, 0), (1, 2, 1), f_const=np.ones((len(tris), 3)),
                  prescribed=(boundary_dofs(dm), 0.0))
    out = capfd.readouterr().out
    if PETSc.COMM_WORLD.rank == 0:
        assert out.count("Linear solve converged due to CONVERGED_ITS") == 3
        assert "KSP Residual norm" in out
    b = solve(pts, tris, (0, 0, 0), (1, 2, 1), f_const=np.ones((len(tris), 3)), prescribed=(boundary_dofs(dm), 0.0))
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-12 * np.abs(b).max())


def test_options_in_effect_include_the_defaults():
    pts, tris = mesh.refine_red(*mesh.unit_square_symmetric(), 2)
    dm = fem.DofMap(pts, tris)
    _, system = solve(pts, tris, (0, 0, 0), (1, 2, 1), f_const=1.0, prescribed=(boundary_dofs(dm), 0.0),
                      return_system=True)
    opts = options_in_effect(system.ksp)
    system.destroy()
    assert opts["ksp_type"] == "preonly" and opts["pc_type"] == "cholesky"
    assert opts["pc_factor_mat_solver_type"] == "mumps"
    assert float(opts["facepetsc_backward_error_tol"]) == 1e-12

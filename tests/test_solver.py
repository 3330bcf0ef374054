"""The distributed assembler and solver: patch tests, plate convergence,
rank independence, and the errors numerical trouble must raise."""

import numpy as np
import pytest
from petsc4py import PETSc
from petsc_testing import boundary_dofs, petsc_options, run_on_three_ranks
from test_element import random_mesh

from facepetsc import fem, mesh
from facepetsc.errors import InputError, NumericalError
from facepetsc.solvers.surface.api import solve
from facepetsc.solvers.surface.assembly import FEMSystem

ELEMENTS = ["paper", "hct"]
PLATE_REFERENCE = 0.001265319064  # clamped square plate, centre, q a^4 / D


def plate(level, element, comm=None):
    pts, tris = mesh.refine_red(*mesh.unit_square_symmetric(), level)
    dm = fem.DofMap(pts, tris)
    a = solve(pts, tris, (0, 0, 0), (1, 2, 1), f_const=1.0, prescribed=(boundary_dofs(dm), 0.0),
              element=element, comm=comm)
    centre = np.flatnonzero(np.all(np.abs(pts - 0.5) < 1e-12, axis=1))[0]
    return a, a[3 * centre]


HARMONIC = {
    "u2-v2": lambda p: (p[:, 0] ** 2 - p[:, 1] ** 2, np.stack([2 * p[:, 0], -2 * p[:, 1]], 1)),
    "uv": lambda p: (p[:, 0] * p[:, 1], np.stack([p[:, 1], p[:, 0]], 1)),
}


@pytest.mark.parametrize("element", ELEMENTS)
@pytest.mark.parametrize("alpha", [(0.0, 0.0, 0.0), (1.0, 0.0, 1.0)], ids=["bending", "bending+stretching"])
@pytest.mark.parametrize("field", sorted(HARMONIC))
def test_patch_test_reproduces_harmonic_quadratic(element, alpha, field):
    pts, tris = random_mesh(seed=5, n=6)
    dm = fem.DofMap(pts, tris)
    exact = fem.interpolate(dm, HARMONIC[field])
    fixed = boundary_dofs(dm)
    a = solve(pts, tris, alpha, (1.0, 2.0, 1.0), prescribed=(fixed, exact[fixed]), element=element)
    interior = np.setdiff1d(np.arange(dm.ndof), fixed)
    assert len(interior) > 20
    err = np.abs(a[interior] - exact[interior]).max() / np.abs(exact).max()
    assert err < 1e-10


@pytest.mark.parametrize("element", ELEMENTS)
def test_translation_has_zero_energy(element, comm):
    pts, tris = random_mesh(seed=2, n=5)
    system = FEMSystem(pts, tris, [], element=element)
    system.assemble((0.3, 0.1, 0.7), (1.0, 2.0, 1.0))
    ones = np.zeros(system.dofmap.ndof)
    ones[0:3 * system.dofmap.nv:3] = 1.0  # w = 1, all derivatives 0
    x, y = system.mat.createVecs()
    x.array[:] = system.owned_rows(ones)
    system.mat.mult(x, y)
    norm_k = system.mat.norm(PETSc.NormType.INFINITY)
    assert y.norm(PETSc.NormType.INFINITY) < 1e-12 * norm_k
    x.destroy()
    y.destroy()
    system.destroy()


@pytest.mark.parametrize("element", ELEMENTS)
def test_clamped_plate_converges_to_timoshenko(element):
    errors = [abs(plate(level, element)[1] - PLATE_REFERENCE) / PLATE_REFERENCE for level in (1, 2, 3, 4)]
    assert all(e1 > e2 for e1, e2 in zip(errors, errors[1:])), errors
    assert errors[-1] < 3e-5, errors
    order = np.log2(errors[-2] / errors[-1])
    assert order > 3.0, errors


@pytest.mark.parametrize("element", ELEMENTS)
def test_one_rank_and_all_ranks_agree(element, comm):
    """Under mpirun -n 2 this compares 1 rank (COMM_SELF) with 2 ranks."""
    a_all, _ = plate(3, element, comm=PETSc.COMM_WORLD)
    a_one, _ = plate(3, element, comm=PETSc.COMM_SELF)
    assert np.abs(a_all - a_one).max() <= 1e-10 * np.abs(a_one).max()


@pytest.mark.skipif(PETSc.COMM_WORLD.size > 1, reason="starts its own mpirun; run from the 1-rank pass")
def test_three_ranks_oversubscribed_agree_with_one(tmp_path):
    a_three = run_on_three_ranks("test_solver", "plate(3, 'hct')[0]", tmp_path / "plate3.npy")
    a_one, _ = plate(3, "hct", comm=PETSc.COMM_SELF)
    assert np.abs(a_three - a_one).max() <= 1e-10 * np.abs(a_one).max()


def test_simply_supported_plate_prescribes_only_w():
    """Navier solution of the simply supported square plate: w_c = 0.00406235 q a^4/D."""
    pts, tris = mesh.refine_red(*mesh.unit_square_symmetric(), 4)
    dm = fem.DofMap(pts, tris)
    bv, _ = dm.boundary()
    # w = 0 on the boundary; so is its tangential derivative (w_u on y = 0, 1; w_v on x = 0, 1)
    on_x = bv[np.isclose(pts[bv, 0], 0) | np.isclose(pts[bv, 0], 1)]
    on_y = bv[np.isclose(pts[bv, 1], 0) | np.isclose(pts[bv, 1], 1)]
    fixed = np.concatenate([dm.vertex_dofs(bv, [0]), dm.vertex_dofs(on_x, [2]), dm.vertex_dofs(on_y, [1])])
    # Delta^2 w = 1 with w = Delta w = 0: the energy with beta = (1, 2, 1) differs from
    # int (Delta w)^2 by a boundary term that vanishes on straight edges with w = 0
    a = solve(pts, tris, (0, 0, 0), (1, 2, 1), f_const=1.0, prescribed=(np.unique(fixed), 0.0), element="hct")
    centre = np.flatnonzero(np.all(np.abs(pts - 0.5) < 1e-12, axis=1))[0]
    navier = 0.0
    for m in range(1, 80, 2):
        for n in range(1, 80, 2):
            navier += 16 / (np.pi ** 6 * m * n * (m * m + n * n) ** 2) * (-1) ** ((m + n) // 2 - 1)
    assert abs(a[3 * centre] - navier) / navier < 1e-4


def test_three_right_hand_sides_one_factorisation():
    pts, tris = random_mesh(seed=4, n=6)
    dm = fem.DofMap(pts, tris)
    fixed = boundary_dofs(dm)
    loads = np.stack([np.ones(len(tris)), np.linspace(0, 1, len(tris)), -np.ones(len(tris))], 1)
    a3 = solve(pts, tris, (0.1, 0, 0.1), (1, 2, 1), f_const=loads, prescribed=(fixed, 0.0))
    for c in range(3):
        a1 = solve(pts, tris, (0.1, 0, 0.1), (1, 2, 1), f_const=loads[:, c], prescribed=(fixed, 0.0))
        np.testing.assert_allclose(a3[:, c], a1, rtol=0, atol=1e-12 * np.abs(a1).max())


def test_partial_reassembly_equals_full():
    pts, tris = random_mesh(seed=6, n=8)
    dm = fem.DofMap(pts, tris)
    system = FEMSystem(pts, tris, boundary_dofs(dm))
    beta = np.tile([1.0, 2.0, 1.0], (len(tris), 1))
    system.assemble(0.0, beta)
    changed = np.arange(0, len(tris), 7)
    beta2 = beta.copy()
    beta2[changed] *= 10.0
    system.assemble(0.0, beta2, changed_cells=changed)
    partial = system.mat.copy()
    system.ke = None
    system.assemble(0.0, beta2)
    partial.axpy(-1.0, system.mat)
    assert partial.norm(PETSc.NormType.FROBENIUS) <= 1e-12 * system.mat.norm(PETSc.NormType.FROBENIUS)
    partial.destroy()
    system.destroy()


# ---------------------------------------------------------------- trouble


def test_no_rigid_dof_is_reported_singular():
    pts, tris = random_mesh(seed=1, n=4)
    with pytest.raises(NumericalError, match="singular"):
        solve(pts, tris, (1, 0, 1), (1, 2, 1), f_const=1.0)


def test_singular_system_passing_the_topology_check_is_caught():
    """Pure bending with one rigid vertex value: linear functions cost nothing,
    K is singular, yet every region has a rigid w. The residual check reports it."""
    pts, tris = random_mesh(seed=1, n=5)
    with pytest.raises(NumericalError, match="singular"):
        solve(pts, tris, (0, 0, 0), (1, 2, 1), f_const=1.0, prescribed=([0], 0.0))


def test_degenerate_triangle_is_named():
    pts, tris = random_mesh(seed=1, n=4)
    pts = pts.copy()
    a, b, c = tris[5]
    pts[c] = 0.5 * (pts[a] + pts[b])  # collapse triangle 5 onto its edge
    with pytest.raises(InputError, match="triangle"):
        solve(pts, tris, (1, 0, 1), (1, 2, 1), f_const=1.0, prescribed=([0], 0.0))


def test_inverted_triangle_is_named():
    pts, tris = random_mesh(seed=1, n=4)
    tris = tris.copy()
    tris[3] = tris[3, ::-1]
    with pytest.raises(InputError, match="triangle 3 .*inverted"):
        solve(pts, tris, (1, 0, 1), (1, 2, 1), f_const=1.0, prescribed=([0], 0.0))


def test_ksp_divergence_is_reported():
    pts, tris = mesh.refine_red(*mesh.unit_square_symmetric(), 3)
    dm = fem.DofMap(pts, tris)
    with petsc_options(ksp_type="cg", pc_type="none", ksp_max_it=3):
        with pytest.raises(NumericalError, match="DIVERGED_MAX_IT"):
            solve(pts, tris, (0, 0, 0), (1, 2, 1), f_const=1.0, prescribed=(boundary_dofs(dm), 0.0))


def test_nan_coefficients_are_refused():
    pts, tris = random_mesh(seed=1, n=4)
    beta = np.ones((len(tris), 3))
    beta[2, 1] = np.nan
    with pytest.raises(InputError, match="beta"):
        solve(pts, tris, (1, 0, 1), beta, f_const=1.0, prescribed=([0], 0.0))


@pytest.mark.parametrize("element", ELEMENTS)
def test_preallocation_is_exact(element):
    """Counted on vertices and edges, the preallocation is exactly the pattern:
    no malloc during assembly, no unused slot, on every rank."""
    pts, tris = random_mesh(seed=8, n=9)
    dm = fem.DofMap(pts, tris)
    system = FEMSystem(pts, tris, boundary_dofs(dm)[::2], element=element)
    system.assemble((0.1, 0.0, 0.1), (1.0, 2.0, 1.0))
    info = system.mat.getInfo()
    assert info["mallocs"] == 0
    assert info["nz_unneeded"] == 0
    assert info["nz_used"] > 0
    system.destroy()

"""The neo-Hookean voxel model (solvers/volume/hyperelastic.py): its element against the
linear one and against finite differences, Newton's convergence, objectivity, the small-move
limit, locking, ranks, and inversion."""
import numpy as np
import pytest
from petsc4py import PETSc
from petsc_testing import petsc_options, run_on_three_ranks
from test_volume import boundary_nodes, hole_nodes, l2_error, layered_block, node_grid, shape_nodes

from facepetsc import hex8
from facepetsc.errors import NumericalError
from facepetsc.solvers.volume.elasticity import VoxelElasticity
from facepetsc.solvers.volume.hyperelastic import (
    InversionError,
    VoxelHyperelastic,
    element_response,
    element_strains,
    gauss_rule,
)


@pytest.fixture(autouse=True)
def no_solver_defaults_left():
    """As test_volume: solver-type options another test left in the database would change these solves."""
    opts = PETSc.Options()
    for key in ("ksp_type", "pc_type", "pc_factor_mat_solver_type", "mat_mumps_icntl_7", "snes_type"):
        if opts.hasName(key):
            opts.delValue(key)
    yield


H = np.array([1.0, 1.5, 0.7])


# ---------------------------------------------------------------- element

def test_tangent_at_zero_is_the_linear_selectively_reduced_element():
    grad, weights = gauss_rule(H)
    k_dev, k_vol = hex8.reference_matrices(H)
    mu, kappa = hex8.shear_bulk(np.array([3.0, 50.0, 0.2]), np.array([0.3, 0.45, 0.499]))
    fe, ke, j = element_response(np.zeros((3, 8, 3)), mu, kappa, grad, weights)
    linear = hex8.element_matrices(k_dev, k_vol, mu, kappa)
    assert np.all(fe == 0.0) and np.all(j == 1.0)
    assert np.abs(ke - linear).max() <= 1e-12 * np.abs(linear).max()
    # the fully integrated volumetric part would be a different matrix: the comparison can fail
    k_full = hex8.element_matrices(*hex8.reference_matrices(H, True), mu, kappa)
    assert np.abs(ke - k_full).max() > 1e-3 * np.abs(linear).max()


def test_assembled_tangent_at_zero_is_the_linear_stiffness():
    young, spacing = layered_block(), (2.0, 2.0, 1.5)
    prescribed = hole_nodes(young)
    prescribed[0] = True
    linear = VoxelElasticity(young, spacing, poisson=0.49)
    nonlinear = VoxelHyperelastic(young, spacing, poisson=0.49)
    linear._build(prescribed)
    nonlinear._build(prescribed)
    x = nonlinear.mat.createVecRight()
    x.set(0.0)
    nonlinear._values_own = np.zeros((len(nonlinear._free_own), 3))
    jmin = nonlinear._assemble(nonlinear._local_field(x, nonlinear._values_own), mat=nonlinear.mat)
    assert jmin == 1.0
    diff = nonlinear.mat.copy()
    diff.axpy(-1.0, linear.mat)
    assert diff.norm(PETSc.NormType.FROBENIUS) <= 1e-12 * linear.mat.norm(PETSc.NormType.FROBENIUS)
    for obj in (diff, x, linear, nonlinear):
        obj.destroy()


def test_tangent_is_the_derivative_of_the_forces_at_a_deformed_state():
    """Central differences of the internal forces along random directions, at a deformation
    with stretches of +-30 % and J from about 0.6 to 1.5, against the tangent."""
    rng = np.random.default_rng(7)
    grad, weights = gauss_rule(H)
    u = 0.25 * rng.normal(size=(4, 8, 3)) * H
    mu, kappa = np.array([1.0, 3.0, 0.5, 2.0]), np.array([10.0, 100.0, 2.0, 1000.0])
    fe, ke, j = element_response(u, mu, kappa, grad, weights)
    assert j.min() > 0.3 and j.max() > 1.2 and j.min() < 0.8
    for _ in range(3):
        v = rng.normal(size=u.shape)
        eps = 1e-6
        plus = element_response(u + eps * v, mu, kappa, grad, weights, tangent=False)[0]
        minus = element_response(u - eps * v, mu, kappa, grad, weights, tangent=False)[0]
        fd = (plus - minus) / (2 * eps)
        jv = np.einsum("eab,eb->ea", ke, v.reshape(4, 24))
        assert np.abs(fd - jv).max() <= 1e-7 * np.abs(jv).max()
    assert np.abs(ke - ke.transpose(0, 2, 1)).max() <= 1e-12 * np.abs(ke).max()      # an energy's Hessian
    # the forces are the energy's gradient: finite differences of the energy
    def energy(w):
        f = np.eye(3) + np.einsum("eai,qaj->eqij", w, grad)
        jq = np.linalg.det(f)
        iso = 0.5 * mu[:, None] * (jq ** (-2.0 / 3.0) * np.einsum("eqij,eqij->eq", f, f) - 3.0)
        jbar = jq @ weights / weights.sum()
        return iso @ weights + weights.sum() * 0.5 * kappa * (jbar - 1.0) ** 2
    v = rng.normal(size=u.shape)
    fd = (energy(u + 1e-6 * v) - energy(u - 1e-6 * v)) / 2e-6
    assert np.allclose(fd, np.einsum("ea,ea->e", fe, v.reshape(4, 24)), rtol=1e-6)


# ---------------------------------------------------------------- the solver

def shear_values(move):
    young = layered_block()
    prescribed = hole_nodes(young)
    prescribed[0] = True      # bottom fixed
    prescribed[-1] = True     # top moved
    values = np.zeros(shape_nodes(young.shape) + (3,))
    values[-1] = move
    return young, prescribed, values


SHEAR = np.array([1.0, -0.5, 0.3])


def nonlinear_shear(amplitude=3.0, comm=None, history=False, **options):
    young, prescribed, values = shear_values(amplitude * SHEAR)
    model = VoxelHyperelastic(young, (2.0, 2.0, 1.5), poisson=0.45, comm=comm)
    with petsc_options(**{"ksp_rtol": 1e-10, **options}):
        u = model.solve(prescribed, values)
    out = (u, model.history) if history else u
    model.destroy()
    return out


def linear_shear(amplitude):
    young, prescribed, values = shear_values(amplitude * SHEAR)
    model = VoxelElasticity(young, (2.0, 2.0, 1.5), poisson=0.45)
    with petsc_options(ksp_rtol=1e-12):
        u = model.solve(prescribed, values)
    model.destroy()
    return u


def convergence_orders(residuals):
    r = np.asarray(residuals)
    r = r[r > 1e-11 * r[0]]                  # above what rounding lets the residual reach
    return np.log(r[2:] / r[1:-1]) / np.log(r[1:-1] / r[:-2])


def test_newton_converges_quadratically():
    """A 3.5 mm shear of a 13.5 mm layered block with a hole (strains of ~40 %): the residual
    history of each increment shows order ~2 once it is small; with the Jacobian frozen
    (-snes_lag_jacobian -2: the same SNES, no longer Newton; a 1 mm shear) the order falls to ~1
    and it takes more iterations than Newton."""
    _, history = nonlinear_shear(history=True, snes_rtol=1e-13, ksp_rtol=1e-13)
    assert all(rec["reason"].startswith("CONVERGED") for rec in history)
    for rec in history:
        orders = convergence_orders(rec["residuals"])
        assert rec["iterations"] <= 7, rec
        assert orders.max() > 1.8, (rec["residuals"], orders)
    _, newton = nonlinear_shear(1.0, history=True, snes_rtol=1e-8, ksp_rtol=1e-10)
    _, frozen = nonlinear_shear(1.0, history=True, snes_rtol=1e-8, ksp_rtol=1e-10, snes_lag_jacobian=-2,
                                snes_max_it=60)
    orders = convergence_orders(frozen[0]["residuals"])
    assert frozen[0]["reason"].startswith("CONVERGED"), frozen
    assert orders.max() < 1.3 and frozen[0]["iterations"] > newton[0]["iterations"] + 2, orders


def test_small_move_is_the_linear_answer_to_second_order():
    """u_nonlinear - u_linear = O(move^2): halving a 0.1 mm move quarters the difference,
    and at 0.05 mm it is below 1e-3 of the move."""
    diffs = []
    for amplitude in (0.1, 0.05):
        diffs.append(np.abs(nonlinear_shear(amplitude) - linear_shear(amplitude)).max())
    assert 3.5 < diffs[0] / diffs[1] < 4.5, diffs
    assert diffs[1] < 1e-3 * 0.05, diffs
    # and the difference is not rounding: at a 3 mm move the two differ by a tenth of a millimetre
    assert np.abs(nonlinear_shear(3.0) - linear_shear(3.0)).max() > 0.05


def rotation(deg, axis=(1.0, 2.0, 2.0)):
    k = np.asarray(axis) / np.linalg.norm(axis)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    a = np.radians(deg)
    return np.eye(3) + np.sin(a) * kx + (1 - np.cos(a)) * kx @ kx


def rotated_block(model_class):
    """A tissue block (layered, a stiff inclusion) whose prescribed nodes (a bone plate under
    it and a bone rod through it) all turn 30 degrees about one axis; the rest of its surface is free."""
    shape, spacing = (6, 7, 8), (2.0, 2.0, 2.0)
    young = np.full(shape, 10.0)
    young[:, :, :3] = 50.0
    young[2:4, 3:5, 4:6] = 0.0                 # the rod's voxels (bone: no element)
    prescribed = hole_nodes(young)
    prescribed[0] = True
    prescribed[2:5, 3:6, 4:7] = True           # the rod's nodes
    points = node_grid(shape, spacing)
    centre = points.reshape(-1, 3).mean(axis=0)

    def values_at(f):
        return (points - centre) @ rotation(30.0 * f).T + centre - points
    model = model_class(young, spacing, poisson=0.45)
    with petsc_options(ksp_rtol=1e-12, snes_rtol=1e-12):
        if model_class is VoxelHyperelastic:
            u = model.solve_path(prescribed, values_at, 0.0, 1.0)
        else:
            u = model.solve(prescribed, values_at(1.0))
    model.destroy()
    return u, values_at(1.0), young, spacing


def test_a_rigid_rotation_moves_the_tissue_rigidly():
    """Objectivity: every prescribed node turned 30 degrees; the free tissue turns with them
    to 1e-6 mm with zero strain. The linear model fails this (its strain is not invariant
    under rotation): it deforms the block by more than a millimetre."""
    u, rigid, young, spacing = rotated_block(VoxelHyperelastic)
    assert np.abs(rigid).max() > 5.0
    assert np.abs(u - rigid).max() < 1e-6
    strain, jbar = element_strains(u, young > 0, spacing[0])
    assert np.abs(strain).max() < 1e-8 and np.abs(jbar[young > 0] - 1.0).max() < 1e-8
    u_linear, *_ = rotated_block(VoxelElasticity)
    assert np.abs(u_linear - rigid).max() > 1.0, "the linear model is expected to fail objectivity"


def test_one_rank_and_all_ranks_agree():
    """Under mpirun -n 2 this compares 2 ranks with 1 (COMM_SELF)."""
    u_all = nonlinear_shear(comm=PETSc.COMM_WORLD)
    u_one = nonlinear_shear(comm=PETSc.COMM_SELF)
    assert np.abs(u_all).max() > 2.9
    assert np.abs(u_all - u_one).max() <= 1e-7 * np.abs(u_one).max()


@pytest.mark.skipif(PETSc.COMM_WORLD.size > 1, reason="starts its own mpirun; run from the 1-rank pass")
def test_three_ranks_agree_with_one(tmp_path):
    u_three = run_on_three_ranks("test_hyperelastic", "nonlinear_shear()", tmp_path / "u3.npy")
    u_one = nonlinear_shear(comm=PETSc.COMM_SELF)
    assert np.abs(u_three - u_one).max() <= 1e-7 * np.abs(u_one).max()


# ---------------------------------------------------------------- locking

def first_piola(f, mu, kappa):
    """P of the continuum energy mu/2 (J^-2/3 tr C - 3) + kappa/2 (J - 1)^2."""
    j = np.linalg.det(f)
    fit = np.linalg.inv(f).transpose(0, 2, 1)
    i1 = np.einsum("nij,nij->n", f, f)
    return (mu * j ** (-2.0 / 3.0))[:, None, None] * (f - i1[:, None, None] / 3.0 * fit) + \
        (kappa * (j - 1.0) * j)[:, None, None] * fit


MMS_SCALE = 0.1


def mms_field(p):
    """u = MMS_SCALE (sin(pi y) sin(pi z), sin(pi z) / 2, 0): F is I plus a strictly upper
    triangular matrix, so J = 1 exactly (no pressure: the isochoric field a locking element
    cannot follow), with shears of ~30 %. Returns (u (n, 3), grad u (n, 3, 3))."""
    s, c = np.sin(np.pi * p), np.cos(np.pi * p)
    u = np.zeros((len(p), 3))
    u[:, 0] = s[:, 1] * s[:, 2]
    u[:, 1] = 0.5 * s[:, 2]
    grad = np.zeros((len(p), 3, 3))
    grad[:, 0, 1] = np.pi * c[:, 1] * s[:, 2]
    grad[:, 0, 2] = np.pi * s[:, 1] * c[:, 2]
    grad[:, 1, 2] = 0.5 * np.pi * c[:, 2]
    return MMS_SCALE * u, MMS_SCALE * grad


def mms_body_force(mu, kappa, step=1e-5):
    """b0 = -Div P(F(X)) of the manufactured field, by central differences of the exact P."""
    def force(p):
        div = np.zeros((len(p), 3))
        for j in range(3):
            d = np.zeros(3)
            d[j] = step
            plus = first_piola(np.eye(3) + mms_field(p + d)[1], mu, kappa)
            minus = first_piola(np.eye(3) + mms_field(p - d)[1], mu, kappa)
            div += (plus[:, :, j] - minus[:, :, j]) / (2 * step)
        return -div
    return force


def mms_l2_error(u, n):
    """Relative L2 error of the trilinear node field u on the n^3 unit-cube grid against mms_field."""
    return l2_error(u, n, lambda p: mms_field(p)[0])


def test_manufactured_gradient_is_the_fields_gradient():
    p = np.random.default_rng(2).uniform(0.1, 0.9, size=(20, 3))
    u, grad = mms_field(p)
    for j in range(3):
        d = np.zeros(3)
        d[j] = 1e-6
        fd = (mms_field(p + d)[0] - mms_field(p - d)[0]) / 2e-6
        assert np.abs(fd - grad[:, :, j]).max() < 1e-7
    assert np.abs(np.linalg.det(np.eye(3) + grad) - 1.0).max() < 1e-14 and np.abs(grad).max() > 0.2


def nonlinear_mms_error(n, poisson):
    mu, kappa = hex8.shear_bulk(1.0, poisson)
    shape = (n, n, n)
    model = VoxelHyperelastic(np.ones(shape), (1.0 / n,) * 3, poisson=poisson)
    model.set_loads(body_force=mms_body_force(mu, kappa))
    exact = mms_field(node_grid(shape, (1.0 / n,) * 3).reshape(-1, 3))[0].reshape(shape_nodes(shape) + (3,))
    with petsc_options(ksp_rtol=1e-11, snes_rtol=1e-10):
        u = model.solve(boundary_nodes(shape), exact)
    model.destroy()
    return mms_l2_error(u, n)


def test_nearly_incompressible_manufactured_solution_does_not_lock():
    """nu = 0.499 (kappa = 500 mu), an isochoric manufactured field (J = 1) with shears of
    ~30 %, its body force from the continuum energy: the L2 error falls at the trilinear
    element's second order and is no larger than at nu = 0.3 (a locking element's grows with
    kappa)."""
    errors = np.array([nonlinear_mms_error(n, 0.499) for n in (4, 8)])
    order = np.log2(errors[0] / errors[1])
    assert order > 1.85, errors
    assert errors[1] < 2.0 * nonlinear_mms_error(8, 0.3), errors


# ---------------------------------------------------------------- inversion

def test_a_plan_that_inverts_tissue_is_refused_with_its_location():
    """A bone plate pushed down through the 4 mm of tissue it rests on: no state with J > 0
    exists beyond; the solve fails naming where, and returns nothing."""
    shape, spacing = (4, 4, 4), (1.0, 1.0, 1.0)
    young = np.full(shape, 10.0)
    prescribed = np.zeros(shape_nodes(shape), dtype=bool)
    prescribed[0] = prescribed[-1] = True
    values = np.zeros(shape_nodes(shape) + (3,))
    values[-1, :, :, 2] = -5.0
    model = VoxelHyperelastic(young, spacing, poisson=0.45)
    try:
        with petsc_options(ksp_rtol=1e-8), pytest.raises(NumericalError, match=r"x, y, z = \[|J") as err:
            model.solve(prescribed, values)
        assert "mm" in str(err.value) and "of the plan" in str(err.value)
        assert err.type is InversionError or "smallest J" in str(err.value)
    finally:
        model.destroy()


# ---------------------------------------------------------------- the job

def test_simulate_neo_hookean_writes_strain_j_and_newton_history(model_path, tmp_path, comm):
    """`simulate --model volume --material neo-hookean` on the phantom: the result has the
    schema's datasets (Green strain, J per element, each step's Newton history), J > 0 in
    every element of the equations, and a skin close to, but not the same as, the linear one."""
    import h5py
    from test_volume import PHANTOM_PLAN

    from facepetsc import cli
    from facepetsc.results import ResultFile
    plan = tmp_path / "plan.toml"
    plan.write_text(PHANTOM_PLAN.format(t=[0.0, -4.0, 0.0]).replace("[boundary]", "[loading]\nsteps = 2\n[boundary]"))
    skins = {}
    for material in ("linear", "neo-hookean"):
        out = tmp_path / f"{material}.h5"
        if comm is not None:
            out = type(tmp_path)(comm.bcast(str(out), root=0))
        assert cli.main(["simulate", model_path, "--plan", str(plan), "--model", "volume", "--voxel-mm", "4",
                         "--material", material, "--out", str(out), "-ksp_rtol", "1e-8"]) == 0
        with ResultFile(str(out)) as r:
            skins[material] = r.step()["displacement"]
        with h5py.File(str(out)) as h5:
            strain, jbar = h5["volume/green_strain"][()], h5["volume/jacobian"][()]
            element = h5["volume/element"][()].astype(bool)
            assert strain.shape == element.shape + (6,) and jbar.shape == element.shape
            assert np.abs(strain[element]).max() > 1e-3 and np.all(strain[~element] == 0)
            if material == "neo-hookean":
                assert h5.attrs["parameters"] is not None
                for k in (1, 2):
                    history = h5[f"steps/{k:04d}/newton_history"][()]
                    assert history.shape[1] == 4 and history[-1, 3] == 1.0
                    assert history[-1, 2] < 1e-6 * history[:, 2].max()
                    assert h5[f"steps/{k:04d}"].attrs["min_j"] > 0.0
                assert np.all(jbar[element] > 0.0)
            else:
                assert "newton_history" not in h5["steps/0001"]
    diff = np.linalg.norm(skins["neo-hookean"] - skins["linear"], axis=1)
    assert 1e-3 < diff.max() < 0.5 * np.linalg.norm(skins["linear"], axis=1).max(), diff.max()


def test_slip_teeth_small_move_is_the_linear_answer(model_path):
    """--teeth slip in the nonlinear model (its penalty force and tangent): a 0.05 mm advance of
    the phantom's lower bone gives the skin of the linear model on the same elements (the
    nonlinear scene leaves out the elements bridging two bones) to O(move^2); the scene's
    bridging elements are counted, and leaving them in changes the answer."""
    from test_volume import phantom_scene

    from facepetsc.schema import read_model
    model = read_model(model_path)
    skull = model["skull/vertices"][model["skull/hit"].astype(bool)]
    teeth = skull[(skull[:, 2] > 66.0) & (skull[:, 2] < 80.0)]
    scene, _ = phantom_scene(model_path, t=(0.0, -0.05, 0.0), teeth="slip", teeth_points=teeth,
                             material="neo-hookean")
    assert scene.slip_node.sum() > 10 and scene.bridging > 0
    with petsc_options(ksp_rtol=1e-10, snes_rtol=1e-10):
        _, skin = scene.solve(1.0)
        values = scene.prescribed_values(1.0)
        linear = VoxelElasticity(scene.young, (scene.h,) * 3, scene.lo, poisson=0.45)
        linear.set_loads(slip_normals=scene.slip_normals)
        u_linear = linear.solve(scene.prescribed, values, slip_values=values)
    linear.destroy()
    skin_linear = scene.skin_displacement(u_linear)
    scene.destroy()
    scale = np.abs(skin_linear).max()
    assert scale > 0.02
    assert np.abs(skin - skin_linear).max() < 2e-3 * scale
    full, _ = phantom_scene(model_path, t=(0.0, -0.05, 0.0), teeth="slip", teeth_points=teeth)
    with petsc_options(ksp_rtol=1e-10):
        _, skin_full = full.solve(1.0)
    full.destroy()
    assert np.abs(skin_full - skin_linear).max() > 1e-2 * scale

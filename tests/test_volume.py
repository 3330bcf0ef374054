"""The volumetric reference: the hex8 element, the distributed voxel solver
and the model built from tissue labels and a plan."""
import os

import numpy as np
import pytest
from petsc4py import PETSc
from petsc_testing import petsc_options, run_on_three_ranks

from facepetsc import hex8
from facepetsc.errors import InputError, NumericalError
from facepetsc.solvers.volume.elasticity import VoxelElasticity


@pytest.fixture(autouse=True)
def no_surface_solver_defaults():
    """Solver-type options another test of the same process may have left in the
    global database (the surface model once wrote its preonly + Cholesky defaults
    there) would turn these CG + GAMG solves into something else."""
    opts = PETSc.Options()
    for key in ("ksp_type", "pc_type", "pc_factor_mat_solver_type", "mat_mumps_icntl_7"):
        if opts.hasName(key):
            opts.delValue(key)
    yield


def node_grid(shape, spacing, origin=(0.0, 0.0, 0.0)):
    """Node coordinates (nnz, nny, nnx, 3) in (x, y, z) of an element grid."""
    nz, ny, nx = (n + 1 for n in shape)
    k, j, i = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    return np.stack([i, j, k], axis=-1) * np.asarray(spacing) + np.asarray(origin)


def boundary_nodes(shape):
    mask = np.ones(tuple(n + 1 for n in shape), dtype=bool)
    mask[1:-1, 1:-1, 1:-1] = False
    return mask


# ---------------------------------------------------------------- element


@pytest.mark.parametrize("full", [False, True], ids=["reduced", "full"])
def test_element_has_exactly_the_rigid_modes_as_kernel(full):
    k_dev, k_vol = hex8.reference_matrices((1.0, 1.5, 0.7), full)
    mu, kappa = hex8.shear_bulk(3.0, 0.45)
    ev = np.linalg.eigvalsh(mu * k_dev + kappa * k_vol)
    assert np.sum(ev < 1e-10 * ev.max()) == 6
    x = hex8.CORNERS * np.array([1.0, 1.5, 0.7])
    rotation = np.array([[0.0, -1.0, 2.0], [1.0, 0.0, -0.5], [-2.0, 0.5, 0.0]])
    u = (x @ rotation.T + [0.3, -1.0, 2.0]).ravel()
    assert np.abs((mu * k_dev + kappa * k_vol) @ u).max() < 1e-12 * ev.max()


def test_element_energy_of_a_uniform_strain():
    h = np.array([1.0, 2.0, 3.0])
    grad = np.random.default_rng(1).normal(size=(3, 3))
    u = (hex8.CORNERS * h) @ grad.T
    eps = 0.5 * (grad + grad.T)
    dev = eps - np.trace(eps) / 3 * np.eye(3)
    k_dev, k_vol = hex8.reference_matrices(h)
    volume = np.prod(h)
    assert np.isclose(u.ravel() @ k_dev @ u.ravel(), 2 * volume * np.sum(dev * dev))
    assert np.isclose(u.ravel() @ k_vol @ u.ravel(), volume * np.trace(eps) ** 2)


# ---------------------------------------------------------------- solver


def patch_field(grad, shape, spacing):
    return node_grid(shape, spacing) @ grad.T + [0.1, -0.2, 0.3]


def solve_patch(young, spacing, exact, poisson=0.45):
    with petsc_options(ksp_rtol=1e-14):
        model = VoxelElasticity(young, spacing, poisson=poisson)
        u = model.solve(boundary_nodes(young.shape), exact)
    model.destroy()
    return u


def test_patch_test_any_linear_field_homogeneous():
    shape, spacing = (5, 6, 7), (1.0, 1.5, 0.7)
    grad = np.array([[0.01, 0.02, -0.005], [0.0, -0.01, 0.03], [0.02, 0.01, 0.015]])
    exact = patch_field(grad, shape, spacing)
    u = solve_patch(np.full(shape, 7.0), spacing, exact)
    assert np.abs(u - exact).max() < 1e-10 * np.abs(exact).max()


def test_patch_test_heterogeneous_moduli():
    """Layers of random stiffness along z: a linear field solves the continuum
    problem when the stress has no z traction (sigma.e_z = 0, i.e. eps_xz = eps_yz
    = 0, eps_zz = -nu/(1-nu) (eps_xx + eps_yy)), plus any rigid rotation; the
    discrete solution must reproduce it exactly. A linear field whose stress
    jumps across the layers is not a solution, and is not reproduced."""
    shape, spacing, poisson = (6, 5, 7), (1.0, 1.5, 0.7), 0.45
    layers = np.random.default_rng(3).uniform(1.0, 200.0, size=shape[0])
    young = np.broadcast_to(layers[:, None, None], shape).copy()
    exx, eyy, exy = 0.01, -0.02, 0.015
    strain = np.array([[exx, exy, 0.0], [exy, eyy, 0.0], [0.0, 0.0, -poisson / (1 - poisson) * (exx + eyy)]])
    rotation = np.array([[0.0, -0.01, 0.02], [0.01, 0.0, -0.03], [-0.02, 0.03, 0.0]])
    exact = patch_field(strain + rotation, shape, spacing)
    u = solve_patch(young, spacing, exact, poisson)
    assert np.abs(u - exact).max() < 1e-10 * np.abs(exact).max()
    # sensitivity: a z-stretch makes the layers' stress jump: no longer reproduced
    strain[2, 2] += 0.01
    exact = patch_field(strain + rotation, shape, spacing)
    assert np.abs(solve_patch(young, spacing, exact, poisson) - exact).max() > 1e-4


MMS_AMPLITUDE = np.array([1.0, 2.0, -1.0])


def mms_exact(p):
    return np.prod(np.sin(np.pi * p), axis=1)[:, None] * MMS_AMPLITUDE


def mms_force(mu, lam):
    """-div sigma of u = c sin(pi x) sin(pi y) sin(pi z): -(mu lap u + (lam + mu) grad div u)."""
    def force(p):
        s, c = np.sin(np.pi * p), np.cos(np.pi * p)
        phi = np.prod(s, axis=1)
        hess = np.empty((len(p), 3, 3))
        for i in range(3):
            for j in range(3):
                hess[:, i, j] = -phi if i == j else c[:, i] * c[:, j] * s[:, 3 - i - j]
        hess *= np.pi ** 2
        return -(mu * (-3 * np.pi ** 2) * phi[:, None] * MMS_AMPLITUDE + (lam + mu) * hess @ MMS_AMPLITUDE)
    return force


def l2_error(u, n, exact_at=mms_exact):
    """Relative L2 error of the trilinear field u (nodes of an n^3 unit-cube grid) against exact_at(points)."""
    h = 1.0 / n
    offsets, weights = hex8.load_rule((h, h, h), 3)
    values = hex8.shape_values(2 * offsets / h - 1)
    k, j, i = np.meshgrid(np.arange(n), np.arange(n), np.arange(n), indexing="ij")
    ijk = np.stack([i.ravel(), j.ravel(), k.ravel()], axis=1)
    corners = ijk[:, None, :] + hex8.CORNERS
    uh = np.einsum("qa,eac->eqc", values, u[corners[..., 2], corners[..., 1], corners[..., 0]])
    exact = exact_at((ijk[:, None, :] * h + offsets).reshape(-1, 3)).reshape(uh.shape)
    w = weights.sum(axis=1)
    return np.sqrt(np.einsum("q,eqc->", w, (uh - exact) ** 2) / np.einsum("q,eqc->", w, exact ** 2))


def mms_errors(poisson, full_integration, sizes=(4, 8, 16), comm=None):
    mu, kappa = hex8.shear_bulk(1.0, poisson)
    errors = []
    for n in sizes:
        shape = (n, n, n)
        model = VoxelElasticity(np.ones(shape), (1.0 / n,) * 3, poisson=poisson,
                                full_integration=full_integration, comm=comm)
        model.set_loads(body_force=mms_force(mu, hex8.lame_lambda(mu, kappa)))
        with petsc_options(ksp_rtol=1e-10):
            u = model.solve(boundary_nodes(shape), np.zeros(shape_nodes(shape) + (3,)))
        model.destroy()
        errors.append(l2_error(u, n))
    return np.array(errors)


def shape_nodes(shape):
    return tuple(n + 1 for n in shape)


@pytest.mark.parametrize("poisson", [0.3, 0.49])
def test_manufactured_solution_converges_at_second_order(poisson):
    errors = mms_errors(poisson, False)
    orders = np.log2(errors[:-1] / errors[1:])
    assert np.all(orders > 1.9), (errors, orders)
    assert errors[-1] < 5e-3, errors


def test_full_integration_locks_where_reduced_does_not():
    """The guard is needed: at nu = 0.49 the fully integrated element is more than
    twice as wrong and converges below second order; at 0.499 it barely converges,
    while the selectively reduced element keeps second order."""
    reduced, full = mms_errors(0.49, False), mms_errors(0.49, True)
    assert full[-1] > 2.0 * reduced[-1], (reduced, full)
    assert np.log2(full[0] / full[1]) < 1.8, full
    reduced, full = mms_errors(0.499, False, (4, 8)), mms_errors(0.499, True, (4, 8))
    assert np.log2(reduced[0] / reduced[1]) > 1.9, reduced
    assert np.log2(full[0] / full[1]) < 1.3, full
    assert full[-1] > 2.0 * reduced[-1], (reduced, full)


def layered_block(shape=(8, 9, 10)):
    """Moduli of a tissue block: layers of different stiffness, a hole of air."""
    young = np.ones(shape) * 10.0
    young[:, :, : shape[2] // 3] = 200.0
    young[2:5, 3:6, 4:7] = 0.0
    return young


def hole_nodes(young):
    """Nodes touching no element."""
    touched = np.zeros(shape_nodes(young.shape), dtype=bool)
    solid = young > 0
    for a in hex8.CORNERS:
        touched[a[2]:a[2] + young.shape[0], a[1]:a[1] + young.shape[1], a[0]:a[0] + young.shape[2]] |= solid
    return ~touched


def shear_problem(comm=None, young=None):
    young = layered_block() if young is None else young
    spacing = (2.0, 2.0, 1.5)
    model = VoxelElasticity(young, spacing, poisson=0.45, comm=comm)
    prescribed = hole_nodes(young)
    prescribed[0] = True      # bottom fixed
    prescribed[-1] = True     # top moved
    values = np.zeros(shape_nodes(young.shape) + (3,))
    values[-1] = [1.0, -0.5, 0.3]
    with petsc_options(ksp_rtol=1e-10):
        u = model.solve(prescribed, values)
    model.destroy()
    return u


def test_one_rank_and_all_ranks_agree():
    """Under mpirun -n 2 this compares 2 ranks with 1 (COMM_SELF)."""
    u_all = shear_problem(PETSc.COMM_WORLD)
    u_one = shear_problem(PETSc.COMM_SELF)
    assert np.abs(u_all).max() > 0.1
    assert np.abs(u_all - u_one).max() <= 1e-8 * np.abs(u_one).max()


@pytest.mark.skipif(PETSc.COMM_WORLD.size > 1, reason="starts its own mpirun; run from the 1-rank pass")
def test_three_ranks_agree_with_one(tmp_path):
    u_three = run_on_three_ranks("test_volume", "shear_problem()", tmp_path / "u3.npy")
    u_one = shear_problem(PETSc.COMM_SELF)
    assert np.abs(u_three - u_one).max() <= 1e-8 * np.abs(u_one).max()


def test_stiffer_layer_changes_the_answer():
    """Sensitivity: the moduli decide the field (homogeneous against layered)."""
    layered = shear_problem()
    young = layered_block()
    homogeneous = shear_problem(young=np.where(young > 0, 10.0, 0.0))
    assert np.abs(layered - homogeneous).max() > 0.05


def test_geometric_multigrid_gives_the_same_field():
    with petsc_options(pc_type="mg", pc_mg_levels=2, pc_mg_galerkin="both"):
        young = np.where(layered_block((8, 8, 8)) > 0, 10.0, 0.0)
        u_mg = shear_problem(young=young)
    u_gamg = shear_problem(young=young)
    assert np.abs(u_mg - u_gamg).max() <= 1e-7 * np.abs(u_gamg).max()


@pytest.mark.parametrize("penalty, tolerance", [(1e4, 1e-3), (None, 0.01 * 0.2)], ids=["1e4", "default"])
def test_slip_prescribes_only_the_normal_component(penalty, tolerance):
    """A block on a plane z = 0 that slips: pushed tangentially at its top, its
    bottom slides (tangential motion), but keeps the prescribed normal motion
    (to ~1/penalty of it: the default meets it to 1 %)."""
    shape, spacing = (4, 5, 5), (1.0, 1.0, 1.0)
    extra = {} if penalty is None else {"slip_penalty": penalty}
    model = VoxelElasticity(np.ones(shape), spacing, poisson=0.3, **extra)
    normals = np.zeros(shape_nodes(shape) + (3,))
    normals[0] = [0.0, 0.0, 1.0]
    model.set_loads(slip_normals=normals)
    prescribed = np.zeros(shape_nodes(shape), dtype=bool)
    prescribed[-1] = True
    values = np.zeros(shape_nodes(shape) + (3,))
    values[-1] = [1.0, 0.0, 0.0]
    slip_values = np.zeros_like(values)
    slip_values[0] = [5.0, 5.0, -0.2]        # only the normal part (-0.2) counts
    with petsc_options(ksp_rtol=1e-10):
        u = model.solve(prescribed, values, slip_values=slip_values)
    model.destroy()
    bottom = u[0]
    assert np.abs(bottom[..., 2] + 0.2).max() < tolerance
    assert bottom[..., 0].mean() > 0.3       # slides along x with the top
    # bonded (all three components prescribed) the bottom would not move along x
    assert np.abs(bottom[..., 1]).max() < 0.2


def test_a_later_solve_starts_from_the_last_answer_scaled():
    """Load steps of a linear model: twice the move is the last answer doubled, found
    before the first iteration; a move of another shape still converges to a fresh solve's."""
    young = layered_block()
    model = VoxelElasticity(young, (2.0, 2.0, 1.5), poisson=0.45)
    prescribed = hole_nodes(young)
    prescribed[0] = prescribed[-1] = True
    values = np.zeros(shape_nodes(young.shape) + (3,))
    values[-1] = [1.0, -0.5, 0.3]
    with petsc_options(ksp_rtol=1e-8):
        half = model.solve(prescribed, 0.5 * values)
        first_iterations = model.iterations
        full = model.solve(prescribed, values)
        assert first_iterations > 3 and model.iterations == 0
        other = values.copy()
        other[-1] = [-0.3, 0.2, 1.0]
        turned = model.solve(prescribed, other)
        assert model.iterations > 0
    model.destroy()
    fresh = VoxelElasticity(young, (2.0, 2.0, 1.5), poisson=0.45)
    with petsc_options(ksp_rtol=1e-8):
        expected = fresh.solve(prescribed, other)
    fresh.destroy()
    assert np.abs(full - 2.0 * half).max() <= 1e-6 * np.abs(full).max()
    assert np.abs(turned - expected).max() <= 1e-5 * np.abs(expected).max()


def test_zero_load_and_zero_prescription_give_zero():
    young = layered_block()
    model = VoxelElasticity(young, (1.0, 1.0, 1.0))
    prescribed = hole_nodes(young)
    prescribed[0] = True
    u = model.solve(prescribed, np.zeros(shape_nodes(young.shape) + (3,)))
    model.destroy()
    assert np.all(u == 0.0)


# ---------------------------------------------------------------- trouble


def test_unprescribed_empty_nodes_are_refused():
    young = layered_block()
    model = VoxelElasticity(young, (1.0, 1.0, 1.0))
    prescribed = np.zeros(shape_nodes(young.shape), dtype=bool)
    prescribed[0] = True
    with pytest.raises(InputError, match="touch no tissue element"):
        model.solve(prescribed, np.zeros(shape_nodes(young.shape) + (3,)))
    model.destroy()


def test_grid_without_tissue_is_refused():
    with pytest.raises(InputError, match="no tissue"):
        VoxelElasticity(np.zeros((3, 3, 3)), (1.0, 1.0, 1.0))


@pytest.mark.parametrize("poisson", [0.5, -0.1])
def test_bad_poisson_ratio_is_refused(poisson):
    with pytest.raises(InputError, match="Poisson"):
        VoxelElasticity(np.ones((2, 2, 2)), (1.0, 1.0, 1.0), poisson=poisson)


def test_non_convergence_is_reported():
    young = layered_block()
    model = VoxelElasticity(young, (1.0, 1.0, 1.0))
    prescribed = hole_nodes(young)
    prescribed[0] = prescribed[-1] = True
    values = np.zeros(shape_nodes(young.shape) + (3,))
    values[-1] = 1.0
    with petsc_options(pc_type="none", ksp_max_it=3):
        with pytest.raises(NumericalError, match="DIVERGED_MAX_IT"):
            model.solve(prescribed, values)
    model.destroy()


def test_preallocation_is_exact():
    """Counted on the 27-node stencil of tissue elements, the preallocation is the
    pattern: no malloc during assembly, no unused slot, on every rank."""
    young = layered_block()
    model = VoxelElasticity(young, (1.0, 1.0, 1.0))
    prescribed = hole_nodes(young)
    prescribed[0] = True
    prescribed[:, :, -1] = True
    model.solve(prescribed, np.zeros(shape_nodes(young.shape) + (3,)))
    info = model.mat.getInfo()
    assert info["mallocs"] == 0
    assert info["nz_unneeded"] == 0
    assert model.mat.getSize()[0] == model.nfree == 3 * int((~prescribed).sum())
    model.destroy()


# ---------------------------------------------------------------- the model on a phantom CT

from facepetsc import cli  # noqa: E402
from facepetsc.ct_frame import CTFrame  # noqa: E402
from facepetsc.results import ResultFile  # noqa: E402
from facepetsc.schema import read_model  # noqa: E402
from facepetsc.solvers.free_skin import surface_free_vertices  # noqa: E402
from facepetsc.solvers.plan import parse_plan  # noqa: E402
from facepetsc.solvers.volume.scene import LABEL_NAMES, VolumeScene  # noqa: E402
from facepetsc.solvers.volume.simulate import read_labels, slip_teeth_points  # noqa: E402

PHANTOM_PLAN = """
[[segment]]
name = "mandible"
box_min_mm = [0.0, 0.0, 66.0]
box_max_mm = [96.0, 47.5, 96.0]
translation_mm = {t}
[boundary]
margin_mm = 15.0
"""
MODULI = {"dark_fat": 10.0, "bright_fat": 20.0, "muscle": 100.0, "skin": 200.0}


@pytest.fixture(scope="module")
def phantom_model(model_path):
    """The phantom's model, preprocessed once per run (conftest)."""
    return model_path


def phantom_scene(path, t=(0.0, -8.0, 0.0), plan_text=None, comm=None, **kwargs):
    model = read_model(path)
    labels, names = read_labels(path)
    plan = parse_plan(plan_text or PHANTOM_PLAN.format(t=list(t)))
    free = surface_free_vertices(model, plan)
    options = {"voxel_mm": 4.0, "moduli": MODULI, **kwargs}
    return VolumeScene(labels, names, CTFrame.from_attrs(model["attrs"]), plan, model["skin/vertices"], free,
                       comm=comm, **options), free


def solve_scene(scene, fraction=1.0):
    with petsc_options(ksp_rtol=1e-9):
        u, skin = scene.solve(fraction)
    scene.destroy()
    return u, skin


def test_label_volume_is_written_compressed(phantom_model):
    import h5py
    with h5py.File(phantom_model) as h5:
        labels = h5["tissue/labels"]
        assert labels.dtype == np.uint8 and labels.compression == "gzip" and labels.chunks
        assert labels.shape == tuple(h5.attrs["volume_shape"])
        names = [n.decode() for n in h5["tissue/names"][()]]
        assert names == LABEL_NAMES_LIST
        counts = np.bincount(labels[()].ravel(), minlength=len(names))
    # the phantom has air around it, bone, and every soft class
    assert counts[names.index("outside_air")] > 0 and counts[names.index("bone")] > 0
    assert all(counts[names.index(n)] > 0 for n in ("dark_fat", "bright_fat", "muscle", "skin"))


LABEL_NAMES_LIST = list(LABEL_NAMES)


def test_chin_follows_the_advance(phantom_model):
    scene, free = phantom_scene(phantom_model)
    u, skin = solve_scene(scene)
    forward = -skin[:, 1]
    assert forward.max() > 6.0                       # tissue over the moved bone follows it
    assert forward.max() < 8.0 + 1e-6                # and never outruns it
    assert np.abs(skin[~scene.skin_inside]).max() == 0.0


def test_plan_that_moves_nothing_gives_zero(phantom_model):
    scene, _ = phantom_scene(phantom_model, t=(0.0, 0.0, 0.0))
    assert scene.nfree_nodes > 1000
    u, skin = solve_scene(scene)
    assert np.all(u == 0.0) and np.all(skin == 0.0)


def test_translating_all_bone_translates_all_tissue(phantom_model):
    """One segment holding all bone, the cut left free: a rigid translation of
    the whole model, exact to the solver tolerance."""
    plan = PHANTOM_PLAN.format(t=[1.0, -2.0, 0.5]).replace("box_min_mm = [0.0, 0.0, 66.0]",
                                                           "box_min_mm = [-10.0, -10.0, -10.0]")
    plan = plan.replace("box_max_mm = [96.0, 47.5, 96.0]", "box_max_mm = [200.0, 200.0, 200.0]")
    scene, _ = phantom_scene(phantom_model, plan_text=plan, fixed_faces=False, margin_mm=4.0)
    u, skin = solve_scene(scene)
    carried = scene.tissue_node | scene.bone_node
    np.testing.assert_allclose(u[carried], np.broadcast_to([1.0, -2.0, 0.5], u[carried].shape), atol=1e-6)
    inside = scene.skin_inside
    assert inside.sum() > 100
    np.testing.assert_allclose(skin[inside], np.broadcast_to([1.0, -2.0, 0.5], skin[inside].shape), atol=1e-6)


def test_model_one_rank_and_all_ranks_agree(phantom_model):
    s_all, _ = phantom_scene(phantom_model, comm=PETSc.COMM_WORLD)
    s_one, _ = phantom_scene(phantom_model, comm=PETSc.COMM_SELF)
    _, skin_all = solve_scene(s_all)
    _, skin_one = solve_scene(s_one)
    assert np.abs(skin_all - skin_one).max() < 1e-6 * np.abs(skin_one).max()


@pytest.mark.parametrize("change", [{"poisson": 0.3}, {"moduli": {k: 1.0 for k in MODULI}},
                                    {"margin_mm": 30.0}, {"voxel_mm": 3.0}],
                         ids=["poisson", "homogeneous", "margin", "voxel"])
def test_reference_moves_with_its_parameters(phantom_model, change):
    """Sensitivity: each modelling choice moves the skin (measurably, not wildly)."""
    _, base = solve_scene(phantom_scene(phantom_model)[0])
    _, other = solve_scene(phantom_scene(phantom_model, **change)[0])
    diff = np.linalg.norm(base - other, axis=1)
    assert 0.01 < diff.max() < 8.0, diff.max()


def test_slip_at_teeth_frees_the_tangential_motion(phantom_model):
    """Teeth: the bone surface under the lips. Sliding lets the tissue there lag
    behind the forward move (its normal is mostly along the move, so the change
    is in the sideways and vertical components)."""
    model = read_model(phantom_model)
    skull = model["skull/vertices"][model["skull/hit"].astype(bool)]
    teeth = skull[(skull[:, 2] > 66.0) & (skull[:, 2] < 80.0)]
    bonded, _ = phantom_scene(phantom_model)
    _, skin_b = solve_scene(bonded)
    slip, _ = phantom_scene(phantom_model, teeth="slip", teeth_points=teeth)
    assert slip.slip_node.sum() > 10
    _, skin_s = solve_scene(slip)
    assert np.linalg.norm(skin_s - skin_b, axis=1).max() > 0.05


def test_plan_teeth_regions_slip_in_the_volume_too(phantom_model, tmp_path, comm):
    """--teeth slip takes the plan's [[teeth]] regions as the surface model does
    (the phantom's model flags no teeth: without the region it is refused, see
    below): the bone vertices inside the region, and a different answer from
    bonded teeth."""
    model = read_model(phantom_model)
    region = "[[teeth]]\nbox_min_mm = [0.0, 0.0, 66.0]\nbox_max_mm = [96.0, 47.5, 80.0]\n"
    text = PHANTOM_PLAN.format(t=[0.0, -8.0, 0.0]) + region
    bone = np.asarray(model["bone/vertices"], float)
    want = bone[np.all((bone >= [0.0, 0.0, 66.0]) & (bone <= [96.0, 47.5, 80.0]), axis=1)]
    got = slip_teeth_points(model, parse_plan(text))
    assert len(want) > 10 and np.array_equal(got, want)
    plan = tmp_path / "plan.toml"
    plan.write_text(text)
    skins = {}
    for teeth in ("bonded", "slip"):
        out = tmp_path / f"{teeth}.h5"
        if comm is not None:
            out = type(tmp_path)(comm.bcast(str(out), root=0))
        assert cli.main(["simulate", phantom_model, "--plan", str(plan), "--model", "volume", "--voxel-mm", "4",
                         "--teeth", teeth, "--out", str(out), "-ksp_rtol", "1e-9"]) == 0
        with ResultFile(str(out)) as r:
            skins[teeth] = r.step()["displacement"]
    assert np.linalg.norm(skins["slip"] - skins["bonded"], axis=1).max() > 0.05


def test_simulate_volume_writes_a_result_the_outputs_read(phantom_model, tmp_path, comm):
    plan = tmp_path / "plan.toml"
    plan.write_text(PHANTOM_PLAN.format(t=[0.0, -8.0, 0.0]))
    out = tmp_path / "ref.h5"
    if comm is not None:  # rank 0 writes: every rank names its file
        out = type(tmp_path)(comm.bcast(str(out), root=0))
    assert cli.main(["simulate", phantom_model, "--plan", str(plan), "--model", "volume", "--voxel-mm", "4",
                     "--out", str(out)]) == 0
    with ResultFile(str(out)) as r:
        assert r.model_kind == "volume"
        assert r.free is not None and r.free.any()
        step = r.step()
        assert step["displacement"].shape == (r.nv, 3)
        assert -step["displacement"][:, 1].max() < 8.0 + 1e-6 and -step["displacement"][:, 1].min() >= -1.0
    assert os.path.exists(str(out).replace(".h5", "_volume.xdmf"))
    assert cli.main(["inspect", str(out)]) == 0


@pytest.mark.parametrize("args, needle", [
    (["--voxel-mm", "0.5"], "smaller than the CT"),
    (["--poisson", "0.5"], "Poisson"),
    (["--teeth", "slip"], "teeth"),
])
def test_simulate_volume_bad_input_one_line_no_output(phantom_model, tmp_path, capsys, args, needle):
    plan = tmp_path / "plan.toml"
    plan.write_text(PHANTOM_PLAN.format(t=[0.0, -8.0, 0.0]))
    out = tmp_path / "bad.h5"
    code = cli.main(["simulate", phantom_model, "--plan", str(plan), "--model", "volume", "--out", str(out)] + args)
    assert code == 2
    err = capsys.readouterr().err
    if PETSc.COMM_WORLD.rank == 0:
        assert needle in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not out.exists() and not os.path.exists(str(out) + ".partial")


def test_old_model_without_labels_is_refused(phantom_model, tmp_path, capsys):
    import shutil

    import h5py
    old = tmp_path / "old.h5"
    shutil.copy(phantom_model, old)     # every rank has its own tmp_path (conftest)
    with h5py.File(old, "a") as h5:
        del h5["tissue/labels"]
    plan = tmp_path / "plan.toml"
    plan.write_text(PHANTOM_PLAN.format(t=[0.0, -8.0, 0.0]))
    out = tmp_path / "r.h5"
    assert cli.main(["simulate", str(old), "--plan", str(plan), "--model", "volume", "--out", str(out)]) == 2
    assert ("no tissue label volume" in capsys.readouterr().err) == (PETSc.COMM_WORLD.rank == 0)
    assert not out.exists()


def test_region_without_tissue_is_refused():
    labels = np.zeros((20, 20, 20), dtype=np.uint8)
    labels[5:15, 5:15, 5:15] = LABEL_NAMES.index("bone")
    plan = parse_plan(PHANTOM_PLAN.format(t=[0.0, -1.0, 0.0]).replace("66.0", "0.0"))
    frame = CTFrame((1.0, 1.0, 1.0))
    with pytest.raises(InputError, match="no soft tissue"):
        VolumeScene(labels, LABEL_NAMES, frame, plan, np.zeros((3, 3)), np.zeros(3, bool), voxel_mm=2.0)

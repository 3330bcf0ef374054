"""Springs that decide the face: series stiffness through soft tissue only, the
tissue model's block-3 springs (axial + transverse, sliding on teeth), and the
invariants and sensitivities the prediction must show (issue 10)."""
import os

import h5py
import numpy as np
import pytest
from mpi4py import MPI
from petsc4py import PETSc
from petsc_testing import petsc_options

from facepetsc import fem
from facepetsc import mesh as meshlib
from facepetsc.ct_frame import CTFrame
from facepetsc.errors import InputError, NumericalError
from facepetsc.preprocess import springs, tissue
from facepetsc.preprocess.phantom import HU
from facepetsc.results import ResultFile
from facepetsc.schema import read_model
from facepetsc.solvers.options import SCALAR_PREFIX
from facepetsc.solvers.plan import DEFAULT_FORCE_SCALE, parse_plan
from facepetsc.solvers.surface.assembly import FEMSystem
from facepetsc.solvers.surface.scene import Scene
from facepetsc.solvers.surface.simulate import run_simulation
from facepetsc.solvers.surface.spring_system import BlockSpringSolver, spring_blocks, vertex_sums
from facepetsc.solvers.surface.tissue_rays import RAY_DIRECTIONS, cast_rays, class_tables, sphere_directions
from facepetsc.solvers.volume.scene import LABEL_NAMES

MID = np.array([-500.0, -90.0, -10.0, 65.0, 300.0])   # thresholds halfway between the phantom's HU levels

MANDIBLE = """
[[segment]]
name = "mandible"
box_min_mm = {box_min}
box_max_mm = {box_max}
translation_mm = {t}
{extra}
[boundary]
mode = "auto"
margin_mm = {margin}
[material]
alpha = {alpha}
beta = 0.02
[loading]
steps = {steps}
spring_model = "{model}"
{loading}"""


def plan_text(t=(0.0, -8.0, 0.0), steps=1, model="tissue", margin=15.0, alpha=0.01, loading="", extra="",
              whole=False):
    box = ([-1e3] * 3, [1e3] * 3) if whole else ([0.0, 0.0, 66.0], [96.0, 47.5, 96.0])
    return MANDIBLE.format(t=list(t), steps=steps, model=model, margin=1000.0 if whole else margin, alpha=alpha,
                           loading=loading, extra=extra, box_min=box[0], box_max=box[1])


# ---------------------------------------------------------------- series stiffness


def test_series_stiffness_ends_at_the_bone():
    """A spring through skin, dark fat and muscle into bone, and on through
    muscle again: the stiffness counts the soft tissue up to the bone entry
    only, 1/c = (1/l) sum l_h / c_h (layers 0.02 mm-sharp: within 1 %), and the
    length is the distance to the bone entry."""
    h = 0.02
    x = np.arange(0.0, 50.0 + h / 2, h)
    prof = np.select([x < 6.0, x < 16.0, x < 21.0, x < 30.0], [HU["skin"], HU["dark_fat"], HU["muscle"], HU["bone"]],
                     HU["muscle"]).astype(np.float32)
    hu = np.broadcast_to(prof, (3, 3, len(x))).copy()
    sp = np.array([1.0, 1.0, h])
    p0 = np.array([[1.0, 1.0, 1.0], [1.0, 1.0, 1.0]])
    p1 = np.array([[25.0, 1.0, 1.0], [45.0, 1.0, 1.0]])   # ends inside the bone / beyond it, in muscle
    S = tissue.DEFAULT_STIFFNESS
    layers = {"skin": 5.0, "dark_fat": 10.0, "muscle": 5.0}
    want = sum(layers.values()) / sum(length / S[name] for name, length in layers.items())
    got, length = springs.series_stiffness(hu, sp, p0, p1, MID, S, return_length=True)
    np.testing.assert_allclose(got, want, rtol=0.01)
    np.testing.assert_allclose(length, 20.0, atol=2 * h)
    # counting the bone's length (the old integral) would have made it 1.9 times stiffer
    assert want * 24.0 / 20.0 > 1.01 * got[0]


def test_series_stiffness_of_a_spring_starting_in_bone_is_zero():
    hu = np.full((3, 3, 20), HU["bone"], np.float32)
    c, length = springs.series_stiffness(hu, np.ones(3), np.array([[2.0, 1.0, 1.0]]), np.array([[15.0, 1.0, 1.0]]),
                                         MID, tissue.DEFAULT_STIFFNESS, return_length=True)
    assert c[0] == 0.0 and length[0] == 0.0


# ---------------------------------------------------------------- rays through the tissue


def layered_labels(top_mm=10, layers=(("skin", 5), ("dark_fat", 10)), below="bone", shape=(64, 121, 121)):
    """Label volume (1 mm voxels) in z-layers: outside air, then `layers`, then `below`."""
    names = list(LABEL_NAMES)
    lab = np.full(shape, names.index("outside_air"), np.uint8)
    z = top_mm
    for name, thick in layers:
        lab[z:z + thick] = names.index(name)
        z += thick
    lab[z:] = names.index(below)
    return lab, names, np.array([tissue.DEFAULT_STIFFNESS.get(n, 0.0) if n != "bone" else np.inf for n in names])


def test_rays_through_a_flat_layer_match_the_analytic_springs():
    """Skin 5 mm over dark fat 10 mm over bone, rays in a 60 degree cone from
    the skin: each ray's soft length is h / cos(theta), its series stiffness
    the layers' harmonic mean, and the vertex's ray stiffness mean(c / l) is
    c <cos> / h (within 1 %, 0.1 mm march)."""
    lab, names, stiff = layered_labels()
    frame = CTFrame(np.ones(3))
    origin = np.array([[60.0, 60.0, 9.55]])           # the skin's top face: voxel 10 starts at 9.5 mm
    r = cast_rays(lab, frame, class_tables(names, stiff), origin, np.array([[0.0, 0.0, 1.0]]), 60.0, 80.0,
                  step_mm=0.1)
    skin, fat = 14.5 - 9.55, 10.0                   # mm along the normal
    h = skin + fat
    c = h / (skin / 200.0 + fat / 10.0)
    assert len(r["cos"]) == np.sum(sphere_directions(RAY_DIRECTIONS)[:, 2] >= 0.5) > 40
    np.testing.assert_allclose(r["length"], h / r["cos"], atol=0.15)
    np.testing.assert_allclose(r["stiffness"], c, rtol=0.01)
    np.testing.assert_allclose(np.mean(r["stiffness"] / r["length"]), c * np.mean(r["cos"]) / h, rtol=0.01)
    np.testing.assert_allclose(r["point"][:, 2], 24.6, atol=0.1)   # the first sample in bone
    np.testing.assert_allclose(r["direction"][:, 2], r["cos"])


def test_rays_that_leave_the_body_or_the_reach_are_no_springs():
    tables = lambda names, stiff: class_tables(names, stiff)  # noqa: E731
    frame, origin, down = CTFrame(np.ones(3)), np.array([[60.0, 60.0, 9.55]]), np.array([[0.0, 0.0, 1.0]])
    lab, names, stiff = layered_labels(below="outside_air")        # skin and fat, then air again: no bone
    assert len(cast_rays(lab, frame, tables(names, stiff), origin, down, 60.0, 80.0)["vertex"]) == 0
    lab, names, stiff = layered_labels()
    assert len(cast_rays(lab, frame, tables(names, stiff), origin, down, 60.0, 12.0)["vertex"]) == 0  # bone at 15 mm
    assert len(cast_rays(lab, frame, tables(names, stiff), origin, down, 60.0, 16.0)["vertex"]) > 0


@pytest.mark.parametrize("key, value", [("ray_share", 1.5), ("ray_share", -0.1), ("ray_half_angle_deg", 0.0),
                                        ("ray_half_angle_deg", 91.0), ("ray_reach_mm", 0.0), ("ray_reach_mm", 1e4)])
def test_bad_ray_keys_are_one_line_errors(key, value):
    with pytest.raises(InputError, match=f"loading.{key} must be in"):
        parse_plan(plan_text(loading=f"{key} = {value}"))


# ---------------------------------------------------------------- the block-3 springs


def test_spring_blocks_axial_transverse_and_sliding():
    s = np.array([[0.0, 1.0, 0.0], [0.0, 0.6, 0.8]])
    b = spring_blocks(s, np.array([2.0, 3.0]), 0.25, sliding=np.array([False, True]),
                      normal=np.array([[0, 0, 0], [1.0, 0.0, 0.0]]))
    np.testing.assert_allclose(b[0] @ [0, 1, 0], [0, 2, 0])          # axial: k
    np.testing.assert_allclose(b[0] @ [1, 0, 0], [0.5, 0, 0])        # transverse: tau k
    np.testing.assert_allclose(b[1] @ [0, 0.6, 0.8], 0.0, atol=1e-15)  # sliding: nothing along the tooth
    np.testing.assert_allclose(b[1] @ [1, 0, 0], [3, 0, 0])          # only along its normal


def _global_matrix(system):
    """The free-DOF scalar matrix on every rank (small systems only)."""
    ai, aj, av = system.mat.getValuesCSR()
    rows = np.repeat(np.arange(system.rstart, system.rend), np.diff(ai))
    parts = system.mpicomm.allgather((rows, aj, av))
    dense = np.zeros((system.nfree, system.nfree))
    for r, c, v in parts:
        np.add.at(dense, (r, c), v)
    return dense


def _random_block_system(comm, seed=3, few_every=None, bending=(1.0, 2.0, 1.0), **options):
    """A small plate with random anisotropic spring blocks at every vertex (tau 0.2,
    k in [0.5, 2]); with `few_every` = n, every n-th vertex on a stiff, nearly
    rank-one block instead (k 1000, tau 0.01: springs that mostly slide) and the
    others nearly isotropic (tau 0.5). PETSc `options` while the solver is made:
    (system, solver, S, shift, f)."""
    points, tris = meshlib.refine_red(*meshlib.unit_square_symmetric(), 2)
    dm = fem.DofMap(points, tris)
    bv, _ = dm.boundary()
    system = FEMSystem(points, tris, dm.vertex_dofs(bv[:3]), comm=comm, dofmap=dm, options_prefix=SCALAR_PREFIX)
    rng = np.random.default_rng(seed)
    nv = dm.nv
    dirs = rng.normal(size=(nv, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    k, tau = rng.uniform(0.5, 2.0, nv), 0.2
    if few_every:
        few = np.arange(nv) % few_every == 0
        k, tau = np.where(few, 1000.0, k), np.where(few, 0.01, 0.5)
    blocks = spring_blocks(dirs, k, tau)
    S, _ = vertex_sums(np.arange(nv), blocks, np.zeros((nv, 3)), nv)
    shift = np.trace(S, axis1=1, axis2=2) / 3
    ns = np.zeros(dm.ndof)
    ns[0:3 * nv:3] = shift
    system.assemble((0.0, 0.0, 0.0), bending, nodal_stiffness=ns)
    with petsc_options(**options):
        solver = BlockSpringSolver(system)
    solver.set_blocks(S, shift)
    return system, solver, S, shift, rng.normal(size=(dm.ndof, 3))


def test_block_solver_equals_a_dense_solve(comm):
    """(K (x) I + S) d = f by CG with the scalar preconditioner against numpy's
    dense solve of the same 3N system, anisotropic random blocks."""
    system, solver, S, shift, f = _random_block_system(comm)
    solver.ksp.setTolerances(rtol=1e-10)  # the default (1e-5) is for displacements in mm
    nv = system.dofmap.nv
    x = system.full_vector(solver.solve(system.owned_rows(f)))
    P = _global_matrix(system)
    A = np.kron(P, np.eye(3))
    free = system.free_dofs
    for k, g in enumerate(free):
        if g < 3 * nv and g % 3 == 0:
            A[3 * k:3 * k + 3, 3 * k:3 * k + 3] += S[g // 3] - shift[g // 3] * np.eye(3)
    want = np.linalg.solve(A, f[free].ravel()).reshape(-1, 3)
    np.testing.assert_allclose(x[free], want, rtol=0, atol=1e-7 * np.abs(want).max())
    assert 1 < solver.iterations < 60
    solver.destroy()
    system.destroy()


def test_anisotropic_vertices_solved_exactly_cut_the_iterations(comm):
    """The second level (the nearly rank-one vertices' value DOFs, solved exactly)
    leaves the answer as it is and takes fewer CG iterations than without it
    (-facepetsc_spring_local_ratio 0); its preconditioner stays symmetric positive definite."""
    answers, counts, levels = {}, {}, {}
    for ratio in ("0", "0.1"):
        # a soft plate, a few stiff nearly rank-one vertices
        system, solver, _, _, f = _random_block_system(comm, seed=5, few_every=7, bending=(0.01, 0.02, 0.01),
                                                       facepetsc_spring_local_ratio=ratio)
        solver.ksp.setTolerances(rtol=1e-10)
        answers[ratio] = system.full_vector(solver.solve(system.owned_rows(f)))
        counts[ratio] = solver.iterations
        levels[ratio] = solver.local
        if ratio == "0.1":
            x, y = solver.mat.createVecs()
            u, v, mu, mv = x.duplicate(), x.duplicate(), x.duplicate(), x.duplicate()
            for vec, seed in ((u, 1), (v, 2)):
                vec.array[:] = np.random.default_rng(seed + 10 * system.rank).normal(size=vec.getLocalSize())
            solver.apply_preconditioner(u, mu)
            solver.apply_preconditioner(v, mv)
            assert abs(v.dot(mu) - u.dot(mv)) <= 1e-10 * abs(u.dot(mv))
            assert u.dot(mu) > 0 and v.dot(mv) > 0
            for vec in (x, y, u, v, mu, mv):
                vec.destroy()
        solver.destroy()
        system.destroy()
    assert levels["0"] is None and levels["0.1"] is not None and levels["0.1"].m > 0
    scale = np.abs(answers["0"]).max()
    np.testing.assert_allclose(answers["0.1"], answers["0"], rtol=0, atol=1e-7 * scale)
    assert counts["0.1"] <= 0.8 * counts["0"]


def test_block_solver_tolerance_is_the_users(comm):
    """A loose -ksp_rtol on the block CG is obeyed, not refused by the true-residual check
    (which allows 10 x rtol), and costs accuracy in proportion; a true residual
    above that allowance is refused."""
    system, solver, _, _, f = _random_block_system(comm)
    rhs = system.owned_rows(f)
    solutions, counts = {}, {}
    for rtol in (1e-10, 1e-3):
        solver.ksp.setTolerances(rtol=rtol)
        solutions[rtol], counts[rtol] = solver.solve(rhs), solver.iterations
    assert counts[1e-3] < counts[1e-10]
    scale = system.mpicomm.allreduce(float(np.abs(solutions[1e-10]).max()), op=MPI.MAX)
    err = system.mpicomm.allreduce(float(np.abs(solutions[1e-3] - solutions[1e-10]).max()), op=MPI.MAX)
    assert 1e-9 * scale < err < 0.1 * scale
    with pytest.raises(NumericalError, match="relative residual of 1.00e-01"):
        solver._check_residual(0.1, 1.0)  # allowed here: 10 x 1e-3
    solver.destroy()
    system.destroy()


# ---------------------------------------------------------------- on the phantom


@pytest.fixture(scope="module")
def model(model_path):
    return read_model(model_path)


@pytest.fixture(scope="module")
def cylinder_model(phantom_ct):
    """The session phantom on the cylinder chart (the default before issue 25), 1500 triangles:
    each rank its own copy, beside its own phantom."""
    from facepetsc import cli
    path = os.path.join(os.path.dirname(phantom_ct), "model_cylinder.h5")
    if not os.path.exists(path):
        assert cli.main(["preprocess", phantom_ct, "--out", path, "--triangles", "1500", "--chart", "cylinder",
                         "-q"]) == 0
    return read_model(path)


def solve(model, text, comm=None):
    """All steps in memory: (scene, skin displacement (nv, 3) after the last step, infos)."""
    scene = Scene(model, parse_plan(text), comm=comm)
    steps = list(scene.steps())
    scene.close()
    return scene, steps[-1].skin_displacement, [step.info for step in steps]


def lag(scene, disp):
    """How far each free skin vertex lags behind its main spring's bone move."""
    bone = scene.skull_at(1.0) - scene.skull0
    return np.linalg.norm(bone - disp, axis=1)[scene.free_vertex & scene.moving_skull]


def test_softer_springs_let_the_skin_lag_behind(model):
    """Halving k_c, or the tissue's stiffness, lets the skin over the moving
    bone lag further behind it (the isotropic springs stiff against the
    surface did not: their skin interpolated the bone whatever k_c)."""
    scene, base, _ = solve(model, plan_text())
    _, half, _ = solve(model, plan_text(loading=f"force_scale = {0.5 * DEFAULT_FORCE_SCALE['tissue']}"))
    softer = dict(model)   # every soft class half as stiff: the springs' c and the table the rays integrate
    softer["springs/stiffness"] = 0.5 * model["springs/stiffness"]
    softer["tissue/stiffness"] = 0.5 * model["tissue/stiffness"]
    _, soft_tissue, _ = solve(softer, plan_text())
    grows = lag(scene, half) - lag(scene, base)
    assert grows.max() > 0.3, grows.max()          # mm, somewhere in the free region
    assert np.median(grows) > 0.0
    np.testing.assert_allclose(soft_tissue, half, rtol=0, atol=1e-6)   # c and k_c enter as a product
    # the old default pinned the skin: halving its k_c changed it by micrometres
    _, c1, _ = solve(model, plan_text(model="coupled", loading="force_scale = 1.0"))
    _, c2, _ = solve(model, plan_text(model="coupled", loading="force_scale = 0.5"))
    assert np.abs(c2 - c1).max() < 0.05 * grows.max()


def test_a_stiffer_surface_resists_and_spreads_the_move(model, cylinder_model, monkeypatch):
    """alpha x 10: the skin, held at the rigid border, follows the moving bone
    less (more lag); held by its main springs and struts alone (no rays and no
    tissue columns, the previous default with the k_c calibrated for it) it
    spreads the move further over bone that stays.
    With rays part of the move reaches that skin through the tissue directly
    (test_rays_carry_the_move_through_the_tissue), and alpha x 10 lowers both
    sides alike (the ratio by 3 %).
    The spread is measured on the cylinder chart's model, the configuration it was
    written for: the capsule chart also meshes the underside of this phantom's
    head, which has no neck, beside the scan's end, and that still skin lags
    under alpha x 10 instead (spread ratio 0.95: 1.05 above the fan's rows,
    0.88 on them)."""
    scene, base, _ = solve(model, plan_text())
    _, stiff, _ = solve(model, plan_text(alpha=0.1))
    assert np.median(lag(scene, stiff)) > np.median(lag(scene, base)) + 0.5
    # and it smooths the move: the displacement jumps less across the free edges
    e = scene.dofmap.edge_vertices
    free = scene.free_vertex[e[:, 0]] & scene.free_vertex[e[:, 1]]
    jump = lambda d: np.linalg.norm(d[e[free, 0]] - d[e[free, 1]], axis=1).mean()  # noqa: E731
    assert jump(stiff) < 0.85 * jump(base), (jump(stiff), jump(base))
    no_rays = "ray_share = 0.0\nforce_scale = 5e-5\npoisson = 0.0"
    scene, base, _ = solve(cylinder_model, plan_text(loading=no_rays))
    _, stiff, _ = solve(cylinder_model, plan_text(alpha=0.1, loading=no_rays))
    still, moving = scene.free_vertex & ~scene.moving_skull, scene.free_vertex & scene.moving_skull
    assert still.sum() > 20
    spread = lambda d: np.linalg.norm(d[still], axis=1).mean() / np.linalg.norm(d[moving], axis=1).mean()  # noqa: E731
    assert spread(stiff) > 1.05 * spread(base)


def test_rays_carry_the_move_through_the_tissue(model):
    """ray_share from 0 (main springs and struts only) to the default: skin over
    bone that stays, beside the moving jaw, sees the jaw through the tissue and
    moves further; skin over the moving jaw sees bone that stays and lags more
    (both as the volumetric reference does, docs/surgery.md)."""
    scene, rays, _ = solve(model, plan_text())
    _, none, _ = solve(model, plan_text(loading="ray_share = 0.0"))
    assert scene.springs.rays is not None
    assert len(np.unique(scene.springs.rays["vertex"])) > 0.9 * scene.free_vertex.sum()
    assert set(np.unique(scene.springs.rays["segment"])) == {-1, 0}       # rays end on moving and on fixed bone
    still = scene.free_vertex & ~scene.moving_skull
    moved = lambda d: np.linalg.norm(d[still], axis=1).mean()  # noqa: E731
    assert moved(rays) > moved(none) + 0.5, (moved(rays), moved(none))
    assert np.median(lag(scene, rays)) > np.median(lag(scene, none)) + 0.5
    # no label volume in the model: no rays, the main springs and struts carry everything
    bare = {k: v for k, v in model.items() if k != "tissue/labels"}
    scene_bare, d_bare, _ = solve(bare, plan_text())
    assert scene_bare.springs.rays is None
    np.testing.assert_allclose(d_bare, none, rtol=0, atol=1e-6)



def test_spring_sums_equal_the_springs_one_by_one(model):
    """The per-vertex sums of the tissue springs (main springs, struts and rays)
    made once at set-up give each step's blocks and loads as summing every
    spring's tangent k_i w B (T(p) - p) does, the main springs' bone ends moved
    as the attachment points are (Scene.skull_at), for a rotating and
    translating segment at several fractions, part of the jaw's springs on teeth."""
    extra = ("rotation_deg = 7.0\nrotation_axis = [1.0, 0.3, 0.0]\nrotation_center_mm = [48.0, 20.0, 80.0]\n"
             "[[teeth]]\nbox_min_mm = [0.0, 0.0, 80.0]\nbox_max_mm = [96.0, 47.5, 96.0]\n")
    scene = Scene(model, parse_plan(plan_text(t=(1.0, -5.0, 2.0), extra=extra)))
    r, ld, nv = scene.springs.rays, scene.plan.loading, len(scene.uv)
    kw = np.random.default_rng(5).uniform(0.5, 2.0, nv)
    sliding = r["teeth"] if r["teeth"].any() else None
    ray_blocks = spring_blocks(-r["direction"], kw[r["vertex"]] * scene.springs.ray_stiffness_per_area(),
                               ld.transverse_ratio, sliding, r["normal"] if sliding is not None else None)
    si, sj = scene.si, scene.sj
    direction = scene.skin0[si] - scene.skull0[sj]
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    teeth = scene.skull_teeth[sj]
    assert teeth.any() and not teeth.all() and sliding is not None and (scene.member[sj] == 0).any()
    main_blocks = spring_blocks(direction, kw[si] * scene.springs.main_stiffness_per_area(), ld.transverse_ratio,
                                teeth, scene.skull_normal[sj])
    seg = scene.plan.segments[0]
    for fraction in (0.25, 1.0):
        end = np.where((r["segment"] == 0)[:, None], seg.transform(r["point"], fraction), r["point"])
        want_S, want_f = vertex_sums(r["vertex"], ray_blocks, np.einsum("nij,nj->ni", ray_blocks, end - r["point"]), nv)
        moved = scene.skull_at(fraction)[sj] - scene.skull0[sj]
        main_S, main_f = vertex_sums(si, main_blocks, np.einsum("nij,nj->ni", main_blocks, moved), nv)
        want_S, want_f = want_S + main_S, want_f + main_f
        got_S, got_f = scene.springs.summed_terms(kw, fraction)
        np.testing.assert_allclose(got_S, want_S, rtol=0, atol=1e-12 * np.abs(want_S).max())
        np.testing.assert_allclose(got_f, want_f, rtol=0, atol=1e-10 * np.abs(want_f).max())
        assert np.abs(main_f).max() > 0 and np.abs(want_f - main_f).max() > 0
    scene.close()


def test_oblique_springs_move_the_skin_sideways_and_vertically(model):
    """A purely forward bone move: the tissue model moves skin in x and z as
    well where springs pull obliquely; the isotropic one cannot."""
    _, tissue_d, _ = solve(model, plan_text())
    _, coupled_d, _ = solve(model, plan_text(model="coupled"))
    assert np.abs(tissue_d[:, 2]).max() > 0.1 and np.abs(tissue_d[:, 0]).max() > 0.05
    assert np.abs(coupled_d[:, [0, 2]]).max() < 1e-9


def test_springs_on_teeth_slide(model):
    """The mandible's attachments named teeth and the jaw moved along its
    front surface (vertically): sliding springs transmit less of it."""
    teeth = "[[teeth]]\nbox_min_mm = [0.0, 0.0, 66.0]\nbox_max_mm = [96.0, 47.5, 96.0]\n"
    up = (0.0, 0.0, -4.0)
    scene, tied, _ = solve(model, plan_text(t=up, extra=teeth, loading="sliding_teeth = false"))
    _, sliding, _ = solve(model, plan_text(t=up, extra=teeth))
    front = scene.free_vertex & scene.moving_skull
    assert scene.skull_teeth[front].all()
    assert np.abs(sliding[front, 2]).mean() < 0.8 * np.abs(tied[front, 2]).mean()


def test_step_count_converges(model):
    _, d8, _ = solve(model, plan_text(steps=8))
    _, d16, _ = solve(model, plan_text(steps=16))
    assert np.abs(d8 - d16).max() < 0.05


def test_soft_and_stiff_springs_are_both_solved_not_refused(model):
    """Five decades of k_c: every system is SPD, so every one converges and passes
    the true-residual check (a solvable system is never refused)."""
    for kc in (1e-6, 1e-5, 1e-4, 1e-3, 1e-2):
        _, disp, infos = solve(model, plan_text(loading=f"force_scale = {kc}"))
        assert infos[0]["ksp_reason"] == ["CONVERGED_RTOL"], (kc, infos[0])
        assert np.all(np.isfinite(disp))


def test_later_steps_start_from_the_last_answer_and_keep_the_factor(model):
    """Steps after the first start from the scaled last answer (fewer CG
    iterations) and reuse the first factor by default; refactoring every step
    (-facepetsc_spring_reuse_factor false) gives the same skin to the solver's tolerance."""
    _, kept, infos = solve(model, plan_text(steps=4))
    its = [sum(info["ksp_iterations"]) for info in infos]     # every block solve of the step
    assert max(its[1:]) < its[0], its
    with petsc_options(facepetsc_spring_reuse_factor="false", ksp_rtol=1e-9):
        _, fresh, _ = solve(model, plan_text(steps=4))
    assert np.abs(kept - fresh).max() < 1e-3

def test_whole_skull_translation_moves_the_whole_skin(model):
    t = np.array([1.5, -2.0, 0.5])
    scene, d, infos = solve(model, plan_text(t=tuple(t), whole=True))
    assert scene.free_vertex.all()
    np.testing.assert_allclose(d, np.broadcast_to(t, d.shape), rtol=0, atol=1e-8)
    assert all(r.startswith("CONVERGED") for info in infos for r in info["ksp_reason"])


def test_plan_that_moves_nothing_gives_exactly_zero(model, tmp_path):
    from facepetsc import texture
    moving, _, _ = solve(model, plan_text())
    bc = tmp_path / "bc.png"
    texture.write_rgb(str(bc), texture.bc_template(moving.uv, moving.tris, moving.free_vertex, (400, 800)))
    text = plan_text(t=(0.0, 0.0, 0.0), steps=2).replace('mode = "auto"', f'mode = "map"\nmap = "{bc}"')
    scene, d, _ = solve(model, text)
    assert scene.free_dofs > 1000
    assert np.all(d == 0.0)


def test_one_rank_and_all_ranks_agree(model):
    _, all_ranks, _ = solve(model, plan_text(steps=2), comm=PETSc.COMM_WORLD)
    _, one_rank, _ = solve(model, plan_text(steps=2), comm=PETSc.COMM_SELF)
    assert np.abs(all_ranks - one_rank).max() <= 1e-7 * np.abs(one_rank).max()


def test_result_carries_the_bone_and_its_transforms(model_path, model, tmp_path):
    """result.h5: the bone surface, each bone vertex's segment, and per step the
    segments' transforms that move the bone (CONTRACTS item 4)."""
    plan = tmp_path / "plan.toml"
    plan.write_text(plan_text(t=(0.0, -6.0, 2.0), steps=2))
    out = str(tmp_path / "r.h5")
    run_simulation(model_path, str(plan), out)
    if PETSc.COMM_WORLD.rank != 0:
        return
    with ResultFile(out) as res:
        skull0 = res.dataset("initial/skull")
        step = res.step(2, skull=True)
    with h5py.File(out) as h5:
        bv, seg = h5["bone/vertices"][()], h5["bone/segment"][()]
        assert h5["bone/triangles"].shape == model["bone/triangles"].shape
        T = h5["steps/0002/segment_transforms"][()]
        T1 = h5["steps/0001/segment_transforms"][()]
    np.testing.assert_array_equal(bv, model["bone/vertices"])
    parsed = parse_plan(plan.read_text())
    inside = parsed.segments[0].contains(bv)
    np.testing.assert_array_equal(seg == 0, inside)
    assert T.shape == (1, 4, 4)
    np.testing.assert_allclose(T1[0, :3, 3], [0.0, -3.0, 1.0])
    moved = skull0 @ T[0, :3, :3].T + T[0, :3, 3]
    members = parsed.segments[0].contains(skull0) & model["skull/hit"].astype(bool)
    np.testing.assert_allclose(step["skull"][members], moved[members], atol=1e-12)


def test_default_prediction_against_the_volumetric_reference(model_path, model, tmp_path):
    """The phantom at 4 mm voxels (a small, fast reference): the default tissue
    springs lie within 2 mm RMS of the volumetric model over the free skin and
    much closer than the isotropic springs did. The issue's 1 mm is met against
    the 2 mm reference of the shipped CT (0.95 / 0.53 mm, docs/surgery.md), not
    here: this small phantom's coarse reference is itself 1.1-1.8 mm RMS from
    its 1.5 mm run (2, 3 and 4 mm voxels), so it cannot certify 1 mm."""
    from facepetsc.solvers.volume.simulate import run_volume_simulation
    plan = tmp_path / "plan.toml"
    plan.write_text(plan_text())
    ref, _ = run_volume_simulation(model_path, str(plan), str(tmp_path / "volume.h5"), voxel_mm=4.0)
    scene, tissue_d, _ = solve(model, plan_text())
    _, coupled_d, _ = solve(model, plan_text(model="coupled"))
    free = scene.free_vertex
    rms = lambda d: float(np.sqrt(np.mean(np.sum((d - ref)[free] ** 2, axis=1))))  # noqa: E731
    assert free.sum() > 100
    assert rms(tissue_d) < 2.0, rms(tissue_d)
    assert rms(tissue_d) < 0.75 * rms(coupled_d), (rms(tissue_d), rms(coupled_d))


# ---------------------------------------------------------------- tissue columns (Poisson shortening)

def test_areal_strain_is_zero_for_rigid_moves_and_exact_for_a_stretch():
    """The skin's linearised areal strain (solvers/surface/tissue_columns.py): 2 e at every
    vertex of a plane stretched by e in both directions, e along one, 0 for a translation, and
    0 for an infinitesimal rotation of a curved skin (the phantom's)."""
    from facepetsc.solvers.surface.tissue_columns import areal_strain_operator
    g = np.stack(np.meshgrid(np.linspace(0, 40, 9), np.linspace(0, 30, 7), indexing="ij"), -1).reshape(-1, 2)
    from scipy.spatial import Delaunay
    tris = Delaunay(g).simplices
    pts = np.c_[g, np.zeros(len(g))]
    G = areal_strain_operator(pts, tris)
    e = 0.03
    np.testing.assert_allclose(G @ (e * pts * [1, 1, 0]).ravel(), 2 * e, rtol=0, atol=1e-12)
    np.testing.assert_allclose(G @ (e * pts * [1, 0, 0]).ravel(), e, rtol=0, atol=1e-12)
    np.testing.assert_allclose(G @ np.tile([0.3, -1.0, 2.0], len(pts)), 0.0, rtol=0, atol=1e-12)
    # a normal move of the plane changes its area only to second order
    np.testing.assert_allclose(G @ np.tile([0.0, 0.0, 1.0], len(pts)), 0.0, rtol=0, atol=1e-12)


def test_areal_strain_of_a_rotated_curved_skin_is_zero(model):
    from facepetsc.solvers.surface.tissue_columns import areal_strain_operator
    P, tris = np.asarray(model["skin/vertices"], float), np.asarray(model["mesh/triangles"])
    G = areal_strain_operator(P, tris)
    omega = np.array([0.01, -0.02, 0.005])
    rotation = np.cross(omega, P - P.mean(axis=0))
    stretch = 0.01 * (P - P.mean(axis=0))               # a uniform dilation: areal strain 2 x 0.01
    assert np.abs(G @ rotation.ravel()).max() < 1e-12
    np.testing.assert_allclose(G @ stretch.ravel(), 0.02, rtol=1e-9)


def test_tissue_columns_draw_the_stretched_skin_in(model, monkeypatch):
    """The lower-jaw plan on the phantom: with the columns (nu 0.45) skin the move stretches is
    drawn inwards against the springs alone (nu 0), by about p h eps where the springs dominate;
    a softer Poisson ratio draws it in less; the coupled system is one Krylov solve (GMRES, its
    load in the operator) of a few iterations more than the springs alone; nu 0 is the springs
    alone exactly (no columns built, CG)."""
    from facepetsc.solvers.surface.tissue_columns import areal_strain_operator
    scene, with_columns, infos = solve(model, plan_text())
    cols = scene.springs.columns
    assert cols is not None
    results = {}
    for nu in (0.3, 0.0):
        s, results[nu], alone = solve(model, plan_text(loading=f"poisson = {nu}"))
    assert s.springs.columns is None
    # one solve each; the columns cost iterations, not solves
    assert len(infos[0]["ksp_iterations"]) == len(alone[0]["ksp_iterations"]) == 1
    assert alone[0]["ksp_iterations"][0] <= infos[0]["ksp_iterations"][0] < 3 * alone[0]["ksp_iterations"][0] + 5
    n = np.asarray(model["skin/normals"], float)
    eps = areal_strain_operator(scene.skin0, scene.tris) @ results[0.0].ravel()
    stretched = scene.free_vertex & (eps > 0.02)
    assert stretched.sum() > 10
    inward = lambda d: -np.sum((d - results[0.0]) * n, axis=1)[stretched]  # noqa: E731
    assert np.median(inward(with_columns)) > 0.05, np.median(inward(with_columns))
    assert np.median(inward(with_columns)) > 1.2 * np.median(inward(results[0.3]))
    # a rigid move of everything still moves the skin rigidly (test_whole_skull_translation...) and the
    # columns never act off the free skin
    assert np.all(with_columns[~scene.free_vertex] == 0.0)


def test_tissue_columns_that_do_not_converge_are_reported(model):
    """A coupled solve stopped before it converges (-ksp_max_it 2) is a NumericalError naming the
    system with the tissue columns, not an answer."""
    with petsc_options(ksp_max_it=2):
        with pytest.raises(NumericalError, match="with the tissue columns did not converge"):
            solve(model, plan_text())


def test_tissue_columns_equal_a_direct_solve_of_the_coupled_system(model, comm):
    """The coupled system (P (x) I_3 + S - s_bar I - L) d = f, L the columns' load, recorded from the
    phantom's lower-jaw step and solved by SciPy's SuperLU (the load assembled as a matrix from the
    columns' parts, no PETSc, no Krylov): GMRES's answer within 1e-4 mm on 1 and 2 ranks, and the
    springs alone (the same system without L) more than 0.01 mm away (the load matters)."""
    from test_speed_invariants import Recorder, direct_block_solve
    scene = Scene(model, parse_plan(plan_text()), comm=comm)
    rec = Recorder(scene.springs)
    list(scene.steps())
    scene.close()
    step = rec.steps[0]
    assert step["columns"] is not None
    exact = direct_block_solve(step)
    alone = direct_block_solve(dict(step, columns=None))
    assert np.abs(exact).max() > 1.0
    err = np.abs(step["x"] - exact).max()
    assert err < 1e-4, err
    assert np.abs(alone - exact).max() > 0.01


def test_tissue_columns_that_feed_back_on_themselves_are_reported(model, monkeypatch):
    """Columns whose Poisson shortening is made 40 times stronger (their factor p h) feed back on
    themselves: GMRES still solves the system (its residual passes), but the columns' load then
    supplies more than COLUMN_ENERGY_LIMIT of the energy the springs and the skin store, and the
    amplified answer is a NumericalError, not a prediction (on the shipped CT a 5 mm plan at 10x the
    default k_c, ray_share 0.5, gave 155 mm before the check). The real factor passes on the same plan."""
    from facepetsc.solvers.surface.springs import TissueSprings
    real = TissueSprings.tissue_columns

    def stronger(self, model_):
        cols = real(self, model_)
        cols.factor = 40.0 * cols.factor
        return cols

    _, disp, _ = solve(model, plan_text())
    assert np.linalg.norm(disp, axis=1).max() < 9.0       # an 8 mm plan: no amplified mode
    monkeypatch.setattr(TissueSprings, "tissue_columns", stronger)
    with pytest.raises(NumericalError, match="feeds back on itself"):
        solve(model, plan_text())

"""What keeps the neo-Hookean voxel model's Newton going where the plan is hard
(solvers/volume/hyperelastic.py, scene.py): the retry of an increment whose linear solve meets
an indefinite tangent (-facepetsc_newton_retry), and the thin tissue layers between two bones
moving against each other that the scene leaves out (-facepetsc_bridge_shear)."""
import numpy as np
import pytest
from petsc4py import PETSc
from petsc_testing import petsc_options

from facepetsc.solvers.volume.hyperelastic import VoxelHyperelastic, project_psd

COLUMN = (12, 2, 2)      # voxels along z, y, x: a slender column, clamped at both ends


@pytest.fixture(autouse=True)
def no_solver_defaults_left():
    opts = PETSc.Options()
    for key in ("ksp_type", "pc_type", "pc_factor_mat_solver_type", "snes_type", "facepetsc_newton_retry",
                "facepetsc_bridge_shear", "facepetsc_increment_voxels", "facepetsc_newton_predictor",
                "facepetsc_newton_retry_after", "facepetsc_newton_retry_max_it", "facepetsc_newton_retry_ksp_max_it"):
        if opts.hasName(key):
            opts.delValue(key)
    yield


def test_projection_keeps_a_semidefinite_tangent_and_clears_negative_curvature():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(4, 24, 24))
    spd = np.matmul(a, a.transpose(0, 2, 1))
    assert np.allclose(project_psd(spd), spd, atol=1e-10 * np.abs(spd).max())
    sym = a + a.transpose(0, 2, 1)
    assert np.linalg.eigvalsh(sym).min() < -1.0                      # indefinite
    projected = project_psd(sym)
    assert np.linalg.eigvalsh(projected).min() > -1e-10 * np.abs(sym).max()
    assert np.allclose(projected, projected.transpose(0, 2, 1))
    # the positive part is untouched: the two differ by the negative part only
    w, v = np.linalg.eigh(sym)
    negative = np.matmul(v * np.minimum(w, 0.0)[:, None, :], v.transpose(0, 2, 1))
    assert np.allclose(sym - projected, negative, atol=1e-10 * np.abs(sym).max())


def compressed_column(press, **options):
    """The column (one stiffer voxel off its axis, an imperfection) shortened by `press` of its
    length in one plan step: (node displacement, the model's load-increment history)."""
    nodes = tuple(n + 1 for n in COLUMN)
    prescribed = np.zeros(nodes, dtype=bool)
    prescribed[0] = prescribed[-1] = True
    values = np.zeros(nodes + (3,))
    values[-1, ..., 2] = -press * COLUMN[0]
    young = np.ones(COLUMN)
    young[5, :, 0] = 1.2
    with petsc_options(snes_rtol=1e-10, ksp_rtol=1e-10, **options):
        model = VoxelHyperelastic(young, (1.0, 1.0, 1.0), poisson=0.45, comm=PETSc.COMM_WORLD)
        u = model.solve_path(prescribed, lambda f: f * values, 0.0, 1.0)
        history = list(model.history)
    model.destroy()
    return u, history


def test_an_indefinite_tangent_is_retried_with_minres_instead_of_halving_the_increment():
    """A column shortened by 8 % in one increment: CG meets an indefinite tangent in Newton's
    first iteration (DIVERGED_LINEAR_SOLVE). With the retry taken at once
    (-facepetsc_newton_retry_after 0; MINRES on the tangent, GAMG on its positive semi-definite
    projection) the same increment converges and the history says so (a record with tangent
    'minres', accepted, at the full fraction: no cut); with -facepetsc_newton_retry none, and by
    default (the retry after two cuts), the increment is halved instead. Every answer equals the
    same equations solved with a direct linear solver (which an indefinite tangent does not stop)."""
    direct = {"ksp_type": "preonly", "pc_type": "lu"}
    if PETSc.COMM_WORLD.size > 1:
        direct["pc_factor_mat_solver_type"] = "mumps"
    u_lu, h_lu = compressed_column(0.08, **direct)
    assert all(r["accepted"] for r in h_lu)
    assert np.abs(u_lu[..., :2]).max() > 0.01              # the imperfection bends it: not a 1-D problem
    u_retry, h_retry = compressed_column(0.08, facepetsc_newton_retry_after=0)
    first = h_retry[0]
    assert first["reason"] == "DIVERGED_LINEAR_SOLVE" and first["tangent"] == "exact" and not first["accepted"]
    retried = [r for r in h_retry if r["tangent"] == "minres"]
    assert retried and all(r["accepted"] and r["reason"].startswith("CONVERGED") for r in retried)
    assert retried[0]["fraction"] == first["fraction"]        # the same increment, not a halved one
    assert all(r["fraction"] == 1.0 for r in h_retry) and h_retry[-1]["accepted"]     # one increment (< 1 voxel)
    u_none, h_none = compressed_column(0.08, facepetsc_newton_retry="none")
    assert not any(r["tangent"] != "exact" for r in h_none)
    assert h_none[0]["reason"] == "DIVERGED_LINEAR_SOLVE" and h_none[1]["fraction"] == 0.5 * h_none[0]["fraction"]
    # the default: halve first, the retry only after 2 cuts (here the halved increments converge)
    u_default, h_default = compressed_column(0.08)
    assert [r["fraction"] for r in h_default] == [r["fraction"] for r in h_none]
    scale = np.abs(u_lu).max()
    for u in (u_retry, u_none, u_default):
        assert np.abs(u - u_lu).max() < 1e-6 * scale


def test_a_retry_that_runs_out_of_its_budget_halves_the_increment():
    """The retry's own limits: the 8 % column's MINRES retry needs more than 2 Newton iterations
    and more than 150 Krylov iterations in all. Capped at 2 Newton iterations
    (-facepetsc_newton_retry_max_it 2) it ends DIVERGED_MAX_IT after 2 and the increment is
    halved; with 3 or 150 Krylov iterations in all (-facepetsc_newton_retry_ksp_max_it; 150:
    after a Newton iteration or more, a linear solve runs out of what is left) it ends
    DIVERGED_LINEAR_SOLVE within them and the increment is halved. The exact Newton after it has its own
    limits back (the full increment's second half takes more than 2 Newton iterations and
    converges), and the answer is the direct solver's; a limit of 0 is refused."""
    from facepetsc.errors import InputError
    direct = {"ksp_type": "preonly", "pc_type": "lu"}
    if PETSc.COMM_WORLD.size > 1:
        direct["pc_factor_mat_solver_type"] = "mumps"
    u_lu, _ = compressed_column(0.08, **direct)
    _, h_free = compressed_column(0.08, facepetsc_newton_retry_after=0)
    free = [r for r in h_free if r["tangent"] == "minres"]
    assert len(free) == 1 and free[0]["accepted"] and free[0]["iterations"] > 2 and free[0]["ksp_iterations"] > 150
    for cap, reason in (({"facepetsc_newton_retry_max_it": 2}, "DIVERGED_MAX_IT"),
                        ({"facepetsc_newton_retry_ksp_max_it": 3}, "DIVERGED_LINEAR_SOLVE"),
                        ({"facepetsc_newton_retry_ksp_max_it": 150}, "DIVERGED_LINEAR_SOLVE")):
        u, h = compressed_column(0.08, facepetsc_newton_retry_after=0, **cap)
        retried = [i for i, r in enumerate(h) if r["tangent"] == "minres"]
        assert retried == [1], h
        r = h[1]
        assert r["reason"] == reason and not r["accepted"] and r["fraction"] == 1.0
        if "facepetsc_newton_retry_max_it" in cap:
            assert r["iterations"] == 2
        else:       # the budget is the retry's total: Newton iterations done, then a solve runs out of it
            assert r["ksp_iterations"] <= cap["facepetsc_newton_retry_ksp_max_it"]
            assert r["iterations"] >= (1 if cap["facepetsc_newton_retry_ksp_max_it"] > 100 else 0)
        assert h[2]["fraction"] == 0.5 and h[2]["tangent"] == "exact"          # halved, not retried again
        accepted = [q for q in h if q["accepted"]]
        assert [q["fraction"] for q in accepted] == [0.5, 1.0] and all(q["tangent"] == "exact" for q in accepted)
        assert max(q["iterations"] for q in accepted) > 2                      # the exact Newton's limit is back
        assert np.abs(u - u_lu).max() < 1e-6 * np.abs(u_lu).max()
    for name in ("facepetsc_newton_retry_max_it", "facepetsc_newton_retry_ksp_max_it"):
        with petsc_options(**{name: 0}):
            with pytest.raises(InputError, match=name):
                VoxelHyperelastic(np.ones((2, 2, 2)), (1.0, 1.0, 1.0))


def test_increment_size_option_sets_the_number_of_load_increments():
    """-facepetsc_increment_voxels: a 0.36 mm shortening is one increment at the default (one
    voxel, 1 mm), three at 0.15 voxels; the same converged column either way (a hyperelastic
    answer does not depend on the path to it); 0 is refused."""
    from facepetsc.errors import InputError
    u_one, h_one = compressed_column(0.03)
    u_three, h_three = compressed_column(0.03, facepetsc_increment_voxels=0.15)
    assert [r["fraction"] for r in h_one if r["accepted"]] == [1.0]
    assert np.allclose([r["fraction"] for r in h_three if r["accepted"]], [1 / 3, 2 / 3, 1.0])
    assert np.abs(u_three - u_one).max() < 1e-6 * np.abs(u_one).max()
    with pytest.raises(InputError, match="facepetsc_increment_voxels"):
        compressed_column(0.03, facepetsc_increment_voxels=0.0)


def test_secant_predictor_starts_the_later_increments_and_gives_the_same_answer():
    """-facepetsc_newton_predictor secant: the first increment starts from the linear predictor
    (no two converged states yet), the later ones from the secant; the same column."""
    u_lin, h_lin = compressed_column(0.03, facepetsc_increment_voxels=0.15)
    u_sec, h_sec = compressed_column(0.03, facepetsc_increment_voxels=0.15, facepetsc_newton_predictor="secant")
    assert [r["predictor"] for r in h_lin] == ["linear"] * 3
    assert [r["predictor"] for r in h_sec] == ["linear", "secant", "secant"]
    assert all(r["accepted"] for r in h_sec)
    assert np.abs(u_sec - u_lin).max() < 1e-6 * np.abs(u_lin).max()


def test_an_unknown_retry_is_refused():
    from facepetsc.errors import InputError
    with petsc_options(facepetsc_newton_retry="bisect"):
        with pytest.raises(InputError, match="facepetsc_newton_retry"):
            VoxelHyperelastic(np.ones((2, 2, 2)), (1.0, 1.0, 1.0))


# ---------------------------------------------------------------- thin layers between bones

def sandwich_scene(slide, layer_mm=4.0, lip=False, shear=None, comm=None, post=False):
    """A 1 mm label volume: a fixed bone plate (z 8-12 mm) and a moving one (z 16 + layer - 4 ...),
    a soft layer of layer_mm between them, soft tissue above and below; the lower plate slides
    `slide` mm along x. lip: the plates stop at y = 8 mm and soft tissue fills the front (y < 8)
    from top to bottom, as lips in front of the teeth. post: a column of tissue one voxel wide
    through holes in both plates and the layer. 2 mm voxels, the region's faces free."""
    from facepetsc.ct_frame import CTFrame
    from facepetsc.solvers.plan import parse_plan
    from facepetsc.solvers.volume.scene import LABEL_NAMES, VolumeScene
    bone, soft = (LABEL_NAMES.index(n) for n in ("bone", "muscle"))
    top = 12
    bottom = top + int(layer_mm)
    labels = np.full((32, 32, 32), soft, np.uint8)
    y0 = 8 if lip else 0
    labels[8:top, y0:, :] = bone                 # the fixed plate
    labels[bottom:bottom + 4, y0:, :] = bone     # the moving plate
    if post:     # a hole through both plates, one 2 mm voxel wide: a column of tissue through them and the layer
        labels[8:top, 14:16, 14:16] = labels[bottom:bottom + 4, 14:16, 14:16] = soft
    plan = parse_plan('[[segment]]\nname = "lower"\nbox_min_mm = [-1.0, -1.0, %g]\n'
                      'box_max_mm = [40.0, 40.0, 40.0]\ntranslation_mm = [%g, 0.0, 0.0]\n'
                      '[boundary]\nmargin_mm = 0.0\n' % (bottom - 0.5, slide))
    skin = np.array([[0.0, 0.0, 0.0], [31.0, 31.0, 31.0]])
    with petsc_options(**({} if shear is None else {"facepetsc_bridge_shear": shear})):
        return VolumeScene(labels, LABEL_NAMES, CTFrame((1.0, 1.0, 1.0)), plan, skin, np.ones(2, bool),
                           voxel_mm=2.0, material="neo-hookean", fixed_faces=False, comm=comm)


def layer_voxels(scene, layer_mm=4.0):
    """The grid's voxels of the soft layer between the plates (z 12 to 12 + layer_mm mm)."""
    z = scene.lo[2] + (np.arange(scene.young.shape[0]) + 0.5) * scene.h
    return (z > 12.0) & (z < 12.0 + layer_mm)


def test_a_thin_layer_between_bones_sliding_past_each_other_is_left_out():
    """The 4 mm layer (two voxels, no element with nodes on both plates) sheared by an 8 mm
    slide (relative move / thickness 2 > 1.5, the default): every voxel of it is left out, and
    nothing else (the tissue above and below, and the lip in front, which is not between the
    plates); a 3 mm slide (0.75) or -facepetsc_bridge_shear 2.5 keeps it; a 6 mm layer (1.33)
    goes with -facepetsc_bridge_shear 1 but not at the default."""
    for lip in (False, True):
        scene = sandwich_scene(8.0, lip=lip)
        in_layer = layer_voxels(scene)[:, None, None] & np.ones(scene.young.shape, bool)
        if lip:
            y = scene.lo[1] + (np.arange(scene.young.shape[1]) + 0.5) * scene.h
            in_layer &= (y > 8.0)[None, :, None]
        assert scene.bridging == scene.thin_layer == int(in_layer.sum()) > 0
        assert not np.any((scene.young > 0) & in_layer)
        tissue = scene.young > 0
        assert tissue.sum() > 0.5 * (~scene.bone & ~in_layer).sum()
        if lip:       # the lip at the layer's height is still there
            assert np.any(tissue & layer_voxels(scene)[:, None, None])
        scene.destroy()
    for kwargs in ({"slide": 3.0}, {"slide": 8.0, "shear": 2.5}, {"slide": 8.0, "layer_mm": 6.0}):
        scene = sandwich_scene(**kwargs)
        assert scene.bridging == scene.thin_layer == 0
        assert np.all(scene.young[layer_voxels(scene, kwargs.get("layer_mm", 4.0))] > 0)
        scene.destroy()
    scene = sandwich_scene(8.0, layer_mm=6.0, shear=1.0)
    assert scene.thin_layer == int(layer_voxels(scene, 6.0).sum() * scene.young.shape[1] * scene.young.shape[2])
    scene.destroy()


def test_without_the_layer_each_tissue_goes_rigidly_with_its_bone():
    """The 8 mm slide: with the layer left out, the tissue under the moving plate translates
    with it and the tissue over the fixed one stays (the exact answer: rigid motion); with the layer kept
    (-facepetsc_bridge_shear 0) the layer's middle nodes shear to half the slide (the
    symmetry of the sandwich) and the model's answer differs there."""
    comm = PETSc.COMM_WORLD
    scene = sandwich_scene(8.0, comm=comm)
    with petsc_options(snes_rtol=1e-10, ksp_rtol=1e-10):
        u, _ = scene.solve(1.0)
    history = scene.solver.history
    assert all(r["accepted"] for r in history)
    z = scene.lo[2] + np.arange(scene.young.shape[0] + 1) * scene.h
    free = ~scene.prescribed
    below, above = free & (z > 16.0)[:, None, None], free & (z < 12.0)[:, None, None]
    assert below.sum() > 100 and above.sum() > 100
    assert np.abs(u[below] - [8.0, 0.0, 0.0]).max() < 1e-6
    assert np.abs(u[above]).max() < 1e-6
    scene_prescribed = scene.prescribed
    scene.destroy()
    kept = sandwich_scene(8.0, shear=0.0, comm=comm)
    assert kept.thin_layer == 0 and np.all(kept.young[layer_voxels(kept)] > 0)
    with petsc_options(snes_rtol=1e-10, ksp_rtol=1e-10, facepetsc_bridge_shear=0.0):
        u_kept, _ = kept.solve(1.0)
    k_middle = int(np.argmin(np.abs(z - 14.0)))            # the node plane halfway across the layer
    ny, nx = kept.young.shape[1:]
    centre = u_kept[k_middle, ny // 2, nx // 2]
    assert (~kept.prescribed[k_middle]).sum() > 50 and (~scene_prescribed[k_middle]).sum() == 0
    assert abs(centre[0] - 4.0) < 0.05 * 8.0, centre
    kept.destroy()


def test_hanging_tissue_peels_chains_and_columns_but_keeps_a_slab():
    """hanging_tissue: a chain sticking out of a slab (its tip held by one face, each voxel
    under it by two) and a column between the slab and a bone bar (two faces each) go, from
    the tip down and at once; a slab two voxels thick stays (three faces or more each), and
    so does a chain outside the zone."""
    from facepetsc.solvers.volume.scene import hanging_tissue
    bone = np.zeros((10, 12, 12), bool)
    bone[0] = True                                   # a bone plate under everything
    bone[8, 2, :] = True                             # a bone bar above
    tissue = np.zeros_like(bone)
    tissue[1:3, 0:6, :] = True                       # the slab, two voxels thick, on the plate
    chain = np.zeros_like(bone)
    chain[3:7, 4, 9] = True                          # a chain standing on the slab: tip at k = 6
    column = np.zeros_like(bone)
    column[3:8, 2, 3] = True                         # a column from the slab to the bar
    far = np.zeros_like(bone)
    far[3:6, 4, 1] = True                            # another chain, outside the zone
    tissue |= chain | column | far
    zone = np.ones_like(bone)
    zone[:, :, :2] = False
    out = hanging_tissue(tissue, bone, zone)
    assert np.array_equal(out, chain | column)
    assert not np.any(out & far) and not np.any(out[1:3, 0:6])
    assert not hanging_tissue(tissue, bone, zone, max_faces=0).any()          # nothing is held by no face
    only_tip = hanging_tissue(tissue, bone, zone, max_faces=1)                 # one face: the chain, tip first
    assert np.array_equal(only_tip, chain)


def test_tissue_left_hanging_in_the_removed_layer_goes_too(monkeypatch):
    """The 8 mm slide with a column of tissue through holes in both plates: the thin-layer rule
    keeps the column's two voxels in the layer (the bones nearest them lie to the side, not on
    opposite sides), held by two faces each; they go as hanging tissue, and nothing else does
    (and with -facepetsc_bridge_shear 0, no thin layer left out, they stay).
    Then each side's tissue moves rigidly with its plate (exact) and no node is left free in
    the layer; with them kept (no hanging rule) they are sheared between the plates: their
    nodes in the layer's middle move by neither plate's motion."""
    import facepetsc.solvers.volume.scene as scene_module
    comm = PETSc.COMM_WORLD
    plain = sandwich_scene(8.0)
    scene = sandwich_scene(8.0, post=True, comm=comm)
    layer = layer_voxels(scene)
    column = np.zeros(scene.young.shape, bool)
    column[layer, 7, 7] = True                     # the 2 mm voxel holding the labels' y, x 14-15
    assert scene.hanging == int(column.sum()) == 2
    assert scene.bridging == scene.thin_layer + scene.hanging
    assert scene.thin_layer == plain.thin_layer - 2          # the column's layer voxels: not thin-layer ones
    assert not np.any(scene.young[layer] > 0)
    plain.destroy()
    no_layer = sandwich_scene(8.0, post=True, shear=0.0)     # no thin layer left out: nothing hangs
    assert no_layer.hanging == no_layer.thin_layer == 0 and np.all(no_layer.young[column] > 0)
    no_layer.destroy()
    with petsc_options(snes_rtol=1e-10, ksp_rtol=1e-10):
        u, _ = scene.solve(1.0)
    z = scene.lo[2] + np.arange(scene.young.shape[0] + 1) * scene.h
    free = ~scene.prescribed
    below, above = free & (z > 16.0)[:, None, None], free & (z < 12.0)[:, None, None]
    assert np.abs(u[below] - [8.0, 0.0, 0.0]).max() < 1e-6 and np.abs(u[above]).max() < 1e-6
    scene_prescribed = scene.prescribed
    scene.destroy()
    monkeypatch.setattr(scene_module, "HANGING_FACES", -1)
    kept = sandwich_scene(8.0, post=True, comm=comm)
    assert kept.hanging == 0 and np.all(kept.young[column] > 0)
    with petsc_options(snes_rtol=1e-10, ksp_rtol=1e-10):
        u_kept, _ = kept.solve(1.0)
    assert min(r["min_j"] for r in kept.solver.history if r["accepted"]) < 0.95      # sheared
    k_middle = int(np.argmin(np.abs(z - 14.0)))            # the node plane halfway across the layer
    middle = ~kept.prescribed[k_middle]                     # the column's nodes there
    assert 0 < middle.sum() <= 4 and not np.any(~scene_prescribed[k_middle])
    assert np.all((u_kept[k_middle][middle][:, 0] > 1.0) & (u_kept[k_middle][middle][:, 0] < 7.0))   # no plate's
    kept.destroy()

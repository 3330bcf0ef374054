"""Computational surgery on the phantom: plan validation, invariants, hard cases,
stepped loading with partial re-assembly, results and resume."""
import os

import h5py
import numpy as np
import pytest
from petsc4py import PETSc

from facepetsc import cli, log
from facepetsc.errors import InputError, NumericalError
from facepetsc.results import ResultFile
from facepetsc.schema import read_model
from facepetsc.solvers.plan import parse_plan
from facepetsc.solvers.surface.scene import Scene
from facepetsc.solvers.surface.simulate import run_simulation

MANDIBLE = """
[[segment]]
name = "mandible"
box_min_mm = [0.0, 0.0, 66.0]
box_max_mm = [96.0, 47.5, 96.0]
translation_mm = {t}
{extra_segment}
[boundary]
mode = "auto"
margin_mm = {margin}
[material]
alpha = {alpha}
beta = {beta}
[loading]
steps = {steps}
spring_model = "{model}"
{kc}"""


def plan_text(t=(0.0, -8.0, 0.0), steps=1, model="coupled", margin=15.0, alpha=0.01, beta=0.02, kc=None,
              extra_segment=""):
    """A mandible plan on the phantom; kc None = the model's default force scale."""
    return MANDIBLE.format(t=list(t), steps=steps, model=model, margin=margin, alpha=alpha, beta=beta,
                           kc="" if kc is None else f"force_scale = {kc}", extra_segment=extra_segment)


@pytest.fixture(scope="module")
def model(model_path):
    return read_model(model_path)


def solve_plan(model, text, comm=None):
    """Run all steps in memory; returns (scene, skin displacement per step)."""
    scene = Scene(model, parse_plan(text), comm=comm)
    return scene, [step.skin_displacement.copy() for step in scene.steps()]


def chin_vertex(scene):
    """Most anterior skin vertex over the mandible (the soft-tissue chin)."""
    over = (scene.skin0[:, 2] > 70) & (scene.skin0[:, 2] < 90)
    idx = np.flatnonzero(over)
    return idx[np.argmin(scene.skin0[idx, 1])]


# ---------------------------------------------------------------- plan validation


@pytest.mark.parametrize("text, needle", [
    (plan_text() + "\n[extra]\nx = 1\n", "unknown key"),
    (plan_text().replace("steps = 1", "steps = 1.5"), "loading.steps"),
    (plan_text().replace("margin_mm = 15.0", "margin_mm = nan"), "margin_mm"),
    (plan_text().replace("translation_mm = [0.0, -8.0, 0.0]", "translation_mm = [0.0, nan, 0.0]"), "translation_mm"),
    (plan_text().replace('spring_model = "coupled"', 'spring_model = "magic"'), "spring_model"),
    (plan_text().replace("translation_mm", "translation"), "unknown key"),
    ("[[segment]\n", "TOML"),
])
def test_bad_plans_are_refused_naming_the_key(text, needle):
    with pytest.raises(InputError, match=needle):
        parse_plan(text)


@pytest.mark.parametrize("move, warned", [
    ("translation_mm = [0.0, -8.0, 0.0]", None),
    ("translation_mm = [0.0, -80.0, 0.0]", "translates 80.0 mm, beyond the clinical range of 20 mm"),
    ("translation_mm = [15.0, -15.0, 0.0]", "translates 21.2 mm"),
    ("rotation_deg = 35.0\nrotation_center_mm = [0.0, 0.0, 0.0]", "rotates 35.0 degrees, beyond the clinical range"),
    ("rotation_deg = -25.0\nrotation_center_mm = [0.0, 0.0, 0.0]", None),
])
def test_a_move_beyond_the_clinical_range_is_warned_about(tmp_path, capsys, move, warned):
    """Accepted (a large move can be meant), but said: 80 for 8 is a typo the job would otherwise run."""
    from facepetsc.solvers.plan import load_plan
    path = tmp_path / "plan.toml"
    path.write_text(plan_text().replace("translation_mm = [0.0, -8.0, 0.0]", move))
    log.set_verbosity(False)
    assert load_plan(str(path)).segments
    err = capsys.readouterr().err
    if PETSc.COMM_WORLD.rank != 0:     # only rank 0 speaks
        assert "clinical range" not in err
    elif warned is None:
        assert "clinical range" not in err
    else:
        assert warned in err and err.count("\n") == 1


def test_a_job_refuses_a_plan_that_moves_nothing(tmp_path):
    """load_plan (every job's plan) refuses, naming the segments; parse_plan (the solvers' tests) takes it."""
    from facepetsc.solvers.plan import load_plan
    text = plan_text(t=(0.0, 0.0, 0.0), extra_segment='[[segment]]\nname = "chin"\nbox_min_mm = [0.0, 0.0, 90.0]\n')
    assert len(parse_plan(text).segments) == 2
    path = tmp_path / "plan.toml"
    path.write_text(text)
    with pytest.raises(InputError, match=r"segment\(s\) 'mandible', 'chin' move nothing"):
        load_plan(str(path))
    path.write_text(text.replace("[0.0, 0.0, 0.0]", "[0.0, 0.0, 1.0]", 1))
    assert load_plan(str(path)).segments[0].moves()


def test_segment_without_attachment_points_is_refused(model):
    text = plan_text(extra_segment='[[segment]]\nname = "nowhere"\nbox_min_mm = [500.0, 500.0, 500.0]\n')
    with pytest.raises(InputError, match="nowhere"):
        Scene(model, parse_plan(text))


def test_missing_map_file_is_refused(model, tmp_path):
    text = plan_text().replace('mode = "auto"', f'mode = "map"\nmap = "{tmp_path}/none.png"')
    with pytest.raises(InputError, match="none.png"):
        Scene(model, parse_plan(text))


def test_too_small_map_is_refused(model, tmp_path):
    from facepetsc import texture
    bc = tmp_path / "tiny.png"
    texture.write_rgb(str(bc), np.full((4, 4, 3), 255, np.uint8))
    text = plan_text().replace('mode = "auto"', f'mode = "map"\nmap = "{bc}"')
    with pytest.raises(InputError, match="tiny.png is 4x4 pixels"):
        Scene(model, parse_plan(text))


def test_material_map_varies_the_coefficients(model, tmp_path):
    from facepetsc import texture
    img = np.zeros((50, 100, 3), np.uint8)
    img[:, 50:] = 255  # right half white (+variation), left half black (-variation)
    path = tmp_path / "beta.png"
    texture.write_rgb(str(path), img)
    text = plan_text().replace("beta = 0.02", f'beta = 0.02\nbeta_map = {{file = "{path}", variation = 0.1}}')
    scene = Scene(model, parse_plan(text))
    factors = np.unique(np.round(scene.beta0[:, 0] / 0.02, 12))
    np.testing.assert_allclose(factors, [0.9, 1.1])


# ---------------------------------------------------------------- invariants


def test_plan_that_moves_nothing_has_no_unknowns(model):
    scene, steps = solve_plan(model, plan_text(t=(0.0, 0.0, 0.0), steps=2))
    assert scene.free_vertex.sum() == 0
    assert all(np.all(d == 0.0) for d in steps)


@pytest.mark.parametrize("steps", [1, 3])
@pytest.mark.parametrize("spring_model", ["coupled", "paper"])
def test_plan_that_moves_nothing_gives_zero_displacement(model, tmp_path, steps, spring_model):
    """The free region painted as a map (the moving plan's automatic region),
    the segment not moving: a real system is solved, and d is exactly 0."""
    from facepetsc import texture
    moving = Scene(model, parse_plan(plan_text()))
    bc = tmp_path / "bc.png"
    texture.write_rgb(str(bc), texture.bc_template(moving.uv, moving.tris, moving.free_vertex, (400, 800)))
    text = plan_text(t=(0.0, 0.0, 0.0), steps=steps, model=spring_model).replace(
        'mode = "auto"', f'mode = "map"\nmap = "{bc}"')
    scene, disp = solve_plan(model, text)
    assert scene.free_dofs > 1000
    np.testing.assert_array_equal(scene.free_vertex, moving.free_vertex)
    assert all(np.all(d == 0.0) for d in disp)


@pytest.mark.parametrize("spring_model", ["coupled", "paper"])
def test_rigid_nodes_never_move(model, spring_model):
    scene, steps = solve_plan(model, plan_text(steps=2, model=spring_model))
    rigid = ~scene.free_vertex
    assert rigid.sum() > 100 and scene.free_vertex.sum() > 50
    for d in steps:
        assert np.all(d[rigid] == 0.0)
        assert np.abs(d[scene.free_vertex]).max() > 0.1


def test_coupled_whole_skull_translation_moves_whole_skin(model):
    t = np.array([1.5, -2.0, 0.5])
    text = plan_text(t=tuple(t), margin=1000.0) \
        .replace("box_min_mm = [0.0, 0.0, 66.0]", "box_min_mm = [-1e3, -1e3, -1e3]") \
        .replace("box_max_mm = [96.0, 47.5, 96.0]", "box_max_mm = [1e3, 1e3, 1e3]")
    scene, steps = solve_plan(model, text)
    assert scene.free_vertex.all()
    np.testing.assert_allclose(steps[-1], np.broadcast_to(t, steps[-1].shape), rtol=0, atol=1e-8)


def test_paper_model_is_linear_in_the_translation_to_first_order(model):
    """eq. 20 is exactly linear for t along a spring and quadratic across it:
    d(2t) - 2 d(t) is O(|t|^2), so its relative size halves with |t|."""
    dev = []
    for size in (0.2, 0.1):
        _, one = solve_plan(model, plan_text(t=(0.0, -size, 0.0), model="paper"))
        _, two = solve_plan(model, plan_text(t=(0.0, -2 * size, 0.0), model="paper"))
        dev.append(np.abs(two[0] - 2 * one[0]).max() / np.abs(2 * one[0]).max())
    assert dev[0] < 2e-2
    assert 0.4 < dev[1] / dev[0] < 0.6, dev


def test_step_count_convergence(model):
    finals = {n: solve_plan(model, plan_text(steps=n, model="paper"))[1][-1] for n in (1, 2, 4, 8)}
    diffs = [np.abs(finals[n] - finals[2 * n]).max() for n in (1, 2, 4)]
    assert diffs[0] > diffs[1] > diffs[2] > 0, diffs


def test_one_rank_and_all_ranks_agree(model):
    text = plan_text(steps=2)
    _, all_ranks = solve_plan(model, text, comm=PETSc.COMM_WORLD)
    _, one_rank = solve_plan(model, text, comm=PETSc.COMM_SELF)
    assert np.abs(all_ranks[-1] - one_rank[-1]).max() <= 1e-10 * np.abs(one_rank[-1]).max()


def test_partial_reassembly_equals_full_reassembly(model):
    scene, _ = solve_plan(model, plan_text(steps=3, model="paper"))
    partial = scene.system.mat.copy()
    scene.system.ke = None
    scene.system.assemble(scene.system.alpha, scene.system.beta, nodal_stiffness=scene.system.nodal_stiffness)
    partial.axpy(-1.0, scene.system.mat)
    assert partial.norm(PETSc.NormType.FROBENIUS) <= 1e-12 * scene.system.mat.norm(PETSc.NormType.FROBENIUS)
    partial.destroy()
    scene.close()


# ---------------------------------------------------------------- hard cases


def test_one_way_model_without_rigid_boundary_is_singular(model):
    text = plan_text(model="paper", margin=1000.0) \
        .replace("box_min_mm = [0.0, 0.0, 66.0]", "box_min_mm = [-1e3, -1e3, -1e3]") \
        .replace("box_max_mm = [96.0, 47.5, 96.0]", "box_max_mm = [1e3, 1e3, 1e3]")
    with pytest.raises(NumericalError, match="singular"):
        solve_plan(model, text)


@pytest.mark.parametrize("case", ["contrast1e4", "pure_bending", "pure_stretching", "advance20mm"])
def test_hard_cases_end_finite_and_bounded(model, case):
    kwargs = {"contrast1e4": {}, "pure_bending": {"alpha": 0.0}, "pure_stretching": {"beta": 0.0},
              "advance20mm": {"t": (0.0, -20.0, 0.0)}}[case]
    plan = parse_plan(plan_text(**kwargs))
    scene = Scene(model, plan)
    if case == "contrast1e4":
        odd = np.arange(len(scene.tris)) % 2 == 1
        scene.alpha0[odd] *= 1e4
        scene.beta0[odd] *= 1e4
    step = next(scene.steps())
    d, info = step.d, step.info
    disp = step.skin_displacement
    assert np.all(np.isfinite(d))
    bone = np.abs(plan.segments[0].translation_mm).max()
    # the coupled springs pull toward the bone move: no vertex overshoots it by more than 10 %
    assert np.linalg.norm(disp, axis=1).max() <= 1.1 * bone
    assert np.linalg.norm(disp, axis=1).max() >= 0.5 * bone
    assert all(r.startswith("CONVERGED") for r in info["ksp_reason"])


# ---------------------------------------------------------------- the batch job


def test_simulate_writes_steps_and_resume_gives_same_result(model_path, tmp_path):
    plan = tmp_path / "plan.toml"
    plan.write_text(plan_text(steps=3, model="paper"))
    full = str(tmp_path / "full.h5")
    cut = str(tmp_path / "cut.h5")
    root = PETSc.COMM_WORLD.rank == 0  # only rank 0 writes files: only it checks them
    run_simulation(model_path, str(plan), full)
    run_simulation(model_path, str(plan), cut, max_steps=1)
    cut_short = (not os.path.exists(cut) and os.path.exists(cut + ".partial")) if root else True
    run_simulation(model_path, str(plan), cut, resume=True)
    assert cut_short
    if not root:
        return
    with ResultFile(full) as a, ResultFile(cut) as b:
        assert a.steps == b.steps == [1, 2, 3]
        for k in a.steps:
            np.testing.assert_allclose(b.step(k)["dofs"], a.step(k)["dofs"], rtol=0, atol=1e-10)
    with h5py.File(full) as h5:
        assert h5.attrs["steps_done"] == 3
        assert h5["steps/0003"].attrs["ksp_reason"]
    assert os.path.exists(str(tmp_path / "full.xdmf"))


def test_simulate_cli_bad_model_clear_error(tmp_path, capsys):
    plan = tmp_path / "plan.toml"
    plan.write_text(plan_text())
    bad = tmp_path / "bad.h5"
    bad.write_bytes(b"not hdf5")
    out = tmp_path / "r.h5"
    code = cli.main(["simulate", str(bad), "--plan", str(plan), "--out", str(out)])
    assert code != 0  # every rank: the error is raised on all of them
    assert not out.exists() and not os.path.exists(str(out) + ".partial")
    # said once, by rank 0
    assert ("error" in capsys.readouterr().err) == (PETSc.COMM_WORLD.rank == 0)


@pytest.mark.parametrize("name", sorted(os.listdir(os.path.join(os.path.dirname(__file__), "..", "run", "plans"))))
def test_example_plans_are_valid(name):
    from facepetsc.solvers.plan import load_plan
    plan = load_plan(os.path.join(os.path.dirname(__file__), "..", "run", "plans", name))
    assert plan.segments and all(seg.moves() for seg in plan.segments)

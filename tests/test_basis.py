"""The response basis (solvers/surface/basis.py): any move of a basis's segments equals
the full solve of that plan (1e-6 mm at a tight solver tolerance, the documented
tolerance at the defaults), for translations, rotations up to 15 degrees and two
segments at once; `simulate --basis` writes an ordinary result; a plan the basis
cannot stand for is refused in one line (exit 2), nothing written."""
import os

import numpy as np
import pytest
from petsc4py import PETSc
from petsc_testing import petsc_options

from facepetsc import cli
from facepetsc.results import ResultFile
from facepetsc.schema import read_model
from facepetsc.solvers.plan import parse_plan
from facepetsc.solvers.surface import basis as basislib
from facepetsc.solvers.surface.scene import Scene

RANK = PETSc.COMM_WORLD.rank
TIGHT_RTOL = 1e-12
# docs/planning.md: at the default CG tolerance (rtol 1e-5) the basis answer is within
# BASIS_DEFAULT_TOL x the largest displacement of the full job's
BASIS_DEFAULT_TOL = 1e-4

SEGMENT = """
[[segment]]
name = "{name}"
box_min_mm = {lo}
box_max_mm = {hi}
translation_mm = {t}
rotation_deg = {r}
rotation_axis = {axis}
rotation_center_mm = [48.0, 40.0, 70.0]
"""
MANDIBLE = {"name": "mandible", "lo": [0.0, 0.0, 66.0], "hi": [96.0, 47.5, 96.0]}
MAXILLA = {"name": "maxilla", "lo": [0.0, 0.0, 40.0], "hi": [96.0, 47.5, 65.9]}
REST = """
[boundary]
mode = "auto"
margin_mm = {margin}
[material]
alpha = {alpha}
[loading]
steps = {steps}
spring_model = "{model}"
"""


def plan_text(moves, margin=15.0, alpha=0.01, steps=1, model="tissue"):
    """moves: [(segment dict, translation, rotation_deg, axis)]."""
    text = "".join(SEGMENT.format(t=list(t), r=r, axis=list(axis), **seg) for seg, t, r, axis in moves)
    return text + REST.format(margin=margin, alpha=alpha, steps=steps, model=model)


BASIS_ONE = plan_text([(MANDIBLE, (0, -8, 0), 0.0, (1, 0, 0))])
BASIS_TWO = plan_text([(MANDIBLE, (0, -8, 0), 0.0, (1, 0, 0)), (MAXILLA, (0, -4, 0), 0.0, (1, 0, 0))])


@pytest.fixture(scope="module")
def model(model_path):
    return read_model(model_path)


def full_dofs(model, text):
    scene = Scene(model, parse_plan(text))
    try:
        return [step.dofs for step in scene.steps()][-1]
    finally:
        scene.close()


def basis_dofs(basis, text):
    return basis.a_init + basis.dof_displacement(basislib.plan_transforms(parse_plan(text)))


@pytest.fixture(scope="module")
def tight_bases(model):
    with petsc_options(ksp_rtol=TIGHT_RTOL):
        return {n: basislib.Basis(*basislib.compute_basis(model, parse_plan(t))[:2])
                for n, t in (("one", BASIS_ONE), ("two", BASIS_TWO))}


CASES = {
    "translation": ("one", [(MANDIBLE, (1.0, -5.0, 2.0), 0.0, (1, 0, 0))]),
    "rotation 15": ("one", [(MANDIBLE, (0.0, -2.0, 0.0), 15.0, (1, 0.3, 0.1))]),
    "rotation -15 about z": ("one", [(MANDIBLE, (0.0, 0.0, 0.0), -15.0, (0, 0, 1))]),
    "two segments": ("two", [(MANDIBLE, (0.0, -6.0, 1.0), 8.0, (1, 0, 0)),
                             (MAXILLA, (0.5, -3.0, -1.0), -5.0, (0, 1, 0))]),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_the_basis_equals_the_full_solve_at_a_tight_tolerance(model, tight_bases, case):
    which, moves = CASES[case]
    text = plan_text(moves)
    with petsc_options(ksp_rtol=TIGHT_RTOL):
        full = full_dofs(model, text)
    got = basis_dofs(tight_bases[which], text)
    moved = np.abs(full - tight_bases[which].a_init).max()
    assert moved > 2.0  # the plan moves the skin by millimetres
    assert np.abs(got - full).max() < 1e-6


def test_the_basis_is_within_its_documented_tolerance_at_the_defaults(model):
    b = basislib.Basis(*basislib.compute_basis(model, parse_plan(BASIS_TWO))[:2])
    text = plan_text(CASES["two segments"][1])
    full = full_dofs(model, text)
    moved = np.abs(full - b.a_init).max()
    err = np.abs(basis_dofs(b, text) - full).max()
    assert err < BASIS_DEFAULT_TOL * moved


def test_the_basis_scales_linearly_and_a_zero_move_is_zero(tight_bases):
    b = tight_bases["one"]
    m = basislib.rigid_matrix(translation_mm=(0, -4, 0))
    d4 = b.skin_displacement({"mandible": m})
    d8 = b.skin_displacement({"mandible": basislib.rigid_matrix(translation_mm=(0, -8, 0))})
    np.testing.assert_allclose(d8, 2 * d4, atol=1e-12)
    assert np.abs(b.skin_displacement({"mandible": np.eye(4)})).max() == 0.0
    assert np.abs(d4[~b.free]).max() == 0.0  # rigid skin never moves


def test_the_coupled_model_has_a_basis_too(model):
    with petsc_options(ksp_rtol=TIGHT_RTOL):
        b = basislib.Basis(*basislib.compute_basis(model, parse_plan(plan_text(
            [(MANDIBLE, (0, -8, 0), 0.0, (1, 0, 0))], model="coupled")))[:2])
        text = plan_text([(MANDIBLE, (0.0, -3.0, 1.0), 12.0, (1, 0, 0))], model="coupled")
        full = full_dofs(model, text)
    assert np.abs(basis_dofs(b, text) - full).max() < 1e-6


def test_the_paper_model_is_refused(model):
    from facepetsc.errors import InputError
    with pytest.raises(InputError, match="not linear"):
        basislib.compute_basis(model, parse_plan(plan_text([(MANDIBLE, (0, -8, 0), 0.0, (1, 0, 0))],
                                                           model="paper")))


# ---------------------------------------------------------------- the command line


@pytest.fixture(scope="module")
def shared_model(model_path):
    """Rank 0's model (a basis knows the checksum of the model it was computed from; under
    mpirun each rank has its own copy)."""
    return PETSc.COMM_WORLD.tompi4py().bcast(model_path, root=0)


@pytest.fixture(scope="module")
def cli_basis(shared_model, tmp_path_factory):
    folder = tmp_path_factory.mktemp("basis")
    plan = folder / "basis_plan.toml"
    plan.write_text(BASIS_TWO)
    out = folder / "basis.h5"
    assert cli.main(["basis", shared_model, "--plan", str(plan), "--out", str(out), "-q"]) == 0
    # under mpirun rank 0 writes: every rank reads rank 0's file (the folder is rank 0's)
    out = PETSc.COMM_WORLD.tompi4py().bcast(str(out), root=0)
    return out


def test_simulate_from_the_basis_writes_the_full_jobs_result(shared_model, cli_basis, tmp_path):
    model_path = shared_model
    folder = PETSc.COMM_WORLD.tompi4py().bcast(str(tmp_path), root=0)
    plan = os.path.join(folder, "p.toml")
    if RANK == 0:
        with open(plan, "w") as f:
            f.write(plan_text(CASES["two segments"][1]))
    PETSc.COMM_WORLD.tompi4py().barrier()
    fast, slow = os.path.join(folder, "fast.h5"), os.path.join(folder, "slow.h5")
    assert cli.main(["simulate", model_path, "--plan", plan, "--basis", cli_basis, "--out", fast, "-q"]) == 0
    assert cli.main(["simulate", model_path, "--plan", plan, "--out", slow, "-q"]) == 0
    with ResultFile(fast) as a, ResultFile(slow) as b:
        sa, sb = a.step(), b.step()
        assert a.h5.attrs["basis_path"] == os.path.abspath(cli_basis)
        np.testing.assert_array_equal(a.free, b.free)
        moved = np.abs(sb["displacement"]).max()
        assert moved > 2.0
        assert np.abs(sa["displacement"] - sb["displacement"]).max() < BASIS_DEFAULT_TOL * moved
        np.testing.assert_allclose(a.h5["steps/0001/skull"][()], b.h5["steps/0001/skull"][()], atol=1e-9)
        np.testing.assert_allclose(a.h5["steps/0001/segment_transforms"][()],
                                   b.h5["steps/0001/segment_transforms"][()], atol=1e-12)


REFUSED = {
    "another segment": (plan_text([(dict(MANDIBLE, name="chin"), (0, -4, 0), 0.0, (1, 0, 0))]),
                        "has no response for it"),
    "other bone": (plan_text([(dict(MANDIBLE, lo=[0.0, 0.0, 70.0]), (0, -4, 0), 0.0, (1, 0, 0))]),
                   "other bone"),
    "a larger free region": (plan_text([(MANDIBLE, (0, -4, 0), 0.0, (1, 0, 0))], margin=30.0),
                             "leaves the basis's free region"),
    "another material": (plan_text([(MANDIBLE, (0, -4, 0), 0.0, (1, 0, 0))], alpha=0.02), "material.alpha"),
    "steps": (plan_text([(MANDIBLE, (0, -4, 0), 0.0, (1, 0, 0))], steps=4), "loading.steps = 4"),
}


@pytest.mark.parametrize("case", sorted(REFUSED))
def test_a_plan_the_basis_cannot_stand_for_is_refused(shared_model, cli_basis, tmp_path, capsys, case):
    model_path = shared_model
    text, needle = REFUSED[case]
    folder = PETSc.COMM_WORLD.tompi4py().bcast(str(tmp_path), root=0)
    plan, out = os.path.join(folder, "p.toml"), os.path.join(folder, "r.h5")
    if RANK == 0:
        with open(plan, "w") as f:
            f.write(text)
    PETSc.COMM_WORLD.tompi4py().barrier()
    capsys.readouterr()
    code = cli.main(["simulate", model_path, "--plan", plan, "--basis", cli_basis, "--out", out])
    err = capsys.readouterr().err
    assert code == 2
    PETSc.COMM_WORLD.tompi4py().barrier()
    assert not os.path.exists(out) and not os.path.exists(out + ".partial")
    if RANK == 0:
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert len(lines) == 1 and needle in lines[0] and "Traceback" not in err, err


def test_a_plan_moving_fewer_segments_is_evaluated_and_warned_about(model, cli_basis):
    b = basislib.read_basis(cli_basis)
    plan = parse_plan(plan_text([(MANDIBLE, (0, -4, 0), 0.0, (1, 0, 0))]))
    note = basislib.check_plan_against_basis(b, model, plan)
    assert note is not None and "fewer skin vertices" in note


def test_a_file_that_is_not_a_basis_is_refused(model_path):
    from facepetsc.errors import InputError
    with pytest.raises(InputError, match="not a facepetsc-basis file"):
        basislib.read_basis(model_path)

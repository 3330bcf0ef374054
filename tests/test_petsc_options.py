"""PETSc options as PETSc users expect (issue 19): the un-prefixed options reach
the solve that gives the answer (the tissue model's block-3 CG, its scalar solve
nested under `scalar_`), unused options are named, -help lists facepetsc's own,
-log_view accounts for the whole job in named stages, the volume model's
preconditioner set-up is announced, the option files work on every model, and a
resumed run is the uninterrupted one.

In-process through facepetsc.cli.main (every rank runs the same job; rank 0
prints PETSc's output and the warning); the tests that read -log_view start
their own job from the 1-rank pass."""
import json
import os
import re
import subprocess

import h5py
import numpy as np
import pytest
from petsc4py import PETSc
from petsc_testing import petsc_options

from facepetsc import cli
from facepetsc.errors import InputError
from facepetsc.results import ResultFile
from facepetsc.solvers.surface.simulate import run_simulation

RANK, SIZE = PETSc.COMM_WORLD.rank, PETSc.COMM_WORLD.size
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PLAN = """
[[segment]]
name = "mandible"
box_min_mm = [0.0, 0.0, 66.0]
box_max_mm = [96.0, 47.5, 96.0]
translation_mm = [0.0, -8.0, 0.0]
[boundary]
mode = "auto"
margin_mm = {margin}
[loading]
steps = {steps}
spring_model = "{model}"
"""
ENV = dict(os.environ, OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1",
           OMPI_MCA_rmaps_base_oversubscribe="1", PYTHONDONTWRITEBYTECODE="1")
only_one_rank = pytest.mark.skipif(SIZE > 1, reason="starts its own jobs; run from the 1-rank pass")


def plan_file(folder, steps=1, model="tissue", margin=15.0):
    path = folder / f"plan_{model}_{steps}_{margin:g}.toml"
    path.write_text(PLAN.format(steps=steps, model=model, margin=margin))
    return str(path)


def shared(path):
    """Rank 0's name for a file (rank 0 writes results: every rank names the same one)."""
    return PETSc.COMM_WORLD.tompi4py().bcast(str(path), root=0)


def simulate(model, plan, out, *options):
    return cli.main(["simulate", model, "--plan", plan, "--out", out, "-q", "--overwrite", *options])


def recorded_options(out):
    """The result's petsc_options (rank 0 reads; every rank gets them)."""
    opts = None
    if RANK == 0:
        with h5py.File(out) as h5:
            opts = json.loads(h5.attrs["petsc_options"])
    return PETSc.COMM_WORLD.tompi4py().bcast(opts, root=0)


# ------------------------------------------------------------ the un-prefixed options reach the answer


def test_monitor_and_view_reach_the_tissue_models_cg(model_path, tmp_path, capfd):
    """-ksp_monitor, -ksp_converged_reason and -ksp_view reach the default model's
    block-3 CG (the solve that gives the answer); its view shows the scalar solve nested."""
    out = shared(tmp_path / "r.h5")
    capfd.readouterr()
    assert simulate(model_path, plan_file(tmp_path, steps=2), out,
                    "-ksp_monitor", "-ksp_converged_reason", "-ksp_view") == 0
    text = capfd.readouterr().out
    # one solve per entry of the steps' ksp_iterations (one per step: GMRES on the coupled system,
    # the tissue columns' load in its operator)
    solves = sum(len(json.loads(opts_step(out, "ksp_iterations", k))) for k in (1, 2))
    if RANK == 0:
        assert "KSP Residual norm" in text
        assert solves == 2 and text.count("Linear solve converged due to CONVERGED_RTOL") == solves
        view = text[text.index("KSP Object:"):]
        assert re.match(r"KSP Object: \d+ MPI process(es)?\n  type: gmres\n", view), view[:200]
        assert "right preconditioning" in view[:1000] and "UNPRECONDITIONED norm" in view[:1000]
        pc = view.index("PC Object:")
        assert "type: python" in view[pc:pc + 200]
        nested = view.index("KSP Object: (scalar_)")
        assert pc < nested and "type: preonly" in view[nested:nested + 200]
        assert "PC Object: (scalar_)" in view and "type: mumps" in view


def test_ksp_rtol_reaches_the_tissue_models_cg_and_the_result_records_both_solves(model_path, tmp_path):
    """A tighter -ksp_rtol costs CG iterations; petsc_options records the CG and the
    scalar solve under its prefix, defaults included."""
    plan = plan_file(tmp_path)
    iterations = {}
    for rtol in ("1e-5", "1e-10"):
        out = shared(tmp_path / f"r{rtol}.h5")
        assert simulate(model_path, plan, out, "-ksp_rtol", rtol) == 0
        opts = recorded_options(out)
        assert float(opts["ksp_rtol"]) == float(rtol)
        iterations[rtol] = int(np.sum(json.loads(opts_step(out, "ksp_iterations"))))
    assert iterations["1e-10"] > iterations["1e-5"], iterations
    assert (opts["ksp_type"], opts["pc_type"]) == ("gmres", "python")   # the coupled system (the columns)
    assert (opts["scalar_ksp_type"], opts["scalar_pc_type"]) == ("preonly", "cholesky")
    assert opts["scalar_pc_factor_mat_solver_type"] == "mumps" and opts["scalar_mat_mumps_icntl_7"] == "2"
    assert opts["facepetsc_spring_reuse_factor"] == "true"


def opts_step(out, key, step=1):
    """A step's (default 1) attribute `key` as JSON text (rank 0 reads; every rank gets it)."""
    value = None
    if RANK == 0:
        with h5py.File(out) as h5:
            v = h5[f"steps/{step:04d}"].attrs[key]
            value = v if isinstance(v, str) else json.dumps(np.asarray(v).tolist())
    return PETSc.COMM_WORLD.tompi4py().bcast(value, root=0)


def test_options_files_do_what_the_readme_says_on_every_model(model_path, tmp_path, capsys):
    """Each solvers/*.opts file: directly on the coupled model (its direct solve is
    un-prefixed), under -prefix_push scalar_ on the tissue model; the solve it
    names is the one set up, no option is left unused; CHOLMOD is refused under
    mpirun with its one line."""
    for name in ("mumps", "cholmod", "cg-icc", "cg-gamg"):
        path = os.path.join(ROOT, "solvers", f"{name}.opts")
        given = dict(re.findall(r"^-(\S+)\s+(\S+)", open(path).read(), re.M))
        for model, prefix, wrap in (("coupled", "", lambda a: a),
                                    ("tissue", "scalar_", lambda a: ["-prefix_push", "scalar_", *a, "-prefix_pop"])):
            out = shared(tmp_path / f"{name}_{model}.h5")
            capsys.readouterr()
            code = simulate(model_path, plan_file(tmp_path, model=model, margin=8.0), out,
                            *wrap(["-options_file", path]))
            err = capsys.readouterr().err
            if name == "cholmod" and SIZE > 1:
                assert code == 2
                if RANK == 0:
                    assert err.strip() == (f"facepetsc simulate: error: -{prefix}pc_factor_mat_solver_type cholmod "
                                           f"factors on one rank only and this job has {SIZE}: run it without mpirun "
                                           "(or -n 1), or use mumps under mpirun")
                continue
            assert code == 0, (name, model, err)
            assert "never used" not in err, (name, model, err)
            opts = recorded_options(out)
            assert prefix + "ksp_atol" in opts    # the solve's settings as set up, under its prefix
            if model == "tissue":                 # the answer's GMRES (FGMRES around an iterative scalar solve)
                direct = given["pc_type"] == "cholesky"
                assert (opts["ksp_type"], opts["pc_type"]) == ("gmres" if direct else "fgmres", "python"), opts
            for key in ("ksp_type", "pc_type", "pc_factor_mat_solver_type", "ksp_rtol"):
                if key in given:
                    assert float(opts[prefix + key]) == float(given[key]) if key == "ksp_rtol" \
                        else opts[prefix + key] == given[key], (name, model, key, opts)


@pytest.mark.skipif(SIZE == 1, reason="CHOLMOD works on one rank")
def test_a_sequential_scalar_factor_is_refused_on_several_ranks(model_path, tmp_path):
    with petsc_options(scalar_pc_factor_mat_solver_type="cholmod"):
        with pytest.raises(InputError, match="-scalar_pc_factor_mat_solver_type cholmod factors on one rank only"):
            run_simulation(model_path, plan_file(tmp_path), shared(tmp_path / "r.h5"))


# ------------------------------------------------------------ unused options, -help


@pytest.mark.parametrize("model", ["tissue", "volume"])
def test_an_option_never_used_is_named_in_one_warning_line(model_path, tmp_path, capsys, model):
    """A misspelt option is named (with the name it may mean), the old spring_
    prefix with the new name; options the job read are not; exit 0;
    -options_left 0 silences it; a failed job says its error line only."""
    volume = ["--model", "volume", "--voxel-mm", "4"] if model == "volume" else []
    plan = plan_file(tmp_path)
    used = ["-ksp_rtol", "1e-6"] + (["-facepetsc_spring_local_ratio", "0.1"] if model == "tissue" else [])
    capsys.readouterr()
    out = shared(tmp_path / "r.h5")
    assert simulate(model_path, plan, out, *volume, *used, "-ksp_tpye", "cg", "-spring_ksp_rtol", "1e-3") == 0
    err = capsys.readouterr().err.strip().splitlines()
    if RANK == 0:
        assert len(err) == 1, err
        assert err[0].startswith("facepetsc simulate: warning: PETSc option(s) never used: ")
        assert "-ksp_tpye cg (did you mean -ksp_type?)" in err[0]
        assert "-spring_ksp_rtol 1e-3 (the tissue model's block solve is un-prefixed now: -ksp_rtol)" in err[0]
        assert "-ksp_rtol 1e-6" not in err[0] and "local_ratio" not in err[0]
        assert err[0].endswith("(-options_left 0 silences this)")
    else:
        assert err == []
    assert simulate(model_path, plan, out, *volume, "-ksp_tpye", "cg", "-options_left", "0") == 0
    assert capsys.readouterr().err == ""
    bad = tmp_path / "bad.toml"
    bad.write_text("not a plan")
    assert simulate(model_path, str(bad), out, *volume, "-ksp_tpye", "cg") == 2
    assert "never used" not in capsys.readouterr().err


@only_one_rank
def test_help_lists_facepetsc_options_and_the_prefixes(model_path, tmp_path):
    """PETSc's -help has facepetsc's own options with their defaults and meanings, and
    the prefixed scalar solve; `simulate --help` says which prefix reaches which solve."""
    proc = subprocess.run(["facepetsc", "simulate", model_path, "--plan", plan_file(tmp_path), "--out",
                           str(tmp_path / "r.h5"), "-q", "-help"], env=ENV, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    text = proc.stdout
    assert "-facepetsc_spring_local_ratio <0.15>: tissue model:" in text
    assert "-facepetsc_spring_reuse_factor <true>:" in text and "-facepetsc_backward_error_tol <1e-12>:" in text
    assert "-ksp_type <now gmres" in text and "-scalar_pc_type <now cholesky" in text
    assert re.search(r"-scalar_\*\s+surface, spring model tissue \(default\): nested in that PC", text)
    proc = subprocess.run(["facepetsc", "simulate", "--help"], env=ENV, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0
    for line in ("un-prefixed, surface, spring model tissue (default):", "-scalar_*, surface, spring model tissue",
                 "un-prefixed, surface, spring models coupled and paper:", "un-prefixed, volume:"):
        assert line in proc.stdout, proc.stdout


# ------------------------------------------------------------ -log_view


def stage_shares(path):
    """-log_view's Summary of Stages: name -> share of the time (%); and the event stages' names."""
    text = open(path).read()
    block = text[text.index("Summary of Stages:"):text.index("Phase summary info:")]
    shares = {m.group(1).strip(): float(m.group(2))
              for m in re.finditer(r"^\s*\d+:\s+(.*):\s+[0-9.e+-]+\s+([0-9.]+)%", block, re.M)}
    return shares, re.findall(r"--- Event Stage \d+: (.*)", text)


@only_one_rank
@pytest.mark.parametrize("model, ranks", [("tissue", 1), ("tissue", 2), ("volume", 1)])
def test_log_view_puts_every_second_in_a_named_stage(model_path, tmp_path, model, ranks):
    """No "Unknown" stage; the named stages hold the job, PETSc's Main Stage < 5 %."""
    log = tmp_path / "log.txt"
    volume = ["--model", "volume", "--voxel-mm", "4"] if model == "volume" else []
    cmd = ["facepetsc", "simulate", model_path, "--plan", plan_file(tmp_path, steps=3), "--out",
           str(tmp_path / "r.h5"), "-q", *volume, "-log_view", f":{log}"]
    proc = subprocess.run(["mpirun", "-n", str(ranks), *cmd], env=ENV, capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr
    shares, event_stages = stage_shares(log)
    expected = {"start-up", "input", "scene", "assembly", "solve", "output", "exit"}
    expected |= {"rays", "set-up", "factorisation"} if model == "tissue" else {"PC set-up"}
    assert {f"facepetsc: {name}" for name in expected} <= set(shares), shares
    assert "Unknown" not in event_stages and "Unknown" not in shares
    assert shares["Main Stage"] < 5.0, shares
    assert abs(sum(shares.values()) - 100.0) < 1.0


# ------------------------------------------------------------ the volume model's long steps


def test_the_volume_models_preconditioner_set_up_is_announced(model_path, tmp_path, capsys):
    """The long steps of a volume job (assembly, GAMG's set-up, the solve) each say
    when they start, before the step's summary line."""
    out = shared(tmp_path / "v.h5")
    capsys.readouterr()
    assert cli.main(["simulate", model_path, "--plan", plan_file(tmp_path), "--out", out, "--model", "volume",
                     "--voxel-mm", "4"]) == 0
    err = capsys.readouterr().err
    if RANK == 0:
        said = [line.split("step 1/1: ", 1)[1] for line in err.splitlines() if "step 1/1: " in line]
        assert len(said) == 4, err
        assert re.fullmatch(rf"assembling \d+ hexahedra, {SIZE} rank\(s\)", said[0]), said
        assert re.fullmatch(r"preconditioner set-up \(-pc_type gamg\), \d+ DOFs", said[1]), said
        assert re.fullmatch(r"preconditioner set up in [0-9.]+ s; solving \(-ksp_type cg\)", said[2]), said
        assert said[3].startswith("max skin displacement "), said


# ------------------------------------------------------------ resume


@pytest.mark.parametrize("stop", [1, 3])
def test_a_resumed_run_equals_the_uninterrupted_one(model_path, tmp_path, stop):
    """--max-steps then --resume on the default tissue model (its CG at the default
    rtol, its factor kept from the first step): every step as the uninterrupted run's,
    to 1e-9 mm."""
    plan = plan_file(tmp_path, steps=4)
    full, cut = shared(tmp_path / "full.h5"), shared(tmp_path / "cut.h5")
    run_simulation(model_path, plan, full)
    run_simulation(model_path, plan, cut, max_steps=stop)
    run_simulation(model_path, plan, cut, resume=True)
    if RANK != 0:
        return
    with ResultFile(full) as a, ResultFile(cut) as b:
        assert a.steps == b.steps == [1, 2, 3, 4]
        for k in a.steps:
            np.testing.assert_allclose(b.step(k)["displacement"], a.step(k)["displacement"], rtol=0, atol=1e-9)
            np.testing.assert_allclose(b.step(k)["dofs"], a.step(k)["dofs"], rtol=0, atol=1e-9)

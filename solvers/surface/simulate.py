"""The step loop of `facepetsc simulate model.h5 --plan plan.toml --out result.h5`.

Run it under mpirun; every rank reads the model and the plan, the FEM system
is distributed, rank 0 writes the result after every finished step.
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import asdict
from typing import Any

import numpy as np
from petsc4py import PETSc  # initialised by facepetsc.cli with the command line's PETSc options

from facepetsc.errors import InputError
from facepetsc.log import get_logger, progress, status_lines

from ..job import ResultJob, read_inputs
from ..log_stages import log_stage
from ..mpi import collective
from .scene import Scene, check_scene_solver_options

__all__ = ["run_simulation"]

log = get_logger(__name__)


def run_simulation(model_path: str, plan_path: str, out: str, resume: bool = False, quiet: bool = True,
                   comm: Any = None, max_steps: int | None = None, overwrite: bool = False) -> np.ndarray:
    """The batch job (collective: call it on every rank).

    Everything that can be refused is refused before the first step: the model
    (solvers/inputs.py), the plan, the solver options, the output (solvers/job.py:
    the lock, an existing result or unfinished `.partial` kept unless overwrite).

    Args:
        model_path, plan_path: model.h5 and plan.toml.
        out: result.h5 (written as `out`.partial, renamed when the last step is in).
        resume: continue `out`.partial from its last finished step.
        quiet: no status lines (else rank 0 logs them).
        comm: the PETSc or mpi4py communicator (default: PETSc.COMM_WORLD).
        max_steps: stop after this many steps, leaving `out`.partial for a later resume.
        overwrite: replace an existing result or unfinished `.partial`.

    Returns:
        The skin displacement (nv, 3) after the last step run, on every rank.
    """
    out = os.fspath(out)
    if max_steps is not None and max_steps < 1:
        raise InputError(f"--max-steps must be >= 1, got {max_steps}")
    pcomm = comm or PETSc.COMM_WORLD
    mpicomm = pcomm.tompi4py()
    t_start = time.perf_counter()
    model, plan = read_inputs(mpicomm, model_path, plan_path)
    with log_stage("facepetsc: start-up"):
        collective(mpicomm, check_scene_solver_options, plan.loading.spring_model, mpicomm.size)
        job = ResultJob(mpicomm, out, model_path, plan_path, resume=resume, overwrite=overwrite)
    try:
        scene = Scene(model, plan, comm=pcomm)
        # not in a `finally`: destroying the factorisation is collective (MUMPS), and after
        # an error on one rank the others may be inside another collective: the CLI ends the job
        d = _steps(scene, model, plan, job, quiet, max_steps, t_start)
        with log_stage("facepetsc: output"):
            scene.close()
        return d
    except BaseException:
        job.abandon()
        raise
    finally:
        job.close()


def _open(job, scene, model, plan):
    """The result file: re-opened under --resume, else created with the initial state.
    Returns (steps done, displacement d (ndof, 3), skull) to go on from."""
    if job.resume:
        done, dofs, skull = job.reopen(plan)
        if dofs.shape != scene.a_init.shape or skull.shape != scene.skull0.shape:
            raise InputError(f"--resume: {job.out}.partial holds states of another shape than the model's")
        return done, dofs - scene.a_init, skull
    initial = {"mesh/uv": scene.uv, "mesh/triangles": scene.tris, "initial/skin": scene.skin0,
               "initial/skull": scene.skull0, "initial/dofs": scene.a_init,
               "free/vertex": scene.free_vertex.astype(np.uint8), **(scene.bone or {})}
    job.create(model, plan, initial, {
        "element": plan.loading.element, "spring_model": plan.loading.spring_model,
        "free_triangles": scene.free_triangles, "free_dofs": scene.free_dofs,
        "init_distance_mm": json.dumps(scene.init_report)}, {"plan": job.plan_path, "loading": asdict(plan.loading)})
    return 0, np.zeros((scene.dofmap.ndof, 3)), scene.skull0.copy()


def _steps(scene, model, plan, job, quiet, max_steps, t_start):
    """The step loop of run_simulation (Scene.steps), rank 0 writing each finished step."""
    say = status_lines(log, quiet)
    nv = len(scene.uv)
    steps = plan.loading.steps
    say(f"simulate: {len(scene.tris)} triangles, {scene.free_triangles} free triangles, "
        f"{scene.free_dofs} free DOFs per coordinate ({plan.boundary.mode} region), "
        f"{job.mpicomm.size} rank(s), spring model {plan.loading.spring_model}")
    for name, (rms, mx) in scene.init_report.items():
        say(f"  initial FEM surface ({name}): {rms:.3f} mm RMS, {mx:.3f} mm max from the extracted surface")
    done, d, skull = _open(job, scene, model, plan)
    if job.resume and done >= steps:
        say(f"simulate: all {done} steps were already done")
    last = steps if max_steps is None else min(steps, done + max_steps)
    for step in progress(scene.steps(done, (d, skull), last), total=last - done, desc="steps", quiet=quiet):
        d, info = step.d, step.info
        say(f"  step {step.k}/{steps}: max displacement "
            f"{np.linalg.norm(step.skin_displacement, axis=1).max():.3f} mm, "
            f"{info['patches_recomputed']} patches recomputed, "
            f"assemble {info['assemble_s']:.3f} s, solve {info['solve_s']:.3f} s, "
            f"KSP {','.join(info['ksp_reason'])}")
        job.write_step(step.k, {"displacement": step.dofs[0:3 * nv:3] - scene.skin0, "skull": step.skull,
                                "dofs": step.dofs}, info, scene.ksps())
    job.finish(complete=last == steps, total_s=time.perf_counter() - t_start)
    if last == steps:
        say(f"simulate: wrote {job.out} (and {os.path.splitext(job.out)[0]}.xdmf)")
    else:
        say(f"simulate: stopped after step {last}; continue with --resume ({job.out}.partial)")
    return d[0:3 * nv:3]

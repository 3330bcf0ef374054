"""The step loop of `facepetsc simulate model.h5 --plan plan.toml --out result.h5`.

Run it under mpirun; every rank reads the model and the plan, the FEM system
is distributed, rank 0 writes the result after every finished step.
"""
from __future__ import annotations

import json
import os
import time
from typing import Any

import numpy as np
from petsc4py import PETSc  # initialised by facepetsc.cli with the command line's PETSc options

from facepetsc.errors import InputError
from facepetsc.log import get_logger, progress
from facepetsc.paths import OutputClaim, claim_result
from facepetsc.results import ResultWriter, partial_path
from facepetsc.schema import read_model, sha256_file

from ..checks import options_in_effect
from ..inputs import validate_model
from ..log_stages import log_stage
from ..mpi import collective, on_root
from ..plan import load_plan
from .scene import Scene, check_scene_solver_options

log = get_logger(__name__)

# model.h5 root attributes a result carries over (the anatomical and coordinate frame)
FRAME_ATTRS = ("anterior", "superior", "coordinate_frame", "ct_affine")


def prepare_output(out: str, inputs: list[str], resume: bool, overwrite: bool) -> OutputClaim:
    """Rank 0, before any work: the output policy (facepetsc.paths.claim_result,
    shared with the volume job): the checks, the lock on `out` (a second live run
    is refused) and the existing-result rule: an existing result or unfinished
    `.partial` is kept unless --overwrite (or --resume, which continues the
    `.partial`). Returns the held claim."""
    return claim_result(out, inputs, side=[os.path.splitext(out)[0] + ".xdmf"], resume=resume, overwrite=overwrite)


def run_simulation(model_path: str, plan_path: str, out: str, resume: bool = False, quiet: bool = True,
                   comm: Any = None, max_steps: int | None = None, overwrite: bool = False) -> np.ndarray:
    """The batch job; returns the skin displacement (nv, 3) after the last step
    run, on every rank. With max_steps the run stops early and leaves
    `out`.partial for a later resume. Status lines (rank 0) unless quiet.

    Everything that can be refused is refused before the first step: the model
    (solvers/inputs.py), the plan, the solver options, the output (see
    prepare_output; overwrite=True replaces an existing result)."""
    out = os.fspath(out)
    if max_steps is not None and max_steps < 1:
        raise InputError(f"--max-steps must be >= 1, got {max_steps}")
    pcomm = comm or PETSc.COMM_WORLD
    mpicomm = pcomm.tompi4py()
    t_start = time.perf_counter()
    with log_stage("facepetsc: input"):
        model = collective(mpicomm, read_model, model_path)
        collective(mpicomm, validate_model, model, model_path)
        plan = collective(mpicomm, load_plan, plan_path)
    with log_stage("facepetsc: start-up"):
        collective(mpicomm, check_scene_solver_options, plan.loading["spring_model"], mpicomm.size)
        lock = on_root(mpicomm, prepare_output, out, [model_path, plan_path], resume, overwrite)
    try:
        return _run(model, plan, model_path, plan_path, out, resume, quiet, pcomm, mpicomm, max_steps, t_start)
    finally:
        if lock is not None:
            lock.close()


def _run(model, plan, model_path, plan_path, out, resume, quiet, pcomm, mpicomm, max_steps, t_start):
    scene = Scene(model, plan, comm=pcomm)
    # not in a `finally`: destroying the factorisation is collective (MUMPS), and after
    # an error on one rank the others may be inside another collective: the CLI ends the job
    d = _steps(scene, model, plan, model_path, plan_path, out, resume, quiet, mpicomm, max_steps, t_start)
    with log_stage("facepetsc: output"):
        scene.close()
    return d


def _steps(scene, model, plan, model_path, plan_path, out, resume, quiet, mpicomm, max_steps, t_start):
    """The step loop of run_simulation, rank 0 writing each finished step."""

    def say(message):
        if not quiet:
            log.info(message)

    nv = len(scene.uv)
    steps = plan.loading["steps"]
    say(f"simulate: {len(scene.tris)} triangles, {scene.free_triangles} free triangles, "
        f"{scene.free_dofs} free DOFs per coordinate ({plan.boundary['mode']} region), "
        f"{mpicomm.size} rank(s), spring model {plan.loading['spring_model']}")
    for name, (rms, mx) in scene.init_report.items():
        say(f"  initial FEM surface ({name}): {rms:.3f} mm RMS, {mx:.3f} mm max from the extracted surface")

    writer = None
    done = 0
    d = np.zeros((scene.dofmap.ndof, 3))
    skull = scene.skull0.copy()

    def open_writer():
        nonlocal writer, done, d, skull
        if resume:
            writer, done = ResultWriter.resume(out, steps, expect={"model_sha256": sha256_file(model_path),
                                                                   "plan": plan.text})
            dofs, skull = writer.last_step()
            if dofs.shape != scene.a_init.shape or skull.shape != scene.skull0.shape:
                writer.close()
                raise InputError(f"--resume: {out}.partial holds states of another shape than the model's")
            d = dofs - scene.a_init
        else:
            initial = {"mesh/uv": scene.uv, "mesh/triangles": scene.tris, "initial/skin": scene.skin0,
                       "initial/skull": scene.skull0, "initial/dofs": scene.a_init,
                       "free/vertex": scene.free_vertex.astype(np.uint8), **(scene.bone or {})}
            frame = {k: model["attrs"][k] for k in FRAME_ATTRS if k in model["attrs"]}
            writer = ResultWriter.create(out, initial, {
                **frame, "model_path": os.path.abspath(model_path), "model_sha256": sha256_file(model_path),
                "plan": plan.text, "petsc_options": json.dumps(options_in_effect()), "ranks": mpicomm.size,
                "element": plan.loading["element"], "steps": steps,
                "spring_model": plan.loading["spring_model"],
                "free_triangles": scene.free_triangles, "free_dofs": scene.free_dofs,
                "init_distance_mm": json.dumps(scene.init_report)},
                {"plan": plan_path, "loading": plan.loading})

    try:
        with log_stage("facepetsc: output"):
            on_root(mpicomm, open_writer)
        done = mpicomm.bcast(done, root=0)
        if resume:
            d = mpicomm.bcast(d, root=0)
            skull = mpicomm.bcast(skull, root=0)
            if done >= steps:
                say(f"simulate: all {done} steps were already done")
        # None: the first step of this process assembles every triangle (a resumed
        # run too; partial re-assembly equals full to rounding)
        factor = None
        last = steps if max_steps is None else min(steps, done + max_steps)
        if done < last:
            scene.restart(done)  # what the uninterrupted run carries over from its first step
        for k in progress(range(done + 1, last + 1), total=last - done, desc="steps", quiet=quiet):
            d, skull, factor, info = scene.run_step(k, d, skull, factor)
            a = scene.a_init + d
            # the next step starts from the state the file holds, as a resumed run does
            d = a - scene.a_init
            skin = a[0:3 * nv:3]
            say(f"  step {k}/{steps}: max displacement "
                f"{np.linalg.norm(d[0:3 * nv:3], axis=1).max():.3f} mm, "
                f"{info['patches_recomputed']} patches recomputed, "
                f"assemble {info['assemble_s']:.3f} s, solve {info['solve_s']:.3f} s, "
                f"KSP {','.join(info['ksp_reason'])}")
            ksps = (scene.block_solver.ksp if scene.block_solver is not None else None,
                    scene.system.ksp if scene.system is not None else None)
            with log_stage("facepetsc: output"):
                transforms = scene.segment_transforms(info["fraction"])
                on_root(mpicomm, lambda: writer.write_step(k, {"displacement": skin - scene.skin0, "skull": skull,
                                                                "dofs": a, "segment_transforms": transforms}, info))
                # the options as the solver set itself up (defaults included)
                on_root(mpicomm, lambda: writer.set_attrs(petsc_options=options_in_effect(*ksps)))

        def finish():
            writer.set_attrs(total_s=time.perf_counter() - t_start)
            if last == steps:
                writer.finish()
            else:
                writer.close()
        with log_stage("facepetsc: output"):
            on_root(mpicomm, finish)
    except BaseException:
        # nothing finished yet in a fresh run: no half-written output left behind
        fresh = writer is not None and not resume and writer.h5.id.valid and int(writer.h5.attrs["steps_done"]) == 0
        if fresh:
            writer.close()
            os.remove(partial_path(out))
        raise
    finally:
        if writer is not None:
            writer.close()
    if last == steps:
        say(f"simulate: wrote {out} (and {os.path.splitext(out)[0]}.xdmf)")
    else:
        say(f"simulate: stopped after step {last}; continue with --resume ({out}.partial)")
    return d[0:3 * nv:3]


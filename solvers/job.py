"""The batch job's result file, one path for both models (README.md, Errors:
"Files are never lost"; the file itself: facepetsc/results.py, docs/schema.md).

Rank 0 claims the output before any work (facepetsc.paths.claim_result: the
checks, the lock on `<out>.lock`, an existing result or unfinished
`.partial` kept unless --overwrite, --resume for the surface model), writes
`<out>.partial` through facepetsc.results.ResultWriter with the root
attributes every result carries and each finished step, and renames it onto
`<out>` (with its XDMF) when the last step is in. A run that fails keeps a
`.partial` it can be resumed from (the surface model, after a finished step
or under --resume) and otherwise removes exactly the files it wrote itself.
"""
from __future__ import annotations

import json
import os
from typing import Any, Callable, Mapping

import numpy as np

from facepetsc.paths import claim_result
from facepetsc.results import FRAME_ATTRS, ResultWriter, xdmf_paths
from facepetsc.schema import CLINICAL_FRAME_ATTRS, read_model, sha256_file

from .checks import options_in_effect
from .collision import check_bone_collisions
from .inputs import validate_model
from .log_stages import log_stage
from .mpi import collective, on_root
from .plan import load_plan

__all__ = ["ResultJob", "read_inputs"]


def read_inputs(mpicomm: Any, model_path: str, plan_path: str) -> tuple[dict, Any]:
    """(model, plan) of a job, read on every rank in the `input` stage: the model checked
    (solvers/inputs.py), the plan resolved on it (presets and clinical moves) and checked to move
    something (plan.load_plan) and to drive no bone into bone (solvers/collision.py, on rank 0)."""
    with log_stage("facepetsc: input"):
        model = collective(mpicomm, read_model, model_path)
        collective(mpicomm, validate_model, model, model_path)
        plan = collective(mpicomm, load_plan, plan_path, model)     # presets and clinical moves resolved on it
        on_root(mpicomm, check_bone_collisions, model_path, model, plan)
    return model, plan


class ResultJob:
    """The result file of one batch job. The methods are collective (every rank calls
    them; rank 0 writes), except abandon and close, which never communicate.

    Args:
        mpicomm: the job's mpi4py communicator.
        out: the result's path; model_path, plan_path: the job's inputs (never overwritten).
        model: "surface" or "volume" (the result's `model`; only a surface run can be resumed).
        resume, overwrite: as `simulate --resume`, `--overwrite` (claim_result).
    """

    def __init__(self, mpicomm, out: str, model_path: str, plan_path: str, model: str = "surface",
                 resume: bool = False, overwrite: bool = False):
        self.mpicomm = mpicomm
        self.out, self.model_path, self.plan_path = os.fspath(out), model_path, plan_path
        self.model, self.resume = model, resume
        self.resumable = model == "surface"
        self.writer = None
        self.plan = None
        self.finished = False
        self.claim = on_root(mpicomm, claim_result, self.out, [model_path, plan_path],
                             side=xdmf_paths(self.out, model), resume=resume, overwrite=overwrite,
                             resumable=self.resumable)

    def create(self, model: Mapping[str, Any], plan, initial: Mapping[str, np.ndarray], attrs: Mapping[str, Any],
               parameters: Mapping[str, Any]) -> None:
        """A new `<out>.partial` with the initial state.

        Args:
            model: the model (schema.read_model's dict), whose frame attributes the result carries.
            plan: the Plan (its text and step count go to the root attributes).
            initial: the initial datasets (results.RESULT_DATASETS).
            attrs: the model's own root attributes, besides those every result has (the frame,
                model_path, model_sha256, plan, petsc_options, ranks, steps).
            parameters: the job's parameters (root attribute `parameters`).
        """
        self.plan = plan
        plan.say_report()                           # each segment's bone, before the first step (rank 0 speaks)

        def create():
            frame = {k: model["attrs"][k] for k in FRAME_ATTRS + CLINICAL_FRAME_ATTRS if k in model["attrs"]}
            common = {**frame, "model_path": os.path.abspath(self.model_path),
                      "model_sha256": sha256_file(self.model_path), "plan": plan.text,
                      "petsc_options": json.dumps(options_in_effect()), "ranks": self.mpicomm.size,
                      "steps": plan.loading.steps, "segment_report": json.dumps(list(plan.report[0])),
                      "segment_warnings": json.dumps(list(plan.report[1]))}
            self.writer = ResultWriter.create(self.out, initial, {**common, **attrs}, parameters, model=self.model)
        with log_stage("facepetsc: output"):
            on_root(self.mpicomm, create)

    def reopen(self, plan) -> tuple[int, np.ndarray, np.ndarray]:
        """--resume: `<out>.partial` re-opened (ResultWriter.resume), refused unless it was
        started from this model file (its checksum) and this plan (its text). Returns on
        every rank (steps done, dofs, skull) of its last finished step (the initial state
        when none)."""
        self.plan = plan

        def reopen():
            expect = {"model_sha256": sha256_file(self.model_path), "plan": plan.text}
            self.writer, done = ResultWriter.resume(self.out, plan.loading.steps, expect=expect)
            return (done, *self.writer.last_step())
        with log_stage("facepetsc: output"):
            return self.mpicomm.bcast(on_root(self.mpicomm, reopen), root=0)

    def write_step(self, k: int, data: Mapping[str, np.ndarray], info: Mapping[str, Any], ksps=()) -> None:
        """Step k finished: its datasets, with `segment_transforms` (the plan's segments at
        info["fraction"]), and its attributes `info`; given the step's KSPs, the root
        attribute petsc_options becomes the options as they set themselves up (defaults
        included: options_in_effect)."""
        with log_stage("facepetsc: output"):
            transforms = np.array([seg.matrix(info["fraction"]) for seg in self.plan.segments]).reshape(-1, 4, 4)

            def write():
                self.writer.write_step(k, {**data, "segment_transforms": transforms}, info)
                if ksps:
                    self.writer.set_attrs(petsc_options=options_in_effect(*ksps))
            on_root(self.mpicomm, write)

    def finish(self, complete: bool = True, add: Callable[[ResultWriter], None] | None = None, ksps=(),
               **attrs: Any) -> None:
        """The end of the run: `add(writer)` if given (more datasets), the root attributes
        `attrs` (and petsc_options from `ksps`, as write_step), then the result renamed
        onto `out` with its XDMF (complete) or its `.partial` closed for a later --resume
        (not complete)."""
        def finish():
            if add is not None:
                add(self.writer)
            if ksps:
                attrs["petsc_options"] = options_in_effect(*ksps)
            self.writer.set_attrs(**attrs)
            if complete:
                self.writer.finish()
            else:
                self.writer.close()
        with log_stage("facepetsc: output"):
            on_root(self.mpicomm, finish)
        self.finished = True

    def abandon(self) -> None:
        """After a failure (no communication: the ranks may be out of step): the `.partial`
        closed, and kept when it can be resumed (a surface run that finished a step, or
        one under --resume); otherwise the files this run wrote are removed, never
        another run's nor an older file it did not replace (OutputClaim.discard_written)."""
        if self.finished:
            return
        done = 0
        if self.writer is not None:
            h5 = self.writer.h5
            done = int(h5.attrs["steps_done"]) if h5.id.valid else None   # None: closed already
            self.writer.close()
        if self.resumable and (self.resume or done != 0):
            return
        if self.claim is not None:
            self.claim.discard_written()

    def close(self) -> None:
        """Close the file (if open) and release the lock."""
        if self.writer is not None:
            self.writer.close()
        if self.claim is not None:
            self.claim.close()

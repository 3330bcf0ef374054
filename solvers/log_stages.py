"""The PETSc log stages of a facepetsc job, so -log_view tells where its time goes.

Every part of a job runs in a named stage (PETSc counts a second in the stage
on top of the stack only, so a nested stage takes its time out of the outer
one); PETSc's Main Stage keeps only what lies outside the command, PETSc's
own start and end:

    facepetsc: start-up        the command's imports and checks of options and paths
    facepetsc: input           reading the model and the plan
    facepetsc: scene           the plan on the model: segments, free region, initial FEM surface
                               (the volume model: the voxel region, its moduli and boundary conditions)
    facepetsc: rays            the tissue springs' rays through the label volume
    facepetsc: set-up          partition, DOF numbering, preallocation, the structure check
    facepetsc: assembly        element matrices and springs, the PETSc matrix and right-hand sides
    facepetsc: factorisation   the scalar factorisation and the spring solver's second level
    facepetsc: PC set-up       the volume model's preconditioner (GAMG's hierarchy)
    facepetsc: solve           the KSP solves and their residual checks
    facepetsc: output          the result file
    facepetsc: bench           a benchmark's own work (meshes, errors, tables) around its solves
    facepetsc: exit            after the command, the interpreter freeing the job's objects and
                               modules (pushed last by facepetsc.cli; PETSc pops it at -log_view)

petsc4py registers one stage of its own at import (stage 1, empty, which
-log_view lists as "Unknown"); it is hidden when facepetsc registers its first.
"""
from __future__ import annotations

import contextlib

from petsc4py import PETSc  # initialised by facepetsc.cli with the command line's PETSc options

from .petsc_c import hide_log_stage

__all__ = ["log_stage", "stage"]

_STAGES: dict = {}


def stage(name: str):
    """The PETSc log stage `name`, registered on first use."""
    if name not in _STAGES:
        _STAGES[name] = PETSc.Log.Stage(name)
    return _STAGES[name]


def _hide_foreign_stages(first) -> None:
    """Hide the stages registered before facepetsc's first (petsc4py's empty one)."""
    for stage_id in range(1, first.id):
        hide_log_stage(stage_id)


@contextlib.contextmanager
def log_stage(name: str):
    """Run the block in the PETSc log stage `name` (the module docstring lists them)."""
    first = not _STAGES
    current = stage(name)
    current.push()
    if first:  # in the stage: its time is the job's
        _hide_foreign_stages(current)
    try:
        yield
    finally:
        current.pop()

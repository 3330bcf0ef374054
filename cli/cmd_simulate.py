"""`facepetsc simulate model.h5 --plan plan.toml --out result.h5 [--resume] [PETSc options]`."""
from __future__ import annotations

import argparse


def cmd_simulate(args: argparse.Namespace) -> int:
    # imported here, not at the top: the solvers import petsc4py.PETSc, which must
    # come after facepetsc.cli.init_petsc has handed PETSc the command line's options
    from facepetsc.solvers.simulate import run_simulation
    run_simulation(args.model, args.plan, args.out, resume=args.resume, quiet=False, max_steps=args.max_steps)
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("simulate", help="move bone as a plan says and predict the face (MPI)")
    p.add_argument("model", help="model.h5 from facepetsc preprocess")
    p.add_argument("--plan", required=True, help="plan.toml (see solvers/plan.py, run/plans/)")
    p.add_argument("--out", required=True, help="result.h5 (result.xdmf is written beside it)")
    p.add_argument("--resume", action="store_true", help="continue an interrupted run from its last finished step")
    p.add_argument("--max-steps", type=int, default=None,
                   help="stop after this many steps (a batch-queue time slice); continue later with --resume")
    p.set_defaults(func=cmd_simulate, collective=True)

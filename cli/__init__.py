"""The `facepetsc` command: the top of the layering (README.md, Layout).

Each cmd_* module registers its sub-commands (argparse parsers with
set_defaults(func=handler)) and calls down into the rooms; a new command is a
register() in one of them (or a new cmd_* module listed in COMMAND_MODULES).
"""
from __future__ import annotations

import argparse
import sys
from typing import Sequence

import petsc4py

from facepetsc import __version__, log
from facepetsc.errors import FacepetscError

from . import cmd_bench, cmd_outputs, cmd_preprocess, cmd_reports, cmd_simulate

# in the order of the pipeline; each has register(subparsers)
COMMAND_MODULES = (
    cmd_preprocess,   # preprocess, phantom
    cmd_simulate,     # simulate
    cmd_outputs,      # render, export, inspect
    cmd_reports,      # landmarks, compare, report
    cmd_bench,        # bench plate|system|preprocess|surgery
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="facepetsc", description=__doc__.split("\n")[0])
    parser.add_argument("--version", action="version", version=f"facepetsc {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module in COMMAND_MODULES:
        module.register(sub)
    # --quiet / --verbose before or after the sub-command
    log.add_arguments(parser)
    parser.set_defaults(quiet=False, verbose=False)
    return parser


def init_petsc(petsc_args: Sequence[str]) -> None:
    """Hand the PETSc options (-ksp_type …, -options_file …, -log_view) to PETSc, once,
    before any module imports petsc4py.PETSc (the handlers of the commands that
    use PETSc import the solvers late for this reason)."""
    if "petsc4py.PETSc" not in sys.modules:
        petsc4py.init(["facepetsc"] + list(petsc_args))


def main(argv: Sequence[str] | None = None) -> int:
    """The console script: run one sub-command; returns the exit code."""
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser()
    # PETSc options (-ksp_type …) pass through to PETSc untouched
    args, rest = parser.parse_known_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    unknown = [a for a in rest if a.startswith("--")]
    if unknown:
        parser.error(f"unrecognised arguments: {' '.join(unknown)}")
    args.petsc_args = rest
    log.configure_from_args(args)
    init_petsc(rest)
    try:
        return args.func(args) or 0
    except FacepetscError as exc:
        # a collective command (simulate, bench) raises the same error on every
        # rank: say it once; serial commands run alone on each rank and each speaks
        if not getattr(args, "collective", False) or log.rank() == 0:
            print(f"facepetsc {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

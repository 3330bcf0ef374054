"""The `facepetsc` command: sub-commands gathered from the modules that own them."""
import argparse
import importlib
import sys

from . import log
from .errors import FacepetscError

# each module has register(subparsers) adding parsers with set_defaults(func=...)
COMMAND_MODULES = [
    "facepetsc.bench",        # bench plate
    "preprocess.commands",    # preprocess, phantom
    "facepetsc.inspect",      # inspect
    "solvers.commands",       # simulate
    "facepetsc.outputs",      # render, export
]


class UsageError(FacepetscError):
    """Bad command-line usage."""


def build_parser():
    parser = argparse.ArgumentParser(prog="facepetsc", description=__doc__)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:
                continue
            raise
        module.register(sub)
    # --quiet / --verbose before or after the sub-command
    log.add_arguments(parser)
    parser.set_defaults(quiet=False, verbose=False)
    return parser


def init_petsc(petsc_args):
    """Hand the PETSc options (-ksp_type …, -options_file …) to PETSc, once,
    before any module imports petsc4py.PETSc (command modules import it lazily)."""
    import petsc4py
    if "petsc4py.PETSc" not in sys.modules:
        petsc4py.init(["facepetsc"] + list(petsc_args))


def main(argv=None):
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

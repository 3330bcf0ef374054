"""The `facepetsc` command: the top of the layering (README.md, Layout).

Each cmd_* module registers its sub-commands (argparse parsers with
set_defaults(func=handler)) and calls down into the rooms; a new command is a
register() in one of them (or a new cmd_* module listed in COMMAND_MODULES).

PETSc options (the commands in PETSC_COMMANDS): everything argparse does not
know goes to petsc4py.init; `-help` adds facepetsc's own options and solver
prefixes (facepetsc.solvers.options); after a command that succeeded, rank 0
names in one warning line every option no one queried (`-options_left 0`
silences it). A failed command says its error line only: the options its
work never reached would be named for nothing.

Failures (README.md, Errors): a FacepetscError is one line,
`facepetsc CMD: error: ...`, exit 2. Under mpirun a collective command that
fails on some ranks only (or is interrupted there) must not leave the others
waiting in a collective call: the failed ranks wait a few seconds for the
others on a communicator of their own; if all arrive the job ends normally
(exit 2, the error printed once by rank 0), otherwise the failed rank prints
its error and aborts the whole job (MPI_Abort). An open result file is closed
first, so its `.partial` stays resumable.
"""
from __future__ import annotations

import argparse
import os
import re
import sys
import time
import traceback
from typing import Sequence

import petsc4py

from facepetsc import __version__, log, results
from facepetsc.errors import FacepetscError
from facepetsc.paths import check_output

from . import cmd_bench, cmd_outputs, cmd_preprocess, cmd_reports, cmd_simulate

# in the order of the pipeline; each has register(subparsers)
COMMAND_MODULES = (
    cmd_preprocess,   # preprocess, phantom
    cmd_simulate,     # simulate
    cmd_outputs,      # render, export, inspect
    cmd_reports,      # landmarks, compare, report
    cmd_bench,        # bench plate|system|preprocess|surgery
)

# the commands that run PETSc and so take PETSc options (-ksp_type ..., -log_view, -help)
PETSC_COMMANDS = ("simulate", "bench")
# how long ranks that failed wait for the others before aborting the job
FAILURE_WAIT_S = 5.0
# how long a rank that aborts the job lets mpirun forward its error line first
ABORT_FORWARD_S = 0.5
EXIT_ERROR, EXIT_INTERRUPT, EXIT_BROKEN_PIPE = 2, 130, 141
_NEGATIVE_VALUE = re.compile(r"^-(\d|\.\d)")

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")
# command -> (output attribute, input attributes, allowed suffixes, output may be a folder); checked
# before the work starts (simulate checks its own, with the lock: solvers/simulate.py prepare_output)
OUTPUT_RULES = {
    "preprocess": ("out", ("input",), None, False),
    "phantom": ("out", (), None, True),
    "render": ("out", ("file",), IMAGE_SUFFIXES, False),
    "export": ("out", ("file",), None, True),
}


def check_outputs(args: argparse.Namespace) -> None:
    """The output checks of facepetsc.paths for the command's --out (OUTPUT_RULES)."""
    rule = OUTPUT_RULES.get(args.command)
    if rule is None:
        return
    name, inputs, suffixes, folder_ok = rule
    out = getattr(args, name, None)
    if out is None:
        return
    if folder_ok and (out.endswith(("/", "\\")) or os.path.isdir(out)):
        suffixes = None
    check_output(out, inputs=[getattr(args, i) for i in inputs], suffixes=suffixes, folder_ok=folder_ok)


class Parser(argparse.ArgumentParser):
    """argparse with one-line usage errors (`facepetsc CMD: error: ...`, exit 2)."""

    def error(self, message):
        # a collective command's usage error: every rank has it, rank 0 says it
        if self.get_default("collective") and log.rank() != 0:
            self.exit(EXIT_ERROR)
        self.exit(EXIT_ERROR, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


class DefaultsHelpFormatter(argparse.HelpFormatter):
    """Each option's default in its help line (unless the help already gives it);
    a text with indented lines (a table in an epilog) is kept as written."""

    def _fill_text(self, text, width, indent):
        if "\n  " in text:
            return "".join(indent + line for line in text.splitlines(keepends=True))
        return super()._fill_text(text, width, indent)

    def _get_help_string(self, action):
        text = action.help or ""
        default = action.default
        if ("default" in text.lower() or default is None or default is False or default == argparse.SUPPRESS
                or not action.option_strings):
            return text
        if isinstance(default, (list, tuple)):
            default = ",".join(str(v) for v in default)
        return f"{text} (default: {default})"


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="facepetsc", description=__doc__.split("\n")[0])
    parser.add_argument("--version", action="version", version=f"facepetsc {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    for module in COMMAND_MODULES:
        module.register(sub)
    # --quiet / --verbose before or after the sub-command
    log.add_arguments(parser)
    parser.set_defaults(quiet=False, verbose=False)
    for p in _all_parsers(parser):
        p.formatter_class = DefaultsHelpFormatter
    return parser


def _all_parsers(parser):
    out = [parser]
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for p in action.choices.values():
                out.extend(_all_parsers(p))
    return out


def _options_taking_values(parser) -> set[str]:
    return {s for p in _all_parsers(parser) for a in p._actions
            if a.option_strings and a.nargs != 0 for s in a.option_strings}


def join_negative_values(parser: argparse.ArgumentParser, argv: Sequence[str]) -> list[str]:
    """`--z-range -10,50` -> `--z-range=-10,50`: argparse would take a value that
    starts with '-' (negative HU, millimetres) for an option."""
    takes = _options_taking_values(parser)
    out, i = [], 0
    argv = list(argv)
    while i < len(argv):
        tok = argv[i]
        if tok in takes and i + 1 < len(argv) and _NEGATIVE_VALUE.match(argv[i + 1]):
            out.append(f"{tok}={argv[i + 1]}")
            i += 2
            continue
        out.append(tok)
        i += 1
    return out


def init_petsc(petsc_args: Sequence[str]) -> dict | None:
    """Hand the PETSc options (-ksp_type …, -options_file …, -log_view, -help) to PETSc
    before any module imports petsc4py.PETSc (the handlers of the commands that use
    PETSc import the solvers late for this reason). When PETSc is already running
    (main called again in one process) the options are inserted for this call;
    returns the database as it was then, for restore_petsc_options."""
    if "petsc4py.PETSc" not in sys.modules:
        petsc4py.init(["facepetsc"] + list(petsc_args))
        return None
    from petsc4py import PETSc
    opts = PETSc.Options()
    before = opts.getAll()
    if petsc_args:
        opts.insertString(" ".join(petsc_args))
    return before


def restore_petsc_options(before: dict | None) -> None:
    if before is None:
        return
    from petsc4py import PETSc
    opts = PETSc.Options()
    for key in opts.getAll():
        if key not in before:
            opts.delValue(key)
    for key, value in before.items():
        opts.setValue(key, value)


def _error_line(command: str, exc: BaseException) -> str:
    if isinstance(exc, KeyboardInterrupt):
        return f"facepetsc {command}: interrupted"
    if isinstance(exc, FacepetscError):
        return f"facepetsc {command}: error: {exc}"
    if isinstance(exc, MemoryError):
        return f"facepetsc {command}: error: not enough memory ({exc})"
    if isinstance(exc, OSError) and exc.strerror:
        where = f"{exc.filename}: " if exc.filename else ""
        return f"facepetsc {command}: error: {where}{exc.strerror}"
    return f"facepetsc {command}: internal error: {type(exc).__name__}: {exc}"


def _say(line: str) -> None:
    sys.stderr.write(line + "\n")
    sys.stderr.flush()


class FailureGuard:
    """Ends a collective job on every rank when it fails on some (see the module docstring)."""

    def __init__(self, collective: bool, verbose: bool = False):
        self.verbose = verbose
        self.comm = None
        if collective:
            from mpi4py import MPI
            if MPI.COMM_WORLD.size > 1:
                # its own context: never matched against a collective the others are in
                self.comm = MPI.COMM_WORLD.Dup()

    def fail(self, command: str, exc: BaseException) -> int:
        code = EXIT_INTERRUPT if isinstance(exc, KeyboardInterrupt) else EXIT_ERROR
        line = _error_line(command, exc)
        # a bug: its traceback with --verbose (after the line: the line stays the first thing said)
        internal = not isinstance(exc, (FacepetscError, KeyboardInterrupt, OSError, MemoryError))
        show_trace = internal and self.verbose
        if internal and not show_trace:
            line += " (--verbose shows the traceback)"
        if self.comm is None:
            _say(line)
            if show_trace:
                traceback.print_exc()
            return code
        request = self.comm.Ibarrier()
        deadline = time.monotonic() + FAILURE_WAIT_S
        while not request.Test():
            if time.monotonic() > deadline:
                # the others are busy or stuck in a collective: end the job from here
                _say(f"{line} (rank {self.comm.rank}; ending the job)")
                if show_trace:
                    traceback.print_exc()
                results.close_open_writers()
                # mpirun forwards a rank's stderr asynchronously and prints its own abort banner at
                # once: give the forwarding a moment, so the one-line error is the first thing said
                time.sleep(ABORT_FORWARD_S)
                from mpi4py import MPI
                MPI.COMM_WORLD.Abort(code)
            time.sleep(0.01)
        # every rank failed: the same error, said once
        codes = self.comm.allgather(code)
        if self.comm.rank == 0:
            _say(line)
            if show_trace:
                traceback.print_exc()
        return max(codes)

    def close(self) -> None:
        if self.comm is not None:
            self.comm.Free()
            self.comm = None


def warn_unused_options(args: argparse.Namespace, before: dict | None) -> None:
    """After a PETSc command that succeeded: one warning line on rank 0 naming every
    option never queried (PETSc's -options_left), unless -options_left is false."""
    if "petsc4py.PETSc" not in sys.modules:  # this command never started PETSc (bench preprocess)
        given = [a for a in args.petsc_args if a.startswith("-") and not _NEGATIVE_VALUE.match(a)]
        if given and "-options_left" not in given and log.rank() == 0:
            _say(f"facepetsc {args.command}: warning: PETSc option(s) never used: {', '.join(given)} "
                 "(this command does not run PETSc)")
        return
    from facepetsc.solvers import options
    if not options.wants_unused_warning():
        return
    mpicomm = None
    if getattr(args, "collective", False):
        from mpi4py import MPI
        mpicomm = MPI.COMM_WORLD
    unused = options.unused_options(before, mpicomm)
    if unused and log.rank() == 0:
        _say(options.unused_warning(args.command, unused))


def _split_petsc_help(argv: list[str]) -> tuple[list[str], list[str]]:
    """PETSc's -help (argparse would read it as -h elp)."""
    keep = [a for a in argv if a != "-help"]
    return keep, ["-help"] * (len(keep) != len(argv))


def main(argv: Sequence[str] | None = None) -> int:
    """The console script: run one sub-command; returns the exit code."""
    argv = sys.argv[1:] if argv is None else list(argv)
    argv, petsc_help = _split_petsc_help(argv)
    parser = build_parser()
    # PETSc options (-ksp_type …) pass through to PETSc untouched
    args, rest = parser.parse_known_args(join_negative_values(parser, argv))
    if args.command is None:
        parser.print_help()
        return EXIT_ERROR
    unknown = [a for a in rest if a.startswith("--")]
    if unknown:
        if getattr(args, "collective", False) and log.rank() != 0:
            parser.exit(EXIT_ERROR)
        parser.exit(EXIT_ERROR, f"facepetsc {args.command}: error: unrecognised arguments: {' '.join(unknown)} "
                                f"(see facepetsc {args.command} --help)\n")
    args.petsc_args = rest + petsc_help
    log.configure_from_args(args)
    before = None
    petsc = args.command in PETSC_COMMANDS
    if petsc:
        before = init_petsc(args.petsc_args)
        if petsc_help:
            from facepetsc.solvers.options import print_help
            print_help()
    elif args.petsc_args:
        # the other commands never start PETSc (its signal handlers would turn a closed pipe,
        # `facepetsc inspect f.h5 | head`, into a PETSc abort), so PETSc options mean nothing to them
        parser.exit(EXIT_ERROR, f"facepetsc {args.command}: error: unrecognised arguments: "
                                f"{' '.join(args.petsc_args)} (PETSc options go to simulate and bench)\n")
    guard = FailureGuard(getattr(args, "collective", False), verbose=bool(getattr(args, "verbose", False)))
    try:
        check_outputs(args)
        code = args.func(args) or 0
        if petsc and code == 0:
            warn_unused_options(args, before)
        return code
    except BrokenPipeError:
        # the reader went away (`facepetsc inspect f.h5 | head`): stop quietly, as a
        # command killed by SIGPIPE does; stdout to /dev/null so the exit's flush cannot fail again
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_BROKEN_PIPE
    except (Exception, KeyboardInterrupt) as exc:
        return guard.fail(args.command, exc)
    finally:
        guard.close()
        restore_petsc_options(before)
        if petsc and before is None and "petsc4py.PETSc" in sys.modules:
            # this process ends with the command: its exit (the interpreter freeing the job's
            # objects and modules, before PETSc's own finalisation) is a stage of its own
            from facepetsc.solvers.log_stages import stage
            stage("facepetsc: exit").push()


if __name__ == "__main__":
    sys.exit(main())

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
from dataclasses import dataclass
from typing import Callable, Sequence

import petsc4py

# A command started without mpirun initialises MPI as a singleton: Open MPI then starts its server
# (orted) unless told the process is on its own, which facepetsc is (it never spawns): 0.2-0.4 s
# less per command (measured on this machine). Under mpirun the launcher's settings stand.
if "OMPI_COMM_WORLD_SIZE" not in os.environ and "PMIX_RANK" not in os.environ:
    os.environ.setdefault("OMPI_MCA_ess_singleton_isolated", "1")

from facepetsc import __version__, log, results  # noqa: E402
from facepetsc.errors import FacepetscError, InputError
from facepetsc.paths import OutputClaim, claim_output

from . import cmd_bench, cmd_outputs, cmd_plan, cmd_planning, cmd_preprocess, cmd_reports, cmd_simulate

# in the order of the pipeline; each has register(subparsers)
COMMAND_MODULES = (
    cmd_preprocess,   # preprocess, phantom
    cmd_plan,         # plan new|show (a group: more sub-commands register in cmd_plan.register)
    cmd_simulate,     # simulate
    cmd_outputs,      # render, export, inspect
    cmd_reports,      # landmarks, compare, report
    cmd_bench,        # bench plate|system|preprocess|surgery
    cmd_planning,     # basis, simulate --basis/--band, plan fit, studio (after simulate: it extends it)
)

# the commands that run PETSc and so take PETSc options (-ksp_type ..., -log_view, -help)
PETSC_COMMANDS = ("simulate", "bench", "basis")
# how long ranks that failed wait for the others before aborting the job
FAILURE_WAIT_S = 5.0
# how long a rank that aborts the job lets mpirun forward its error line first
ABORT_FORWARD_S = 0.5
EXIT_ERROR, EXIT_INTERRUPT, EXIT_BROKEN_PIPE = 2, 130, 141
_NEGATIVE_VALUE = re.compile(r"^-(\d|\.\d)")

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")


@dataclass(frozen=True)
class Output:
    """One output of a command, as the output policy (facepetsc.paths) sees it.

    option: the args attribute holding the path; inputs: the args attributes holding
    the paths the command reads (None: not given); suffixes: the extensions allowed;
    folder_ok: the output may be a folder (written into, or made: phantom's DICOM
    series, a bench's work folder; its parent must exist); when: an args attribute that
    must be true for the output to be written (landmarks --csv); files(args, path): the
    files written, the first one locked (default: [path]; called with path None too, when
    the command writes without the option: export beside the result); lock: False when the job
    claims the output itself (simulate: claim_result on rank 0, with the existing-result
    rule); default(args): the path when the option is not given; makes_default_folder:
    that default's folder is made when missing (the bench commands' out/, the one
    folder facepetsc makes)."""
    option: str
    inputs: tuple[str, ...] = ()
    suffixes: tuple[str, ...] | None = None
    folder_ok: bool = False
    when: str | None = None
    files: Callable[[argparse.Namespace, str | None], list[str]] | None = None
    lock: bool = True
    default: Callable[[argparse.Namespace], str] | None = None
    makes_default_folder: bool = False


def _simulate_files(args, out):
    return [out, results.partial_path(out), *results.xdmf_paths(out, getattr(args, "model_kind", "surface"))]


def _export_files(args, out):
    from facepetsc.outputs.export import export_paths
    # every name it may write (bone_* or skull_* depend on what the result holds); out None: beside the result
    paths = {**export_paths(args.file, out, args.format, skull=True, bone=True),
             **export_paths(args.file, out, args.format, skull=True, bone=False)}
    return list(paths.values())


def _bench(option, name, **kw):
    """A bench output: by default out/<name> (out/ made when missing)."""
    return Output(option, default=lambda args: os.path.join("out", name(args) if callable(name) else name),
                  makes_default_folder=True, **kw)


def _ranks():
    from mpi4py import MPI
    return MPI.COMM_WORLD.size


# command (bench: "bench NAME") -> its outputs; claim_outputs applies them before the work
# starts and the locks are held until the command ends. tests/test_failures.py checks that
# every command taking an output path (--out, --png, --csv FILE, --picture) is here.
OUTPUT_RULES: dict[str, tuple[Output, ...]] = {
    "preprocess": (Output("out", ("input", "labels")),),
    "phantom": (Output("out", folder_ok=True),),
    "simulate": (Output("out", ("model", "plan"), files=_simulate_files, lock=False),),
    "render": (Output("out", ("file",), IMAGE_SUFFIXES),),
    # --out DIR/ (or an existing DIR) writes DIR/<result name>_*; without --out beside the result
    "export": (Output("out", ("file",), folder_ok=True, files=_export_files),),
    "landmarks": (Output("out", ("file",), when="csv"), Output("png", ("file",), (".png",), when="bone")),
    "compare": (Output("png", ("a", "b"), (".png",)),),
    "report": (Output("out", ("file", "reference")),),
    "basis": (Output("out", ("model", "plan"), (".h5",)),),
    "plan fit": (Output("out", ("basis",), (".toml",)),),
    "studio": (Output("out", ("basis",), (".html", ".htm")),),
    "plan new": (Output("out", ("model",), (".toml",)),),
    "plan show": (Output("out", ("model", "plan"), IMAGE_SUFFIXES),),
    "bench plate": (_bench("csv", "bench_plate.csv"),),
    "bench system": (_bench("csv", lambda args: f"bench_system_np{_ranks()}.csv"),),
    "bench preprocess": (_bench("csv", "bench_preprocess.csv"), Output("picture", suffixes=(".png",))),
    "bench ct-read": (_bench("csv", "bench_ct_read.csv"),),
    # work folders: the bench makes the folder (its parent must exist); --reuse reads what is in it
    "bench surgery": (_bench("out", "bench_surgery", folder_ok=True),),
    "bench calibrate-springs": (_bench("out", "calibrate_springs", folder_ok=True),),
    "bench volume": (_bench("out", "bench_volume", folder_ok=True),),
    "bench speed": (_bench("out", "bench_speed", folder_ok=True),),
}


def command_name(args: argparse.Namespace) -> str:
    """The OUTPUT_RULES key of a parsed command line ("render", "bench plate", "plan new", ...)."""
    if args.command == "bench":
        return f"bench {args.bench}"
    if args.command == "plan":
        return f"plan {args.plan_command}"
    return args.command


def claim_outputs(args: argparse.Namespace) -> list[OutputClaim]:
    """The output policy (facepetsc.paths.claim_output) for every output of the command
    (OUTPUT_RULES), before any work; returns the held claims (closed when the command
    ends). A default path is filled into args. A collective job checks on every rank and
    locks on rank 0 (the rank that writes); a refusal on any rank is raised on all."""
    comm = None
    if getattr(args, "collective", False):
        from mpi4py import MPI
        if MPI.COMM_WORLD.size > 1:
            comm = MPI.COMM_WORLD.Dup()  # its own context (FailureGuard's reasoning)
    writes = comm is None or comm.rank == 0
    claims, error = [], None
    try:
        for rule in OUTPUT_RULES.get(command_name(args), ()):
            if rule.when is not None and not getattr(args, rule.when, False):
                continue
            path = getattr(args, rule.option, None)
            if path is None and rule.default is not None:
                path = rule.default(args)
                setattr(args, rule.option, path)
                if rule.makes_default_folder:
                    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
            if path is None and rule.files is None:
                continue  # nothing written (an optional output not asked for)
            files = rule.files(args, path) if rule.files else [path]
            inputs = [getattr(args, name, None) for name in rule.inputs]
            claims.append(claim_output(files[0], inputs, also=files[1:], suffixes=rule.suffixes,
                                       what="--" + rule.option, folder_ok=rule.folder_ok and files[0] == path,
                                       lock=rule.lock and writes))
    except (FacepetscError, OSError) as exc:
        error = exc
    if comm is not None:
        try:
            said = comm.allgather(None if error is None else _error_text(error))
        finally:
            comm.Free()
        first = next((e for e in said if e is not None), None)
        if error is None and first is not None:
            error = InputError(first)
    if error is not None:
        for claim in claims:
            claim.close()
        raise error
    return claims


def _error_text(exc: BaseException) -> str:
    """An error's text without the command: `FILE: reason` for an OSError."""
    if isinstance(exc, OSError) and exc.strerror:
        return f"{exc.filename}: {exc.strerror}" if exc.filename else exc.strerror
    return str(exc)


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
        return f"facepetsc {command}: error: {_error_text(exc)}"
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
    claims = []
    try:
        claims = claim_outputs(args)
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
        for claim in claims:
            claim.close()
        guard.close()
        restore_petsc_options(before)
        if petsc and before is None and "petsc4py.PETSc" in sys.modules:
            # this process ends with the command: its exit (the interpreter freeing the job's
            # objects and modules, before PETSc's own finalisation) is a stage of its own
            from facepetsc.solvers.log_stages import stage
            stage("facepetsc: exit").push()


if __name__ == "__main__":
    sys.exit(main())

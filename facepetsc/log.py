"""Log lines with levels and progress bars, for every facepetsc command.

Under MPI only rank 0 speaks: the other ranks log errors only (prefixed with
their rank), so output from several ranks never interleaves in normal runs.
Nothing here communicates: every function is safe to call on any subset of
ranks, at any time.

API for commands (preprocess, simulate, render, …)::

    from facepetsc.log import get_logger, progress
    log = get_logger(__name__)            # "facepetsc.<module>" logger
    log.info("assembled %d triangles", nt)
    for k in progress(range(1, steps + 1), desc="steps"):
        ...

`facepetsc --quiet …` / `facepetsc CMD … --quiet` (wired in cli.py) calls
set_verbosity(True): warnings and errors only, no progress bars.
"""
import argparse
import logging
import os
import sys
import time

_ROOT = "facepetsc"
_RANK_ENV = ("OMPI_COMM_WORLD_RANK", "PMIX_RANK", "PMI_RANK", "MV2_COMM_WORLD_RANK", "SLURM_PROCID")
_state = {"quiet": False, "verbose": False, "handler": None}


def rank():
    """MPI rank of this process (0 when not under MPI); never initialises MPI."""
    mpi = sys.modules.get("mpi4py.MPI")
    if mpi is not None:
        try:
            if mpi.Is_initialized() and not mpi.Is_finalized():
                return mpi.COMM_WORLD.rank
        except Exception:
            pass
    for name in _RANK_ENV:
        value = os.environ.get(name)
        if value is not None and value.strip().isdigit():
            return int(value)
    return 0


class _Formatter(logging.Formatter):
    def format(self, record):
        r = rank()
        who = f"[rank {r}] " if r != 0 else ""
        level = "" if record.levelno == logging.INFO else f"{record.levelname.lower()}: "
        name = record.name[len(_ROOT) + 1:] if record.name.startswith(_ROOT + ".") else record.name
        text = f"{who}{name}: {level}{record.getMessage()}"
        if record.exc_info:
            text += "\n" + self.formatException(record.exc_info)
        return text


class _Handler(logging.StreamHandler):
    """One write per record, flushed: whole lines even when ranks share stderr."""

    def emit(self, record):
        try:
            msg = self.format(record) + "\n"
            stream = sys.stderr          # looked up per record (pytest capture swaps it)
            stream.write(msg)
            stream.flush()
        except Exception:
            self.handleError(record)


def _level():
    if rank() != 0:
        return logging.ERROR
    if _state["quiet"]:
        return logging.WARNING
    return logging.DEBUG if _state["verbose"] else logging.INFO


def _configure():
    root = logging.getLogger(_ROOT)
    if _state["handler"] is None:
        handler = _Handler()
        handler.setFormatter(_Formatter())
        root.addHandler(handler)
        root.propagate = False
        _state["handler"] = handler
    root.setLevel(_level())
    return root


def get_logger(name=None):
    """A logger under "facepetsc" (levels: debug, info, warning, error)."""
    _configure()
    if not name or name == _ROOT:
        return logging.getLogger(_ROOT)
    if name.startswith(_ROOT + "."):
        return logging.getLogger(name)
    return logging.getLogger(f"{_ROOT}.{name}")


def status_lines(logger, quiet=False):
    """A job's status lines: say(message) logs the message at info level on `logger`,
    or nothing when quiet."""
    def say(message):
        if not quiet:
            logger.info(message)
    return say


def set_verbosity(quiet=False, verbose=False):
    """quiet: warnings and errors only, no progress; verbose: debug lines too."""
    _state["quiet"] = bool(quiet)
    _state["verbose"] = bool(verbose) and not quiet
    _configure()


def add_arguments(parser):
    """--quiet / --verbose on a parser and on its nested sub-command parsers
    (cli.py calls it for the top parser and every sub-command)."""
    existing = {s for a in parser._actions for s in a.option_strings}
    if "--quiet" not in existing:
        parser.add_argument("-q", "--quiet", action="store_true", default=argparse.SUPPRESS,
                            help="warnings and errors only, no progress bars")
    if "--verbose" not in existing:
        parser.add_argument("--verbose", action="store_true", default=argparse.SUPPRESS,
                            help="debug log lines too")
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                add_arguments(sub)


def configure_from_args(args):
    set_verbosity(getattr(args, "quiet", False), getattr(args, "verbose", False))


def _bar_allowed(quiet):
    if quiet or _state["quiet"] or rank() != 0:
        return False
    try:
        return sys.stderr.isatty()
    except Exception:
        return False


def progress(iterable, total=None, desc="", quiet=False, every_s=10.0, logger=None):
    """Iterate over `iterable`, showing progress on rank 0.

    A bar (redrawn at most 10 times a second) when stderr is a terminal;
    otherwise an info log line at most every `every_s` seconds and one at the
    end; nothing on other ranks, under `quiet=True` or after set_verbosity(True).
    Never communicates, so ranks may call it with different iterables."""
    if total is None:
        try:
            total = len(iterable)
        except TypeError:
            total = None
    if quiet or _state["quiet"] or rank() != 0:
        yield from iterable
        return
    log = logger or get_logger("progress")
    bar = _bar_allowed(quiet)
    label = desc or "progress"
    t0 = last = time.monotonic()
    n = 0

    def draw(final=False):
        elapsed = time.monotonic() - t0
        if total:
            frac = min(n / total, 1.0)
            width = 30
            fill = int(round(frac * width))
            text = f"\r{label} [{'#' * fill}{'.' * (width - fill)}] {n}/{total} {elapsed:6.1f} s"
        else:
            text = f"\r{label} {n} {elapsed:6.1f} s"
        sys.stderr.write(text + ("\n" if final else ""))
        sys.stderr.flush()

    try:
        if bar:
            draw()
        for item in iterable:
            yield item
            n += 1
            now = time.monotonic()
            if bar and now - last >= 0.1:
                draw()
                last = now
            elif not bar and now - last >= every_s:
                log.info("%s: %s%s, %.1f s", label, n, f"/{total}" if total else "", now - t0)
                last = now
    finally:
        if bar:
            draw(final=True)
        else:
            log.info("%s: %s%s done in %.1f s", label, n, f"/{total}" if total else "",
                     time.monotonic() - t0)

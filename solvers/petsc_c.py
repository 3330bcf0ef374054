"""The few PETSc C functions petsc4py 3.18 does not wrap, called through ctypes.

petsc4py's `PETSc.Options` cannot tell whether an option was ever queried
(PETSc's `-options_left`), and its `Log.Stage` objects exist only for the
stages it registered (petsc4py's own empty stage 1, which -log_view lists as
"Unknown", cannot be reached to hide it). Both live in the libpetsc this
process already runs: it is found in the process's memory map, so ctypes
binds the very library (and options database) petsc4py uses.
"""
from __future__ import annotations

import ctypes
import functools
import glob
import os

from petsc4py import PETSc  # initialised by facepetsc.cli with the command line's PETSc options

__all__ = ["options_left", "hide_log_stage"]

_INT = ctypes.c_int64 if PETSc.IntType().itemsize == 8 else ctypes.c_int32


@functools.lru_cache(maxsize=1)
def libpetsc() -> ctypes.CDLL:
    """The loaded libpetsc (the one petsc4py's extension links)."""
    try:
        with open("/proc/self/maps") as maps:
            paths = [line.split()[-1] for line in maps if "/libpetsc" in line and ".so" in line]
    except OSError:  # not Linux: the library next to the configured PETSc
        paths = []
    if not paths:
        import petsc4py
        paths = sorted(glob.glob(os.path.join(petsc4py.get_config()["PETSC_DIR"], "lib", "libpetsc*.so*")))
    return ctypes.CDLL(paths[0])


def _check(ierr: int, what: str) -> None:
    if ierr:
        raise RuntimeError(f"PETSc error {ierr} in {what}")


def options_left() -> dict[str, str]:
    """Options in the database that no one ever queried, name (no leading '-') -> value
    ('' for a flag): PetscOptionsLeftGet, what -options_left lists at PetscFinalize."""
    lib = libpetsc()
    count, names, values = _INT(), ctypes.POINTER(ctypes.c_char_p)(), ctypes.POINTER(ctypes.c_char_p)()
    _check(lib.PetscOptionsLeftGet(None, ctypes.byref(count), ctypes.byref(names), ctypes.byref(values)),
           "PetscOptionsLeftGet")
    try:
        return {names[i].decode(): (values[i] or b"").decode() for i in range(count.value)}
    finally:
        lib.PetscOptionsLeftRestore(None, ctypes.byref(count), ctypes.byref(names), ctypes.byref(values))


def hide_log_stage(stage_id: int) -> None:
    """Leave log stage `stage_id` out of -log_view (PetscLogStageSetVisible)."""
    _check(libpetsc().PetscLogStageSetVisible(ctypes.c_int(stage_id), 0), "PetscLogStageSetVisible")

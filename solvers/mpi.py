"""MPI helpers every solver uses: the communicator pair, and running a function
on every rank (or on rank 0) so that an error on one rank is raised on all.

A rank that raises alone and goes on would wait forever in the next
collective call of the others (a deadlock); `collective` makes every rank
raise together instead.
"""
from petsc4py import PETSc  # initialised by facepetsc.cli with the command line's PETSc options

from facepetsc.errors import NumericalError

__all__ = ["mpi_comm", "collective", "on_root"]


def mpi_comm(comm):
    """(PETSc communicator, mpi4py communicator) from either kind or None."""
    if comm is None:
        comm = PETSc.COMM_WORLD
    if isinstance(comm, PETSc.Comm):
        return comm, comm.tompi4py()
    return PETSc.Comm(comm), comm  # an mpi4py communicator


def collective(mpicomm, func, *args, **kwargs):
    """Run func on every rank; if it raises anywhere, raise on every rank.

    Keeps ranks from going alone into the next collective call (a deadlock)."""
    error = None
    try:
        result = func(*args, **kwargs)
    except Exception as exc:  # re-raised below, on all ranks
        error, result = exc, None
    messages = mpicomm.allgather(None if error is None else f"{type(error).__name__}: {error}")
    if error is not None:
        raise error
    failed = [(r, m) for r, m in enumerate(messages) if m is not None]
    if failed:
        rank, message = failed[0]
        raise NumericalError(f"rank {rank} failed: {message}")
    return result


def on_root(mpicomm, func, *args, **kwargs):
    """Run func on rank 0 only (file output); an error there is raised on every rank."""
    return collective(mpicomm, func if mpicomm.rank == 0 else (lambda *a, **k: None), *args, **kwargs)

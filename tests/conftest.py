"""Pytest set-up for 1 and N MPI ranks.

Under mpirun every rank runs the same tests in the same order. A failure on
any rank is made a failure on every rank (so no rank goes on alone into a
collective and hangs), and each rank gets its own temporary directory.
"""
import gc
import os

import pytest

try:
    from mpi4py import MPI
    COMM = MPI.COMM_WORLD.Dup()  # its own context: never mixed with the library's collectives
except Exception:  # pragma: no cover - mpi4py is part of the stack
    COMM = None

RANK = COMM.rank if COMM is not None else 0
SIZE = COMM.size if COMM is not None else 1


def pytest_configure(config):
    if SIZE > 1 and not config.option.basetemp:
        # one folder per rank and per job (rank 0 makes it, every rank learns its name), so two
        # mpirun pytest jobs on one machine never delete each other's files
        import tempfile
        job = COMM.bcast(tempfile.mkdtemp(prefix=f"facepetsc-pytest-np{SIZE}-") if RANK == 0 else None, root=0)
        config.option.basetemp = os.path.join(job, f"rank{RANK}")
    if SIZE > 1:
        # Destroying a parallel PETSc object is collective. Python's cyclic
        # collector runs at moments that differ between ranks, so a PETSc object
        # in a reference cycle (a test's exception traceback holds frames) would
        # be destroyed on one rank only and hang the next collective. Collect
        # only at test boundaries, on every rank together (below).
        gc.disable()


@pytest.fixture(autouse=True)
def collect_petsc_garbage_together():
    yield
    if SIZE > 1:
        gc.collect()
        from petsc4py import PETSc
        PETSc.garbage_cleanup(PETSc.COMM_WORLD)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    if SIZE == 1 or call.when not in ("setup", "call"):
        return
    failed_here = report.failed
    failed_ranks = COMM.allgather(RANK if failed_here else -1)
    failed_ranks = [r for r in failed_ranks if r >= 0]
    if failed_ranks and not failed_here:
        report.outcome = "failed"
        report.longrepr = f"failed on rank(s) {failed_ranks} (this is rank {RANK})"


@pytest.fixture
def comm():
    """The world communicator (all ranks of this pytest run)."""
    return COMM


@pytest.fixture(scope="session")
def phantom_ct(tmp_path_factory):
    """The small phantom head CT (48 x 96 x 96 voxels, .npz), written once per run: the path.
    Under mpirun each rank writes its own copy into its own folder (pytest_configure)."""
    from facepetsc import cli
    ct = str(tmp_path_factory.mktemp("phantom") / "ct.npz")
    assert cli.main(["phantom", "--out", ct, "--shape", "48,96,96", "-q"]) == 0
    return ct


@pytest.fixture(scope="session")
def model_path(phantom_ct):
    """phantom_ct preprocessed once per run into a model of 1500 triangles, beside it: the path.
    Shared by every test file that needs a real model; tests read it, none writes it."""
    from facepetsc import cli
    model = os.path.join(os.path.dirname(phantom_ct), "model.h5")
    assert cli.main(["preprocess", phantom_ct, "--out", model, "--triangles", "1500", "-q"]) == 0
    return model


@pytest.fixture
def rank0(monkeypatch):
    """facepetsc's log speaks as rank 0 does (under mpirun the others log errors only)."""
    from facepetsc import log
    monkeypatch.setattr(log, "rank", lambda: 0)
    log.set_verbosity(False)
    yield
    log.set_verbosity(False)

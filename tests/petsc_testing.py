"""Helpers the PETSc tests share: options set for one block, files every rank sees, boundary DOFs, a 3-rank run."""
import contextlib
import os
import subprocess
import sys

import numpy as np
from petsc4py import PETSc


@contextlib.contextmanager
def petsc_options(**values):
    """PETSc options set for the block, removed after it."""
    opts = PETSc.Options()
    for key, value in values.items():
        opts.setValue(key, value)
    try:
        yield
    finally:
        for key in values:
            opts.delValue(key)


def shared_files(folder, names, texts=None):
    """The paths of `names` in rank 0's `folder`, the same on every rank (a job on all ranks reads and
    writes one file), once rank 0 has written `texts` ({name: text}) there."""
    comm = PETSc.COMM_WORLD.tompi4py()
    folder = comm.bcast(str(folder), root=0)
    if comm.rank == 0:
        for name, text in (texts or {}).items():
            with open(os.path.join(folder, name), "w") as f:
                f.write(text)
    comm.barrier()
    return [os.path.join(folder, name) for name in names]


def boundary_dofs(dm):
    """Every DOF on the mesh boundary (a clamped plate)."""
    bv, be = dm.boundary()
    return np.concatenate([dm.vertex_dofs(bv), dm.edge_dofs(be)])


def run_on_three_ranks(module, call, out):
    """`module.call` under `mpirun --oversubscribe -n 3` (from a 1-rank pytest); rank 0 saves the
    array it returns to `out`; returns that array."""
    script = (
        "import sys, numpy as np\n"
        f"sys.path.insert(0, {os.path.dirname(__file__)!r})\n"
        f"import {module}\n"
        "from petsc4py import PETSc\n"
        f"result = {module}.{call}\n"
        f"PETSc.COMM_WORLD.rank == 0 and np.save({str(out)!r}, result)\n")
    env = dict(os.environ, OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1")
    subprocess.run(["mpirun", "--oversubscribe", "-n", "3", sys.executable, "-c", script],
                   check=True, env=env, timeout=300, stdout=subprocess.DEVNULL)
    return np.load(out)

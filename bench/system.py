"""`facepetsc bench system [--triangles 3100 40000] [--element paper|hct|all]`: assembly,
factorisation and three solves of face-sized systems (seed-like coefficients).
Runs under mpirun; median of --repeat runs after one warm-up."""
import argparse
import time

import numpy as np

from facepetsc import fem
from facepetsc.solvers.surface.assembly import FEMSystem

from .tables import emit, fem_rows


def face_like_mesh(ntri, seed=0):
    """A jittered grid over a 200 x 160 mm patch with about `ntri` triangles."""
    n = max(2, int(round(np.sqrt(ntri / 2 / 1.25))))
    nu, nv = int(round(1.25 * n)) + 1, n + 1
    u, v = np.meshgrid(np.linspace(0, 200, nu), np.linspace(0, 160, nv))
    pts = np.stack([u.ravel(), v.ravel()], 1)
    rng = np.random.default_rng(seed)
    inner = (pts[:, 0] > 0) & (pts[:, 0] < 200) & (pts[:, 1] > 0) & (pts[:, 1] < 160)
    pts[inner] += rng.uniform(-0.25, 0.25, (inner.sum(), 2)) * [200 / (nu - 1), 160 / (nv - 1)]
    i, j = np.meshgrid(np.arange(nu - 1), np.arange(nv - 1))
    a = (j * nu + i).ravel()
    b, c, d = a + 1, a + nu + 1, a + nu
    tris = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return pts, tris


def face_system(ntri, element, comm=None):
    """Seed-like scene: alpha = 0.01, beta = 0.02, rim rigid, 3 right-hand sides."""
    pts, tris = face_like_mesh(ntri)
    dm = fem.DofMap(pts, tris)
    bv, be = dm.boundary()
    fixed = np.concatenate([dm.vertex_dofs(bv), dm.edge_dofs(be)])
    load = np.stack([np.ones(len(tris)), 0.5 * np.ones(len(tris)), -np.ones(len(tris))], 1)
    t0 = time.perf_counter()
    system = FEMSystem(pts, tris, fixed, element=element, comm=comm)
    system.assemble((0.01, 0.0, 0.01), (0.02, 0.04, 0.02))
    rhs = system.rhs(f_const=load, ncomp=3)
    t1 = time.perf_counter()
    system.solve(rhs)
    t2 = time.perf_counter()
    system.destroy()
    return {"element": element, "triangles": len(tris), "dofs": dm.ndof, "free_dofs": system.nfree,
            "assemble_s": t1 - t0, "solve_s": t2 - t1}


def run_system(args: argparse.Namespace) -> int:
    """The system table (and CSV); rank 0 prints."""
    comm, _, rows = fem_rows(args, args.triangles, face_system)
    columns = ["element", "triangles", "dofs", "free_dofs", "assemble_s", "solve_s", "total_s", "ranks"]
    emit(rows, columns, args, f"out/bench_system_np{comm.size}.csv", comm.rank)
    return 0

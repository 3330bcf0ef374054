"""`facepetsc bench`: speed against error, printed as tables, written as CSV.

    facepetsc bench plate  [--element paper|hct|all] [--levels N] [--json] [--peer skfem]
    facepetsc bench system [--triangles 3100 40000] [--element ...]

Runs under mpirun (the FEM rows use every rank; the peer runs on rank 0).
Each row is the median of --repeat runs after one warm-up: the machines are
shared and noisy, compare ratios within one run.
"""
import csv
import json
import os
import statistics
import sys
import time

import numpy as np

PLATE_REFERENCE = 0.001265319064  # Timoshenko & Woinowsky-Krieger, clamped square, centre


def register(subparsers):
    p = subparsers.add_parser("bench", help="benchmarks: speed against error")
    sub = p.add_subparsers(dest="bench", metavar="BENCH", required=True)
    plate = sub.add_parser("plate", help="clamped unit square plate under uniform load")
    plate.add_argument("--element", default="all", choices=["paper", "hct", "all"])
    plate.add_argument("--levels", type=int, default=5, help="refinement levels 1..N (level L: 4*4^L triangles)")
    plate.add_argument("--json", action="store_true", help="one JSON object per row")
    plate.add_argument("--peer", choices=["skfem"], help="also run scikit-fem's Argyris element (rank 0)")
    plate.add_argument("--repeat", type=int, default=3)
    plate.add_argument("--csv", default=None, help="write the rows here (default out/bench_plate.csv)")
    plate.set_defaults(func=run_plate, collective=True)
    system = sub.add_parser("system", help="assembly + factorisation + 3 solves of face-sized systems")
    system.add_argument("--triangles", type=int, nargs="+", default=[3100, 40000])
    system.add_argument("--element", default="all", choices=["paper", "hct", "all"])
    system.add_argument("--repeat", type=int, default=3)
    system.add_argument("--json", action="store_true")
    system.add_argument("--csv", default=None, help="default out/bench_system.csv")
    system.set_defaults(func=run_system, collective=True)


def clamped_plate_fem(level, element, comm=None):
    """One clamped-plate solve; returns (row dict, DOF vector)."""
    from facepetsc import fem, mesh
    from solvers.api import check_anchored
    from solvers.assembly import FEMSystem
    pts, tris = mesh.refine_red(*mesh.unit_square_symmetric(), level)
    dm = fem.DofMap(pts, tris)
    bv, be = dm.boundary()
    fixed = np.concatenate([dm.vertex_dofs(bv), dm.edge_dofs(be)])
    t0 = time.perf_counter()
    system = FEMSystem(pts, tris, fixed, element=element, comm=comm)  # its own DofMap: timed
    check_anchored(system)
    system.assemble((0.0, 0.0, 0.0), (1.0, 2.0, 1.0))
    rhs = system.rhs(f_const=np.ones(len(tris)))
    t1 = time.perf_counter()
    x = system.solve(rhs)
    t2 = time.perf_counter()
    a = system.full_vector(x)[:, 0]
    system.destroy()
    centre = np.flatnonzero(np.all(np.abs(pts - 0.5) < 1e-12, axis=1))[0]
    w = float(a[3 * centre])
    return {"element": element, "level": level, "triangles": len(tris), "dofs": dm.ndof,
            "w_center": w, "rel_error": abs(w - PLATE_REFERENCE) / PLATE_REFERENCE,
            "assemble_s": t1 - t0, "solve_s": t2 - t1}, a


def clamped_plate_skfem(level):
    """scikit-fem's Argyris element, fully clamped (w, grad w, w_n and the
    tangential second derivatives w_tt, w_tn on the boundary)."""
    from skfem import Basis, BilinearForm, ElementTriArgyris, MeshTri, asm, condense, solve
    from skfem.helpers import dd, ddot
    from skfem.models.poisson import unit_load

    @BilinearForm
    def bilinf(u, v, w):
        return ddot(dd(u), dd(v))

    m = MeshTri.init_symmetric().refined(level)
    t0 = time.perf_counter()
    ib = Basis(m, ElementTriArgyris())
    k = asm(bilinf, ib)
    f = asm(unit_load, ib)
    dofs = [ib.get_dofs().all(["u", "u_x", "u_y", "u_n", "u_xy"]),
            ib.get_dofs(lambda x: np.isclose(x[1], 0) | np.isclose(x[1], 1)).all(["u_xx"]),
            ib.get_dofs(lambda x: np.isclose(x[0], 0) | np.isclose(x[0], 1)).all(["u_yy"])]
    kc, fc, _, idx = condense(k, f, D=np.unique(np.concatenate(dofs)))
    t1 = time.perf_counter()
    x = np.zeros(k.shape[0])
    x[idx] = solve(kc, fc)
    t2 = time.perf_counter()
    centre = np.flatnonzero(np.all(np.abs(m.p.T - 0.5) < 1e-12, axis=1))[0]
    w = float(x[ib.nodal_dofs[0, centre]])
    return {"element": "skfem-argyris", "level": level, "triangles": m.t.shape[1], "dofs": k.shape[0],
            "w_center": w, "rel_error": abs(w - PLATE_REFERENCE) / PLATE_REFERENCE,
            "assemble_s": t1 - t0, "solve_s": t2 - t1}


def median_row(run, repeat, comm=None):
    """Warm up once, then the median of `repeat` runs (times agreed over ranks: max)."""
    run()
    rows = [run() for _ in range(max(1, repeat))]
    row = dict(rows[0])
    for key in ("assemble_s", "solve_s"):
        values = [r[key] for r in rows]
        if comm is not None:
            values = [comm.allreduce(v, op=_max_op()) for v in values]
        row[key] = statistics.median(values)
    row["total_s"] = row["assemble_s"] + row["solve_s"]
    return row


def _max_op():
    from mpi4py import MPI
    return MPI.MAX


def emit(rows, columns, args, default_csv, rank):
    if rank != 0:
        return
    if args.json:
        for row in rows:
            print(json.dumps({k: row[k] for k in columns}))
    else:
        widths = [max(len(c), 11) for c in columns]
        print("  ".join(c.rjust(w) for c, w in zip(columns, widths)))
        for row in rows:
            cells = []
            for c, w in zip(columns, widths):
                v = row[c]
                cells.append((f"{v:.4g}" if isinstance(v, float) else str(v)).rjust(w))
            print("  ".join(cells))
    path = args.csv or default_csv
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=columns + ["ranks"], extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    if not args.json:
        print(f"# wrote {path}")


def observed_orders(rows):
    """log2 of successive error ratios, per element (a level halves h)."""
    out = {}
    for row in rows:
        out.setdefault(row["element"], []).append(row["rel_error"])
    return {el: [float(np.log2(e1 / e2)) for e1, e2 in zip(errs, errs[1:])] for el, errs in out.items()}


def fem_rows(args, sizes, run):
    """Median rows of run(size, element) for each element and size, on all ranks."""
    from petsc4py import PETSc  # initialised with the command line's options by facepetsc.cli
    comm = PETSc.COMM_WORLD.tompi4py()
    elements = ["paper", "hct"] if args.element == "all" else [args.element]
    rows = []
    for element in elements:
        for size in sizes:
            row = median_row(lambda: run(size, element), args.repeat, comm)
            row["ranks"] = comm.size
            rows.append(row)
    return comm, elements, rows


def run_plate(args):
    comm, elements, rows = fem_rows(args, range(1, args.levels + 1),
                                    lambda level, element: clamped_plate_fem(level, element)[0])
    if args.peer == "skfem" and comm.rank == 0:
        try:
            import skfem  # noqa: F401
        except ImportError:
            print("# peer skfem: scikit-fem is not installed, skipped", file=sys.stderr)
        else:
            for level in range(0, min(args.levels, 4) + 1):
                row = median_row(lambda: clamped_plate_skfem(level), args.repeat)
                row["ranks"] = 1
                rows.append(row)
    columns = ["element", "level", "triangles", "dofs", "w_center", "rel_error", "assemble_s", "solve_s"]
    if not args.json:
        columns = columns + ["total_s"]
    emit(rows, columns, args, "out/bench_plate.csv", comm.rank)
    if comm.rank == 0 and not args.json:
        for el, orders in observed_orders([r for r in rows if r["element"] in elements]).items():
            print(f"# observed order {el}: " + ", ".join(f"{o:.2f}" for o in orders))
        for target in (1e-4, 1e-5):
            best = {}
            for row in rows:
                if row["rel_error"] <= target:
                    el = row["element"]
                    best[el] = min(best.get(el, np.inf), row["total_s"])
            reached = ", ".join(f"{el} {t:.4f} s" for el, t in sorted(best.items())) or "not reached at these levels"
            print(f"# fastest to rel. error {target:g}: {reached}")
    return 0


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
    from facepetsc import fem
    from solvers.assembly import FEMSystem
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


def run_system(args):
    comm, _, rows = fem_rows(args, args.triangles, face_system)
    columns = ["element", "triangles", "dofs", "free_dofs", "assemble_s", "solve_s", "total_s", "ranks"]
    emit(rows, columns, args, f"out/bench_system_np{comm.size}.csv", comm.rank)
    return 0

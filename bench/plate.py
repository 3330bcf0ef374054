"""`facepetsc bench plate [--element paper|hct|all] [--levels N] [--json] [--peer skfem]`:
the clamped unit square plate under uniform load, error against the series
solution and time, beside scikit-fem's Argyris element (rank 0).

Runs under mpirun (the FEM rows use every rank). Each row is the median of
--repeat runs after one warm-up: compare ratios within one run.
"""
import argparse
import sys
import time

import numpy as np

from facepetsc import fem, mesh
from facepetsc.solvers.surface.assembly import FEMSystem
from facepetsc.solvers.surface.structure import check_anchored

from .tables import emit, fem_rows, median_row

PLATE_REFERENCE = 0.001265319064  # Timoshenko & Woinowsky-Krieger, clamped square, centre


def clamped_plate_fem(level, element, comm=None):
    """One clamped-plate solve; returns (row dict, DOF vector)."""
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
    # scikit-fem is the optional peer (only `--peer skfem` needs it): imported here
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


def observed_orders(rows):
    """log2 of successive error ratios, per element (a level halves h)."""
    out = {}
    for row in rows:
        out.setdefault(row["element"], []).append(row["rel_error"])
    return {el: [float(np.log2(e1 / e2)) for e1, e2 in zip(errs, errs[1:])] for el, errs in out.items()}


def run_plate(args: argparse.Namespace) -> int:
    """The plate table (and CSV); rank 0 prints."""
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

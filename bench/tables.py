"""What the benchmarks share: median rows over repeats, tables on rank 0, CSV."""
import csv
import io
import json
import statistics
import sys

from mpi4py import MPI
from petsc4py import PETSc  # initialised by facepetsc.cli with the command line's PETSc options

from facepetsc.schema import atomic_write_text


def csv_text(fieldnames, rows, **options):
    """The CSV of `rows` (dicts) as text, for an atomic write (the output policy)."""
    buf = io.StringIO(newline="")
    writer = csv.DictWriter(buf, fieldnames=fieldnames, **options)
    writer.writeheader()
    writer.writerows(rows)
    return buf.getvalue()


def median_row(run, repeat, comm=None):
    """Warm up once, then the median of `repeat` runs (times agreed over ranks: max)."""
    run()
    rows = [run() for _ in range(max(1, repeat))]
    row = dict(rows[0])
    for key in ("assemble_s", "solve_s"):
        values = [r[key] for r in rows]
        if comm is not None:
            values = [comm.allreduce(v, op=MPI.MAX) for v in values]
        row[key] = statistics.median(values)
    row["total_s"] = row["assemble_s"] + row["solve_s"]
    return row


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
    atomic_write_text(path, csv_text(columns + ["ranks"], rows, extrasaction="ignore"))
    if not args.json:
        print(f"# wrote {path}")


def fem_rows(args, sizes, run):
    """Median rows of run(size, element) for each element and size, on all ranks."""
    comm = PETSc.COMM_WORLD.tompi4py()
    elements = ["paper", "hct"] if args.element == "all" else [args.element]
    rows = []
    for element in elements:
        for size in sizes:
            row = median_row(lambda: run(size, element), args.repeat, comm)
            row["ranks"] = comm.size
            rows.append(row)
    return comm, elements, rows


def write_rows(rows, path, title):
    """Rows (dicts; keys in first-seen order) to a CSV at `path` and a `|` table on stdout (one process)."""
    if not rows:
        return
    keys = list(dict.fromkeys(k for r in rows for k in r))
    atomic_write_text(path, csv_text(keys, rows))
    print(f"\n## {title} ({path})")
    print(" | ".join(keys))
    for r in rows:
        print(" | ".join(f"{r[k]:.3g}" if isinstance(r.get(k), float) else str(r.get(k, "")) for k in keys))
    sys.stdout.flush()

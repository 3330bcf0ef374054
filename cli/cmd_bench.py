"""`facepetsc bench plate|system|preprocess|ct-read|surgery|volume`: the benchmarks (facepetsc.bench),
speed against error, printed as tables and written as CSV (and PNG).

Their output paths default under out/ (facepetsc.cli.OUTPUT_RULES fills them in and
makes out/ when missing); a path given on the command line follows the output policy."""
from __future__ import annotations

import argparse

# The handlers import the benchmark modules late: plate, system and surgery import
# petsc4py.PETSc, which must come after facepetsc.cli.init_petsc has handed PETSc the
# command line's options (-log_view, -ksp_type ...).

def _petsc_bench(module: str, run: str, args: argparse.Namespace) -> int:
    """A benchmark that runs PETSc: its imports in the log stage `facepetsc: start-up`,
    its own work in `facepetsc: bench` (its solves push their own stages over it)."""
    import importlib

    from facepetsc.solvers.log_stages import log_stage
    with log_stage("facepetsc: start-up"):
        bench = importlib.import_module(f"facepetsc.bench.{module}")
    with log_stage("facepetsc: bench"):
        return getattr(bench, run)(args)


def cmd_plate(args: argparse.Namespace) -> int:
    return _petsc_bench("plate", "run_plate", args)


def cmd_system(args: argparse.Namespace) -> int:
    return _petsc_bench("system", "run_system", args)


def cmd_preprocess(args: argparse.Namespace) -> int:
    from facepetsc.bench.preprocess import run_preprocess
    return run_preprocess(args)


def cmd_ct_read(args: argparse.Namespace) -> int:
    from facepetsc.bench.ct_read import run_ct_read
    return run_ct_read(args)


def cmd_surgery(args: argparse.Namespace) -> int:
    return _petsc_bench("surgery", "run_surgery", args)


def cmd_calibrate_springs(args: argparse.Namespace) -> int:
    return _petsc_bench("calibrate_springs", "run_calibrate", args)


def cmd_volume(args: argparse.Namespace) -> int:
    return _petsc_bench("volume", "run_volume", args)


def cmd_speed(args: argparse.Namespace) -> int:
    from facepetsc.bench.speed import run_speed
    return run_speed(args)


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("bench", help="benchmarks: speed against error")
    sub = p.add_subparsers(dest="bench", metavar="BENCH", required=True)
    plate = sub.add_parser("plate", help="clamped unit square plate under uniform load (MPI)")
    plate.add_argument("--element", default="all", choices=["paper", "hct", "all"])
    plate.add_argument("--levels", type=int, default=5, help="refinement levels 1..N (level L: 4*4^L triangles)")
    plate.add_argument("--json", action="store_true", help="one JSON object per row")
    plate.add_argument("--peer", choices=["skfem"], help="also run scikit-fem's Argyris element (rank 0)")
    plate.add_argument("--repeat", type=int, default=3)
    plate.add_argument("--csv", default=None, help="write the rows here (default out/bench_plate.csv; a given "
                                                   "path's folder must exist)")
    plate.set_defaults(func=cmd_plate, collective=True)

    system = sub.add_parser("system", help="assembly + factorisation + 3 solves of face-sized systems (MPI)")
    system.add_argument("--triangles", type=int, nargs="+", default=[3100, 40000])
    system.add_argument("--element", default="all", choices=["paper", "hct", "all"])
    system.add_argument("--repeat", type=int, default=3)
    system.add_argument("--json", action="store_true")
    system.add_argument("--csv", default=None, help="default out/bench_system_np<ranks>.csv")
    system.set_defaults(func=cmd_system, collective=True)

    pre = sub.add_parser("preprocess", help="stage-by-stage preprocess times on the shipped CT and a phantom")
    pre.add_argument("--big", action="store_true", help="phantom 512x512x300 instead of 256x256x150")
    pre.add_argument("--csv", default=None, help="default out/bench_preprocess.csv")
    pre.add_argument("--picture", default=None, help="draw the cthead skin and skull meshes to this PNG")
    pre.add_argument("--cthead-only", action="store_true")
    pre.set_defaults(func=cmd_preprocess)

    ct_read = sub.add_parser("ct-read", help="CT read speed: a 512x512x300 DICOM series (target < 5 s), "
                             "multi-frame, JPEG-LS, NIfTI")
    ct_read.add_argument("--shape", default="300,512,512", help="nz,ny,nx")
    ct_read.add_argument("--repeat", type=int, default=3)
    ct_read.add_argument("--all", action="store_true", help="also JPEG-LS compressed and NIfTI")
    ct_read.add_argument("--cthead", action="store_true",
                         help="instead: the shipped CT as a usual-order DICOM series against the .npz (same model)")
    ct_read.add_argument("--csv", default=None, help="default out/bench_ct_read.csv")
    ct_read.set_defaults(func=cmd_ct_read)

    surgery = sub.add_parser("surgery", help="surgery plausibility and displacement error against time (1 rank)")
    surgery.add_argument("--out", default=None, help="work folder (default out/bench_surgery)")
    surgery.add_argument("--quick", action="store_true", help="smaller budgets, for a look")
    surgery.add_argument("--scenes", nargs="+", default=["cthead", "phantom"], choices=["cthead", "phantom"])
    surgery.set_defaults(func=cmd_surgery)
    calib = sub.add_parser("calibrate-springs", help="fit the tissue springs' k_c and transverse ratio against the "
                           "volumetric reference (one CT plan), check on the other plan and the phantom")
    calib.add_argument("--out", default=None, help="work folder (default out/calibrate_springs)")
    calib.add_argument("--triangles", type=int, default=7000, help="surface mesh budget")
    calib.add_argument("--voxel-mm", type=float, default=2.0, help="the reference's voxel size")
    calib.add_argument("--teeth", choices=("bonded", "slip"), default="bonded",
                       help="tissue on teeth in both models: bonded, or slip (the surface's sliding springs)")
    calib.set_defaults(func=cmd_calibrate_springs)

    volume = sub.add_parser("volume", help="the volumetric reference: convergence, sensitivity, speed, and the "
                                           "surface model against it (runs its own mpirun jobs)")
    volume.add_argument("--out", default=None, help="work folder (default out/bench_volume)")
    volume.add_argument("--parts", nargs="+", default=["convergence", "sensitivity", "speed", "surface"],
                        choices=["convergence", "sensitivity", "speed", "surface"])
    volume.add_argument("--sizes", type=float, nargs="+", default=[4.0, 3.0, 2.0, 1.5],
                        help="voxel sizes of the convergence study (mm, coarse to fine)")
    volume.add_argument("--repeat", type=int, default=2, help="runs per solver configuration (medians)")
    volume.add_argument("--speed-mm", type=float, default=2.0, help="voxel size of the solver comparison")
    volume.add_argument("--reuse", action="store_true",
                        help="read the results already in --out instead of running them again (tables, pictures)")
    volume.set_defaults(func=cmd_volume)

    speed = sub.add_parser("speed", help="issue 24's speed table: tissue vs coupled step, the job, preprocess, "
                                         "file sizes, beside a baseline checkout (--base) in the same run")
    speed.add_argument("--base", default=None, help="a baseline checkout with its own .venv (today's column)")
    speed.add_argument("--repeat", type=int, default=3, help="interleaved rounds (medians, min-max)")
    speed.add_argument("--parts", nargs="+", default=["steps", "system", "job", "preprocess", "files"],
                       choices=["steps", "system", "job", "preprocess", "files", "volume"],
                       help="what to time (volume, the volumetric reference's job, only when named)")
    speed.add_argument("--out", default=None, help="work folder (default out/bench_speed)")
    speed.add_argument("--replot", action="store_true", help="only redraw the table and picture from <out>/speed.csv")
    speed.set_defaults(func=cmd_speed)

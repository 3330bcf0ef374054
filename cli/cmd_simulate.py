"""`facepetsc simulate model.h5 --plan plan.toml --out result.h5 [--resume] [PETSc options]`."""
from __future__ import annotations

import argparse

from facepetsc.errors import InputError


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def cmd_simulate(args: argparse.Namespace) -> int:
    # imported here, not at the top: the solvers import petsc4py.PETSc, which must
    # come after facepetsc.cli.init_petsc has handed PETSc the command line's options.
    # Both models claim their output in the job (facepetsc.paths.claim_result, rank 0): the
    # lock, and an existing result or unfinished .partial kept unless --overwrite
    from facepetsc.solvers.log_stages import log_stage
    if args.model_kind == "volume":
        with log_stage("facepetsc: start-up"):
            if args.resume or args.max_steps is not None:
                raise InputError("--resume and --max-steps are for the surface model; a volume run is one job")
            from facepetsc.solvers.volume.simulate import run_volume_simulation
        run_volume_simulation(args.model, args.plan, args.out, voxel_mm=args.voxel_mm, poisson=args.poisson,
                              margin_mm=args.margin_mm, teeth=args.teeth, moduli=args.moduli, cut=args.cut,
                              quiet=False, overwrite=args.overwrite, material=args.material, lips=args.lips)
        return 0
    with log_stage("facepetsc: start-up"):
        from facepetsc.solvers.surface.simulate import run_simulation
    run_simulation(args.model, args.plan, args.out, resume=args.resume, quiet=False, max_steps=args.max_steps,
                   overwrite=args.overwrite)
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    from facepetsc.solvers.options import prefix_epilog  # tables only: PETSc is not started here
    from facepetsc.solvers.plan import plan_epilog
    p = subparsers.add_parser("simulate", help="move bone as a plan says and predict the face (MPI)",
                              epilog=plan_epilog() + "\n\n" + prefix_epilog())
    p.add_argument("model", help="model.h5 from facepetsc preprocess")
    p.add_argument("--plan", required=True, help="plan.toml (its keys below; docs/plan.md; examples: run/plans/)")
    p.add_argument("--out", required=True, help="result.h5 (result.xdmf is written beside it; an existing result is "
                                                "refused without --overwrite)")
    p.add_argument("--resume", action="store_true", help="continue an interrupted run from its last finished step")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing result (or an unfinished .partial); without it they are kept")
    p.add_argument("--max-steps", type=positive_int, default=None,
                   help="stop after this many steps (a batch-queue time slice); continue later with --resume")
    v = p.add_argument_group("volumetric reference (--model volume; docs/surgery.md)")
    v.add_argument("--model", dest="model_kind", choices=("surface", "volume"), default="surface",
                   help="surface: the C1 skin model (default); volume: linear elasticity on the CT's voxels")
    v.add_argument("--voxel-mm", type=float, default=2.0, help="voxel size of the hexahedra (default 2)")
    v.add_argument("--poisson", type=float, default=0.45, help="Poisson ratio of all soft tissue (default 0.45)")
    v.add_argument("--margin-mm", type=float, default=None,
                   help="region of interest: margin around the moving bone and free skin (default: the plan's "
                        "boundary.margin_mm)")
    v.add_argument("--teeth", choices=("bonded", "slip", "contact"), default="bonded",
                   help="tissue on teeth: bonded (moves with them), slip (normal motion only) or contact "
                        "(neo-hookean: frictionless, slides and separates, no penetration; docs/volume.md)")
    v.add_argument("--lips", choices=("fused", "slit"), default="fused",
                   help="the closed mouth's lips: fused tissue (default) or slit (neo-hookean: cut between the lips, "
                        "the two in frictionless contact; docs/volume.md)")
    v.add_argument("--cut", choices=("fixed", "free"), default="fixed",
                   help="the region's cut faces: fixed (default) or traction-free (bounds what the cut does)")
    v.add_argument("--moduli", choices=("table", "homogeneous"), default="table",
                   help="Young's moduli: the model's stiffness table (seed Table 1) or one for all soft tissue")
    v.add_argument("--material", choices=("linear", "neo-hookean"), default="linear",
                   help="linear: small-strain elasticity (default); neo-hookean: Total-Lagrangian near-incompressible "
                        "neo-Hookean, Newton through PETSc SNES (-snes_* options; docs/volume.md)")
    p.set_defaults(func=cmd_simulate, collective=True)

"""Planning from a response basis (docs/planning.md): `facepetsc basis`, `simulate --basis`,
`simulate --band N`, `plan fit`, `studio`.

Registered after cmd_simulate: `simulate`'s parser gets the options --basis and --band
here (its handler dispatches to them), and `plan fit` joins a `plan` command group
(made here when no other module has made it).
"""
from __future__ import annotations

import argparse

from facepetsc.errors import InputError

from .cmd_simulate import positive_int


def cmd_basis(args: argparse.Namespace) -> int:
    from facepetsc.log import get_logger
    from facepetsc.solvers.surface.basis import write_basis_job
    t = write_basis_job(args.model, args.plan, args.out, quiet=False)
    get_logger(__name__).info(
        "basis: %d solves in %.2f s (set-up %.2f s, total %.2f s); wrote %s", t["solves"], t["solve_s"],
        t["setup_s"], t["total_s"], args.out)
    return 0


def _simulate_with(original):
    """simulate's handler, with --basis and --band dispatched first."""
    def cmd(args: argparse.Namespace) -> int:
        basis = getattr(args, "basis", None)
        band = getattr(args, "band", None)
        if basis is None and band is None:
            return original(args)
        if args.model_kind != "surface" or args.resume or args.max_steps is not None:
            raise InputError("--basis and --band are for the surface model, one job (no --resume, --max-steps, "
                             "--model volume)")
        if basis is not None and band is not None:
            raise InputError("--basis and --band go separately (a band re-solves with other parameters)")
        if basis is not None:
            from facepetsc.solvers.surface.basis import run_from_basis
            run_from_basis(args.model, args.plan, basis, args.out, quiet=False, overwrite=args.overwrite)
            return 0
        from facepetsc.solvers.surface.band import run_band_simulation
        run_band_simulation(args.model, args.plan, args.out, members=band, quiet=False, overwrite=args.overwrite,
                            seed=args.band_seed)
        return 0
    return cmd


def _plan_group(subparsers):
    """The `plan` command group's sub-parsers (made when no module has made it)."""
    parser = subparsers.choices.get("plan")
    if parser is None:
        parser = subparsers.add_parser("plan", help="plans: fit one to soft-tissue targets from a basis")
        parser.add_subparsers(dest="plan_command", metavar="PLAN_COMMAND", parser_class=type(parser))
        parser.set_defaults(func=lambda args: (parser.print_help(), 2)[1])
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return action
    raise RuntimeError("the plan command has no sub-commands")


def cmd_plan_fit(args: argparse.Namespace) -> int:
    from facepetsc.log import get_logger
    from facepetsc.outputs.studio import landmark_points
    from facepetsc.solvers.surface.basis import read_basis
    from facepetsc.solvers.surface.plan_fit import fit_plan, parse_targets, target_frame, write_fitted_plan
    say = get_logger(__name__).info
    basis = read_basis(args.basis)
    frame = target_frame(basis.attrs, args.frame)
    points = landmark_points(basis.skin0, basis.tris, basis.attrs)
    targets = parse_targets(args.target, points, len(basis.skin0), frame)
    say(f"plan fit: targets in the {frame[0]} frame"
        + (" (forward along the anterior, up along the superior, to the patient's left)" if frame[1] is not None
           else " (the model's x, y, z)"))
    fit = fit_plan(basis, targets, segments=args.segments, max_translation_mm=args.max_translation_mm,
                   max_rotation_deg=args.max_rotation_deg)
    write_fitted_plan(args.out, basis, fit)
    for line in fit.summary_lines():
        say(line)
    say(f"plan fit: wrote {args.out}")
    return 0


def cmd_studio(args: argparse.Namespace) -> int:
    from facepetsc.log import get_logger
    from facepetsc.outputs.studio import landmark_points, write_studio
    from facepetsc.solvers.surface.basis import read_basis
    basis = read_basis(args.basis)
    points = landmark_points(basis.skin0, basis.tris, basis.attrs)
    size = write_studio(args.out, basis_arrays(basis), points, skull_faces=args.skull_faces)
    get_logger(__name__).info("studio: wrote %s (%.1f MB)", args.out, size / 1e6)
    return 0


def basis_arrays(basis):
    """What the studio shows of a basis (plain arrays: outputs/ does not import the solvers)."""
    return {"names": basis.names, "centers": basis.centers, "skin_basis": basis.skin_basis,
            "skin_init": basis.skin(None), "skin0": basis.skin0, "triangles": basis.tris, "free": basis.free,
            "bone": basis.bone, "segment_index": basis.arrays["basis/segment_index"], "attrs": basis.attrs}


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("basis", help="the response basis of a plan's segments: any move in milliseconds (MPI)")
    p.add_argument("model", help="model.h5 from facepetsc preprocess")
    p.add_argument("--plan", required=True, help="plan.toml: its moving segments, free region and materials "
                                                 "(the moves themselves do not matter; docs/planning.md)")
    p.add_argument("--out", required=True, help="basis.h5")
    p.set_defaults(func=cmd_basis, collective=True)

    simulate = subparsers.choices["simulate"]
    g = simulate.add_argument_group("planning (docs/planning.md)")
    g.add_argument("--basis", default=None, help="basis.h5 (facepetsc basis): the result from the basis, no solve")
    g.add_argument("--band", type=positive_int, default=None,
                   help="N: add the prediction band of N ensemble members over the unknown parameters")
    g.add_argument("--band-seed", type=int, default=0, help="the band's random seed")
    simulate.set_defaults(func=_simulate_with(simulate.get_default("func")))

    plan = _plan_group(subparsers)
    f = plan.add_parser("fit", help="the bone move that best gives soft-tissue targets, from a basis")
    f.add_argument("basis", help="basis.h5 (facepetsc basis)")
    f.add_argument("--target", action="append", required=True,
                   help="NAME=dx,dy,dz (mm, in --frame): a landmark (Pog', B', Li, Ls, Sn, Sto, Prn, Me' "
                        "or its CSV name) or vertex:INDEX; optional @WEIGHT; repeat for more")
    f.add_argument("--frame", choices=("clinical", "model"), default=None,
                   help="the targets' frame: clinical = (forward, up, the patient's left) in the patient's "
                        "clinical frame (the default when the basis has one), model = the model's x, y, z")
    f.add_argument("--segments", nargs="+", default=None, help="the segments allowed to move (default: all)")
    f.add_argument("--max-translation-mm", type=float, default=None, help="bound on each translation component")
    f.add_argument("--max-rotation-deg", type=float, default=None, help="bound on each rotation angle")
    f.add_argument("--out", required=True, help="plan.toml, an ordinary plan (simulate it to check)")
    f.set_defaults(func=cmd_plan_fit, plan_command="fit")   # whatever the group's dest is (OUTPUT_RULES "plan fit")

    s = subparsers.add_parser("studio", help="an interactive planner in one offline HTML file, from a basis")
    s.add_argument("basis", help="basis.h5 (facepetsc basis)")
    s.add_argument("--out", required=True, help="studio.html")
    s.add_argument("--skull-faces", type=int, default=8000, help="the skull's display mesh, decimated to this")
    s.set_defaults(func=cmd_studio)

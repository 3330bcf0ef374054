"""facepetsc's PETSc options: its own knobs, its solvers' prefixes, -help, -options_left.

Every solver object takes its own options prefix and the un-prefixed options
reach the solve that produces the answer (PETSc's convention, as
`-fieldsplit_0_` or `-sub_` for nested solvers): SOLVER_PREFIXES says, per
model, which prefix reaches which solve. facepetsc's own knobs are PETSc
options too (KNOBS, all named `-facepetsc_*`), listed by `-help`.

After a PETSc command, the options no one ever queried are named in one
warning line (PETSc's `-options_left`; `-options_left 0` silences it).

The tables import nothing from PETSc (the command-line parser shows them
before PETSc starts); the functions that read the database import it when
called, after facepetsc.cli has handed PETSc the command line's options.
"""
from __future__ import annotations

import difflib
from dataclasses import dataclass

__all__ = ["Knob", "KNOBS", "KNOB_DEFAULTS", "SCALAR_PREFIX", "SOLVER_PREFIXES", "knob", "knobs_in_effect",
           "help_text", "print_help", "unused_options", "wants_unused_warning", "unused_warning", "prefix_epilog"]


@dataclass(frozen=True)
class Knob:
    """One of facepetsc's own options: name (without '-'), default, meaning."""
    name: str
    default: float | int | bool
    meaning: str


KNOBS = (
    Knob("facepetsc_backward_error_tol", 1e-12,
         "accept a direct solve whose backward error max_i |b - Kx|_i / (|K||x| + |b|)_i is at or below this"),
    Knob("facepetsc_refine_max_it", 3, "iterative refinement steps of a direct solve above that tolerance"),
    Knob("facepetsc_residual_slack", 10.0,
         "an iterative KSP's true residual may exceed max(rtol ||b||, atol) by this factor"),
    Knob("facepetsc_spring_reuse_factor", True,
         "tissue model: later steps keep the first step's scalar factorisation in CG's preconditioner "
         "(false: factor every step)"),
    Knob("facepetsc_spring_local_ratio", 0.15,
         "tissue model: spring vertices whose block's smallest / largest eigenvalue is below this are "
         "solved exactly, the preconditioner's second level (0: none)"),
    Knob("facepetsc_contact_penalty", 100.0,
         "volume model, --teeth contact / --lips slit: penalty on a negative normal gap, in units of a "
         "typical diagonal entry (the penetration falls as 1 / this)"),
    Knob("facepetsc_bridge_shear", 1.5,
         "volume model, --material neo-hookean: tissue in a layer between two bones that move against each "
         "other is left out where their relative move exceeds this times the layer's thickness (0: only "
         "the elements with nodes on both bones)"),
    Knob("facepetsc_newton_retry", "minres",
         "volume model, --material neo-hookean: a load increment whose Newton linear solve fails (an indefinite "
         "tangent) is retried before it is halved: minres (MINRES on the tangent, preconditioned with GAMG on its "
         "positive semi-definite element-wise projection), projected (modified Newton: CG on the projection), "
         "none"),
    Knob("facepetsc_newton_retry_after", 2,
         "volume model, --material neo-hookean: that retry is taken once a plan step's increments have been halved "
         "this many times (before: a failed increment is halved, cheaper where a smaller one converges)"),
    Knob("facepetsc_newton_retry_max_it", 8,
         "volume model, --material neo-hookean: the retry's own Newton iteration limit (its SNES max_it; "
         "the increment is halved when the retry has not converged by then)"),
    Knob("facepetsc_newton_retry_ksp_max_it", 500,
         "volume model, --material neo-hookean: the retry's Krylov iterations in all (its predictor's and every "
         "Newton iteration's; a linear solve that runs out of them ends the retry, DIVERGED_LINEAR_SOLVE, and the "
         "increment is halved)"),
    Knob("facepetsc_newton_predictor", "linear",
         "volume model, --material neo-hookean: each load increment's first guess: linear (the tangent at the last "
         "converged state solved for the bones' increment) or secant (extrapolated from the last two converged "
         "increments; the linear one where that would invert an element)"),
    Knob("facepetsc_increment_voxels", 1.0,
         "volume model, --material neo-hookean: a plan step's load increments move no prescribed node more than this "
         "many voxels (before any is cut)"),
)
KNOB_DEFAULTS = {knob.name: knob.default for knob in KNOBS}

# the tissue model's nested solve (solvers/surface/spring_system.py says why the name)
SCALAR_PREFIX = "scalar_"
# (models, prefix, the solve it reaches): `facepetsc simulate --help`, -help and the README
SOLVER_PREFIXES = (
    ("surface, spring model tissue (default)", "",
     "the block-3 Krylov solve of (K (x) I3 + S - L) d = f, the solve that gives the answer (GMRES with "
     "the tissue columns' load L, CG without) "
     "(-ksp_type, -ksp_rtol, -ksp_monitor, ...; its PC is facepetsc's own: -pc_type python, or none)"),
    ("surface, spring model tissue (default)", SCALAR_PREFIX,
     "nested in that PC: the scalar solve of K + trace(S)/3 for x, y and z (MUMPS Cholesky by default; "
     "an options file: -prefix_push scalar_ -options_file F -prefix_pop)"),
    ("surface, spring models coupled and paper", "",
     "the scalar direct solve of K (+ springs), one factor for x, y and z (MUMPS Cholesky by default)"),
    ("volume", "",
     "CG + GAMG on the voxel elasticity (GAMG's levels take -mg_levels_ and -mg_coarse_, the grid -da_)"),
    ("bench plate, bench system", "", "the plate's / the system's scalar solve"),
)
# old names: what they are now
RENAMED = {"spring_reuse_factor": "facepetsc_spring_reuse_factor",
           "spring_local_ratio": "facepetsc_spring_local_ratio"}
# names a misspelt option is compared with (the "did you mean" of the unused-option warning)
COMMON_NAMES = ("ksp_type", "ksp_rtol", "ksp_atol", "ksp_divtol", "ksp_max_it", "ksp_monitor",
                "ksp_monitor_true_residual", "ksp_converged_reason", "ksp_view", "ksp_norm_type",
                "ksp_initial_guess_nonzero", "pc_type", "pc_factor_mat_solver_type", "pc_factor_levels",
                "pc_gamg_type", "pc_gamg_agg_nsmooths", "pc_gamg_threshold", "pc_mg_levels", "pc_mg_galerkin",
                "sub_pc_type", "sub_pc_factor_levels", "mat_mumps_icntl_7", "mat_mumps_icntl_14", "log_view",
                "options_left", "options_file", "help")


def knob(name: str):
    """A knob's value: the options database's, else its default (KNOBS)."""
    from petsc4py import PETSc
    default = KNOB_DEFAULTS[name]
    opts = PETSc.Options()
    if isinstance(default, str):
        return opts.getString(name, default)
    if isinstance(default, bool):
        return opts.getBool(name, default)
    if isinstance(default, int):
        return opts.getInt(name, default)
    return opts.getReal(name, default)


def knobs_in_effect() -> dict[str, str]:
    """Every knob's value as given or its default, read without marking anything used."""
    from petsc4py import PETSc
    given = PETSc.Options().getAll()
    return {name: given.get(name, _text(default)) for name, default in KNOB_DEFAULTS.items()}


def _text(value) -> str:
    if isinstance(value, str):
        return value
    return str(value).lower() if isinstance(value, bool) else f"{value:g}"


# ------------------------------------------------------------ -help


def help_text() -> str:
    """facepetsc's section of -help: the knobs (PETSc's `<now ... : formerly ...>` style) and the prefixes."""
    from petsc4py import PETSc
    given = PETSc.Options().getAll()
    lines = ["facepetsc options (solvers/options.py) -------------------------------------------"]
    for k in KNOBS:
        default = _text(k.default)
        value = f"now {given[k.name]} : formerly {default}" if k.name in given else default
        lines.append(f"  -{k.name} <{value}>: {k.meaning}")
    lines.append("facepetsc solver prefixes (the un-prefixed options reach the solve that gives the answer):")
    for models, prefix, what in SOLVER_PREFIXES:
        lines.append(f"  {'-' + prefix + '*' if prefix else '(none)':<10} {models}: {what}")
    return "\n".join(lines) + "\n"


def print_help() -> None:
    """The section on rank 0's standard output, through PETSc (in order with PETSc's own help)."""
    from petsc4py import PETSc
    PETSc.Sys.Print(help_text(), end="")


# ------------------------------------------------------------ -options_left


def unused_options(before: dict | None = None, mpicomm=None) -> dict[str, str]:
    """The options never queried, name -> value. before: the database before this
    command (main() called again in one process): only what this command added or
    changed counts. Under MPI an option counts as used when any rank used it."""
    from .petsc_c import options_left
    left = options_left()
    if before is not None:
        left = {k: v for k, v in left.items() if k not in before or before[k] != v}
    if mpicomm is not None and mpicomm.size > 1:
        everywhere = set.intersection(*map(set, mpicomm.allgather(list(left))))
        left = {k: v for k, v in left.items() if k in everywhere}
    return dict(sorted(left.items()))


def wants_unused_warning() -> bool:
    """-options_left false (0, no) silences the warning; PETSc's own listing at exit
    (-options_left true) comes on top of it."""
    from petsc4py import PETSc
    return PETSc.Options().getBool("options_left", True)


def _hint(name: str) -> str:
    """What an unused option may have meant ('' when nothing comes to mind)."""
    if name in RENAMED:
        return f"now -{RENAMED[name]}"
    if name.startswith("spring_"):
        return f"the tissue model's block solve is un-prefixed now: -{name[len('spring_'):]}"
    if name.startswith(("pc_factor_", "mat_mumps_", "mat_superlu", "sub_")):
        return f"on the tissue model the scalar solve takes -{SCALAR_PREFIX}{name}"
    prefix = SCALAR_PREFIX if name.startswith(SCALAR_PREFIX) else ""
    names = [prefix + n for n in COMMON_NAMES] + list(KNOB_DEFAULTS)
    close = difflib.get_close_matches(name, names, n=1, cutoff=0.8)
    return f"did you mean -{close[0]}?" if close else ""


def unused_warning(command: str, unused: dict[str, str]) -> str:
    """One line naming every unused option, its value and a hint where one helps."""
    parts = []
    for name, value in unused.items():
        hint = _hint(name)
        parts.append(f"-{name}{' ' + value if value else ''}{f' ({hint})' if hint else ''}")
    return (f"facepetsc {command}: warning: PETSc option(s) never used: {', '.join(parts)} "
            "(-options_left 0 silences this)")


def prefix_epilog() -> str:
    """SOLVER_PREFIXES for `facepetsc simulate --help`: which prefix reaches which solve."""
    import textwrap
    lines = ["PETSc options (any argument argparse does not know goes to PETSc; -help lists them all):",
             "the un-prefixed ones reach the solve that gives the answer, nested solvers take a prefix."]
    for models, prefix, what in SOLVER_PREFIXES:
        if models.startswith("bench"):
            continue
        lines.append(f"  {'-' + prefix + '*' if prefix else 'un-prefixed'}, {models}:")
        lines += textwrap.wrap(what, 100, initial_indent="      ", subsequent_indent="      ")
    lines += textwrap.wrap("facepetsc's own (defaults): " + ", ".join(f"-{k.name} {_text(k.default)}" for k in KNOBS),
                           104, initial_indent="  ", subsequent_indent="      ")
    lines.append("  unused options are named in one warning line at the end (-options_left 0 silences it)")
    return "\n".join(lines)

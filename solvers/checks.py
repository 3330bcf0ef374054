"""Is a linear solve believable? The checks every solve of both models runs.

Before any work, the solver options, each solve under its own options prefix
(check_solver_options; solvers/options.py SOLVER_PREFIXES): the checks read
the database without querying it, so they never count an option as used.
The C1 system's structure, the motions its energy leaves free, is the
surface model's own check before its solve (solvers/surface/structure.py).

After every KSP solve, its converged reason (check_converged) and its true
residual r = b - A x. A direct solve is judged by the componentwise backward
error (Oettli-Prager)

    omega = max_i |b - A x|_i / (|A| |x| + |b|)_i,

which scaling of rows and of DOFs (values against derivatives) cannot fool,
and improved by iterative refinement with the same factor when it is too
large; ||r|| / ||b|| cannot be met in double precision by accurate solutions
of systems with cond(A) ~ 1e13 and is not used for them (SolveCheck). An
iterative KSP is held to what it reported (check_residual): the true
residual must meet its rtol, ||r|| <= slack max(rtol ||b||, atol), unless
its solution is as good as a direct one (omega at or below the tolerance,
where |A| is at hand). The same rule for every iterative solve: the surface
model's scalar solve (SolveCheck), its block-3 spring CG and the volume
model's CG.

Options (PETSc options database; defaults and meanings in solvers/options.py KNOBS):
  -facepetsc_backward_error_tol  1e-12   accept a solution with omega at or below this
  -facepetsc_refine_max_it       3       iterative refinement steps of a direct solve
  -facepetsc_residual_slack      10      an iterative KSP's true residual may exceed max(rtol ||b||, atol) by this
"""
from __future__ import annotations

from typing import Any, Callable

import numpy as np
import scipy.sparse as sp
from petsc4py import PETSc  # initialised by facepetsc.cli with the command line's PETSc options

from facepetsc.errors import InputError, NumericalError

from .options import SCALAR_PREFIX, knob, knobs_in_effect

__all__ = ["check_solver_options", "check_converged", "check_residual", "SolveCheck", "KSP_REASONS", "ksp_reason_name",
           "is_direct", "wants_ksp_output", "options_in_effect", "ksp_settings", "check_options", "SEQUENTIAL_SOLVERS"]

CHECK_KNOBS = ("facepetsc_backward_error_tol", "facepetsc_refine_max_it", "facepetsc_residual_slack")
# packages that factor sequential matrices only
SEQUENTIAL_SOLVERS = {"cholmod", "umfpack", "klu", "superlu", "petsc", "spqr", "mkl_pardiso", "lusol",
                      "bas", "essl", "matlab", "cusparse"}
MONITOR_OPTIONS = ("ksp_monitor", "ksp_monitor_true_residual", "ksp_converged_reason", "ksp_view",
                   "ksp_view_pre", "ksp_monitor_short", "ksp_view_solution", "ksp_view_rhs")


def check_options() -> dict[str, float]:
    """The check tolerances: the options database's, else their defaults (KNOB_DEFAULTS)."""
    return {key: float(knob(key)) for key in CHECK_KNOBS}


# ------------------------------------------------------------ after the solve


KSP_REASONS = {getattr(PETSc.KSP.ConvergedReason, k): k for k in dir(PETSc.KSP.ConvergedReason)
               if not k.startswith("_") and isinstance(getattr(PETSc.KSP.ConvergedReason, k), int)}
NORM_NAMES = {v: k.lower() for k, v in vars(PETSc.KSP.NormType).items() if isinstance(v, int)}


def ksp_reason_name(reason: int) -> str:
    """The name of a KSP converged reason (CONVERGED_RTOL, DIVERGED_ITS, ...)."""
    return KSP_REASONS.get(reason, str(reason))


def is_direct(ksp) -> bool:
    """A plain application of a factorisation (-ksp_type preonly -pc_type cholesky|lu)."""
    return ksp.getType() == "preonly" and ksp.getPC().getType() in ("cholesky", "lu")


def wants_ksp_output(prefix: str = "") -> bool:
    """A monitor or viewer was asked for the KSP with this options prefix: solve
    through KSPSolve so it prints."""
    opts = PETSc.Options()
    return any(opts.hasName(prefix + name) for name in MONITOR_OPTIONS)


def _solver_words(ksp) -> str:
    p = ksp.getOptionsPrefix() or ""
    return f"-{p}ksp_type {ksp.getType()} -{p}pc_type {ksp.getPC().getType()}"


def check_converged(ksp, what: str = "KSP") -> str:
    """The converged reason of the KSP's last solve, by name; NumericalError when it diverged.

    Args:
        ksp: the solver, after KSPSolve.
        what: the solve's name in the message.
    """
    reason = ksp.getConvergedReason()
    if reason < 0:
        raise NumericalError(f"{what} did not converge: {ksp_reason_name(reason)} after "
                             f"{ksp.getIterationNumber()} iterations ({_solver_words(ksp)})")
    return ksp_reason_name(reason)


def check_residual(ksp, rnorm: float, bnorm: float, reason: str = "converged", omega: float | None = None,
                   at_least: float = 0.0, what: str = "", remedy: str = "") -> float:
    """Accept an iterative solve's true residual, or raise NumericalError (one column).

    Held to what the KSP was asked: ||r|| <= slack max(rtol ||b||, atol)
    (-facepetsc_residual_slack), or at_least ||b|| where that is more; a solution
    whose backward error omega is at or below -facepetsc_backward_error_tol is as
    good as a direct one and passes too.

    Args:
        ksp: the solver (its tolerances, prefix and norm type).
        rnorm, bnorm: ||b - A x|| and ||b|| (2-norms over all ranks).
        reason: the KSP's converged reason, for the message.
        omega: the componentwise backward error, None where |A| is not at hand.
        at_least: a relative allowance below which the residual always passes.
        what: the solve's name at the start of the message ("" none).
        remedy: a last clause naming what would work instead ("" none).

    Returns:
        The relative residual ||r|| / ||b|| (||r|| when b = 0).
    """
    rel = rnorm / bnorm if bnorm > 0 else rnorm
    if not np.isfinite(rnorm):
        raise NumericalError(f"{what + ': ' if what else ''}the solution has NaN/Inf entries: the system is "
                             f"singular or the solver broke down ({_solver_words(ksp)})")
    options = check_options()
    rtol, atol, _, _ = ksp.getTolerances()
    slack = options["facepetsc_residual_slack"]
    allowed = max(slack * max(rtol * bnorm, atol), at_least * bnorm)
    if rnorm <= allowed or (omega is not None and omega <= options["facepetsc_backward_error_tol"]):
        return rel
    p, norm = ksp.getOptionsPrefix() or "", ksp.getNormType()
    if norm == PETSc.KSP.NormType.NONE:
        cause = "the KSP tested no residual at all"
    elif norm != PETSc.KSP.NormType.UNPRECONDITIONED:
        cause = (f"the {NORM_NAMES.get(norm, norm)} norm the KSP tested hides an ill-conditioned system "
                 f"(-{p}ksp_norm_type unpreconditioned tests the true one)")
    else:
        cause = "its own residual drifted from the true one: the system is singular or badly conditioned"
    limit = f"{slack:g} x rtol {rtol:.0e}" + (f", at least {at_least:.0e}" if at_least else "")
    backward = f"; backward error {omega:.1e}" if omega is not None else ""
    raise NumericalError(
        f"{what + ': ' if what else ''}{_solver_words(ksp)} reported {reason}, but the true residual leaves a "
        f"relative residual of {rel:.2e} (||b - A x|| / ||b||; allowed {limit}{backward}): {cause}"
        + (f"; {remedy}" if remedy else ""))


def csr_abs_matvec(mat, mpicomm) -> Callable[[np.ndarray], np.ndarray]:
    """|A| |x| for an AIJ matrix: x (nlocal, ncomp) owned rows -> (nlocal, ncomp)."""
    ai, aj, av = mat.getValuesCSR()
    rstart, rend = mat.getOwnershipRange()
    n = mat.getSize()[1]
    absa = sp.csr_matrix((np.abs(av), aj, ai), shape=(rend - rstart, n))

    def matvec(x_local):
        full = np.concatenate(mpicomm.allgather(np.abs(x_local)), axis=0)
        return absa @ full
    return matvec


class SolveCheck:
    """The true residual of A x = b after a KSP solve, on every rank.

    A direct solve is judged by its backward error and refined with its factor
    (the |A| |x| it needs: abs_matvec, else from A's CSR, built when first
    needed); an iterative one by check_residual, with the backward error as
    further evidence when abs_matvec is given.

    Args:
        ksp: the solver (its operator is A).
        mpicomm: the mpi4py communicator.
        abs_matvec: |A| |x| for owned rows (nlocal, ncomp) -> (nlocal, ncomp), or None.
        what, remedy: check_residual's words for this solve.
    """

    def __init__(self, ksp, mpicomm, abs_matvec: Callable[[np.ndarray], np.ndarray] | None = None,
                 what: str = "", remedy: str = ""):
        self.ksp = ksp
        self.mpicomm = mpicomm
        self.mat = ksp.getOperators()[0]
        self.abs_matvec = abs_matvec
        self.with_omega = abs_matvec is not None or is_direct(ksp)
        self.what, self.remedy = what, remedy
        self.options = check_options()

    def _max(self, value):
        return float(self.mpicomm.allreduce(float(value), op=_mpi_max()))

    def _norm2(self, a):
        return float(np.sqrt(self.mpicomm.allreduce(float(np.sum(a * a)))))

    def measure(self, b_local, x_local):
        """(residual (nlocal, ncomp), omega per column (None without |A|), ||r||/||b|| per column)."""
        x, y = self.mat.createVecs()
        try:
            r = np.empty_like(b_local)
            for c in range(b_local.shape[1]):
                x.array[:] = x_local[:, c]
                self.mat.mult(x, y)
                r[:, c] = b_local[:, c] - y.array
        finally:
            x.destroy()
            y.destroy()
        omega = [None] * r.shape[1]
        if self.with_omega:
            if self.abs_matvec is None:
                self.abs_matvec = csr_abs_matvec(self.mat, self.mpicomm)
            denom = self.abs_matvec(x_local) + np.abs(b_local)
            with np.errstate(divide="ignore", invalid="ignore"):
                ratio = np.where(denom > 0, np.abs(r) / denom, np.where(r == 0, 0.0, np.inf))
            omega = [self._max(ratio[:, c].max(initial=0.0)) for c in range(r.shape[1])]
        rel = []
        for c in range(r.shape[1]):
            bn = self._norm2(b_local[:, c])
            rel.append(self._norm2(r[:, c]) / bn if bn > 0 else self._norm2(r[:, c]))
        return r, omega, rel

    def verify(self, b_local, x_local, reasons=None) -> dict[str, Any]:
        """Accept x (refining it in place for a direct solve) or raise NumericalError.

        Args:
            b_local, x_local: (nlocal, ncomp) owned rows of the right-hand sides and solutions.
            reasons: the KSP's converged reason per column (for the message), or None.

        Returns:
            backward_error, relative_residual (lists per column) and refinements.
        """
        b_local = np.asarray(b_local, dtype=float).reshape(len(b_local), -1)
        bad = self._max((~np.isfinite(x_local)).sum())
        if bad:
            raise NumericalError(f"the solution has {int(bad)} NaN/Inf entries: the system is singular "
                                 "or the solver broke down")
        r, omega, rel = self.measure(b_local, x_local)
        steps = 0
        if is_direct(self.ksp):
            tol = self.options["facepetsc_backward_error_tol"]
            while max(omega) > tol and steps < int(self.options["facepetsc_refine_max_it"]):
                self._refine(x_local, r)
                steps += 1
                r, omega, rel = self.measure(b_local, x_local)
            if max(omega) > tol:
                p, pc = self.ksp.getOptionsPrefix() or "", self.ksp.getPC()
                raise NumericalError(
                    f"the direct solve's backward error |b - K x|_i / (|K| |x| + |b|)_i is {max(omega):.1e} "
                    f"after {steps} refinement step(s), above {tol:.0e}: K is too ill-conditioned for the "
                    f"factorisation (-{p}pc_factor_mat_solver_type {pc.getFactorSolverType()}); it is not "
                    "singular by structure (every motion is held)")
        else:
            for c in range(r.shape[1]):
                check_residual(self.ksp, self._norm2(r[:, c]), self._norm2(b_local[:, c]),
                               reasons[c] if reasons else "converged", omega[c], what=self.what, remedy=self.remedy)
        return {"backward_error": omega, "relative_residual": rel, "refinements": steps}

    def _refine(self, x_local, r):
        """One step of iterative refinement with the factor: x += A^-1 r, column by column (in place)."""
        d, e = self.mat.createVecs()
        try:
            for c in range(r.shape[1]):
                e.array[:] = r[:, c]
                self.ksp.solve(e, d)
                x_local[:, c] += d.array
        finally:
            d.destroy()
            e.destroy()


def _mpi_max():
    from mpi4py import MPI
    return MPI.MAX


# ------------------------------------------------------------ options


def _type_names(cls) -> set[str]:
    return {v for k, v in vars(cls).items() if not k.startswith("_") and isinstance(v, str)}


def check_solver_options(size: int, prefix: str = "", default_pc: str = "cholesky",
                         default_package: str | None = "mumps", matrix_free: bool = False) -> None:
    """InputError for solver options PETSc would refuse late (or with an opaque code):
    unknown -ksp_type / -pc_type / -pc_factor_mat_solver_type, a sequential factor
    package or PC on more than one rank, a factorisation of a matrix-free operator.

    prefix: the solve's options prefix; default_pc, default_package: what the code
    sets when the options say nothing (None: PETSc picks); matrix_free: the solve's
    operator is a shell (the tissue model's block-3 Krylov solve), only PC python or none."""
    opts = PETSc.Options().getAll()   # read, not queried: nothing counts as used
    for key, cls in (("ksp_type", PETSc.KSP.Type), ("pc_type", PETSc.PC.Type),
                     ("pc_factor_mat_solver_type", PETSc.Mat.SolverType)):
        value = opts.get(prefix + key)
        if value is not None and value not in _type_names(cls):
            raise InputError(f"-{prefix}{key} {value}: not a PETSc {key.split('_')[0].upper()} type "
                             f"(e.g. {', '.join(sorted(_type_names(cls))[:8])} ...)")
    pc = opts.get(prefix + "pc_type", default_pc)
    if matrix_free and pc not in ("python", "none"):
        raise InputError(f"-{prefix}pc_type {pc} reaches the tissue model's Krylov solve, whose operator is "
                         f"matrix-free: its preconditioner is the scalar solve, -{prefix}{SCALAR_PREFIX}pc_type {pc} "
                         f"(an options file: -prefix_push {prefix}{SCALAR_PREFIX} -options_file FILE -prefix_pop)")
    if size > 1:
        package = opts.get(prefix + "pc_factor_mat_solver_type", default_package)
        if pc in ("cholesky", "lu") and package in SEQUENTIAL_SOLVERS:
            raise InputError(f"-{prefix}pc_factor_mat_solver_type {package} factors on one rank only and this job "
                             f"has {size}: run it without mpirun (or -n 1), or use mumps under mpirun")
        if pc in ("icc", "ilu"):
            raise InputError(f"-{prefix}pc_type {pc} works on one rank only; under mpirun use -{prefix}pc_type "
                             f"bjacobi -{prefix}sub_pc_type {pc} (solvers/cg-icc.opts)")


def ksp_settings(ksp) -> dict[str, str]:
    """A set-up KSP's types, tolerances and factor package, keyed by its options prefix."""
    prefix = ksp.getOptionsPrefix() or ""
    pc = ksp.getPC()
    rtol, atol, dtol, max_it = ksp.getTolerances()
    out = {"ksp_type": ksp.getType(), "pc_type": pc.getType(), "ksp_rtol": repr(rtol), "ksp_atol": repr(atol),
           "ksp_divtol": repr(dtol), "ksp_max_it": str(max_it)}
    if pc.getType() in ("cholesky", "lu", "icc", "ilu"):
        try:
            out["pc_factor_mat_solver_type"] = pc.getFactorSolverType()
            if out["pc_factor_mat_solver_type"] == "mumps":
                out["mat_mumps_icntl_7"] = str(pc.getFactorMatrix().getMumpsIcntl(7))
        except PETSc.Error:  # pragma: no cover - a PC without a factor package
            pass
    return {prefix + key: value for key, value in out.items()}


def options_in_effect(*ksps) -> dict[str, str]:
    """The options database plus facepetsc's knobs (defaults included) and each
    given KSP's settings as set up, under its own prefix (None entries skipped)."""
    out = knobs_in_effect()
    out.update({k: str(v) for k, v in PETSc.Options().getAll().items()})
    for ksp in ksps:
        if ksp is not None:
            out.update(ksp_settings(ksp))
    return dict(sorted(out.items()))

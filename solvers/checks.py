"""Is a linear solve believable? The checks of every solver path, both models.

Before the solve, the solver options (check_solver_options); the C1 system's
structure, the motions its energy leaves free, is the surface model's own
check (solvers/surface/structure.py).

The true residual, after every KSP solve. A direct solve is judged by the
componentwise backward error (Oettli-Prager)

    omega = max_i |b - K x|_i / (|K| |x| + |b|)_i,

which scaling of rows and of DOFs (values against derivatives) cannot fool,
and improved by iterative refinement with the same factor when it is too
large; ||r|| / ||b|| cannot be met in double precision by accurate solutions
of systems with cond(K) ~ 1e13 and is not used for them. An iterative KSP is
held to what it reported: the true (unpreconditioned) residual must meet its
rtol, unless its solution is as good as a direct one (omega below the
tolerance).

Options (PETSc options database; defaults and meanings in solvers/options.py KNOBS):
  -facepetsc_backward_error_tol  1e-12   accept a solution with omega at or below this
  -facepetsc_refine_max_it       3       iterative refinement steps of a direct solve
  -facepetsc_residual_slack      10      an iterative KSP's true residual may exceed rtol*||b|| by this

The solver options are checked before any work, each solve under its own
options prefix (solvers/options.py SOLVER_PREFIXES); the checks read the
database without querying it, so they never count an option as used.
"""
from __future__ import annotations

from typing import Any, Callable

import numpy as np
import scipy.sparse as sp
from petsc4py import PETSc  # initialised by facepetsc.cli with the command line's PETSc options

from facepetsc.errors import InputError, NumericalError

from .options import SCALAR_PREFIX, knob, knobs_in_effect

CHECK_KNOBS = ("facepetsc_backward_error_tol", "facepetsc_refine_max_it", "facepetsc_residual_slack")
# packages that factor sequential matrices only
SEQUENTIAL_SOLVERS = {"cholmod", "umfpack", "klu", "superlu", "petsc", "spqr", "mkl_pardiso", "lusol",
                      "bas", "essl", "matlab", "cusparse"}
MONITOR_OPTIONS = ("ksp_monitor", "ksp_monitor_true_residual", "ksp_converged_reason", "ksp_view",
                   "ksp_view_pre", "ksp_monitor_short", "ksp_view_solution", "ksp_view_rhs")


def check_options() -> dict[str, float]:
    """The check tolerances: the options database's, else their defaults (KNOB_DEFAULTS)."""
    return {key: float(knob(key)) for key in CHECK_KNOBS}


# ------------------------------------------------------------ residual


def is_direct(ksp) -> bool:
    """A plain application of a factorisation (-ksp_type preonly -pc_type cholesky|lu)."""
    return ksp.getType() == "preonly" and ksp.getPC().getType() in ("cholesky", "lu")


def wants_ksp_output(prefix: str = "") -> bool:
    """A monitor or viewer was asked for the KSP with this options prefix: solve
    through KSPSolve so it prints."""
    opts = PETSc.Options()
    return any(opts.hasName(prefix + name) for name in MONITOR_OPTIONS)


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
    """The true residual of K x = b after a KSP solve, on every rank.

    ksp: the solver (its operator is K); mpicomm: mpi4py communicator;
    abs_matvec: |K| |x| for owned rows (nlocal, ncomp) (default: from K's CSR)."""

    def __init__(self, ksp, mpicomm, abs_matvec: Callable[[np.ndarray], np.ndarray] | None = None):
        self.ksp = ksp
        self.mpicomm = mpicomm
        self.mat = ksp.getOperators()[0]
        self.abs_matvec = abs_matvec or csr_abs_matvec(self.mat, mpicomm)
        self.options = check_options()

    def _max(self, value):
        return float(self.mpicomm.allreduce(float(value), op=_mpi_max()))

    def _norm2(self, a):
        return float(np.sqrt(self.mpicomm.allreduce(float(np.sum(a * a)))))

    def measure(self, b_local, x_local):
        """(residual (nlocal, ncomp), omega per column, ||r||/||b|| per column)."""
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

        b_local, x_local (nlocal, ncomp) owned rows. Returns backward_error,
        relative_residual (lists per column) and refinements."""
        tol = self.options["facepetsc_backward_error_tol"]
        b_local = np.asarray(b_local, dtype=float).reshape(len(b_local), -1)
        bad = self._max((~np.isfinite(x_local)).sum())
        if bad:
            raise NumericalError(f"the solution has {int(bad)} NaN/Inf entries: the system is singular "
                                 "or the solver broke down")
        r, omega, rel = self.measure(b_local, x_local)
        ksp, pc = self.ksp, self.ksp.getPC()
        p = ksp.getOptionsPrefix() or ""
        steps = 0
        if is_direct(ksp):
            d, e = self.mat.createVecs()
            try:
                while max(omega) > tol and steps < int(self.options["facepetsc_refine_max_it"]):
                    for c in range(r.shape[1]):
                        e.array[:] = r[:, c]
                        ksp.solve(e, d)
                        x_local[:, c] += d.array
                    steps += 1
                    r, omega, rel = self.measure(b_local, x_local)
            finally:
                d.destroy()
                e.destroy()
            if max(omega) > tol:
                raise NumericalError(
                    f"the direct solve's backward error |b - K x|_i / (|K| |x| + |b|)_i is {max(omega):.1e} "
                    f"after {steps} refinement step(s), above {tol:.0e}: K is too ill-conditioned for the "
                    f"factorisation (-{p}pc_factor_mat_solver_type {pc.getFactorSolverType()}); it is not singular "
                    "by structure (every motion is held)")
        else:
            rtol, atol, _, _ = ksp.getTolerances()
            slack = self.options["facepetsc_residual_slack"]
            for c in range(r.shape[1]):
                bn = self._norm2(b_local[:, c])
                if omega[c] <= tol or self._norm2(r[:, c]) <= slack * max(rtol * bn, atol):
                    continue
                reason = reasons[c] if reasons else "converged"
                norm = ksp.getNormType()
                norm_name = {v: k for k, v in vars(PETSc.KSP.NormType).items() if isinstance(v, int)}.get(norm, norm)
                raise NumericalError(
                    f"-{p}ksp_type {ksp.getType()} -{p}pc_type {pc.getType()} reported {reason}, but the true residual "
                    f"||b - K x|| / ||b|| is {rel[c]:.1e}, not below rtol {rtol:.0e} (backward error "
                    f"{omega[c]:.1e}): the {str(norm_name).lower()} norm the KSP tested hides an ill-conditioned "
                    f"system. Use the direct default (-{p}ksp_type preonly -{p}pc_type cholesky) or "
                    f"-{p}ksp_norm_type unpreconditioned")
        return {"backward_error": omega, "relative_residual": rel, "refinements": steps}


def _mpi_max():
    from mpi4py import MPI
    return MPI.MAX


def solve_checked(ksp, b, x, mpicomm, check: SolveCheck | None = None) -> dict[str, Any]:
    """KSPSolve b -> x (PETSc Vecs), then the reason and the true-residual check.

    For other solvers on PETSc (the volumetric model): raises NumericalError on
    divergence or an unbelievable solution; x is refined in place."""
    ksp.solve(b, x)
    reason = ksp.getConvergedReason()
    name = ksp_reason_name(reason)
    if reason < 0:
        p = ksp.getOptionsPrefix() or ""
        raise NumericalError(f"KSP did not converge: {name} after {ksp.getIterationNumber()} iterations "
                             f"(-{p}ksp_type {ksp.getType()} -{p}pc_type {ksp.getPC().getType()})")
    check = check or SolveCheck(ksp, mpicomm)
    x_local = np.array(x.array, copy=True).reshape(-1, 1)
    info = check.verify(np.array(b.array).reshape(-1, 1), x_local, [name])
    x.array[:] = x_local[:, 0]
    info.update(reason=name, iterations=ksp.getIterationNumber())
    return info


KSP_REASONS = {getattr(PETSc.KSP.ConvergedReason, k): k for k in dir(PETSc.KSP.ConvergedReason)
               if not k.startswith("_") and isinstance(getattr(PETSc.KSP.ConvergedReason, k), int)}


def ksp_reason_name(reason: int) -> str:
    return KSP_REASONS.get(reason, str(reason))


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
    operator is a shell (the tissue model's block-3 CG), only PC python or none."""
    opts = PETSc.Options().getAll()   # read, not queried: nothing counts as used
    for key, cls in (("ksp_type", PETSc.KSP.Type), ("pc_type", PETSc.PC.Type),
                     ("pc_factor_mat_solver_type", PETSc.Mat.SolverType)):
        value = opts.get(prefix + key)
        if value is not None and value not in _type_names(cls):
            raise InputError(f"-{prefix}{key} {value}: not a PETSc {key.split('_')[0].upper()} type "
                             f"(e.g. {', '.join(sorted(_type_names(cls))[:8])} ...)")
    pc = opts.get(prefix + "pc_type", default_pc)
    if matrix_free and pc not in ("python", "none"):
        raise InputError(f"-{prefix}pc_type {pc} reaches the tissue model's CG, whose operator is matrix-free: "
                         f"its preconditioner is the scalar solve, -{prefix}{SCALAR_PREFIX}pc_type {pc} (an options "
                         f"file: -prefix_push {prefix}{SCALAR_PREFIX} -options_file FILE -prefix_pop)")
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

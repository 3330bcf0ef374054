"""The response basis of the surface model (docs/planning.md): every move of a plan's
segments from 12 solves per segment.

One loading step of the surface model is linear in the bone's move: the step's
matrix (the surface's stiffness at the initial skin, the springs' blocks) does not
depend on it, and the springs' load (tissue: sum k_i w B (T(p) - p); coupled:
sum kappa (T(p) - p)) is linear in the affine map T(p) = A p + t of each segment.
Written about the segment's centre c, T(p) - p = E (p - c) + t', E = A - I and
t' = t + E c: 12 coefficients per segment (E row by row, then t'). The basis holds,
for each segment and coefficient, the displacement of every C1 DOF that unit
coefficient gives (12 right-hand sides solved with one matrix and, for the tissue
model, one kept scalar factor); the prediction of any move is then

    d = sum_s sum_i c_si phi_si,

exact to the solver's tolerance for a one-step plan (loading.steps = 1) whose free
region is the basis's. The stepped model (steps > 1) updates the area weights and
the stiffening between steps, so it is not linear: a basis refuses to stand for it.

The free region is the basis plan's: with boundary.mode "auto" the skin whose
springs reach the bone of any moving segment, plus the margin, which is the same
for every non-zero move of those segments (it is the union over the moves the
plan may span); a plan moving fewer of them frees less skin, and its basis answer
(the basis's region) is then said to differ from the full job's.

The basis file (`facepetsc basis MODEL --plan PLAN --out basis.h5`) is written by
rank 0; its layout is docs/schema.md, "basis.h5".
"""
from __future__ import annotations

import json
import math
import os
import time
from dataclasses import fields

import h5py
import numpy as np

from facepetsc.errors import InputError
from facepetsc.log import get_logger
from facepetsc.schema import (
    BASIS_DATASETS,
    BASIS_FORMAT,
    FORMAT_VERSION,
    check_format,
    open_h5,
    sha256_file,
    write_dataset,
    write_root_attrs,
)

from ..free_skin import skull_segments, surface_free_vertices
from ..log_stages import log_stage
from ..mpi import collective, on_root
from .scene import Scene

__all__ = ["BASIS_FORMAT", "BASIS_DATASETS", "NCOEF", "Basis", "compute_basis", "write_basis", "read_basis",
           "plan_fingerprint", "coefficients", "rigid_matrix", "check_plan_against_basis", "plan_transforms"]

log = get_logger(__name__)

NCOEF = 12   # E = A - I row by row (9), then t' = t + E c (3)
LINEAR_SPRING_MODELS = ("tissue", "coupled")



def _plain(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, tuple):
        return [_plain(v) for v in value]
    if hasattr(value, "__dataclass_fields__"):
        return {f.name: _plain(getattr(value, f.name)) for f in fields(value)}
    return value


def plan_fingerprint(plan) -> dict:
    """What a plan must share with the basis's (all but its moves, steps and free region,
    which check_plan_against_basis compares as the skin it frees): the materials, the teeth
    regions and the loading's keys."""
    loading = {k: v for k, v in _plain(plan.loading).items() if k != "steps"}
    return {"loading": loading, "material": _plain(plan.material),
            "teeth": [_plain(r) for r in plan.teeth]}


def rigid_matrix(rotation_deg=(0.0, 0.0, 0.0), translation_mm=(0.0, 0.0, 0.0), pivot_mm=(0.0, 0.0, 0.0)):
    """4x4 map p -> R (p - pivot) + pivot + t, R = Rz Ry Rx the rotations about the model's x, y
    and z axes by rotation_deg = (rx, ry, rz) degrees (x first)."""
    rx, ry, rz = (math.radians(a) for a in rotation_deg)
    cx, sx, cy, sy, cz, sz = math.cos(rx), math.sin(rx), math.cos(ry), math.sin(ry), math.cos(rz), math.sin(rz)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    R = Rz @ Ry @ Rx
    m = np.eye(4)
    m[:3, :3] = R
    pivot = np.asarray(pivot_mm, float)
    m[:3, 3] = pivot - R @ pivot + np.asarray(translation_mm, float)
    return m


def coefficients(matrices, centers):
    """(nseg, 12) basis coefficients of the segments' 4x4 affine maps (nseg, 4, 4)."""
    M = np.asarray(matrices, float).reshape(-1, 4, 4)
    E = M[:, :3, :3] - np.eye(3)
    t = M[:, :3, 3] + np.einsum("sab,sb->sa", E, np.asarray(centers, float))
    return np.concatenate([E.reshape(-1, 9), t], axis=1)


class Basis:
    """A response basis read from basis.h5 (read_basis) or just computed: arrays, and the
    evaluation of any affine moves of its segments (pure numpy, no PETSc).

    Attributes: names (segment names), centers (nseg, 3), dofs (nseg, 12, ndof, 3),
    skin_basis (nseg, 12, nv, 3) its skin value DOFs, a_init, skin0, skull0, member,
    free (nv,) bool, tris, uv, bone (dict, maybe empty), attrs (root attributes)."""

    def __init__(self, arrays: dict, attrs: dict):
        self.arrays, self.attrs = arrays, attrs
        self.names = [str(n) for n in arrays["basis/segment_names"]]
        self.centers = np.asarray(arrays["basis/centers"], float)
        self.dofs = np.asarray(arrays["basis/dofs"], float)
        self.a_init = np.asarray(arrays["initial/dofs"], float)
        self.skin0 = np.asarray(arrays["initial/skin"], float)
        self.skull0 = np.asarray(arrays["initial/skull"], float)
        self.member = np.asarray(arrays["basis/member"], np.int64)
        self.free = np.asarray(arrays["free/vertex"]).astype(bool)
        self.tris = np.asarray(arrays["mesh/triangles"], np.int64)
        self.uv = np.asarray(arrays["mesh/uv"], float)
        self.bone = {k: arrays[k] for k in arrays if k.startswith("bone/")}
        nv = len(self.skin0)
        self.skin_basis = np.ascontiguousarray(self.dofs[:, :, 0:3 * nv:3, :])
        self.fingerprint = json.loads(attrs["fingerprint"]) if "fingerprint" in attrs else None

    @property
    def nseg(self):
        return len(self.names)

    def index(self, name):
        if name not in self.names:
            raise InputError(f"segment {name!r} is not in the basis (its segments: {', '.join(self.names)})")
        return self.names.index(name)

    def matrices(self, moves: dict | None = None):
        """(nseg, 4, 4) from {segment name: 4x4 matrix} (the others: identity)."""
        out = np.tile(np.eye(4), (self.nseg, 1, 1))
        for name, m in (moves or {}).items():
            out[self.index(name)] = np.asarray(m, float)
        return out

    def coefficients(self, moves):
        return coefficients(self.matrices(moves), self.centers)

    def skin_displacement(self, moves):
        """(nv, 3) the skin vertices' displacement from a_init's values for the moves
        {segment name: 4x4 matrix}: sum c_si phi_si on the value DOFs."""
        c = self.coefficients(moves)
        return np.tensordot(c.ravel(), self.skin_basis.reshape(self.nseg * NCOEF, -1), axes=1).reshape(-1, 3)

    def skin(self, moves):
        """(nv, 3) the predicted skin positions (a_init's values + the displacement)."""
        nv = len(self.skin0)
        return self.a_init[0:3 * nv:3] + self.skin_displacement(moves)

    def dof_displacement(self, moves):
        """(ndof, 3) d of the moves: the result's dofs are a_init + d."""
        c = self.coefficients(moves)
        return np.tensordot(c.ravel(), self.dofs.reshape(self.nseg * NCOEF, -1), axes=1).reshape(-1, 3)

    def skull(self, moves):
        """(nv, 3) the attachment points, each basis segment's moved by its matrix."""
        out = self.skull0.copy()
        M = self.matrices(moves)
        for s in range(self.nseg):
            sel = self.member == s
            out[sel] = self.skull0[sel] @ M[s, :3, :3].T + M[s, :3, 3]
        return out


def _unit_loads(scene, s):
    """The 12 per-vertex loads (12, nv, 3) of segment s's unit coefficients (docstring of
    the module), at step 1 (the initial skin's area weights)."""
    springs, nv = scene.springs, len(scene.uv)
    center = scene.skull0[scene.member == s].mean(axis=0)
    units = []
    for k in range(NCOEF):
        E, t = np.zeros((3, 3)), np.zeros(3)
        if k < 9:
            E.flat[k] = 1.0
            t = -E @ center
        else:
            t[k - 9] = 1.0
        units.append((E, t))
    kw = springs.area_weights(scene.skin0)
    loads = np.zeros((NCOEF, nv, 3))
    if springs.name == "tissue":
        seg = scene.plan.segments[s]
        parts = [(b, g) for sg, b, g in springs.sums[1] if sg is seg]
        for k, (E, t) in enumerate(units):
            for b, g in parts:
                loads[k] += kw[:, None] * (np.einsum("vabc,bc->va", g, E) + b @ t)
    else:  # coupled: sum kappa_ij (T(p_j) - p_j)
        weight = springs.kc * kw[scene.si] * scene.sc
        on = scene.member[scene.sj] == s
        p = scene.skull0[scene.sj[on]]
        for k, (E, t) in enumerate(units):
            move = p @ E.T + t
            loads[k] = np.stack([np.bincount(scene.si[on], weights=weight[on] * move[:, c], minlength=nv)
                                 for c in range(3)], axis=1)
    return loads, center


def compute_basis(model, plan, comm=None, quiet=True):
    """The basis of a plan's moving segments (collective: call on every rank).

    Returns (arrays, attrs, timings): the basis file's datasets and root attributes
    (docs/schema.md), and {"setup_s", "solve_s", "solves", "iterations"}."""
    say = (lambda m: None) if quiet else log.info
    if plan.loading.spring_model not in LINEAR_SPRING_MODELS:
        raise InputError(f"plan: spring_model {plan.loading.spring_model!r} is not linear in the bone's move "
                         f"(its forces follow the spring's length); a basis needs {' or '.join(LINEAR_SPRING_MODELS)}")
    moving = [s for s, seg in enumerate(plan.segments) if seg.moves()]
    t0 = time.perf_counter()
    scene = Scene(model, plan, comm)
    try:
        if scene.system is None:
            raise InputError("plan: no skin is free, so a basis would be zero")
        ndof, nv = scene.dofmap.ndof, len(scene.uv)
        zero = np.zeros((ndof, 3))
        # step 1's system, exactly as Scene.run_step assembles it
        _, _, terms, _, _, _, _ = scene._assemble_step(1, zero, scene.skull0.copy(), None)
        t_setup = time.perf_counter() - t0
        system = scene.system
        out = np.zeros((len(moving), NCOEF, ndof, 3))
        centers = np.zeros((len(moving), 3))
        iterations, t_solve = [], 0.0
        for i, s in enumerate(moving):
            loads, centers[i] = _unit_loads(scene, s)
            for k in range(NCOEF):
                nodal = np.zeros((ndof, 3))
                nodal[0:3 * nv:3] = loads[k]
                with log_stage("facepetsc: assembly"):
                    rhs = collective(system.mpicomm, system.rhs, None, None, None, nodal, 3)
                t1 = time.perf_counter()
                x, reasons, its = scene.springs.solve(system, terms, rhs, 1, zero)
                out[i, k] = scene.springs.displacement(zero, system.full_vector(x))
                t_solve += time.perf_counter() - t1
                iterations += list(its)
            say(f"basis: segment {plan.segments[s].name!r}: {NCOEF} solves, KSP iterations "
                f"{','.join(str(n) for n in iterations[-NCOEF:])}")
        member = np.full(nv, -1, np.int64)
        for i, s in enumerate(moving):
            member[scene.member == s] = i
        arrays = {"mesh/uv": scene.uv, "mesh/triangles": scene.tris, "initial/skin": scene.skin0,
                  "initial/skull": scene.skull0, "initial/dofs": scene.a_init,
                  "free/vertex": scene.free_vertex.astype(np.uint8), **(scene.bone or {}),
                  "basis/segment_names": np.array([plan.segments[s].name for s in moving]),
                  "basis/segment_index": np.array(moving, np.int64), "basis/centers": centers,
                  "basis/member": member, "basis/dofs": out}
        attrs = {"plan": plan.text, "fingerprint": json.dumps(plan_fingerprint(plan), sort_keys=True),
                 "element": plan.loading.element, "spring_model": plan.loading.spring_model,
                 "free_triangles": scene.free_triangles, "free_dofs": scene.free_dofs,
                 "init_distance_mm": json.dumps(scene.init_report), "ranks": system.mpicomm.size}
        timings = {"setup_s": t_setup, "solve_s": t_solve, "solves": len(moving) * NCOEF,
                   "iterations": iterations}
    finally:
        scene.close()
    return arrays, attrs, timings


def write_basis(path, arrays, attrs, model, model_path, parameters=None):
    """basis.h5 (rank 0 only; the command's output claim holds `path`): written to a temporary
    name beside it and renamed, so a failure leaves no half-written basis."""
    from facepetsc.results import FRAME_ATTRS
    from facepetsc.schema import CLINICAL_FRAME_ATTRS
    frame = {k: model["attrs"][k] for k in FRAME_ATTRS + CLINICAL_FRAME_ATTRS if k in model["attrs"]}
    tmp = f"{os.fspath(path)}.tmp{os.getpid()}"
    try:
        with h5py.File(tmp, "w") as h5:
            write_root_attrs(h5, BASIS_FORMAT, parameters or {}, **frame, **attrs,
                             model_path=os.path.abspath(model_path), model_sha256=sha256_file(model_path))
            for name, data in arrays.items():
                write_dataset(h5, name, data, table=BASIS_DATASETS)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def read_basis(path) -> Basis:
    """A basis.h5 (InputError for another kind of file)."""
    with open_h5(path) as h5:
        try:
            check_format(h5, BASIS_FORMAT, path)
        except Exception as exc:
            raise InputError(str(exc)) from None
        if int(h5.attrs.get("format_version", -1)) != FORMAT_VERSION:
            raise InputError(f"{path}: basis format_version is not {FORMAT_VERSION}")
        missing = [n for n in ("basis/dofs", "basis/centers", "basis/segment_names", "initial/dofs") if n not in h5]
        if missing:
            raise InputError(f"{path}: not a complete basis (missing {', '.join(missing)})")
        arrays = {n: h5[n][()] for n in BASIS_DATASETS if n in h5}
        attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in h5.attrs.items()}
    arrays["basis/segment_names"] = np.array([n.decode() if isinstance(n, bytes) else str(n)
                                              for n in arrays["basis/segment_names"]])
    return Basis(arrays, attrs)


def plan_transforms(plan, fraction=1.0):
    """{segment name: 4x4} of a plan's moving segments."""
    return {seg.name: seg.matrix(fraction) for seg in plan.segments if seg.moves()}


def check_plan_against_basis(basis: Basis, model, plan, model_path=None):
    """What a plan must be for the basis to stand for its full job; InputError otherwise
    (one line naming the difference). Returns a warning text (or None) when the plan's
    own free region is smaller than the basis's (the basis answer is over the basis's)."""
    if model_path is not None and basis.attrs.get("model_sha256") not in (None, sha256_file(model_path)):
        raise InputError(f"{model_path}: not the model the basis was computed from ({basis.attrs.get('model_path')})")
    if plan.loading.steps != 1:
        raise InputError(f"plan: loading.steps = {plan.loading.steps}: a basis is the one-step linear model; "
                         "the stepped model updates the springs and the stiffening between steps "
                         "(set steps = 1, or run the full job)")
    if basis.fingerprint is not None:
        mine = json.loads(json.dumps(plan_fingerprint(plan), sort_keys=True))
        for table, values in basis.fingerprint.items():
            if mine.get(table) != values:
                keys = ([k for k in values if mine[table].get(k) != values[k]] if isinstance(values, dict) else [])
                what = f"{table}.{keys[0]}" if keys else f"[{table}]"
                raise InputError(f"plan: {what} differs from the basis's plan (a basis holds one model; "
                                 "only the segments' moves may change)")
    skull = np.asarray(model["skull/vertices"], float)
    hit = np.asarray(model.get("skull/hit", np.ones(len(skull))), dtype=bool)
    member = skull_segments(plan, skull, hit, model.get("skull/label"))
    for s, seg in enumerate(plan.segments):
        if not seg.moves():
            continue
        if seg.name not in basis.names:
            raise InputError(f"plan: segment {seg.name!r} moves, but the basis has no response for it "
                             f"(its segments: {', '.join(basis.names)}); compute a basis with it")
        if not np.array_equal(member == s, basis.member == basis.index(seg.name)):
            raise InputError(f"plan: segment {seg.name!r} holds other bone than the basis's segment of that name")
    free = surface_free_vertices(model, plan)
    outside = int(np.count_nonzero(free & ~basis.free))
    if outside:
        raise InputError(f"plan: it frees {outside} skin vertices the basis holds rigid (it leaves the basis's free "
                         "region); compute a basis from this plan")
    fewer = int(np.count_nonzero(basis.free & ~free))
    if fewer:
        return (f"the plan alone frees {fewer} fewer skin vertices than the basis (it moves fewer segments): "
                "the basis answer is over the basis's free region, the full job's over the plan's")
    return None


def write_basis_job(model_path, plan_path, out, comm=None, quiet=True):
    """`facepetsc basis`: compute on every rank, rank 0 writes (collective). Returns the timings."""
    from ..job import read_inputs
    from ..mpi import mpi_comm
    _, mpicomm = mpi_comm(comm)
    model, plan = read_inputs(mpicomm, model_path, plan_path)
    t0 = time.perf_counter()
    arrays, attrs, timings = compute_basis(model, plan, comm=comm, quiet=quiet)
    timings["total_s"] = time.perf_counter() - t0
    on_root(mpicomm, write_basis, out, arrays, {**attrs, "basis_s": timings["total_s"]}, model, model_path,
            {"plan": os.path.abspath(plan_path)})
    return timings


def run_from_basis(model_path, plan_path, basis_path, out, comm=None, quiet=True, overwrite=False):
    """`facepetsc simulate MODEL --plan PLAN --basis BASIS --out r.h5` (collective): the
    plan checked against the basis (check_plan_against_basis), evaluated, and written as
    an ordinary result (solvers/job.py) whose step holds the basis answer. Returns the
    skin displacement (nv, 3) from the initial skin, on every rank."""
    from ..job import ResultJob, read_inputs
    from ..mpi import mpi_comm
    say = (lambda m: None) if quiet else log.info
    t_start = time.perf_counter()
    _, mpicomm = mpi_comm(comm)
    model, plan = read_inputs(mpicomm, model_path, plan_path)
    basis = collective(mpicomm, read_basis, basis_path)
    note = collective(mpicomm, check_plan_against_basis, basis, model, plan, model_path)
    if note:
        log.warning("simulate --basis: %s", note)
    job = ResultJob(mpicomm, out, model_path, plan_path, overwrite=overwrite)
    try:
        t0 = time.perf_counter()
        moves = plan_transforms(plan)
        d = basis.dof_displacement(moves)
        eval_s = time.perf_counter() - t0
        dofs = basis.a_init + d
        nv = len(basis.skin0)
        skull = basis.skull(moves)
        initial = {"mesh/uv": basis.uv, "mesh/triangles": basis.tris, "initial/skin": basis.skin0,
                   "initial/skull": basis.skull0, "initial/dofs": basis.a_init,
                   "free/vertex": basis.free.astype(np.uint8), **plan.bone_surface(model)}
        attrs = {k: basis.attrs[k] for k in ("element", "spring_model", "free_triangles", "free_dofs",
                                             "init_distance_mm") if k in basis.attrs}
        job.create(model, plan, initial, {**attrs, "basis_path": os.path.abspath(basis_path),
                                          "basis_sha256": sha256_file(basis_path)},
                   {"plan": plan_path, "basis": basis_path})
        info = {"fraction": 1.0, "assemble_s": 0.0, "solve_s": eval_s, "ksp_reason": ["BASIS"],
                "ksp_iterations": [0], "patches_recomputed": 0, "element_matrices_computed": 0}
        job.write_step(1, {"displacement": dofs[0:3 * nv:3] - basis.skin0, "skull": skull, "dofs": dofs}, info)
        job.finish(total_s=time.perf_counter() - t_start)
        say(f"simulate --basis: evaluated in {1e3 * eval_s:.2f} ms; wrote {job.out}")
    except BaseException:
        job.abandon()
        raise
    finally:
        job.close()
    return dofs[0:3 * nv:3] - basis.skin0

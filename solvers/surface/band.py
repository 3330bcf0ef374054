"""The prediction band (docs/planning.md, "band"): an ensemble of the surface model over
the parameters nobody knows for a patient, spread over MPI rank groups.

Each member draws the unknown parameters (PARAMETERS: the distributions and where their
ranges come from are in docs/planning.md) and runs the plan's loading steps; the band
per skin vertex is, over the members m and against the default member u_0 (the plan's
own parameters):

    radius_90 = 90th percentile of |u_m - u_0| (mm),
    p05, p95  = 5th and 95th percentiles of u_m, per component (mm),
    std       = standard deviation of u_m, per component (mm).

Members go to rank groups (MPI.Comm.Split, GROUP_SIZE ranks each, one member at a time
per group, member m to group m mod groups); every member is drawn from one seeded
generator before any work, so the band does not depend on the number of ranks. A group
builds its Scene once and, per member, re-derives what the parameters change (the
springs' sums, the materials, the solvers: `_apply`), so a member costs a step's
assembly and solve rather than the scene's set-up (the rays). Each soft-tissue class's
modulus (`modulus_<class>`) changes the rays' series stiffness through the soft length
each ray keeps per class (TissueSprings.ray_class_stiffness), without a new ray cast;
the main springs and struts (their stiffness integrated from the CT in preprocess) follow
k_c only.
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, replace

import numpy as np

from facepetsc.errors import InputError
from facepetsc.log import get_logger
from facepetsc.results import BAND_DATASETS

from ..mpi import collective, mpi_comm, on_root
from .scene import Scene

__all__ = ["PARAMETERS", "Range", "draw_members", "band_statistics", "Ensemble", "run_band", "run_band_simulation",
           "BAND_DATASETS", "GROUP_SIZE", "DEFAULT_MEMBER",
           "MODEL_DISCREPANCY_MM"]

log = get_logger(__name__)

# the model-discrepancy term of radius_90_total (mm): fitted so that sqrt(radius_90^2 + delta^2) covers
# 90 % of the free skin's |u_volume - u_default| on the shipped lower-jaw plan (7k mesh, 32 members, the
# per-class moduli varied), checked on the upper-jaw plan (99 % covered) and the phantom (74 %):
# docs/planning.md, "Calibration"
MODEL_DISCREPANCY_MM = 1.41
GROUP_SIZE = 1   # ranks per member: a member's system (one face) is small; the ensemble is the parallel work
# the soft-tissue label classes whose moduli (seed Table 1, the model's /tissue/stiffness) vary one by one
TISSUE_CLASSES = ("dark_fat", "bright_fat", "muscle", "skin")
DEFAULT_MEMBER = {"force_scale": 1.0, "alpha": 1.0, "beta": 1.0, "transverse_ratio": None, "ray_share": None,
                  "sliding_teeth": None, **{f"modulus_{c}": 1.0 for c in TISSUE_CLASSES}}


@dataclass(frozen=True)
class Range:
    """A parameter's distribution: `kind` "factor" (log-uniform factor on the plan's value,
    lo..hi), "value" (uniform lo..hi, the value itself) or "choice" (True with
    probability lo, the plan's value when lo is None)."""
    kind: str
    lo: float | None
    hi: float | None = None


# the unknown parameters and their ranges (sources: docs/planning.md, "The band's parameters")
PARAMETERS = {
    "force_scale": Range("factor", 0.5, 2.0),        # k_c: all the soft tissue's moduli together (Table 1 x 0.5..2)
    "alpha": Range("factor", 0.5, 2.0),              # the skin's stretching stiffness
    "beta": Range("factor", 0.5, 2.0),               # the skin's bending stiffness
    "transverse_ratio": Range("value", 0.05, 0.2),   # tissue springs: transverse / axial
    "ray_share": Range("value", 0.5, 0.9),           # tissue springs: the share on rays
    "sliding_teeth": Range("choice", 0.5),           # the teeth bonded (False) or sliding (True)
    # each class's modulus on its own (Table 1 x 0.5..2): the rays' series stiffness from their per-class lengths
    **{f"modulus_{c}": Range("factor", 0.5, 2.0) for c in TISSUE_CLASSES},
}



def draw_members(n, seed=0, ranges=None):
    """n members' parameters (list of dicts, DEFAULT_MEMBER's keys), from one generator:
    every draw is made for every parameter, whatever the ranges, so a narrower range moves
    each member's value towards the default without changing the others."""
    ranges = {**PARAMETERS, **(ranges or {})}
    unknown = set(ranges) - set(PARAMETERS)
    if unknown:
        raise InputError(f"band: unknown parameter(s) {', '.join(sorted(unknown))} (known: {', '.join(PARAMETERS)})")
    if n < 1:
        raise InputError(f"--band must be >= 1, got {n}")
    rng = np.random.default_rng(seed)
    q = rng.random((n, len(PARAMETERS)))        # one uniform per member and parameter, in PARAMETERS' order
    members = []
    for row in q:
        m = {}
        for u, (name, _) in zip(row, PARAMETERS.items()):
            r = ranges[name]
            if r.kind == "factor":
                m[name] = float(math.exp(math.log(r.lo) + u * (math.log(r.hi) - math.log(r.lo))))
            elif r.kind == "value":
                m[name] = float(r.lo + u * (r.hi - r.lo))
            elif r.kind == "choice":
                m[name] = None if r.lo is None else bool(u < r.lo)
            else:
                raise InputError(f"band: {name}: unknown range kind {r.kind!r}")
        members.append(m)
    return members


def band_statistics(members, default):
    """{radius_90, radius_90_total (nv,), p05, p95, std (nv, 3), default} of members (N, nv, 3) around
    default; radius_90_total adds the model-discrepancy term MODEL_DISCREPANCY_MM in quadrature."""
    U = np.asarray(members, float)
    u0 = np.asarray(default, float)
    dist = np.linalg.norm(U - u0[None], axis=2)
    r90 = np.percentile(dist, 90, axis=0)
    return {"radius_90": r90, "radius_90_total": np.sqrt(r90 ** 2 + MODEL_DISCREPANCY_MM ** 2),
            "p05": np.percentile(U, 5, axis=0), "p95": np.percentile(U, 95, axis=0), "std": U.std(axis=0),
            "default": u0}


class Ensemble:
    """One Scene of a plan on a (group) communicator, re-parameterised per member."""

    def __init__(self, model, plan, comm=None):
        if plan.loading.spring_model != "tissue":
            raise InputError("band: the ensemble varies the tissue spring model's parameters "
                             f"(the plan's spring_model is {plan.loading.spring_model!r})")
        self.plan = plan
        self.scene = Scene(model, plan, comm)
        self.alpha0, self.beta0 = self.scene.alpha0.copy(), self.scene.beta0.copy()
        self.rays0 = self.scene.springs.rays      # the plan's rays (per-class lengths kept), never changed
        self.fresh = True

    def _apply(self, member):
        """The member's parameters in the scene: the plan's loading and materials, the springs'
        per-vertex sums, the materials, and new solvers (none keeps another member's factor)."""
        s, ld = self.scene, self.plan.loading
        loading = replace(ld, force_scale=ld.force_scale * member["force_scale"],
                          transverse_ratio=(ld.transverse_ratio if member["transverse_ratio"] is None
                                            else member["transverse_ratio"]),
                          ray_share=ld.ray_share if member["ray_share"] is None else member["ray_share"],
                          sliding_teeth=(ld.sliding_teeth if member["sliding_teeth"] is None
                                         else member["sliding_teeth"]))
        s.plan = replace(self.plan, loading=loading)
        s.alpha0, s.beta0 = self.alpha0 * member["alpha"], self.beta0 * member["beta"]
        springs = s.springs
        springs.close()                       # the block solver (it would keep a factor)
        springs.block_solver = None
        springs.kc, springs.loading = loading.force_scale, loading
        if self.rays0 is not None:
            springs.rays = self.rays0         # the base of ray_class_stiffness: the plan's own stiffness
            moduli = {c: member[f"modulus_{c}"] for c in TISSUE_CLASSES}
            springs.rays = {**self.rays0, "stiffness": springs.ray_class_stiffness(moduli)}
        springs.sums = springs._spring_sums()
        if s.system is not None:
            s.system._factored = False        # refactor the scalar matrix of this member

    def displacement(self, member):
        """(nv, 3) the member's skin displacement from the initial skin after the last step."""
        if not (self.fresh and member == DEFAULT_MEMBER):   # a fresh scene holds the plan's own parameters
            self._apply(member)
        self.fresh = False
        nv = len(self.scene.uv)
        last = None
        for step in self.scene.steps():
            last = step
        return last.dofs[0:3 * nv:3] - self.scene.skin0

    def close(self):
        self.scene.close()


def run_band(model, plan, n, seed=0, ranges=None, comm=None, group_size=GROUP_SIZE):
    """The band of n members (collective on `comm`): returns (band_statistics dict, members'
    displacements (n, nv, 3), the members' parameters, seconds), the same on every rank."""
    from petsc4py import PETSc
    _, world = mpi_comm(comm)
    members = draw_members(n, seed, ranges)
    t0 = time.perf_counter()
    groups = max(1, world.size // group_size)
    color = min(world.rank // group_size, groups - 1)
    group = world.Split(color, world.rank)
    try:
        mine = [m for m in range(-1, n) if (m + 1) % groups == color]   # -1: the default member, group 0's
        ensemble = collective(group, Ensemble, model, plan, PETSc.Comm(group))
        try:
            out = {}
            # the default member first: a fresh scene, as the ordinary job runs it
            for m in mine:
                out[m] = collective(group, ensemble.displacement, DEFAULT_MEMBER if m < 0 else members[m])
        finally:
            ensemble.close()
    finally:
        group.Free()
    parts = world.allgather(out if world.rank % group_size == 0 else {})
    got = {}
    for p in parts:
        got.update(p)
    missing = [m for m in range(-1, n) if m not in got]
    if missing:
        raise RuntimeError(f"band: members {missing} were not computed")
    U = np.array([got[m] for m in range(n)])
    stats = band_statistics(U, got[-1])
    return stats, U, members, time.perf_counter() - t0


def write_band(path, stats, displacements, members, n, seed, ranges, seconds):
    """The /band group of result.h5 (rank 0), replaced if present; on an error it is removed."""
    import h5py

    from facepetsc.schema import write_dataset
    with h5py.File(path, "r+") as h5:
        if "band" in h5:
            del h5["band"]
        try:
            g = h5.create_group("band")
            for name in ("radius_90", "radius_90_total", "p05", "p95", "std", "default"):
                write_dataset(h5, f"band/{name}", stats[name], table=BAND_DATASETS)
            write_dataset(h5, "band/members", np.asarray(displacements, np.float32), table=BAND_DATASETS)
            g.attrs["members"] = n
            g.attrs["seed"] = seed
            g.attrs["group_size"] = GROUP_SIZE
            used = {**PARAMETERS, **(ranges or {})}
            g.attrs["ranges"] = json.dumps({k: [r.kind, r.lo, r.hi] for k, r in used.items()})
            g.attrs["member_parameters"] = json.dumps(members)
            g.attrs["seconds"] = seconds
            g.attrs["model_discrepancy_mm"] = MODEL_DISCREPANCY_MM
            g.attrs["description"] = ("prediction band: an ensemble over the unknown parameters "
                                      "(docs/planning.md); per skin vertex, mm")
        except BaseException:
            if "band" in h5:
                del h5["band"]
            raise


def run_band_simulation(model_path, plan_path, out, members, quiet=True, overwrite=False, seed=0, ranges=None,
                        comm=None):
    """`facepetsc simulate MODEL --plan PLAN --band N --out r.h5` (collective): the ordinary job
    (its result as without --band), then the band of N members added to the result as /band."""
    from .simulate import run_simulation
    say = (lambda m: None) if quiet else log.info
    _, world = mpi_comm(comm)
    draw_members(members, seed, ranges)  # refuse a bad N before any work
    d = run_simulation(model_path, plan_path, out, quiet=quiet, overwrite=overwrite, comm=comm)
    from ..job import read_inputs
    model, plan = read_inputs(world, model_path, plan_path)
    stats, U, params, seconds = run_band(model, plan, members, seed=seed, ranges=ranges, comm=comm)
    on_root(world, write_band, out, stats, U, params, members, seed, ranges, seconds)
    say(f"simulate --band: {members} members in {seconds:.2f} s on {world.size} rank(s); median radius_90 over "
        f"the moving skin {float(np.median(stats['radius_90'][np.linalg.norm(d, axis=1) > 0.1])):.2f} mm")
    return d, stats

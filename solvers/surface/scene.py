"""Computational surgery (DESIGN.md 2.6): a plan's bone moves -> the new face.

The unknown is the displacement d of the skin's DOFs from a_init. With the
preload F_init = K a_init the seed's K a = F_init + F_def is K d = F_def, so
a plan that moves nothing gives d = 0 exactly and rigid DOFs (d = 0) never move.

Spring models, per spring k from skin vertex i to skull point j with relative
stiffness c_k, area weight k_i and force scale k_c:

- ``paper``: the seed's one-way forces (eq. 20-22),
  f_i = k_c (k_i / mean k) sum_j c_ij (s_ij - t_j)/|s_ij - t_j| (|s_ij| - |s_ij - t_j|),
  F = int f Phi dOmega, stepped incrementally: each step's bone increment t_j
  acts on the current spring vectors s_ij.
- ``coupled``: the springs are also stiffness: an isotropic linear spring
  kappa_ij = k_c k_i c_ij ties skin vertex i to its moved skull points, so the
  skin settles in equilibrium with the bone: (K + kappa) d = sum kappa_ij T_j,
  T_j the skull point's total displacement. Translating the whole skull
  translates the whole skin.
- ``tissue`` (default): the springs are the soft tissue between skin and
  bone: axial stiffness k = k_c (k_i / n_i) c_ij / l_ij (n_i springs at
  vertex i, l_ij the soft length from the skin to the bone entry: a thin
  layer is stiff, a thick one soft) and transverse stiffness tau k, tangent
  k (s s^T + tau (I - s s^T)); springs ending on teeth act along the tooth's
  normal only. (K (x) I_3 + S) d = sum_j S_ij T_j, a block-3 system
  (solvers/surface/spring_system.py). Pulled obliquely, the skin moves sideways and
  vertically too; the whole skull translated still moves the whole skin.
  Distributed attachment (solvers/surface/tissue_rays.py): a share s = `ray_share`
  of each free vertex's stiffness goes to rays through the tissue to all the
  bone the vertex sees in a cone about its inward normal (moving and fixed);
  the main spring and struts keep 1 - s.

Each model is one class of solvers/surface/springs.py (PaperForces,
CoupledSprings, TissueSprings), chosen once from the plan: what it adds to a
step's system, the solver it needs.

Between steps the surface stiffens with strain (a modelling choice beyond the
seed, which re-computed "the stiffness of the patches affected"): each
triangle's alpha and beta are scaled by 1 + gamma (A/A0 - 1)^2, A its current
3-D area; only triangles whose factor changed are re-assembled, in place.
"""
import time
from dataclasses import dataclass

import numpy as np

from facepetsc import fem
from facepetsc import mesh as meshlib
from facepetsc.cylinder import CylinderSurface
from facepetsc.errors import InputError

from ..free_skin import free_vertices, moving_attachments, skull_segments
from ..log_stages import log_stage
from ..maps import variation_factor
from ..mpi import collective, mpi_comm
from .assembly import FEMSystem
from .initialisation import init_lsq, init_range, init_seed, surface_distance
from .springs import SPRING_MODEL
from .structure import check_structure

__all__ = ["Scene", "Step", "check_scene_solver_options"]


def check_scene_solver_options(spring_model, size):
    """The solver options a surface job will use, each under its prefix, before any work
    (the spring model's check_solver_options: the tissue model's matrix-free CG and its
    scalar solve, or the coupled / paper model's direct solve)."""
    SPRING_MODEL[spring_model].check_solver_options(size)


@dataclass(frozen=True, eq=False)
class Step:
    """A finished loading step (Scene.steps).

    k: the step, 1..steps; d: (ndof, 3) the displacement from a_init after it, as the
    result file holds it (dofs - a_init); dofs: (ndof, 3) a_init + d; skull: (nv, 3)
    the attachment points; info: the step's figures (the result's step attributes)."""
    k: int
    d: np.ndarray
    dofs: np.ndarray
    skull: np.ndarray
    info: dict

    @property
    def skin_displacement(self):
        """(nv, 3) the value DOFs of d: the skin vertices' displacement from a_init."""
        return self.d[0:3 * len(self.skull):3]


class Scene:
    """A plan on a model: everything the surface model's steps need, identical on every
    rank (collective: build it, step it and close it on every rank).

    Built once per job: the segments' attachment points, the free region
    (solvers/free_skin.py), the plan's spring model (solvers/surface/springs.py:
    `springs`, with the tissue model's rays), the materials, the initial C1 DOFs
    a_init, and the distributed FEMSystem of the free DOFs (None when nothing is
    free). steps() then runs the loading steps, run_step(k, ...) one of them.

    Args:
        model: the model (schema.read_model's dict; solvers/inputs.py checks it).
        plan: the Plan.
        comm: the PETSc or mpi4py communicator (default: PETSc.COMM_WORLD).
    """

    def __init__(self, model, plan, comm=None):
        with log_stage("facepetsc: scene"):
            self._set_up(model, plan, comm)

    def _set_up(self, model, plan, comm):
        self.plan = plan
        loading = plan.loading
        self.uv = np.asarray(model["mesh/uv"], dtype=float)
        self.tris = np.asarray(model["mesh/triangles"], dtype=np.int64)
        meshlib.check_planar_mesh(self.uv, self.tris, what="model mesh")
        self.skin0 = np.asarray(model["skin/vertices"], dtype=float)
        self.skull0 = np.asarray(model["skull/vertices"], dtype=float)
        nv = len(self.uv)
        hit = np.asarray(model.get("skull/hit", np.ones(nv)), dtype=bool)
        self.si = np.asarray(model["springs/skin_vertex"], dtype=np.int64)
        self.sj = np.asarray(model["springs/skull_vertex"], dtype=np.int64)
        self.sc = np.asarray(model["springs/stiffness"], dtype=float)
        if not np.all(np.isfinite(self.sc)) or np.any(self.sc < 0):
            raise InputError("model: springs/stiffness must be finite and >= 0")
        self._spring_anatomy(model, plan, hit)
        self.dofmap = fem.DofMap(self.uv, self.tris)
        # bone segments: each attachment point belongs to the first segment containing it
        self.member = skull_segments(plan, self.skull0, hit, model.get("skull/label"))
        for s, seg in enumerate(plan.segments):
            if not np.any(self.member == s):
                raise InputError(f"plan: segment {seg.name!r} contains no skull attachment point")
        self.moving_skull = moving_attachments(plan, self.member)
        self.free_vertex = free_vertices(plan, self.uv, self.skin0, (self.si, self.sj, self.sc), self.moving_skull)
        self.springs = SPRING_MODEL[loading.spring_model](self, model, mpi_comm(comm)[1])
        rigid = ~self.free_vertex
        ev = self.dofmap.edge_vertices
        fixed_edges = np.flatnonzero(rigid[ev[:, 0]] & rigid[ev[:, 1]])
        self.fixed = np.concatenate([self.dofmap.vertex_dofs(np.flatnonzero(rigid)),
                                     self.dofmap.edge_dofs(fixed_edges)])
        self.alpha0, self.beta0 = self._materials()
        self.area0 = meshlib.surface_areas(self.skin0, self.tris)
        # initial DOFs (all three estimates are measured; the plan picks one)
        self.surface = CylinderSurface(model) if "range/skin" in model else None
        normals = np.asarray(model.get("skin/normals", np.zeros((nv, 3))), dtype=float)
        self.init_report = {}
        estimates = {"lsq": lambda: init_lsq(self.dofmap, self.skin0)}
        if self.surface is not None:
            estimates["seed"] = lambda: init_seed(self.dofmap, self.skin0, normals, self.surface)
            estimates["range"] = lambda: init_range(self.dofmap, self.skin0, self.surface)
        method = loading.initialisation
        if method not in estimates:
            raise InputError(f"plan: initialisation {method!r} needs the model's range maps")
        geo = fem.Geometry(self.dofmap, loading.element)
        for name, make in estimates.items():
            a = make()
            if name == method:
                self.a_init = a
            if self.surface is not None:
                self.init_report[name] = surface_distance(self.dofmap, a, self.surface, geo)
        self.system = None  # nothing free (a plan that moves nothing): no unknowns at all
        self.free_triangles = self.free_dofs = 0
        if self.free_vertex.any():
            self.system = FEMSystem(self.uv, self.tris, self.fixed, element=loading.element,
                                    comm=comm, dofmap=self.dofmap, options_prefix=self.springs.options_prefix)
            self.free_triangles = int(len(self.system.active))
            self.free_dofs = int(self.system.nfree)

    def close(self):
        """Destroy the PETSc objects (collective: call on every rank)."""
        self.springs.close()
        if self.system is not None:
            self.system.destroy()

    def ksps(self):
        """The KSPs of the steps' solves (the spring model's own, the scalar system's; None
        for one not made), whose options the result records."""
        return self.springs.ksp, self.system.ksp if self.system is not None else None

    def _spring_anatomy(self, model, plan, hit):
        """Spring lengths, the bone normals and teeth at the attachments, the bone
        surface and the segment carrying each bone vertex (-1: fixed bone)."""
        nv = len(self.uv)
        if "springs/length" in model:
            self.slen = np.asarray(model["springs/length"], dtype=float)
        else:  # an older model: the straight distance
            self.slen = np.linalg.norm(self.skin0[self.si] - self.skull0[self.sj], axis=1)
        if self.slen.shape != self.sc.shape or not np.all(np.isfinite(self.slen)) or np.any(self.slen < 0):
            raise InputError("model: springs/length must be finite, >= 0 and one per spring")
        self.skull_normal = np.asarray(model["skull/normals"], float) if "skull/normals" in model else None
        teeth = np.zeros(nv, bool)
        if "skull/teeth" in model:
            teeth |= np.asarray(model["skull/teeth"]).astype(bool)
        teeth |= plan.teeth_at(self.skull0, model.get("skull/label")) & hit
        self.skull_teeth = teeth
        self.bone = plan.bone_surface(model) or None

    def _materials(self):
        nt = len(self.tris)
        m = self.plan.material
        alpha = np.tile(m.alpha, (nt, 1))
        beta = np.tile(m.beta, (nt, 1))
        for painted, arr in ((m.alpha_map, alpha), (m.beta_map, beta)):
            if painted is not None:
                arr *= variation_factor(self.plan.resolve(painted.file), self.uv, self.tris,
                                        painted.variation)[:, None]
        return alpha, beta

    # ------------------------------------------------------------ loading

    def skull_at(self, fraction):
        """Attachment points with every segment moved by `fraction` of its transform."""
        out = self.skull0.copy()
        for s, seg in enumerate(self.plan.segments):
            sel = self.member == s
            if sel.any() and seg.moves():
                out[sel] = seg.transform(self.skull0[sel], fraction)
        return out

    def stiffening(self, skin):
        gamma = self.plan.loading.stiffening
        ratio = meshlib.surface_areas(skin, self.tris) / self.area0
        return 1.0 + gamma * (ratio - 1.0) ** 2

    def _assemble_step(self, k, d_prev, skull_prev, factor_prev):
        """Step k's system: the stiffening, the springs, the matrix (only the triangles
        whose stiffening changed since factor_prev, all when None) and the right-hand
        sides. Returns (skull, stiffening, spring terms, rhs (nlocal, 3), element
        matrices recomputed, changed triangles or None, seconds of the structure check)."""
        n = self.plan.loading.steps
        skin = self.skin0 + d_prev[0:3 * self.dofmap.nv:3]
        skull_new = self.skull_at(k / n)
        factor = self.stiffening(skin)
        changed = np.flatnonzero(factor != factor_prev) if factor_prev is not None else None
        with log_stage("facepetsc: assembly"):
            terms = self.springs.terms(skin, skull_prev, skull_new, k / n)
        alpha, beta = self.alpha0 * factor[:, None], self.beta0 * factor[:, None]
        t_check = 0.0
        if self.system.ke is None:  # once, before the first assembly: set-up, not the step's time
            t_check = time.perf_counter()
            with log_stage("facepetsc: set-up"):
                check_structure(self.system, alpha, beta, terms.stiffness)
            t_check = time.perf_counter() - t_check
            self.system.timings["setup_s"] += t_check
        recomputed = self.system.assemble(alpha, beta, nodal_stiffness=terms.stiffness, changed_cells=changed)
        with log_stage("facepetsc: assembly"):
            rhs = collective(self.system.mpicomm, self.system.rhs, None, None, terms.f_vertex, terms.nodal_load, 3)
        return skull_new, factor, terms, rhs, recomputed, changed, t_check

    def restart(self, steps_done):
        """Before a resumed run's first step (steps_done > 0 finished): rebuild what an
        uninterrupted run carries over from its first step. The tissue model's block
        solver keeps step 1's scalar factor (-facepetsc_spring_reuse_factor): assemble
        the scalar matrix of step 1 (the initial skin's stiffening and springs) here and
        let the spring model keep it, so the later steps are preconditioned, and solved,
        as in the uninterrupted run."""
        if steps_done < 1 or self.system is None or not self.springs.keeps_step_one:
            return
        zero = np.zeros((self.dofmap.ndof, 3))
        self._assemble_step(1, zero, self.skull0.copy(), None)
        self.springs.keep_step_one(self.system)

    def steps(self, done=0, state=None, last=None):
        """The loading steps done + 1 .. last, one Step each as it finishes (collective:
        iterate on every rank). The generator owns the state a step hands the next: the
        displacement, the attachment points, the stiffening.

        Args:
            done: the steps finished already (a resumed run; restart() rebuilds what they
                leave to the later steps).
            state: (d (ndof, 3), skull (nv, 3)) after step `done` (the result file's), or
                None: the initial state (d = 0, the attachment points as they are).
            last: the last step to run (default: the plan's steps).

        Each step starts from the state the result file holds after the one before
        (d = (a_init + d) - a_init), as a resumed run does, so a run resumed at any
        step equals the uninterrupted one bit for bit. The first step of the generator
        assembles every triangle (a resumed run's too; partial re-assembly equals full
        to rounding)."""
        last = self.plan.loading.steps if last is None else last
        d, skull = state if state is not None else (np.zeros((self.dofmap.ndof, 3)), self.skull0.copy())
        if done < last:
            self.restart(done)  # what the uninterrupted run carries over from its first step
        factor = None
        for k in range(done + 1, last + 1):
            d, skull, factor, info = self.run_step(k, d, skull, factor)
            dofs = self.a_init + d
            d = dofs - self.a_init
            yield Step(k, d, dofs, skull, info)

    def run_step(self, k, d_prev, skull_prev, factor_prev):
        """Loading step k (collective); steps() runs them in turn.

        Args:
            k: the step, 1..steps (it applies k / steps of the plan's moves).
            d_prev: (ndof, 3) the displacement from a_init after step k - 1.
            skull_prev: (nv, 3) the attachment points after step k - 1.
            factor_prev: (nt,) the surface's stiffening after step k - 1, or None (the
                first step of this process: every triangle is assembled).

        Returns:
            (d, skull, factor, info): the displacement, attachment points and stiffening
            after step k, and the step's figures (the result's step attributes).
        """
        n = self.plan.loading.steps
        t0 = time.perf_counter()
        if self.system is None:
            return d_prev, self.skull_at(k / n), factor_prev, {
                "fraction": k / n, "assemble_s": 0.0, "solve_s": 0.0, "ksp_reason": ["NO_UNKNOWNS"] * 3,
                "ksp_iterations": [0] * 3, "patches_recomputed": 0, "element_matrices_computed": 0}
        skull_new, factor, terms, rhs, recomputed, changed, t_check = self._assemble_step(
            k, d_prev, skull_prev, factor_prev)
        t0 += t_check
        t1 = time.perf_counter()
        x, reasons, iterations = self.springs.solve(self.system, terms, rhs, k, d_prev)
        with log_stage("facepetsc: solve"):
            delta = self.system.full_vector(x)
        t2 = time.perf_counter()
        d = self.springs.displacement(d_prev, delta)
        patches = len(self.system.active) if changed is None else int(np.isin(changed, self.system.active).sum())
        recomputed_all = int(self.system.mpicomm.allreduce(recomputed))
        info = {"fraction": k / n, "assemble_s": t1 - t0, "solve_s": t2 - t1,
                "ksp_reason": reasons, "ksp_iterations": iterations,
                "patches_recomputed": patches, "element_matrices_computed": recomputed_all,
                "system_setup_s": self.system.timings["setup_s"]}
        return d, skull_new, factor, info

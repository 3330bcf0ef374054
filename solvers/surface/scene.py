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

Between steps the surface stiffens with strain (a modelling choice beyond the
seed, which re-computed "the stiffness of the patches affected"): each
triangle's alpha and beta are scaled by 1 + gamma (A/A0 - 1)^2, A its current
3-D area; only triangles whose factor changed are re-assembled, in place.
"""
import time

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from facepetsc import fem
from facepetsc import mesh as meshlib
from facepetsc.ct_frame import CTFrame
from facepetsc.cylinder import CylinderSurface
from facepetsc.errors import InputError

from ..checks import check_solver_options
from ..free_skin import free_vertices, moving_attachments, skull_segments
from ..log_stages import log_stage
from ..maps import variation_factor
from ..mpi import collective, mpi_comm
from ..options import SCALAR_PREFIX
from .assembly import FEMSystem
from .initialisation import init_lsq, init_range, init_seed, surface_distance
from .spring_system import BlockSpringSolver, spring_blocks
from .structure import check_structure
from .tissue_rays import cast_rays, class_tables

__all__ = ["Scene", "check_scene_solver_options", "scalar_prefix", "MIN_SPRING_LENGTH_MM"]

MIN_SPRING_LENGTH_MM = 1.0  # a spring to bone right under the skin: its stiffness ~ 1 / l stays bounded


def scalar_prefix(spring_model):
    """The scalar system's options prefix: nested (`scalar_`) in the tissue model's
    block-3 CG, none where its solve gives the answer (coupled, paper)."""
    return SCALAR_PREFIX if spring_model == "tissue" else ""


def check_scene_solver_options(spring_model, size):
    """The solver options a surface job will use, each under its prefix, before any work
    (checks.check_solver_options): the tissue model's matrix-free CG and its scalar solve,
    or the coupled / paper model's direct solve."""
    if spring_model == "tissue":
        check_solver_options(size, "", default_pc="python", default_package=None, matrix_free=True)
    check_solver_options(size, scalar_prefix(spring_model))


class Scene:
    """A plan on a model: everything the surface model's steps need, identical on every
    rank (collective: build it, step it and close it on every rank).

    Built once per job: the segments' attachment points, the free region
    (solvers/free_skin.py), the materials, the initial C1 DOFs a_init, the tissue
    springs and their rays, and the distributed FEMSystem of the free DOFs (None when
    nothing is free). run_step(k, ...) then solves loading step k.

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
        with log_stage("facepetsc: rays"):
            self.rays = self.tissue_rays(mpi_comm(comm)[1])  # set-up, not part of a step's time
        self.spring_sums = self._spring_sums() if plan.loading.spring_model == "tissue" else None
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
        method = plan.loading.initialisation
        if method not in estimates:
            raise InputError(f"plan: initialisation {method!r} needs the model's range maps")
        geo = fem.Geometry(self.dofmap, plan.loading.element)
        for name, make in estimates.items():
            a = make()
            if name == method:
                self.a_init = a
            if self.surface is not None:
                self.init_report[name] = surface_distance(self.dofmap, a, self.surface, geo)
        self.block_solver = None
        self.system = None  # nothing free (a plan that moves nothing): no unknowns at all
        self.free_triangles = self.free_dofs = 0
        if self.free_vertex.any():
            self.system = FEMSystem(self.uv, self.tris, self.fixed, element=plan.loading.element,
                                    comm=comm, dofmap=self.dofmap,
                                    options_prefix=scalar_prefix(plan.loading.spring_model))
            self.free_triangles = int(len(self.system.active))
            self.free_dofs = int(self.system.nfree)

    def close(self):
        """Destroy the PETSc objects (collective: call on every rank)."""
        if self.block_solver is not None:
            self.block_solver.destroy()
        if self.system is not None:
            self.system.destroy()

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
        # the ray springs need the label volume
        ray_keys = ("tissue/labels", "tissue/names", "tissue/stiffness", "skin/normals")
        self._ray_model = {k: model[k] for k in ray_keys + ("attrs", "bone/label") if k in model}
        if not all(k in model for k in ray_keys):
            self._ray_model = None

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

    def spring_terms(self, skin, skull_prev, skull_new, fraction=1.0):
        """Nodal stiffness (ndof,) and nodal load (ndof, 3) or f_vertex (nv, 3)."""
        kc = self.plan.loading.force_scale
        nv = len(self.uv)
        kw = meshlib.vertex_area_weights(skin, self.tris)
        weight = kc * kw[self.si] * self.sc
        self.vertex_blocks = None
        if self.plan.loading.spring_model == "tissue":
            return self.tissue_terms(kw, fraction)
        if self.plan.loading.spring_model == "paper":
            # eq. 20 weights by k_i and eq. 22 integrates over the area again;
            # k_i relative to its mean keeps the seed's area weighting without
            # making k_c scale with the mesh resolution (as area^2)
            weight = kc * (kw / kw.mean())[self.si] * self.sc
            s = skin[self.si] - skull_prev[self.sj]
            t = skull_new[self.sj] - skull_prev[self.sj]
            snew = s - t
            ln, lnew = np.linalg.norm(s, axis=1), np.linalg.norm(snew, axis=1)
            ok = lnew > 0
            f = np.zeros_like(s)
            f[ok] = weight[ok, None] * snew[ok] / lnew[ok, None] * (ln[ok] - lnew[ok])[:, None]
            fv = np.stack([np.bincount(self.si, weights=f[:, c], minlength=nv) for c in range(3)], axis=1)
            return None, None, fv
        kappa = np.bincount(self.si, weights=weight, minlength=nv)
        total = skull_new[self.sj] - self.skull0[self.sj]
        load = np.stack([np.bincount(self.si, weights=weight * total[:, c], minlength=nv) for c in range(3)], 1)
        return (*self.on_value_dofs(kappa, load), None)

    def on_value_dofs(self, stiffness, load):
        """Per-vertex spring stiffness (nv,) and load (nv, 3) placed on the vertices' value DOFs:
        nodal stiffness (ndof,) and nodal load (ndof, 3), zero on the derivative DOFs."""
        nv, ndof = len(self.uv), self.dofmap.ndof
        ns = np.zeros(ndof)
        ns[0:3 * nv:3] = stiffness
        nl = np.zeros((ndof, 3))
        nl[0:3 * nv:3] = load
        return ns, nl

    def main_stiffness_per_area(self):
        """Axial stiffness of the main springs and struts per unit of their vertex's
        area weight k_i: k_c c / (n_i l), times 1 - s at a vertex with rays (s = ray_share)."""
        ld = self.plan.loading
        active = self.sc > 0
        count = np.bincount(self.si[active], minlength=len(self.uv))
        w = np.where(active, ld.force_scale * self.sc / np.maximum(count[self.si], 1)
                     / np.maximum(self.slen, MIN_SPRING_LENGTH_MM), 0.0)
        if self.rays is not None:
            n_rays = np.bincount(self.rays["vertex"], minlength=len(self.uv))
            w = np.where(n_rays[self.si] > 0, (1.0 - ld.ray_share) * w, w)
        return w

    def ray_stiffness_per_area(self):
        """Each ray's axial stiffness per unit of its vertex's area weight k_i:
        k_c s c / (N_i l), N_i the vertex's number of rays."""
        ld, r = self.plan.loading, self.rays
        n_rays = np.bincount(r["vertex"], minlength=len(self.uv))
        return ld.force_scale * ld.ray_share / n_rays[r["vertex"]] * r["stiffness"] / np.maximum(
            r["length"], MIN_SPRING_LENGTH_MM)

    def tissue_rays(self, mpicomm):
        """The free vertices' ray springs (solvers/surface/tissue_rays.py) with their bone
        ends' segment (-1 fixed), teeth flag and bone normal; None without rays.
        Each rank casts the rays of a contiguous share of the vertices; gathered in
        rank order they are the one-rank list, identical on every rank."""
        ld = self.plan.loading
        m = self._ray_model
        if ld.spring_model != "tissue" or ld.ray_share == 0.0 or m is None or not self.free_vertex.any():
            return None
        free = np.flatnonzero(self.free_vertex)
        normals = np.asarray(m["skin/normals"], float)[free]
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
        labels = np.asarray(m["tissue/labels"])
        share = np.array_split(np.arange(len(free)), mpicomm.size)[mpicomm.rank]
        mine = collective(mpicomm, cast_rays, labels, CTFrame.from_attrs(m["attrs"]),
                          class_tables(m["tissue/names"], m["tissue/stiffness"]), self.skin0[free[share]],
                          -normals[share], ld.ray_half_angle_deg, ld.ray_reach_mm)
        mine["vertex"] = free[share][mine["vertex"]]
        mine.update(collective(mpicomm, self._ray_ends, m, mine))  # each rank its own rays' ends
        parts = mpicomm.allgather(mine)
        return {key: np.concatenate([p[key] for p in parts]) for key in mine}

    def _ray_ends(self, m, rays):
        """At each ray's bone end: the segment (-1 fixed), teeth flag and bone normal
        (of the nearest bone-surface vertex; the ray's direction without a surface)."""
        point = rays["point"]
        label, teeth, normal = None, np.zeros(len(point), bool), -rays["direction"]
        if self.bone is not None and len(self.bone["bone/vertices"]):
            bv, bt = self.bone["bone/vertices"], self.bone["bone/triangles"]
            _, near = cKDTree(bv).query(point)
            normal = meshlib.vertex_normals(bv, bt)[near]
            if "bone/teeth" in self.bone:
                teeth = self.bone["bone/teeth"][near].astype(bool)
            if "bone/label" in m:
                label = np.asarray(m["bone/label"])[near]
        # a labelled teeth region without bone labels: refused for the main springs already
        teeth |= self.plan.teeth_at(point, label, skip_unlabelled=True)
        return {"segment": self.plan.segment_of(point, label), "teeth": teeth, "normal": normal}

    def tissue_springs(self):
        """The tissue model's springs, main springs and struts then rays, as arrays:
        vertex, per_area (stiffness per area weight), direction (unit), sliding and
        normal (a spring on teeth acts along the bone normal), point (bone end) and
        segment (the point's, -1 fixed)."""
        ld = self.plan.loading
        direction = self.skin0[self.si] - self.skull0[self.sj]
        direction /= np.maximum(np.linalg.norm(direction, axis=1, keepdims=True), 1e-12)
        normal = self.skull_normal[self.sj] if self.skull_normal is not None else direction
        springs = {"vertex": self.si, "per_area": self.main_stiffness_per_area(), "direction": direction,
                   "sliding": self.skull_teeth[self.sj], "normal": normal, "point": self.skull0[self.sj],
                   "segment": self.member[self.sj]}
        r = self.rays
        if r is not None:
            rays = {"vertex": r["vertex"], "per_area": self.ray_stiffness_per_area(), "direction": -r["direction"],
                    "sliding": r["teeth"], "normal": r["normal"], "point": r["point"], "segment": r["segment"]}
            springs = {key: np.concatenate([springs[key], rays[key]]) for key in springs}
        if not ld.sliding_teeth:
            springs["sliding"] = np.zeros(len(springs["vertex"]), bool)
        return springs

    def _spring_sums(self):
        """The tissue springs summed per vertex once. A spring's tangent is k_i w B
        (w its stiffness per area weight, B its fixed shape), so per vertex sum(w B)
        and, per moving segment, sum(w B) and sum(w B (x) p) (p the bone end) give
        every step's blocks and loads from k_i and the segments' affine maps without
        visiting the springs."""
        ld, r, nv = self.plan.loading, self.tissue_springs(), len(self.uv)
        sliding = r["sliding"] if r["sliding"].any() else None
        wb = spring_blocks(r["direction"], r["per_area"], ld.transverse_ratio, sliding,
                           r["normal"] if sliding is not None else None)

        def per_vertex(sel, values):  # sums over the springs `sel` of each vertex, one sparse product
            rows = r["vertex"][sel]
            incidence = sp.csr_matrix((np.ones(len(rows)), (rows, np.arange(len(rows)))), shape=(nv, len(rows)))
            return np.asarray(incidence @ values.reshape(len(rows), -1))

        blocks = per_vertex(slice(None), wb).reshape(nv, 3, 3)
        moving = []
        for s, seg in enumerate(self.plan.segments):
            sel = np.flatnonzero(r["segment"] == s)
            if seg.moves() and len(sel):
                both = np.concatenate([wb[sel].reshape(-1, 9),
                                       np.einsum("nab,nc->nabc", wb[sel], r["point"][sel]).reshape(-1, 27)], axis=1)
                sums = per_vertex(sel, both)
                moving.append((seg, sums[:, :9].reshape(nv, 3, 3), sums[:, 9:].reshape(nv, 3, 3, 3)))
        return blocks, moving

    def summed_terms(self, kw, fraction):
        """The tissue springs' blocks (nv, 3, 3) and loads (nv, 3) at `fraction` of the
        plan: sum k_i w B (T(p) - p), T(p) = M p + m the segment's affine map."""
        blocks, moving = self.spring_sums
        load = np.zeros((len(self.uv), 3))
        for seg, b_s, g_s in moving:
            affine = seg.matrix(fraction)
            load += np.einsum("vabc,bc->va", g_s, affine[:3, :3] - np.eye(3)) + b_s @ affine[:3, 3]
        return kw[:, None, None] * blocks, kw[:, None] * load

    def tissue_terms(self, kw, fraction=1.0):
        """The tissue model's nodal shift s_bar (ndof,) and load (ndof, 3); the
        vertex blocks go to the block solver (self.vertex_blocks)."""
        S, load = self.summed_terms(kw, fraction)
        shift = np.trace(S, axis1=1, axis2=2) / 3.0
        self.vertex_blocks = (S, shift)
        return (*self.on_value_dofs(shift, load), None)

    def _assemble_step(self, k, d_prev, skull_prev, factor_prev):
        """Step k's system: the stiffening, the springs, the matrix (only the triangles
        whose stiffening changed since factor_prev, all when None) and the right-hand
        sides. Returns (skull, stiffening, rhs (nlocal, 3), element matrices recomputed,
        changed triangles or None, seconds of the structure check)."""
        n = self.plan.loading.steps
        skin = self.skin0 + d_prev[0:3 * self.dofmap.nv:3]
        skull_new = self.skull_at(k / n)
        factor = self.stiffening(skin)
        changed = np.flatnonzero(factor != factor_prev) if factor_prev is not None else None
        with log_stage("facepetsc: assembly"):
            ns, nl, fv = self.spring_terms(skin, skull_prev, skull_new, k / n)
        alpha, beta = self.alpha0 * factor[:, None], self.beta0 * factor[:, None]
        t_check = 0.0
        if self.system.ke is None:  # once, before the first assembly: set-up, not the step's time
            t_check = time.perf_counter()
            with log_stage("facepetsc: set-up"):
                check_structure(self.system, alpha, beta, ns)
            t_check = time.perf_counter() - t_check
            self.system.timings["setup_s"] += t_check
        recomputed = self.system.assemble(alpha, beta, nodal_stiffness=ns, changed_cells=changed)
        with log_stage("facepetsc: assembly"):
            rhs = collective(self.system.mpicomm, self.system.rhs, None, None, fv, nl, 3)
        if self.vertex_blocks is not None and self.block_solver is None:
            with log_stage("facepetsc: set-up"):
                self.block_solver = BlockSpringSolver(self.system)
        return skull_new, factor, rhs, recomputed, changed, t_check

    def restart(self, steps_done):
        """Before a resumed run's first step (steps_done > 0 finished): rebuild what an
        uninterrupted run carries over from its first step. The tissue model's block
        solver keeps step 1's scalar factor (-facepetsc_spring_reuse_factor): factor
        the scalar matrix of step 1 (the initial skin's stiffening and springs) here, so
        the later steps are preconditioned, and solved, as in the uninterrupted run."""
        if steps_done < 1 or self.system is None or self.plan.loading.spring_model != "tissue":
            return
        zero = np.zeros((self.dofmap.ndof, 3))
        self._assemble_step(1, zero, self.skull0.copy(), None)
        if self.block_solver.reuse_factor:
            self.block_solver.factor()

    def run_step(self, k, d_prev, skull_prev, factor_prev):
        """Loading step k (collective).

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
        skull_new, factor, rhs, recomputed, changed, t_check = self._assemble_step(k, d_prev, skull_prev, factor_prev)
        t0 += t_check
        t1 = time.perf_counter()
        if self.vertex_blocks is not None:
            self.block_solver.set_blocks(*self.vertex_blocks)
            guess = None
            if k > 1:
                # the loads grow with the step's fraction: the last answer, scaled, is close
                guess = self.system.owned_rows(d_prev * (k / (k - 1)))
            x = self.block_solver.solve(rhs, guess)
            reasons, iterations = [self.block_solver.reason], [self.block_solver.iterations]
        else:
            x = self.system.solve(rhs)
            reasons, iterations = self.system.ksp_reasons, self.system.ksp_iterations
        with log_stage("facepetsc: solve"):
            delta = self.system.full_vector(x)
        t2 = time.perf_counter()
        d = d_prev + delta if self.plan.loading.spring_model == "paper" else delta
        patches = len(self.system.active) if changed is None else int(np.isin(changed, self.system.active).sum())
        recomputed_all = int(self.system.mpicomm.allreduce(recomputed))
        info = {"fraction": k / n, "assemble_s": t1 - t0, "solve_s": t2 - t1,
                "ksp_reason": reasons, "ksp_iterations": iterations,
                "patches_recomputed": patches, "element_matrices_computed": recomputed_all,
                "system_setup_s": self.system.timings["setup_s"]}
        return d, skull_new, factor, info

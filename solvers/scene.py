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

Between steps the surface stiffens with strain (a modelling choice beyond the
seed, which re-computed "the stiffness of the patches affected"): each
triangle's alpha and beta are scaled by 1 + gamma (A/A0 - 1)^2, A its current
3-D area; only triangles whose factor changed are re-assembled, in place.
"""
import time

import numpy as np
from scipy.spatial import cKDTree

from facepetsc import fem, texture
from facepetsc import mesh as meshlib
from facepetsc.cylinder import CylinderSurface
from facepetsc.errors import InputError

from .assembly import FEMSystem, check_structure, collective
from .initialisation import init_lsq, init_range, init_seed, surface_distance
from .maps import read_map, variation_factor


class Scene:
    """Everything a plan needs on a model, identical on every rank."""

    def __init__(self, model, plan, comm=None):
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
        self.dofmap = fem.DofMap(self.uv, self.tris)
        # bone segments: each attachment point belongs to the first segment containing it
        self.member = np.full(nv, -1, dtype=np.int64)
        skull_label = model.get("skull/label")
        for s, seg in enumerate(plan.segments):
            inside = seg.contains(self.skull0, skull_label) & hit & (self.member < 0)
            if not inside.any():
                raise InputError(f"plan: segment {seg.name!r} contains no skull attachment point")
            self.member[inside] = s
        moving = np.zeros(nv, dtype=bool)
        for s, seg in enumerate(plan.segments):
            if seg.moves():
                moving |= self.member == s
        self.moving_skull = moving
        self.free_vertex = self._free_vertices(model)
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
        method = plan.loading["initialisation"]
        if method not in estimates:
            raise InputError(f"plan: initialisation {method!r} needs the model's range maps")
        geo = fem.Geometry(self.dofmap, plan.loading["element"])
        for name, make in estimates.items():
            a = make()
            if name == method:
                self.a_init = a
            if self.surface is not None:
                self.init_report[name] = surface_distance(self.dofmap, a, self.surface, geo)
        self.system = None  # nothing free (a plan that moves nothing): no unknowns at all
        self.free_triangles = self.free_dofs = 0
        if self.free_vertex.any():
            self.system = FEMSystem(self.uv, self.tris, self.fixed, element=plan.loading["element"],
                                    comm=comm, dofmap=self.dofmap)
            self.free_triangles = int(len(self.system.active))
            self.free_dofs = int(self.system.nfree)

    def close(self):
        """Destroy the PETSc objects (collective: call on every rank)."""
        if self.system is not None:
            self.system.destroy()

    def _free_vertices(self, model):
        b = self.plan.boundary
        nv = len(self.uv)
        if b["mode"] == "map":
            return texture.free_from_rgb(read_map(self.plan.resolve(b["map"]), "boundary map"), self.uv)
        reach = np.zeros(nv, dtype=bool)
        reach[self.si[self.moving_skull[self.sj] & (self.sc > 0)]] = True
        if not reach.any():
            return reach  # nothing moves: nothing is free
        dist, _ = cKDTree(self.skin0[reach]).query(self.skin0, distance_upper_bound=b["margin_mm"] + 1e-9)
        return np.isfinite(dist)

    def _materials(self):
        nt = len(self.tris)
        m = self.plan.material
        alpha = np.tile(m["alpha"], (nt, 1))
        beta = np.tile(m["beta"], (nt, 1))
        for key, arr in (("alpha_map", alpha), ("beta_map", beta)):
            if key in m["maps"]:
                arr *= variation_factor(self.plan.resolve(m["maps"][key][0]), self.uv, self.tris,
                                        m["maps"][key][1])[:, None]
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
        gamma = self.plan.loading["stiffening"]
        ratio = meshlib.surface_areas(skin, self.tris) / self.area0
        return 1.0 + gamma * (ratio - 1.0) ** 2

    def spring_terms(self, skin, skull_prev, skull_new):
        """Nodal stiffness (ndof,) and nodal load (ndof, 3) or f_vertex (nv, 3)."""
        kc = self.plan.loading["force_scale"]
        nv = len(self.uv)
        kw = meshlib.vertex_area_weights(skin, self.tris)
        weight = kc * kw[self.si] * self.sc
        if self.plan.loading["spring_model"] == "paper":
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
        ndof = self.dofmap.ndof
        ns = np.zeros(ndof)
        ns[0:3 * nv:3] = kappa
        nl = np.zeros((ndof, 3))
        nl[0:3 * nv:3] = load
        return ns, nl, None

    def run_step(self, k, d_prev, skull_prev, factor_prev):
        """One loading step; returns (d, skull, factor, info)."""
        n = self.plan.loading["steps"]
        t0 = time.perf_counter()
        skin = self.skin0 + d_prev[0:3 * self.dofmap.nv:3]
        skull_new = self.skull_at(k / n)
        if self.system is None:
            return d_prev, skull_new, factor_prev, {
                "fraction": k / n, "assemble_s": 0.0, "solve_s": 0.0, "ksp_reason": ["NO_UNKNOWNS"] * 3,
                "ksp_iterations": [0] * 3, "patches_recomputed": 0, "element_matrices_computed": 0}
        factor = self.stiffening(skin)
        changed = np.flatnonzero(factor != factor_prev) if factor_prev is not None else None
        ns, nl, fv = self.spring_terms(skin, skull_prev, skull_new)
        alpha, beta = self.alpha0 * factor[:, None], self.beta0 * factor[:, None]
        if self.system.ke is None:
            check_structure(self.system, alpha, beta, ns)
        recomputed = self.system.assemble(alpha, beta, nodal_stiffness=ns, changed_cells=changed)
        rhs = collective(self.system.mpicomm, self.system.rhs, None, None, fv, nl, 3)
        t1 = time.perf_counter()
        x = self.system.solve(rhs)
        delta = self.system.full_vector(x)
        t2 = time.perf_counter()
        d = delta if self.plan.loading["spring_model"] == "coupled" else d_prev + delta
        patches = len(self.system.active) if changed is None else int(np.isin(changed, self.system.active).sum())
        recomputed_all = int(self.system.mpicomm.allreduce(recomputed))
        info = {"fraction": k / n, "assemble_s": t1 - t0, "solve_s": t2 - t1,
                "ksp_reason": self.system.ksp_reasons, "ksp_iterations": self.system.ksp_iterations,
                "patches_recomputed": patches, "element_matrices_computed": recomputed_all,
                "system_setup_s": self.system.timings["setup_s"]}
        return d, skull_new, factor, info

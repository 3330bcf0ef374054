"""The spring models of the surface model (solvers/surface/scene.py states the three),
one class each, chosen once from the plan (`spring_model`: SPRING_MODEL) and all
with the same methods:

- `terms(skin, skull_prev, skull_new, fraction)`: what the springs add to one
  loading step's system (SpringTerms: a nodal stiffness on K's value DOFs, a
  load as a per-vertex force or as nodal loads, the tissue model's blocks);
- `solve(system, terms, rhs, k, d_prev)`: the step's solve by the solver the
  model needs (the scalar system's direct solve of three right-hand sides; the
  tissue model's block-3 CG, GMRES with its tissue columns,
  solvers/surface/spring_system.py), and
  `displacement(d_prev, delta)`: the displacement after the step from its
  solution (the paper model's is an increment);
- `options_prefix` and `check_solver_options(size)`: the scalar system's options
  prefix and the solvers' options checked before any work; `ksp`: the model's
  own KSP for the result's options (None); `keeps_step_one` and
  `keep_step_one(system)`: what later steps keep of step 1, which a resumed run
  rebuilds (Scene.restart); `close()`.
"""
import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from facepetsc import mesh as meshlib
from facepetsc.ct_frame import CTFrame
from facepetsc.log import get_logger

from ..checks import check_solver_options
from ..log_stages import log_stage
from ..mpi import collective
from ..options import SCALAR_PREFIX
from .spring_system import BlockSpringSolver, spring_blocks
from .tissue_columns import ColumnLoad, TissueColumns
from .tissue_rays import cast_rays, class_tables, scaled_stiffness

__all__ = ["SpringTerms", "SpringModel", "PaperForces", "CoupledSprings", "TissueSprings", "SPRING_MODEL",
           "MIN_SPRING_LENGTH_MM"]

log = get_logger(__name__)

MIN_SPRING_LENGTH_MM = 1.0  # a spring to bone right under the skin: its stiffness ~ 1 / l stays bounded

class SpringTerms:
    """What a spring model adds to one step's system.

    Args:
        stiffness: (ndof,) nodal stiffness on K's diagonal (the value DOFs), or None.
        f_vertex: (nv, 3) a per-vertex force, integrated over the surface, or None.
        nodal_load: (ndof, 3) nodal loads, or None.
        blocks: the vertex blocks (S (nv, 3, 3), s_bar (nv,)) of a block solve, or None.
    """

    def __init__(self, stiffness=None, f_vertex=None, nodal_load=None, blocks=None):
        self.stiffness, self.f_vertex, self.nodal_load, self.blocks = stiffness, f_vertex, nodal_load, blocks


def on_value_dofs(dofmap, stiffness, load, blocks=None):
    """SpringTerms of a per-vertex stiffness (nv,) and load (nv, 3) on the vertices' value
    DOFs: nodal stiffness (ndof,) and nodal load (ndof, 3), zero on the derivative DOFs."""
    nv, ndof = dofmap.nv, dofmap.ndof
    ns = np.zeros(ndof)
    ns[0:3 * nv:3] = stiffness
    nl = np.zeros((ndof, 3))
    nl[0:3 * nv:3] = load
    return SpringTerms(stiffness=ns, nodal_load=nl, blocks=blocks)


class SpringModel:
    """What every spring model has; the defaults: the scalar system's direct solve (it
    gives the answer, so it takes the un-prefixed options), the solution the
    displacement itself, nothing kept across steps.

    Args:
        scene: the Scene (its springs, attachments, free skin and plan), set up as far as
            its free region.
        model: the model (schema.read_model's dict).
        mpicomm: the mpi4py communicator.
    """
    name = ""
    options_prefix = ""
    keeps_step_one = False

    def __init__(self, scene, model, mpicomm):
        self.scene = scene
        self.kc = scene.plan.loading.force_scale

    @classmethod
    def check_solver_options(cls, size):
        """The options of the solves the model needs, each under its prefix, before any work
        (checks.check_solver_options)."""
        check_solver_options(size, cls.options_prefix)

    def terms(self, skin, skull_prev, skull_new, fraction):
        """SpringTerms of a step: the skin (nv, 3) and attachment points before it, the
        attachment points after it, the fraction of the plan it reaches."""
        raise NotImplementedError

    def solve(self, system, terms, rhs, k, d_prev):
        """Step k's solution on the owned free rows (nlocal, 3), its KSP reasons and
        iterations: the scalar system's solve of the three right-hand sides rhs."""
        x = system.solve(rhs)
        return x, system.ksp_reasons, system.ksp_iterations

    def displacement(self, d_prev, delta):
        """The displacement (ndof, 3) after a step whose solution is delta."""
        return delta

    @property
    def ksp(self):
        """The model's own KSP (the result records its options), or None."""
        return None

    def keep_step_one(self, system):
        """A resumed run, after step 1's assembly: rebuild what the later steps keep of it."""

    def close(self):
        """Destroy the model's PETSc objects (collective)."""

    def area_weights(self, skin):
        """k_i per skin vertex (nv,) of the current skin."""
        return meshlib.vertex_area_weights(skin, self.scene.tris)


class PaperForces(SpringModel):
    """The seed's one-way forces (eq. 20-22), stepped incrementally: each step's
    bone increment acts on the current spring vectors, and each step's solution
    adds to the displacement."""
    name = "paper"

    def terms(self, skin, skull_prev, skull_new, fraction):
        s = self.scene
        kw = self.area_weights(skin)
        # eq. 20 weights by k_i and eq. 22 integrates over the area again;
        # k_i relative to its mean keeps the seed's area weighting without
        # making k_c scale with the mesh resolution (as area^2)
        weight = self.kc * (kw / kw.mean())[s.si] * s.sc
        v = skin[s.si] - skull_prev[s.sj]
        t = skull_new[s.sj] - skull_prev[s.sj]
        vnew = v - t
        ln, lnew = np.linalg.norm(v, axis=1), np.linalg.norm(vnew, axis=1)
        ok = lnew > 0
        f = np.zeros_like(v)
        f[ok] = weight[ok, None] * vnew[ok] / lnew[ok, None] * (ln[ok] - lnew[ok])[:, None]
        nv = len(s.uv)
        return SpringTerms(f_vertex=np.stack([np.bincount(s.si, weights=f[:, c], minlength=nv) for c in range(3)],
                                             axis=1))

    def displacement(self, d_prev, delta):
        return d_prev + delta


class CoupledSprings(SpringModel):
    """Isotropic linear springs kappa_ij = k_c k_i c_ij from each skin vertex to its
    skull points: (K + kappa) d = sum kappa_ij T_j, T_j a point's total displacement."""
    name = "coupled"

    def terms(self, skin, skull_prev, skull_new, fraction):
        s = self.scene
        nv = len(s.uv)
        weight = self.kc * self.area_weights(skin)[s.si] * s.sc
        kappa = np.bincount(s.si, weights=weight, minlength=nv)
        total = skull_new[s.sj] - s.skull0[s.sj]
        load = np.stack([np.bincount(s.si, weights=weight * total[:, c], minlength=nv) for c in range(3)], 1)
        return on_value_dofs(s.dofmap, kappa, load)


class TissueSprings(SpringModel):
    """Axial + transverse springs through the soft tissue, sliding on teeth, and rays
    to all the bone a free vertex sees (solvers/surface/tissue_rays.py): a block-3
    system solved by CG (GMRES with the tissue columns), preconditioned by the scalar system's factor
    (solvers/surface/spring_system.py), which later steps keep from step 1.

    Built once: the rays (None without them), the springs summed per vertex
    (and per moving segment), so each step's blocks and loads take no pass over the
    springs, and the tissue columns under the free skin (solvers/surface/tissue_columns.py;
    None when `poisson` is 0 or the model has no skin normals): the springs pull towards
    their bone ends moved by the column's Poisson shortening, a load linear in the answer,
    part of the block operator (one GMRES solve of the coupled system)."""
    name = "tissue"
    options_prefix = SCALAR_PREFIX
    keeps_step_one = True
    # the model's datasets the rays need
    RAY_DATASETS = ("tissue/labels", "tissue/names", "tissue/stiffness", "skin/normals")

    def __init__(self, scene, model, mpicomm):
        super().__init__(scene, model, mpicomm)
        self.loading = scene.plan.loading
        self.poisson = self.loading.poisson
        self.block_solver = None
        with log_stage("facepetsc: rays"):
            self.rays = self.tissue_rays(model, mpicomm)  # set-up, not part of a step's time
        if self.rays is not None:   # the label classes the rays crossed, for other moduli (ray_class_stiffness)
            self.class_names = [n.decode() if isinstance(n, bytes) else str(n) for n in model["tissue/names"]]
            self.class_inverse = class_tables(model["tissue/names"], model["tissue/stiffness"])[0]
        self.sums = self._spring_sums()
        self.columns = self.tissue_columns(model)

    @classmethod
    def check_solver_options(cls, size):
        """The matrix-free Krylov solve that gives the answer (CG, GMRES with the tissue
        columns), then its nested scalar solve."""
        check_solver_options(size, "", default_pc="python", default_package=None, matrix_free=True)
        super().check_solver_options(size)

    # ------------------------------------------------------------ the springs, once

    def main_stiffness_per_area(self):
        """Axial stiffness of the main springs and struts per unit of their vertex's
        area weight k_i: k_c c / (n_i l), times 1 - s at a vertex with rays (s = ray_share)."""
        s = self.scene
        active = s.sc > 0
        count = np.bincount(s.si[active], minlength=len(s.uv))
        w = np.where(active, self.kc * s.sc / np.maximum(count[s.si], 1)
                     / np.maximum(s.slen, MIN_SPRING_LENGTH_MM), 0.0)
        if self.rays is not None:
            n_rays = np.bincount(self.rays["vertex"], minlength=len(s.uv))
            w = np.where(n_rays[s.si] > 0, (1.0 - self.loading.ray_share) * w, w)
        return w

    def ray_stiffness_per_area(self):
        """Each ray's axial stiffness per unit of its vertex's area weight k_i:
        k_c s c / (N_i l), N_i the vertex's number of rays."""
        r = self.rays
        n_rays = np.bincount(r["vertex"], minlength=len(self.scene.uv))
        return self.kc * self.loading.ray_share / n_rays[r["vertex"]] * r["stiffness"] / np.maximum(
            r["length"], MIN_SPRING_LENGTH_MM)

    def ray_class_stiffness(self, factors):
        """The rays' series stiffness (rays,) with the label classes' stiffness scaled by
        `factors` ({class name: factor}; a class the model lacks is ignored), from the soft
        length each ray keeps per class (no new ray cast); all factors 1: rays["stiffness"]."""
        f = np.array([float(factors.get(name, 1.0)) for name in self.class_names])
        return scaled_stiffness(self.rays, self.class_inverse, f)

    def tissue_rays(self, model, mpicomm):
        """The free vertices' ray springs (solvers/surface/tissue_rays.py) with their bone
        ends' segment (-1 fixed), teeth flag and bone normal; None without rays (ray_share
        0, no label volume in the model, or nothing free).
        Each rank casts the rays of a contiguous share of the vertices; gathered in
        rank order they are the one-rank list, identical on every rank."""
        s, ld = self.scene, self.loading
        if ld.ray_share == 0.0 or not all(k in model for k in self.RAY_DATASETS) or not s.free_vertex.any():
            return None
        free = np.flatnonzero(s.free_vertex)
        normals = np.asarray(model["skin/normals"], float)[free]
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
        labels = np.asarray(model["tissue/labels"])
        share = np.array_split(np.arange(len(free)), mpicomm.size)[mpicomm.rank]
        mine = collective(mpicomm, cast_rays, labels, CTFrame.from_attrs(model["attrs"]),
                          class_tables(model["tissue/names"], model["tissue/stiffness"]), s.skin0[free[share]],
                          -normals[share], ld.ray_half_angle_deg, ld.ray_reach_mm)
        mine["vertex"] = free[share][mine["vertex"]]
        mine.update(collective(mpicomm, self._ray_ends, model, mine))  # each rank its own rays' ends
        parts = mpicomm.allgather(mine)
        return {key: np.concatenate([p[key] for p in parts]) for key in mine}

    def tissue_columns(self, model):
        """The free skin's TissueColumns (depth: the main spring's soft length, skin to bone;
        none where it misses), or None (poisson 0, no skin normals, nothing free)."""
        s = self.scene
        if self.poisson == 0.0 or "skin/normals" not in model or not s.free_vertex.any():
            return None
        normals = np.asarray(model["skin/normals"], float)
        normals = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
        main = (s.si == s.sj) & (s.sc > 0)
        depth = np.zeros(len(s.uv))
        depth[s.si[main]] = s.slen[main]
        return TissueColumns(s.skin0, s.tris, normals, depth, s.free_vertex, self.poisson)

    def _ray_ends(self, model, rays):
        """At each ray's bone end: the segment (-1 fixed), teeth flag and bone normal
        (of the nearest bone-surface vertex; the ray's direction without a surface)."""
        bone, plan = self.scene.bone, self.scene.plan
        point = rays["point"]
        label, teeth, normal = None, np.zeros(len(point), bool), -rays["direction"]
        if bone is not None and len(bone["bone/vertices"]):
            bv, bt = bone["bone/vertices"], bone["bone/triangles"]
            # an unbalanced tree (median of the box, not of the points) builds in half the time over
            # the 286k bone vertices of the shipped CT; the same nearest vertices (exact either way)
            _, near = cKDTree(bv, balanced_tree=False).query(point)
            normal = _normals_at(bv, bt, near)
            if "bone/teeth" in bone:
                teeth = bone["bone/teeth"][near].astype(bool)
            if "bone/label" in model:
                label = np.asarray(model["bone/label"])[near]
        # a labelled teeth region without bone labels: refused for the main springs already
        teeth |= plan.teeth_at(point, label, skip_unlabelled=True)
        return {"segment": plan.segment_of(point, label), "teeth": teeth, "normal": normal}

    def tissue_springs(self):
        """The springs, main springs and struts then rays, as arrays: vertex, per_area
        (stiffness per area weight), direction (unit), sliding and normal (a spring on
        teeth acts along the bone normal), point (bone end) and segment (the point's,
        -1 fixed)."""
        s = self.scene
        direction = s.skin0[s.si] - s.skull0[s.sj]
        direction /= np.maximum(np.linalg.norm(direction, axis=1, keepdims=True), 1e-12)
        normal = s.skull_normal[s.sj] if s.skull_normal is not None else direction
        springs = {"vertex": s.si, "per_area": self.main_stiffness_per_area(), "direction": direction,
                   "sliding": s.skull_teeth[s.sj], "normal": normal, "point": s.skull0[s.sj],
                   "segment": s.member[s.sj]}
        r = self.rays
        if r is not None:
            rays = {"vertex": r["vertex"], "per_area": self.ray_stiffness_per_area(), "direction": -r["direction"],
                    "sliding": r["teeth"], "normal": r["normal"], "point": r["point"], "segment": r["segment"]}
            springs = {key: np.concatenate([springs[key], rays[key]]) for key in springs}
        if not self.loading.sliding_teeth:
            springs["sliding"] = np.zeros(len(springs["vertex"]), bool)
        return springs

    def _spring_sums(self):
        """The springs summed per vertex once. A spring's tangent is k_i w B (w its
        stiffness per area weight, B its fixed shape), so per vertex sum(w B) and, per
        moving segment, sum(w B) and sum(w B (x) p) (p the bone end) give every step's
        blocks and loads from k_i and the segments' affine maps without visiting the
        springs."""
        r, nv = self.tissue_springs(), len(self.scene.uv)
        sliding = r["sliding"] if r["sliding"].any() else None
        wb = spring_blocks(r["direction"], r["per_area"], self.loading.transverse_ratio, sliding,
                           r["normal"] if sliding is not None else None)

        def per_vertex(sel, values):  # sums over the springs `sel` of each vertex, one sparse product
            rows = r["vertex"][sel]
            incidence = sp.csr_matrix((np.ones(len(rows)), (rows, np.arange(len(rows)))), shape=(nv, len(rows)))
            return np.asarray(incidence @ values.reshape(len(rows), -1))

        blocks = per_vertex(slice(None), wb).reshape(nv, 3, 3)
        moving = []
        for s, seg in enumerate(self.scene.plan.segments):
            sel = np.flatnonzero(r["segment"] == s)
            if seg.moves() and len(sel):
                both = np.concatenate([wb[sel].reshape(-1, 9),
                                       np.einsum("nab,nc->nabc", wb[sel], r["point"][sel]).reshape(-1, 27)], axis=1)
                sums = per_vertex(sel, both)
                moving.append((seg, sums[:, :9].reshape(nv, 3, 3), sums[:, 9:].reshape(nv, 3, 3, 3)))
        return blocks, moving

    def summed_terms(self, kw, fraction):
        """The springs' blocks (nv, 3, 3) and loads (nv, 3) at `fraction` of the plan:
        sum k_i w B (T(p) - p), T(p) = M p + m the segment's affine map."""
        blocks, moving = self.sums
        load = np.zeros((len(self.scene.uv), 3))
        for seg, b_s, g_s in moving:
            affine = seg.matrix(fraction)
            load += np.einsum("vabc,bc->va", g_s, affine[:3, :3] - np.eye(3)) + b_s @ affine[:3, 3]
        return kw[:, None, None] * blocks, kw[:, None] * load

    # ------------------------------------------------------------ each step

    def terms(self, skin, skull_prev, skull_new, fraction):
        """The nodal shift s_bar (the scalar system's P = K + s_bar) and load on the value
        DOFs, and the blocks S with s_bar for the block solver."""
        S, load = self.summed_terms(self.area_weights(skin), fraction)
        shift = np.trace(S, axis1=1, axis2=2) / 3.0
        return on_value_dofs(self.scene.dofmap, shift, load, blocks=(S, shift))

    def solver(self, system):
        """The block-3 solver on the scalar system, made at its first use (with the tissue
        columns' load in its operator when there are columns)."""
        if self.block_solver is None:
            with log_stage("facepetsc: set-up"):
                coupling = ColumnLoad(self.columns, system) if self.columns is not None else None
                self.block_solver = BlockSpringSolver(system, coupling=coupling)
        return self.block_solver

    def solve(self, system, terms, rhs, k, d_prev):
        """The block-3 solve (CG; GMRES with the columns), from the last step's answer
        scaled to this step's fraction."""
        solver = self.solver(system)
        solver.set_blocks(*terms.blocks)
        guess = None
        if k > 1:
            # the loads grow with the step's fraction: the last answer, scaled, is close
            guess = system.owned_rows(d_prev * (k / (k - 1)))
        x = solver.solve(rhs, guess)
        return x, [solver.reason], [solver.iterations]

    @property
    def ksp(self):
        return self.block_solver.ksp if self.block_solver is not None else None

    def keep_step_one(self, system):
        """The block solver keeps step 1's scalar factor (-facepetsc_spring_reuse_factor):
        factor the scalar matrix of step 1 now."""
        solver = self.solver(system)
        if solver.reuse_factor:
            solver.factor()

    def close(self):
        if self.block_solver is not None:
            self.block_solver.destroy()


def _normals_at(vertices, triangles, which):
    """meshlib.vertex_normals(vertices, triangles)[which], from the triangles around
    `which` alone (kept in their order: the same sums, bit for bit)."""
    wanted = np.zeros(len(vertices), bool)
    wanted[which] = True
    around = wanted[triangles].any(axis=1)
    return meshlib.vertex_normals(vertices, triangles[around])[which]


# the plan's spring_model -> its class (solvers/plan.py SPRING_MODELS names them)
SPRING_MODEL = {cls.name: cls for cls in (TissueSprings, CoupledSprings, PaperForces)}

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

from facepetsc import fem
from facepetsc import mesh as meshlib
from facepetsc.errors import InputError

from .api import check_anchored
from .assembly import FEMSystem, collective


# ---------------------------------------------------------------- the surface S(u, v)


class CylinderSurface:
    """The extracted skin as a function of (u, v), from the range map r(theta, z)."""

    def __init__(self, model):
        ra = model["range_attrs"]
        self.theta = np.asarray(model["range/theta"], dtype=float)
        self.z = np.asarray(model["range/z"], dtype=float)
        r = np.asarray(model["range/skin"], dtype=float)
        if np.any(~np.isfinite(r)):
            raise InputError("model: range/skin has NaN values; cannot evaluate the surface")
        self.radius = float(ra["reference_radius"])
        self.seam = float(ra["theta_seam"])
        self.axis_xy = np.asarray(ra["axis_xy"], dtype=float)
        self.r = r
        dth = np.diff(self.theta)
        self.dtheta = float(np.mean(dth))
        self.dz = float(np.mean(np.diff(self.z))) if len(self.z) > 1 else 1.0
        self.r_theta = np.gradient(r, self.dtheta, axis=1)
        self.r_z = np.gradient(r, self.dz, axis=0) if len(self.z) > 1 else np.zeros_like(r)

    def _interp(self, field, th, z):
        fi = (th - self.theta[0]) / self.dtheta
        fj = (z - self.z[0]) / self.dz
        fi = np.clip(fi, 0, len(self.theta) - 1 - 1e-9)
        fj = np.clip(fj, 0, len(self.z) - 1 - 1e-9)
        i0, j0 = np.floor(fi).astype(int), np.floor(fj).astype(int)
        a, b = fi - i0, fj - j0
        i1 = np.minimum(i0 + 1, len(self.theta) - 1)
        j1 = np.minimum(j0 + 1, len(self.z) - 1)
        return ((1 - a) * (1 - b) * field[j0, i0] + a * (1 - b) * field[j0, i1]
                + (1 - a) * b * field[j1, i0] + a * b * field[j1, i1])

    def theta_of(self, u):
        return self.seam + np.asarray(u) / self.radius

    def evaluate(self, uv):
        """Points (n, 3) and derivatives dS/du, dS/dv (n, 3) at (u, v)."""
        uv = np.asarray(uv, dtype=float)
        th = self.theta_of(uv[:, 0])
        z = uv[:, 1]
        r = self._interp(self.r, th, z)
        rt = self._interp(self.r_theta, th, z)
        rz = self._interp(self.r_z, th, z)
        c, s = np.cos(th), np.sin(th)
        p = np.stack([self.axis_xy[0] + r * c, self.axis_xy[1] + r * s, z], axis=1)
        du = np.stack([rt * c - r * s, rt * s + r * c, np.zeros_like(r)], axis=1) / self.radius
        dv = np.stack([rz * c, rz * s, np.ones_like(r)], axis=1)
        return p, du, dv


# ---------------------------------------------------------------- initialisation


def _dofs_from_derivatives(dofmap, values, du_v, dv_v, du_m, dv_m):
    """(ndof, 3) DOF vector from vertex values/derivatives and midpoint derivatives."""
    a = np.empty((dofmap.ndof, 3))
    nv = dofmap.nv
    a[0:3 * nv:3] = values
    a[1:3 * nv:3] = du_v
    a[2:3 * nv:3] = dv_v
    n = dofmap.edge_normals()
    a[3 * nv:] = n[:, 0:1] * du_m + n[:, 1:2] * dv_m
    return a


def init_seed(dofmap, skin, normals, surface):
    """Seed eq. 18-19: directions from the vertex normal (w_u along a_cyl x n,
    w_v along w_u x n), magnitudes from the cylindrical parameterisation."""
    _, du, _ = surface.evaluate(dofmap.points)
    axis = np.array([0.0, 0.0, 1.0])
    tu = np.cross(axis, normals)
    tu /= np.linalg.norm(tu, axis=1, keepdims=True)
    tu *= np.sign(np.einsum("ij,ij->i", tu, du))[:, None]
    w_u = tu * np.linalg.norm(du, axis=1, keepdims=True)
    tv = np.cross(w_u, normals)
    tv = tv / tv[:, 2:3]  # v = z: the z component of w_v is 1
    ev = dofmap.edge_vertices
    return _dofs_from_derivatives(dofmap, skin, w_u, tv, w_u[ev].mean(axis=1), tv[ev].mean(axis=1))


def init_lsq(dofmap, skin):
    """Least-squares quadratic fit of the skin over each vertex's two-ring in (u, v)."""
    nv = dofmap.nv
    indptr, nbr = meshlib.vertex_neighbours(dofmap.triangles, nv)
    import scipy.sparse as sp
    adj = sp.csr_matrix((np.ones(len(nbr)), nbr, indptr), shape=(nv, nv))
    ring2 = ((adj + adj @ adj) > 0).tocsr()
    ring2.setdiag(0)
    ring2.eliminate_zeros()
    counts = np.diff(ring2.indptr)
    rows = np.repeat(np.arange(nv), counts)
    cols = ring2.indices
    d = dofmap.points[cols] - dofmap.points[rows]                      # (m, 2)
    phi = np.stack([d[:, 0], d[:, 1], 0.5 * d[:, 0] ** 2, d[:, 0] * d[:, 1], 0.5 * d[:, 1] ** 2], axis=1)
    h2 = np.bincount(rows, weights=np.sum(d * d, axis=1), minlength=nv) / np.maximum(counts, 1)
    w = 1.0 / (np.sum(d * d, axis=1) + 1e-3 * h2[rows])                # nearer points weigh more
    mtx = np.zeros((nv, 5, 5))
    rhs = np.zeros((nv, 5, 3))
    dx = skin[cols] - skin[rows]
    for p in range(5):
        rhs[:, p] = np.stack([np.bincount(rows, weights=w * phi[:, p] * dx[:, c], minlength=nv) for c in range(3)], 1)
        for q in range(p, 5):
            mtx[:, p, q] = mtx[:, q, p] = np.bincount(rows, weights=w * phi[:, p] * phi[:, q], minlength=nv)
    # tiny Tikhonov term on the curvature keeps boundary fits with few neighbours regular
    scale = np.maximum(np.trace(mtx, axis1=1, axis2=2), 1e-300)
    mtx[:, 2:, 2:] += 1e-10 * scale[:, None, None] * np.eye(3)
    coef = np.linalg.solve(mtx, rhs)                                   # (nv, 5, 3)
    g_u, g_v = coef[:, 0], coef[:, 1]
    huu, huv, hvv = coef[:, 2], coef[:, 3], coef[:, 4]
    ev = dofmap.edge_vertices
    mid = dofmap.edge_midpoints()
    du_m = np.zeros((dofmap.ne, 3))
    dv_m = np.zeros((dofmap.ne, 3))
    for end in range(2):
        i = ev[:, end]
        off = mid - dofmap.points[i]
        du_m += g_u[i] + huu[i] * off[:, 0:1] + huv[i] * off[:, 1:2]
        dv_m += g_v[i] + huv[i] * off[:, 0:1] + hvv[i] * off[:, 1:2]
    return _dofs_from_derivatives(dofmap, skin, g_u, g_v, 0.5 * du_m, 0.5 * dv_m)


def init_range(dofmap, skin, surface):
    """Exact derivatives of the range-map surface S(u, v) at vertices and midpoints."""
    _, du, dv = surface.evaluate(dofmap.points)
    _, du_m, dv_m = surface.evaluate(dofmap.edge_midpoints())
    return _dofs_from_derivatives(dofmap, skin, du, dv, du_m, dv_m)


def surface_distance(dofmap, a, surface, geometry=None):
    """RMS and max distance (mm) of the FEM surface from S(u, v) at 4 points per triangle."""
    geo = geometry or fem.Geometry(dofmap, "paper")
    lam = np.array([[1 / 3, 1 / 3, 1 / 3], [2 / 3, 1 / 6, 1 / 6], [1 / 6, 2 / 3, 1 / 6], [1 / 6, 1 / 6, 2 / 3]])
    val, _, _ = geo.evaluate(a[dofmap.cell_dofs], lam)                   # (nt, 4, 3)
    uv = np.einsum("qk,ekd->eqd", lam, dofmap.points[dofmap.triangles]).reshape(-1, 2)
    p, _, _ = surface.evaluate(uv)
    dist = np.linalg.norm(val.reshape(-1, 3) - p, axis=1)
    return float(np.sqrt(np.mean(dist ** 2))), float(dist.max())


# ---------------------------------------------------------------- the scene


MIN_MAP_PIXELS = 8


def read_map(path, what):
    """A painted (u, v) map as RGB; refused when too small to hold a region.

    Maps scale to the mesh's (u, v) box (facepetsc.texture), so any larger
    size and aspect ratio is valid."""
    from facepetsc import texture
    rgb = texture.read_rgb(path)
    if min(rgb.shape[:2]) < MIN_MAP_PIXELS:
        raise InputError(f"plan: {what} {path} is {rgb.shape[1]}x{rgb.shape[0]} pixels; "
                         f"a map needs at least {MIN_MAP_PIXELS} pixels each way")
    return rgb


def variation_factor(path, uv, tris, variation):
    """Per-triangle factor 1 + variation * (2 g - 1), g in [0, 1] the map's grey
    value at the triangle's centroid (mid grey = 1; the texture convention of
    facepetsc.texture)."""
    from facepetsc import texture
    rgb = read_map(path, "material map").astype(float)
    grey = rgb.mean(axis=2) / 255.0
    centroids = uv[tris].mean(axis=1)
    g = texture.sample(grey, centroids, uv.min(axis=0), uv.max(axis=0))
    return 1.0 + variation * (2.0 * g - 1.0)



class Scene:
    """Everything a plan needs on a model, identical on every rank."""

    def __init__(self, model, plan, comm=None, log=print):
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
        for s, seg in enumerate(plan.segments):
            inside = seg.contains(self.skull0) & hit & (self.member < 0)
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
            from facepetsc import texture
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
        if self.system.ke is None:
            check_anchored(self.system, ns)
        recomputed = self.system.assemble(self.alpha0 * factor[:, None], self.beta0 * factor[:, None],
                                          nodal_stiffness=ns, changed_cells=changed)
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

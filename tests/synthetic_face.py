"""An analytic face for the landmark, compare, report and export tests.

The mid-sagittal profile is a polyline of (h, a) corners, h the height
(superior coordinate), a the anterior coordinate, mm; each landmark sits on
a corner, so its true position is known exactly. The surface extrudes the
profile sideways and bends it back, a(h, l) = P(h) - CURVATURE * l^2, so
the midline is the most anterior line at every height.
"""
import numpy as np

from facepetsc.results import ResultWriter
from facepetsc.schema import write_dataset

# (h, a) of the profile's corners, top to bottom; the landmarks are named
PROFILE = [
    (60.0, -10.0),                     # forehead
    (30.0, 0.0),                       # nose dorsum
    (0.0, 20.0),                       # pronasale
    (-6.0, 4.0),                       # subnasale (the columella above runs back at 69 degrees)
    (-14.0, 8.0),                      # labrale superius
    (-20.0, 3.0),                      # stomion
    (-26.0, 6.0),                      # labrale inferius
    (-36.0, 0.0),                      # soft-tissue B point
    (-48.0, 4.0),                      # soft-tissue pogonion
    (-54.0, 0.5),                      # soft-tissue menton (in front of B', then the underside)
    (-56.0, -30.0),                    # throat: the cervical point
    (-100.0, -35.0),                   # neck
]
KNOWN = {"pronasale": 2, "subnasale": 3, "labrale_superius": 4, "stomion": 5, "labrale_inferius": 6,
         "soft_b_point": 7, "soft_pogonion": 8, "soft_menton": 9, "cervical_point": 10}
# the bone's profile: the upper jaw (fixed) and the lower jaw (segment 0)
UPPER_BONE = [(20.0, -20.0), (-4.0, -5.0), (-10.0, -8.0), (-19.0, -3.0), (-20.0, -10.0)]
LOWER_BONE = [(-21.0, -4.0), (-34.0, -10.0), (-46.0, -6.0), (-54.0, -12.0), (-55.0, -40.0), (-70.0, -45.0)]
KNOWN_BONE = {"a_point": (UPPER_BONE, 2), "upper_incisor": (UPPER_BONE, 3), "lower_incisor": (LOWER_BONE, 0),
              "b_point": (LOWER_BONE, 1), "pogonion": (LOWER_BONE, 2), "menton": (-54.32, -21.0)}
# an upper jaw like the shipped CT's: its front runs forward from the anterior nasal spine
# (at the subnasale's height) down to the incisor, the A point (subspinale) a shallow
# concavity below the spine, behind the chord but not the deepest bone of its window
SLOPED_UPPER_BONE = [(20.0, -20.0), (-4.0, -8.0), (-11.0, -7.5), (-19.0, -3.0), (-20.0, -10.0)]
CURVATURE = 0.02            # 1/mm
LOWER_JAW_H = -17.0         # below this height the tissue follows the mandible


def frame(anterior=(0.0, -1.0, 0.0), superior=(0.0, 0.0, -1.0)):
    ant = np.asarray(anterior, float) / np.linalg.norm(anterior)
    sup = np.asarray(superior, float) / np.linalg.norm(superior)
    return ant, sup, np.cross(ant, sup)


def profile_a(h, corners=PROFILE):
    hs, as_ = np.array(corners).T
    return np.interp(-np.asarray(h), -hs, as_)


def face_mesh(fr=None, origin=(100.0, 120.0, 120.0), dh=0.5, dl=2.0, half_width=40.0, drop=0.0,
              corners=PROFILE):
    """(vertices (nv, 3), triangles (nt, 3), (h, l) per vertex) of the face;
    rows of the grid at every profile corner so the corners are mesh vertices.
    `drop`: the profile's h corners are cut off below this (the mesh stops)."""
    ant, sup, lat = frame() if fr is None else fr
    ch = np.array([p[0] for p in corners])
    hs = np.unique(np.concatenate([np.arange(ch[-1], ch[0] + 1e-9, dh), ch]))[::-1]
    if drop:
        hs = hs[hs >= drop]
    ls = np.arange(-half_width, half_width + 1e-9, dl)
    H, L = np.meshgrid(hs, ls, indexing="ij")
    A = profile_a(H, corners) - CURVATURE * L ** 2
    verts = (np.asarray(origin, float) + H[..., None] * sup + L[..., None] * lat + A[..., None] * ant).reshape(-1, 3)
    nh, nl = H.shape
    ij = np.arange(nh * nl).reshape(nh, nl)
    a, b, c, d = ij[:-1, :-1], ij[:-1, 1:], ij[1:, :-1], ij[1:, 1:]
    tri = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)])
    return verts, tri, np.stack([H.ravel(), L.ravel()], axis=1)


def known_landmarks(fr=None, origin=(100.0, 120.0, 120.0)):
    """{name: world position} of the profile corners (skin and bone)."""
    ant, sup, lat = frame() if fr is None else fr
    out = {}
    for name, k in KNOWN.items():
        h, a = PROFILE[k]
        out[name] = np.asarray(origin, float) + h * sup + a * ant
    for name, (corners, k) in KNOWN_BONE.items():
        h, a = (corners, k) if isinstance(corners, float) else corners[k]
        out[name] = np.asarray(origin, float) + h * sup + a * ant
    return out


def bone_mesh(fr=None, upper=UPPER_BONE, merged=False):
    """(vertices, triangles, segment) of the two jaws (upper fixed, lower segment 0);
    merged: one mesh from the top of the upper jaw to the bottom of the lower (teeth
    touching in the scan)."""
    if merged:
        v, t, hl = face_mesh(fr, corners=list(upper) + list(LOWER_BONE), half_width=30.0)
        return v, t, np.where(hl[:, 0] < upper[-1][0] - 0.5, 0, -1)
    up, tu, _ = face_mesh(fr, corners=upper, half_width=30.0)
    lo, tl, _ = face_mesh(fr, corners=LOWER_BONE, half_width=30.0)
    seg = np.r_[np.full(len(up), -1), np.zeros(len(lo), int)]
    return np.vstack([up, lo]), np.vstack([tu, tl + len(up)]), seg


def write_face_result(path, move_mm=8.0, steps=2, fr=None, soft_ratio=0.9, plan_name="synthetic advance",
                      model="surface", drop=0.0, with_skull=True, bone=False, dh=0.5, dl=2.0,
                      shift=(0.0, 0.0, 0.0), volume_field=False):
    """A result file of the analytic face: below LOWER_JAW_H the bone moves
    move_mm forward, the skin soft_ratio * move_mm times a smooth ramp in h
    and a falloff sideways. Returns the mesh and the per-vertex final
    displacement."""
    fr = frame() if fr is None else fr
    ant, sup, lat = fr
    skin, tri, hl = face_mesh(fr, drop=drop, dh=dh, dl=dl)
    skin = skin + np.asarray(shift, float)
    h, l = hl[:, 0], hl[:, 1]
    ramp = np.clip((LOWER_JAW_H + 3.0 - h) / 6.0, 0.0, 1.0)       # 0 above -14, 1 below -20
    falloff = np.exp(-(l / 25.0) ** 2)
    weight = ramp * falloff
    skull = skin - 10.0 * ant
    jaw = h < LOWER_JAW_H
    nv = len(skin)
    free = (h < 10.0) & (np.abs(l) < 35.0)
    plan = (f'# {plan_name}\n[[segment]]\nname = "mandible"\nbox_min_mm = [0, 0, 0]\nbox_max_mm = [1, 1, 1]\n'
            f'translation_mm = [{move_mm * ant[0]:g}, {move_mm * ant[1]:g}, {move_mm * ant[2]:g}]\n')
    root = dict(model_path="/nonexistent/model.h5", model_sha256="0" * 64, plan=plan, petsc_options="",
                ranks=1, element="hct", steps=steps, spring_model="coupled",
                anterior=ant, superior=sup)
    initial = {"mesh/uv": hl.copy(), "mesh/triangles": tri, "initial/skin": skin,
               "free/vertex": free.astype(np.uint8)}
    if with_skull:
        initial["initial/skull"] = skull
        initial["initial/dofs"] = np.zeros((nv, 3))
    w = ResultWriter.create(path, initial, root, {"plan": "synthetic"}, model=model)
    if volume_field:
        write_volume_field(w.h5, skin, fr)
    if bone:
        bv, bt, bs = bone_mesh(fr)
        for name, data, units in (("bone/vertices", bv, "mm"), ("bone/triangles", bt, "1"),
                                  ("bone/segment", bs, "1")):
            write_dataset(w.h5, name, data, units=units, description=name)
    for k in range(1, steps + 1):
        frac = k / steps
        disp = (soft_ratio * move_mm * frac * weight)[:, None] * ant
        data = {"displacement": disp}
        if with_skull:
            sk = skull.copy()
            sk[jaw] += move_mm * frac * ant
            data["skull"] = sk
            data["dofs"] = np.zeros((nv, 3))
        transform = np.eye(4)
        transform[:3, 3] = move_mm * frac * ant
        w.write_step(k, data, {"segment_transforms": transform[None].tolist(), "fraction": frac,
                               "ksp_reason": [4, 4, 4], "ksp_iterations": [1, 1, 1],
                               "assemble_s": 0.01 * k, "solve_s": 0.02 * k, "patches_recomputed": 10})
    w.finish()
    return dict(skin=skin, tri=tri, hl=hl, displacement=(soft_ratio * move_mm * weight)[:, None] * ant,
                frame=fr, jaw=jaw)


def volume_field(points, fr):
    """The synthetic tissue displacement: forward, 0.1 mm per mm below h = -20."""
    ant, sup, _ = fr
    return (0.1 * np.clip(-20.0 - points @ sup, 0.0, None))[:, None] * ant


def write_volume_field(h5, skin, fr, voxel=2.0):
    """/volume as the volumetric model writes it: node displacement on a grid
    (node (k, j, i) at origin + (i, j, k) * voxel, identity rotation)."""
    origin = skin.min(axis=0) - 20.0
    n = np.ceil((skin.max(axis=0) + 20.0 - origin) / voxel).astype(int) + 1          # (ni, nj, nk)
    k, j, i = np.meshgrid(np.arange(n[2]), np.arange(n[1]), np.arange(n[0]), indexing="ij")
    nodes = origin + np.stack([i, j, k], axis=-1) * voxel
    disp = volume_field(nodes.reshape(-1, 3), fr).reshape(nodes.shape)
    g = h5.create_group("volume")
    g.attrs.update({"origin_mm": origin, "voxel_mm": voxel, "rotation": np.eye(3), "translation_mm": np.zeros(3)})
    for name, data, units in (("displacement", disp.astype(np.float32), "mm"),
                              ("element", np.ones(tuple(n[::-1] - 1), np.uint8), "1")):
        write_dataset(g, name, data, units=units, description=name)


def write_plan_result(path, segments, plan_name="synthetic plan", upper=UPPER_BONE, merged=False, steps=1,
                      soft_ratio=0.8, fr=None, root=None):
    """A result of the analytic face under a plan's rigid moves: `segments` is the
    plan's [[segment]] TOML (boxes in the face's world mm); the bone surface
    (bone_mesh) is carried by the plan's segments (`Plan.segment_of`), each step
    stores the plan's transforms (`Segment.matrix`), and the skin moves
    soft_ratio times the movement of its nearest bone, with the sideways
    falloff. Returns the plan (facepetsc.solvers.plan.Plan) and the bone."""
    from scipy.spatial import cKDTree

    from facepetsc.solvers.plan import parse_plan
    fr = frame() if fr is None else fr
    ant, sup, lat = fr
    text = f"# {plan_name}\n{segments}\n[loading]\nsteps = {steps}\n"
    plan = parse_plan(text)
    skin, tri, hl = face_mesh(fr)
    bv, bt, _ = bone_mesh(fr, upper=upper, merged=merged)
    seg = plan.segment_of(bv)
    nearest = cKDTree(bv).query(skin)[1]
    falloff = np.exp(-(hl[:, 1] / 25.0) ** 2)[:, None]
    skull = skin - 10.0 * ant
    attrs = dict(model_path="/nonexistent/model.h5", model_sha256="0" * 64, plan=text, petsc_options="",
                 ranks=1, element="hct", steps=steps, spring_model="tissue", anterior=ant, superior=sup)
    attrs.update(root or {})
    initial = {"mesh/uv": hl.copy(), "mesh/triangles": tri, "initial/skin": skin, "initial/skull": skull,
               "initial/dofs": np.zeros((len(skin), 3)), "free/vertex": np.ones(len(skin), np.uint8)}
    w = ResultWriter.create(path, initial, attrs, {"plan": "synthetic"}, model="surface")
    for name, data, units in (("bone/vertices", bv, "mm"), ("bone/triangles", bt, "1"), ("bone/segment", seg, "1")):
        write_dataset(w.h5, name, data, units=units, description=name)
    for k in range(1, steps + 1):
        frac = k / steps
        T = np.stack([s.matrix(frac) for s in plan.segments])
        moved = bv.copy()
        for s in range(len(T)):
            moved[seg == s] = bv[seg == s] @ T[s, :3, :3].T + T[s, :3, 3]
        bone_move = (moved - bv)[nearest]
        w.write_step(k, {"displacement": soft_ratio * falloff * bone_move, "skull": skull + bone_move,
                         "dofs": np.zeros((len(skin), 3)), "segment_transforms": T},
                     {"fraction": frac, "ksp_reason": [4, 4, 4], "ksp_iterations": [1, 1, 1],
                      "assemble_s": 0.01, "solve_s": 0.02, "patches_recomputed": 10})
    w.finish()
    return plan, dict(vertices=bv, triangles=bt, segment=seg)

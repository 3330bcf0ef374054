"""The bone as a surface, its teeth, and where the skin attaches to it (DESIGN.md 2.7).

- `bone_surface`: VTK flying edges of the HU volume at the bone threshold,
  cropped to the region the springs can reach, small islands (streak
  artefacts, noise) dropped, lightly smoothed (windowed sinc: no shrinkage).
- `tooth_vertices`: enamel is far brighter than bone; a bone vertex within a
  few millimetres of enamel is tooth (tissue touching it may slide).
- `attach`: each skin vertex's main spring goes to its nearest point on the
  bone surface, within a maximum distance; beyond it the vertex is a miss,
  held by the surface alone. The straight segment from a point to its
  nearest bone point crosses no bone, so the spring runs through soft tissue
  (and air) only.
- `attachment_smoothness`: misses, order reversals across skin edges and
  spring-length jumps: how smoothly the attachments vary along the skin.

Coordinates are CT millimetres: point (x, y, z) <-> voxel (z/sz, y/sy, x/sx).
"""
import numpy as np
from scipy import ndimage as ndi

from facepetsc.errors import InputError
from facepetsc.mesh import edges, vertex_normals


class BoneError(InputError):
    pass


def _polydata(vertices, triangles):
    import pyvista as pv  # VTK: heavy, loaded by the stages that use it
    faces = np.hstack([np.full((len(triangles), 1), 3), np.asarray(triangles)]).astype(np.int64)
    return pv.PolyData(np.asarray(vertices, float), faces)


def _crop(shape, spacing, points, margin_mm):
    """Index box (lo, hi) (z, y, x) of the points' bounding box grown by margin_mm."""
    spacing = np.asarray(spacing, float)
    shape = np.asarray(shape)
    pmin = np.asarray(points).min(axis=0) - margin_mm
    pmax = np.asarray(points).max(axis=0) + margin_mm
    lo = np.clip(np.floor(pmin[::-1] / spacing).astype(int) - 1, 0, shape)
    hi = np.clip(np.ceil(pmax[::-1] / spacing).astype(int) + 2, 0, shape)
    return lo, hi


def bone_surface(hu, spacing, threshold, near=None, reach_mm=40.0, smooth_iterations=15, pass_band=0.1,
                 min_area_mm2=50.0):
    """Bone iso-surface at HU `threshold`: vertices (nb, 3) mm, triangles (mb, 3).

    near: points (n, 3) mm (the skin); the volume is cropped to their bounding
    box grown by reach_mm (no spring reaches further). Connected pieces with
    less than min_area_mm2 of surface are dropped. Triangles are oriented with
    their normal pointing out of the bone (towards lower HU)."""
    import pyvista as pv
    spacing = np.asarray(spacing, float)
    if near is not None and len(near):
        lo, hi = _crop(hu.shape, spacing, near, reach_mm)
    else:
        lo, hi = np.zeros(3, int), np.asarray(hu.shape)
    if np.any(hi - lo < 2):
        raise BoneError("bone surface: the region the springs can reach lies outside the volume")
    sub = hu[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
    sz, sy, sx = spacing
    grid = pv.ImageData(dimensions=(sub.shape[2], sub.shape[1], sub.shape[0]), spacing=(sx, sy, sz),
                        origin=(lo[2] * sx, lo[1] * sy, lo[0] * sz))
    grid.point_data["hu"] = np.ascontiguousarray(sub, dtype=np.float32).ravel()  # x fastest = C order of (z, y, x)
    surf = grid.contour([float(threshold)], scalars="hu", method="flying_edges", compute_scalars=False)
    if surf.n_cells == 0:
        raise BoneError(f"bone surface: no voxel above the bone threshold {threshold:g} HU near the skin")
    surf = surf.triangulate().clean().connectivity("all")
    region = np.asarray(surf.cell_data["RegionId"])
    area = surf.compute_cell_sizes(length=False, volume=False)["Area"]
    keep = np.flatnonzero(np.bincount(region, weights=area) >= min_area_mm2)
    if len(keep) == 0:
        raise BoneError(f"bone surface: every piece of bone near the skin is smaller than {min_area_mm2:g} mm^2")
    surf = surf.extract_cells(np.flatnonzero(np.isin(region, keep))).extract_surface(algorithm="dataset_surface")
    surf = surf.clean()
    if smooth_iterations:
        surf = surf.smooth_taubin(n_iter=smooth_iterations, pass_band=pass_band, boundary_smoothing=False)
    vertices = np.asarray(surf.points, float)
    tris = surf.faces.reshape(-1, 4)[:, 1:].astype(np.int64)
    # orientation: the gradient of HU points into bone; normals must point the other way
    n = vertex_normals(vertices, tris)
    probe = np.stack([vertices + 0.5 * n, vertices - 0.5 * n])
    idx = probe[..., ::-1] / spacing
    outside = ndi.map_coordinates(hu, idx.reshape(-1, 3).T, order=1, mode="nearest").reshape(2, -1)
    if np.mean(outside[0] < outside[1]) < 0.5:
        tris = tris[:, [0, 2, 1]]
    return vertices, tris


def tooth_vertices(hu, spacing, vertices, front=None, enamel_hu=1900.0, radius_mm=3.0, min_voxels=20):
    """Bone vertices within radius_mm of enamel: bool (nb,).

    Enamel: connected voxels above enamel_hu (cortical bone stays below it on
    the shipped CT; enamel and fillings reach the scanner's ceiling), at
    least min_voxels of them. With front = (anterior unit vector, depth mm),
    only pieces whose centre lies within `depth` behind the bone's most
    anterior point count (the dense petrous bone by the ears is no tooth)."""
    vertices = np.asarray(vertices, float)
    spacing = np.asarray(spacing, float)
    if len(vertices) == 0:
        return np.zeros(0, bool)
    lo, hi = _crop(hu.shape, spacing, vertices, radius_mm + 2 * spacing.max())
    enamel = hu[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]] > enamel_hu
    if not enamel.any():
        return np.zeros(len(vertices), bool)
    lab, n = ndi.label(enamel)
    sizes = np.bincount(lab.ravel())
    sizes[0] = 0
    ok = sizes >= min_voxels
    if front is not None:
        anterior, depth = np.asarray(front[0], float), float(front[1])
        # each piece's centre (index space), one pass over the enamel voxels
        where = np.nonzero(lab)
        which = lab[where]
        count = np.maximum(sizes[1:], 1)[:, None]
        centres = np.stack([np.bincount(which, weights=w, minlength=n + 1)[1:] for w in where], axis=1) / count
        ahead = ((centres + lo)[:, ::-1] * spacing[::-1]) @ anterior
        ok[1:] &= ahead >= (vertices @ anterior).max() - depth
    ok[0] = False
    enamel = ok[lab]
    if not enamel.any():
        return np.zeros(len(vertices), bool)
    # the distance to enamel only where it can be <= radius_mm: the enamel's box grown by the
    # radius and 3 voxels (a vertex outside it, or interpolating across its border, is farther)
    pad = np.ceil(radius_mm / spacing).astype(int) + 3
    inside = np.nonzero(enamel)
    elo = np.maximum(np.array([a.min() for a in inside]) - pad, 0)
    ehi = np.minimum(np.array([a.max() for a in inside]) + pad + 1, enamel.shape)
    dist = ndi.distance_transform_edt(~enamel[elo[0]:ehi[0], elo[1]:ehi[1], elo[2]:ehi[2]], sampling=spacing)
    idx = vertices[:, ::-1] / spacing - lo - elo
    near = np.all((idx >= 1) & (idx <= ehi - elo - 2), axis=1)
    out = np.zeros(len(vertices), bool)
    out[near] = ndi.map_coordinates(dist, idx[near].T, order=1, mode="nearest") <= radius_mm
    return out


def closest_points(vertices, triangles, points):
    """Nearest point on a triangle surface to each point: (points (n, 3), triangle (n,), distance (n,))."""
    points = np.asarray(points, float)
    surf = _polydata(vertices, triangles)
    cell, closest = surf.find_closest_cell(points, return_closest_point=True)
    closest = np.asarray(closest, float).reshape(-1, 3)
    return closest, np.asarray(cell, np.int64).ravel(), np.linalg.norm(closest - points, axis=1)


def attach(skin, bone_vertices, bone_triangles, bone_teeth=None, max_distance_mm=40.0):
    """Main-spring attachments: the nearest bone point of every skin vertex.

    Returns a dict: points (nv, 3), hit (nv,) bool (bone within
    max_distance_mm; a miss keeps its nearest point but gets no spring),
    normals (nv, 3) (the bone surface's outward normal there), teeth (nv,)
    bool (the attachment's triangle touches a tooth vertex), distance (nv,)."""
    points, tri, dist = closest_points(bone_vertices, bone_triangles, skin)
    corners = np.asarray(bone_triangles)[tri]
    p = np.asarray(bone_vertices)[corners]
    normals = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-300)
    hit = dist <= max_distance_mm
    teeth = np.zeros(len(skin), bool) if bone_teeth is None else np.asarray(bone_teeth, bool)[corners].any(axis=1)
    return {"points": points, "hit": hit, "normals": normals, "teeth": teeth & hit, "distance": dist}


def attachment_smoothness(skin, attachment, hit, triangles):
    """How smoothly main-spring attachments vary along the skin (dict of figures).

    Over the skin edges (i, j) with both ends attached: an edge reverses when
    its attachments run against it, (b_j - b_i) . (s_j - s_i) < 0; the
    length jump is | |s_i - b_i| - |s_j - b_j| |; the stretch is
    |b_j - b_i| / |s_j - s_i| (how far apart neighbours' attachments land)."""
    ev, _ = edges(triangles)
    i, j = ev[:, 0], ev[:, 1]
    both = hit[i] & hit[j]
    i, j = i[both], j[both]
    out = {"vertices": int(len(skin)), "misses": int((~hit).sum()), "edges": int(len(i))}
    if len(i) == 0:
        return {**out, "reversed_fraction": 0.0, "length_jump_p90_mm": 0.0, "length_jump_max_mm": 0.0,
                "stretch_p90": 0.0, "edge_length_median_mm": 0.0}
    length = np.linalg.norm(skin - attachment, axis=1)
    ds, db = skin[j] - skin[i], attachment[j] - attachment[i]
    jump = np.abs(length[i] - length[j])
    edge_len = np.linalg.norm(ds, axis=1)
    stretch = np.linalg.norm(db, axis=1) / np.maximum(edge_len, 1e-12)
    return {**out, "reversed_fraction": float(np.mean(np.einsum("ij,ij->i", db, ds) < 0)),
            "length_jump_p90_mm": float(np.percentile(jump, 90)), "length_jump_max_mm": float(jump.max()),
            "stretch_p90": float(np.percentile(stretch, 90)), "edge_length_median_mm": float(np.median(edge_len))}

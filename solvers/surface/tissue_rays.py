"""Distributed attachment: each free skin vertex tied to all the bone it sees through the tissue.

A skin vertex over thick tissue is held not only by the column of tissue to
its nearest bone point but by the whole body of tissue below it, which ends on
bone in many places, moving and fixed. Rays from the vertex into the tissue,
uniform in solid angle within a cone of half-angle theta about the inward skin
normal, are marched through the model's label volume (`/tissue/labels`) to the
first bone voxel; each is a spring of soft length l (air left out) and series
stiffness c (1/c the length-weighted mean of 1/c_class, as in the main
springs). The scene (solvers/surface/scene.py) gives each of the N_i rays of vertex i
that reach bone the stiffness k_c k_i s c_m / (N_i l_m), s = `ray_share`: the
vertex's ray stiffness is k_c k_i s times the mean of c/l over its rays (over a
flat layer of depth h, <cos theta> c / h: 0.67 c / h in a 70 degree cone), near
bone counts more (1 / l) and bone at the side as much as the solid angle it
fills. A ray that leaves the body (outside air after tissue) or meets no bone
within the reach is no spring.

Vectorised over rays (chunks bound memory); CT coordinates through the CT
grid's frame (facepetsc.ct_frame.CTFrame, given by the scene): the rays read the
CT-grid labels the volumetric reference coarsens.
"""
import numpy as np

__all__ = ["cast_rays", "class_tables", "sphere_directions", "scaled_stiffness", "RAY_DIRECTIONS", "RAY_STEP_MM"]

RAY_DIRECTIONS = 200     # over the whole sphere: ~66 rays in a 70 degree cone (200 to 800: < 0.01 mm RMS, measured)
RAY_STEP_MM = 1.0        # march step (the CT's finest spacing; 0.5 mm changed the skin by < 0.01 mm RMS)
EXIT_SAMPLES = 3         # soft samples a ray must have crossed before outside air counts as leaving the body


def sphere_directions(n):
    """n unit vectors nearly uniform on the sphere (Fibonacci lattice), (n, 3)."""
    k = np.arange(n) + 0.5
    polar = np.arccos(1.0 - 2.0 * k / n)
    azimuth = np.pi * (1.0 + 5.0 ** 0.5) * k
    return np.stack([np.cos(azimuth) * np.sin(polar), np.sin(azimuth) * np.sin(polar), np.cos(polar)], axis=1)


def class_tables(names, stiffness):
    """Per label class: 1/c for soft tissue (0 elsewhere), soft?, bone?, outside air?"""
    names = [n.decode() if isinstance(n, bytes) else str(n) for n in names]
    c = np.asarray(stiffness, float)
    soft = np.isfinite(c) & (c > 0)
    inv = np.where(soft, 1.0 / np.where(soft, c, 1.0), 0.0)
    bone = np.array([n == "bone" for n in names])
    outside = np.array([n in ("outside_air", "air") for n in names])
    return inv, soft, bone, outside


def cast_rays(labels, frame, tables, origins, inward, half_angle_deg, reach_mm, ndir=RAY_DIRECTIONS,
              step_mm=RAY_STEP_MM, block=24, chunk=2000000):
    """Rays from `origins` (n, 3) into the tissue about the unit `inward` directions (n, 3).

    Returns a dict of arrays, one entry per ray that reaches bone: vertex (index
    into origins), direction (unit, from the skin inwards), point (first bone
    sample), length (soft length, mm), stiffness (series c), cos (with `inward`),
    class_length ((rays, classes): the soft length in each label class, mm; their sum
    is `length`), from which `scaled_stiffness` gives c for other class moduli.
    The rays are marched `block` samples at a time; only those still in the
    tissue go on (most meet bone within a few centimetres)."""
    inv, soft, bone, outside = tables
    dirs = sphere_directions(ndir)
    cos = np.asarray(inward, float) @ dirs.T                    # (n, ndir)
    vi, di = np.nonzero(cos >= np.cos(np.radians(half_angle_deg)))
    n = len(vi)
    # voxel index coordinates (x, y, z) of the start and of one step
    start = frame.to_grid(np.asarray(origins, float)[vi]) / frame.spacing
    step = (dirs[di] @ frame.rotation) * step_mm / frame.spacing
    shape_xyz = np.asarray(labels.shape[::-1])
    bounds = shape_xyz.astype(np.uint64)
    flat = labels.ravel()
    nsteps = int(np.ceil(reach_mm / step_mm))
    nsoft, integral = np.zeros(n, np.int64), np.zeros(n)
    ncls = len(inv)
    per_class = np.zeros((n, ncls), np.int64)                   # soft samples per label class
    first = np.full(n, -1, np.int64)                            # sample index of the bone entry
    active = np.ones(n, bool)
    for b0 in range(0, nsteps, block):
        act = np.flatnonzero(active)
        if len(act) == 0:
            break
        k = np.arange(b0 + 1, min(b0 + block, nsteps) + 1)
        for a in range(0, len(act), max(1, chunk // len(k))):
            rows = act[a:a + max(1, chunk // len(k))]
            # voxel index per axis (rays x samples, contiguous); a negative index viewed
            # unsigned is huge, so one comparison per axis tells the samples inside the scan
            idx = []
            for c in range(3):
                x = np.multiply.outer(step[rows, c], k.astype(float))
                x += start[rows, c, None]
                idx.append(np.rint(x, out=x).astype(np.int64))
            inside = ((idx[0].view(np.uint64) < bounds[0]) & (idx[1].view(np.uint64) < bounds[1])
                      & (idx[2].view(np.uint64) < bounds[2]))
            lin = (idx[2] * shape_xyz[1] + idx[1]) * shape_xyz[0] + idx[0]
            lin[~inside] = 0
            lab = flat[lin]
            is_bone = bone[lab] & inside
            is_soft = soft[lab] & inside
            is_out = outside[lab] | ~inside                      # beyond the scan: the ray leaves it
            hit = is_bone.any(axis=1)
            cut = np.where(hit, np.argmax(is_bone, axis=1), len(k))
            before = np.arange(len(k))[None, :] < cut[:, None]
            seen = nsoft[rows, None] + np.cumsum(is_soft, axis=1) > EXIT_SAMPLES
            left = (is_out & seen & before).any(axis=1)
            nsoft[rows] += (is_soft & before).sum(axis=1)
            integral[rows] += (inv[lab] * (is_soft & before)).sum(axis=1)
            counted = is_soft & before
            per_class[rows] += np.bincount(np.nonzero(counted)[0] * ncls + lab[counted],
                                           minlength=len(rows) * ncls).reshape(len(rows), ncls)
            first[rows[hit & ~left]] = k[cut[hit & ~left]]
            active[rows[hit | left]] = False
    keep = np.flatnonzero((first > 0) & (nsoft > 0))
    point = np.asarray(origins, float)[vi[keep]] + (first[keep] * step_mm)[:, None] * dirs[di[keep]]
    return {"vertex": vi[keep], "direction": dirs[di[keep]], "point": point, "length": nsoft[keep] * step_mm,
            "stiffness": nsoft[keep] / integral[keep], "cos": cos[vi[keep], di[keep]],
            "class_length": per_class[keep] * step_mm}


def scaled_stiffness(rays, inverse, factors):
    """The rays' series stiffness (rays,) with each label class's stiffness times `factors`
    (classes,), from their per-class soft lengths: c' = c (sum_c l_c / c_c) / (sum_c l_c / (f_c c_c)),
    `inverse` the classes' 1/c (class_tables). All factors 1: `rays["stiffness"]` bit for bit."""
    lengths = np.asarray(rays["class_length"], float)
    inverse = np.asarray(inverse, float)
    scaled = inverse / np.asarray(factors, float)

    def compliance(inv):  # class by class, elementwise: the same operations for equal factors, bit for bit
        total = np.zeros(len(lengths))
        for c in np.flatnonzero(inverse > 0):
            total += lengths[:, c] * inv[c]
        return total
    return rays["stiffness"] * (compliance(inverse) / compliance(scaled))

"""The bone as a surface, its teeth and the skin's attachments (preprocess/bone.py),
on the phantom (known geometry) and small synthetic volumes."""
import numpy as np
import pytest
from scipy import ndimage as ndi

from facepetsc.mesh import edges
from facepetsc.preprocess import bone
from facepetsc.preprocess.phantom import HU, Phantom
from facepetsc.schema import read_model

MAX_MM = 40.0


@pytest.fixture(scope="module")
def phantom_model(phantom_ct, model_path):
    """(model, CT volume, spacing) of the phantom conftest preprocesses once per run."""
    data = np.load(phantom_ct)
    return read_model(model_path), data["volume"].astype(np.float32), np.asarray(data["spacing_mm"], float)


def test_bone_surface_lies_on_the_phantoms_bone(phantom_model):
    """Vertices on the phantom's 300 HU iso-surface around its bone shell
    (offset ellipsoids with a linear partial-volume ramp between muscle and
    bone) to a fifth of a voxel; the normals point out of the bone."""
    model, vol, sp = phantom_model
    ph = Phantom(vol.shape, sp)
    v = model["bone/vertices"]
    # where the ramp crosses 300 HU: bone fraction f = (300 - muscle) / (bone - muscle) at d = w (1/2 - f)
    shift = ph.ramp * (0.5 - (300.0 - HU["muscle"]) / (HU["bone"] - HU["muscle"]))
    outer = np.abs(ph.d_head(v, ph.depth["bone"][0]) - shift)     # outside the outer shell
    inner = np.abs(ph.d_head(v, ph.depth["bone"][1]) + shift)     # inside the inner one
    on_shell = np.minimum(outer, inner) < 0.2 * sp[1:].max()
    assert on_shell.mean() > 0.9, on_shell.mean()    # the rest: the cut ends (jaw gap, lower back)
    # outward: half a millimetre along the normal the HU is lower than half a millimetre against it
    n = bone.vertex_normals(v, model["bone/triangles"])
    probe = lambda p: ndi.map_coordinates(vol, (p[:, ::-1] / sp).T, order=1, mode="nearest")  # noqa: E731
    assert np.mean(probe(v + 0.5 * n) < probe(v - 0.5 * n)) > 0.95


def test_no_miss_where_bone_is_within_reach(phantom_model):
    """A skin vertex misses exactly when the bone mask's distance exceeds the
    maximum spring length (up to the surface's sub-voxel placement)."""
    model, vol, sp = phantom_model
    skin, hit = model["skin/vertices"], model["skull/hit"].astype(bool)
    dist = ndi.distance_transform_edt(vol <= 300.0, sampling=sp)
    d = ndi.map_coordinates(dist, (skin[:, ::-1] / sp).T, order=1, mode="nearest")
    tol = sp.max()
    assert np.all(hit[d < MAX_MM - tol])
    assert not np.any(hit[d > MAX_MM + tol])
    near = d < MAX_MM - tol
    assert near.sum() > 0.9 * len(skin)
    # the attachment distance is the distance to the bone mask
    gap = np.linalg.norm(skin - model["skull/vertices"], axis=1)
    assert np.all(np.abs(gap[near] - d[near]) < tol)


def _closest_on_triangles(p, a, b, c):
    """Brute force: closest point of each point p (n, 3) on each triangle (m, 3)
    (Ericson, Real-Time Collision Detection 5.1.5), returns (n, m, 3)."""
    p = p[:, None, :]
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = np.einsum("mk,nmk->nm", ab, ap), np.einsum("mk,nmk->nm", ac, ap)
    bp, cp = p - b, p - c
    d3, d4 = np.einsum("mk,nmk->nm", ab, bp), np.einsum("mk,nmk->nm", ac, bp)
    d5, d6 = np.einsum("mk,nmk->nm", ab, cp), np.einsum("mk,nmk->nm", ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    denom = va + vb + vc
    with np.errstate(divide="ignore", invalid="ignore"):
        v_face, w_face = vb / denom, vc / denom
        v_ab = d1 / (d1 - d3)
        w_ac = d2 / (d2 - d6)
        w_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
    out = a + v_face[..., None] * ab + w_face[..., None] * ac
    cases = [
        ((vc <= 0) & (d1 >= 0) & (d3 <= 0), a + v_ab[..., None] * ab),
        ((vb <= 0) & (d2 >= 0) & (d6 <= 0), a + w_ac[..., None] * ac),
        ((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0), b + w_bc[..., None] * (c - b)),
        ((d1 <= 0) & (d2 <= 0), np.broadcast_to(a, out.shape)),
        ((d3 >= 0) & (d4 <= d3), np.broadcast_to(b, out.shape)),
        ((d6 >= 0) & (d5 <= d6), np.broadcast_to(c, out.shape)),
    ]
    for cond, value in reversed(cases):   # the vertex regions take precedence, as in Ericson's order
        out = np.where(cond[..., None], value, out)
    return out


def test_nearest_point_attachment_equals_brute_force():
    """A small bone (a slab with a bump) and points around it: the attachment is
    the closest point over all triangles."""
    sp = np.array([1.0, 1.0, 1.0])
    hu = np.full((14, 16, 16), -1000.0, np.float32)
    hu[4:10, 5:11, 3:13] = 1000.0
    hu[6:8, 3:5, 6:9] = 1000.0
    v, t = bone.bone_surface(hu, sp, 300.0, smooth_iterations=5, min_area_mm2=1.0)
    rng = np.random.default_rng(1)
    pts = rng.uniform([0, 0, 0], [15, 15, 13], size=(60, 3))
    got = bone.attach(pts, v, t, max_distance_mm=MAX_MM)
    cand = _closest_on_triangles(pts, v[t[:, 0]], v[t[:, 1]], v[t[:, 2]])
    dist = np.linalg.norm(cand - pts[:, None, :], axis=2)
    best = cand[np.arange(len(pts)), np.argmin(dist, axis=1)]
    np.testing.assert_allclose(got["distance"], dist.min(axis=1), rtol=0, atol=1e-6)
    np.testing.assert_allclose(got["points"], best, rtol=0, atol=1e-5)


def test_attachments_keep_the_order_of_the_skin(phantom_model):
    model, _, _ = phantom_model
    report = bone.attachment_smoothness(model["skin/vertices"], model["skull/vertices"],
                                        model["skull/hit"].astype(bool), model["mesh/triangles"])
    assert report["edges"] > 2000 and report["misses"] == 0
    assert report["reversed_fraction"] == 0.0
    # the distance to bone is 1-Lipschitz: no main-spring length jumps by more than its edge is long
    skin, att = model["skin/vertices"], model["skull/vertices"]
    ev, _ = edges(model["mesh/triangles"])
    length = np.linalg.norm(skin - att, axis=1)
    jump = np.abs(length[ev[:, 0]] - length[ev[:, 1]])
    assert np.all(jump <= np.linalg.norm(skin[ev[:, 0]] - skin[ev[:, 1]], axis=1) + 1e-3)


def test_teeth_are_the_bone_next_to_enamel():
    """A jaw bar with an enamel crown in front and a dense block far behind:
    only bone next to the crown is tooth; the depth limit drops the block."""
    sp = np.array([1.0, 1.0, 1.0])
    hu = np.full((20, 60, 20), -1000.0, np.float32)
    hu[5:15, 4:56, 5:15] = HU["bone"]
    hu[8:12, 4:7, 8:12] = 2500.0          # crown at the front (small y)
    hu[8:12, 50:54, 8:12] = 2500.0        # dense bone far behind
    v, t = bone.bone_surface(hu, sp, 300.0, smooth_iterations=0, min_area_mm2=1.0)
    anterior = np.array([0.0, -1.0, 0.0])
    teeth = bone.tooth_vertices(hu, sp, v, front=(anterior, 20.0), enamel_hu=1900.0, radius_mm=3.0,
                                min_voxels=8)
    assert teeth.any()
    assert np.all(v[teeth, 1] < 12.0)
    assert not np.any(teeth[v[:, 1] > 20.0])
    both = bone.tooth_vertices(hu, sp, v, front=None, enamel_hu=1900.0, radius_mm=3.0, min_voxels=8)
    assert np.any(both[v[:, 1] > 45.0])


def test_teeth_of_the_model_and_their_attachments(phantom_model):
    model, _, _ = phantom_model
    nb = len(model["bone/vertices"])
    assert model["bone/teeth"].shape == (nb,) and not model["bone/teeth"].any()   # the phantom has no enamel
    assert model["skull/teeth"].shape == (len(model["mesh/uv"]),)
    normals = model["skull/normals"]
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-9)
    # the nearest-point spring runs along the bone's normal
    s = model["skin/vertices"] - model["skull/vertices"]
    hit = model["skull/hit"].astype(bool) & (np.linalg.norm(s, axis=1) > 2.0)
    cos = np.einsum("ij,ij->i", s[hit], normals[hit]) / np.linalg.norm(s[hit], axis=1)
    assert np.median(cos) > 0.95


def test_bone_surface_refuses_a_volume_without_bone():
    hu = np.zeros((8, 8, 8), np.float32)
    with pytest.raises(bone.BoneError, match="no voxel above the bone threshold"):
        bone.bone_surface(hu, np.ones(3), 300.0)

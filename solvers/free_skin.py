"""Which skin a plan frees: the one rule of both models (docs/surgery.md).

The plan's bone segments claim the skull attachment points (each point the
first segment containing it); the free region is then, with `[boundary]`
mode "map", the painted texture over (u, v) (red free, blue rigid:
facepetsc.texture), with mode "auto" the skin whose springs reach moving
bone, grown by the plan's `margin_mm`. The surface model solves for that
skin's DOFs; the volumetric model stores the same `/free/vertex`, so the two
are compared on the same vertices.

Under the chin (a `--chart capsule` model) the rule is the same: the
submental skin's springs reach the mandible, so the free region follows the
moving bone under the chin, and the neck stays fixed from `margin_mm` (3-D)
beyond the last skin whose springs reach it (tests/test_neck.py). On the
shipped CT that skin ends at z = 209 mm in front and the scan at 224 mm,
inside the plan's 20 mm margin: the whole neck the mesh holds is free there,
held by its own springs to the fixed hyoid and spine.
"""
import numpy as np
from scipy.spatial import cKDTree

from facepetsc import texture

from .maps import read_map

__all__ = ["skull_segments", "moving_attachments", "free_vertices", "surface_free_vertices"]


def skull_segments(plan, skull, hit, skull_label=None):
    """(nv,) int64: the plan segment of each skull attachment point (the first one
    containing it), -1 where none does or the skin vertex's ray hit no skull.

    Args:
        plan: the Plan.
        skull: (nv, 3) the attachment points; hit: (nv,) bool, those that are bone.
        skull_label: (nv,) the model's label map at them (segments naming a label), or None.
    """
    member = np.full(len(skull), -1, dtype=np.int64)
    for s, seg in enumerate(plan.segments):
        member[seg.contains(skull, skull_label) & hit & (member < 0)] = s
    return member


def moving_attachments(plan, member):
    """(nv,) bool: the attachment points of the segments that move."""
    return np.isin(member, [s for s, seg in enumerate(plan.segments) if seg.moves()])


def free_vertices(plan, uv, skin, springs, moving_skull):
    """(nv,) bool: the skin vertices the plan frees.

    Args:
        plan: the Plan (its `[boundary]`).
        uv: (nv, 2) the vertices' (u, v), where a painted map is read.
        skin: (nv, 3) the skin vertices.
        springs: (skin vertex, skull vertex, stiffness) per spring, the model's `/springs/*`.
        moving_skull: (nv,) bool, the attachment points on moving bone (moving_attachments).
    """
    b = plan.boundary
    if b.mode == "map":
        return texture.free_from_rgb(read_map(plan.resolve(b.map), "boundary map"), uv)
    si, sj, sc = springs
    reach = np.zeros(len(skin), dtype=bool)
    reach[si[moving_skull[sj] & (sc > 0)]] = True
    if not reach.any():
        return reach  # nothing moves: nothing is free
    dist, _ = cKDTree(skin[reach]).query(skin, distance_upper_bound=b.margin_mm + 1e-9)
    return np.isfinite(dist)


def surface_free_vertices(model, plan):
    """(nv,) bool: the skin the surface model frees for this plan, from a model
    (schema.read_model's dict): free_vertices on its skin, springs and skull."""
    skull = np.asarray(model["skull/vertices"], dtype=float)
    hit = np.asarray(model.get("skull/hit", np.ones(len(skull))), dtype=bool)
    moving = moving_attachments(plan, skull_segments(plan, skull, hit, model.get("skull/label")))
    springs = (np.asarray(model["springs/skin_vertex"], dtype=np.int64),
               np.asarray(model["springs/skull_vertex"], dtype=np.int64),
               np.asarray(model["springs/stiffness"], dtype=float))
    return free_vertices(plan, np.asarray(model["mesh/uv"], dtype=float),
                         np.asarray(model["skin/vertices"], dtype=float), springs, moving)

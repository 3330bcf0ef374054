"""`facepetsc export --format glb|vtp`: skin and bone, before and after, with fields.

Each surface is one file (`<prefix>_skin_before.vtp`, `_skin_after`,
`_bone_before`, `_bone_after`), vertices in mm in the result's coordinates
(root attribute `coordinate_frame`: "LPS" patient coordinates or
"CT-index-mm"). Point fields:

- skin: `displacement_mm` (vector), `signed_distance_mm` (of the after skin
  from the before skin, positive = outward/forward), `free` (1 = non-rigid);
- bone: `displacement_mm`, `segment` (plan segment index, -1 fixed).

VTP (VTK XML PolyData) carries the coordinate frame and the step as field
data. glTF binary (.glb) carries the fields as custom vertex attributes
(`_DISPLACEMENT_MM` …, glTF's convention for application data); its node
transform turns mm in the file's frame into glTF's viewer frame (metres,
+X the patient's left, +Y superior, +Z anterior: a rotation, never a
mirror), so a glTF viewer shows the face upright, facing you, while the
vertex data stay the result's own numbers.
"""
import os

import numpy as np

from facepetsc.errors import InputError
from facepetsc.log import get_logger
from facepetsc.schema import atomic_path

from .step import as_result
from .views import polydata, signed_distance

log = get_logger(__name__)

FORMATS_3D = ("glb", "vtp")


def surfaces(result):
    """{name: (points, triangles, {field: values})} of one loaded step (step.Result), plus info."""
    before, tri, disp, after = result.skin_before, result.triangles, result.displacement, result.skin_after
    sd = signed_distance(before, tri, after)
    free = result.free
    skin_fields = {"displacement_mm": disp, "signed_distance_mm": sd,
                   "free": (free if free is not None else np.ones(len(before), bool)).astype(np.uint8)}
    out = {"skin_before": (before, tri, skin_fields), "skin_after": (after, tri, skin_fields)}
    bone = result.shown_bone   # the display mesh unless the result was loaded with full_bone
    if bone is not None:
        fields = {"displacement_mm": bone.moved - bone.vertices,
                  "segment": bone.segment if bone.segment is not None else np.full(len(bone.vertices), -1, np.int64)}
        out["bone_before"] = (bone.vertices, bone.triangles, fields)
        out["bone_after"] = (bone.moved, bone.triangles, fields)
    info = {"step": result.step, "frame": result.frame, "coordinate_frame": result.coordinate_frame,
            "bone": bone is not None}
    return out, info


def gltf_transform(frame):
    """4x4: mm in the file's frame -> glTF metres, +X the patient's left, +Y superior, +Z anterior.

    glTF is right-handed with +Y up and the asset's front towards +Z, so +X is
    Y x Z = superior x anterior, the patient's left (the frame's `lateral`,
    anterior x superior, is the patient's right). A scaled rotation, never a
    mirror (determinant > 0): a mirrored face swaps the sides of an asymmetry."""
    ant, sup, _ = frame
    T = np.eye(4)
    T[:3, :3] = 0.001 * np.stack([np.cross(sup, ant), sup, ant])
    return T


def _write_vtp(target, points, triangles, fields, info):
    mesh = polydata(points, triangles, **fields)
    mesh.field_data["coordinate_frame"] = np.array([info["coordinate_frame"][0]])
    mesh.field_data["coordinate_frame_description"] = np.array([info["coordinate_frame"][1]])
    mesh.field_data["step"] = np.array([info["step"]])
    with atomic_path(target) as tmp:
        mesh.save(tmp + ".vtp", binary=True)
        os.replace(tmp + ".vtp", tmp)


def _write_glb(target, points, triangles, fields, info):
    import trimesh
    attrs = {}
    for name, values in fields.items():
        attrs[name.upper()] = np.ascontiguousarray(np.asarray(values, dtype=np.float32))
    mesh = trimesh.Trimesh(np.asarray(points, float), np.asarray(triangles), process=False,
                           vertex_attributes=attrs)
    scene = trimesh.Scene()
    scene.add_geometry(mesh, node_name=os.path.splitext(os.path.basename(target))[0],
                       transform=gltf_transform(info["frame"]))
    data = scene.export(file_type="glb")
    from facepetsc.schema import atomic_write_bytes
    atomic_write_bytes(target, data)


def export_3d(source, fmt, step=None, out=None, bone=True):
    """Write skin (and bone) before/after as glb or vtp; returns {key: path}. source: a result
    path (step: 1-based, default the last) or a loaded step.Result."""
    fmt = str(fmt).lower()
    if fmt not in FORMATS_3D:
        raise InputError(f"--format {fmt!r}: choose one of {', '.join(FORMATS_3D)}")
    result = as_result(source, step)
    path = result.path
    meshes, info = surfaces(result)
    if bone and not info["bone"]:
        log.info("%s holds no bone surface: skin only", path)
    stem = os.path.splitext(os.path.basename(path))[0]
    if out is None:
        prefix = os.path.splitext(path)[0]
    elif os.path.isdir(out) or str(out).endswith(os.sep):
        prefix = os.path.join(out, stem)
    else:
        prefix = os.fspath(out)        # the same rule as export.export_prefix (export imports this module)
    writer = _write_vtp if fmt == "vtp" else _write_glb
    paths = {}
    for key, (pts, tri, fields) in meshes.items():
        if key.startswith("bone") and not bone:
            continue
        target = f"{prefix}_{key}.{fmt}"
        writer(target, pts, tri, fields, info)
        log.info("wrote %s (%d vertices, %d triangles)", target, len(pts), len(tri))
        paths[key] = target
    return paths

"""`facepetsc export`: skin (and skull) before and after as PLY (binary), OBJ (text)
or STL (binary), single precision, the result's triangles; as glTF binary or
VTP with the displacement and signed distance as fields (outputs/mesh3d.py).

With --skull: the bone surface when the result holds it (`/bone`), else
the spring attachment points on the skin's triangles."""
from __future__ import annotations

import os
import struct

import numpy as np

from facepetsc.errors import InputError
from facepetsc.log import get_logger
from facepetsc.schema import atomic_write_bytes

from .mesh3d import FORMATS_3D, export_3d
from .step import Result, as_result

log = get_logger(__name__)

MESH_FORMATS = ("ply", "obj", "stl")
FORMATS = MESH_FORMATS + FORMATS_3D


def mesh_bytes(fmt, points, triangles, comment="", scalars=None):
    """The file content of a triangle mesh in `fmt` (single precision)."""
    pts = np.asarray(points, dtype="<f4")
    tri = np.asarray(triangles, dtype=np.int64)
    comment = " ".join(comment.split())
    if fmt == "ply":
        head = ["ply", "format binary_little_endian 1.0", f"comment {comment}" if comment else None,
                "comment quality = |displacement| in mm" if scalars is not None else None,
                f"element vertex {len(pts)}", "property float x", "property float y", "property float z"]
        vdtype = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
        if scalars is not None:
            # "quality": the per-vertex scalar MeshLab and CloudCompare show
            head.append("property float quality")
            vdtype.append(("quality", "<f4"))
        head += [f"element face {len(tri)}", "property list uchar int vertex_indices", "end_header"]
        v = np.empty(len(pts), dtype=vdtype)
        v["x"], v["y"], v["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
        if scalars is not None:
            v["quality"] = scalars
        f = np.empty(len(tri), dtype=[("n", "u1"), ("i", "<i4", 3)])
        f["n"], f["i"] = 3, tri
        return ("\n".join(x for x in head if x is not None) + "\n").encode() + v.tobytes() + f.tobytes()
    if fmt == "obj":
        lines = [f"# {comment}"] if comment else []
        lines.append(f"# {len(pts)} vertices, {len(tri)} triangles, mm")
        body = "\n".join(lines) + "\n"
        body += "".join(f"v {x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in pts.astype(float))
        body += "".join(f"f {a} {b} {c}\n" for a, b, c in tri + 1)
        return body.encode()
    if fmt == "stl":
        p = pts.astype(float)[tri]                                    # (nt, 3, 3)
        n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
        norm = np.linalg.norm(n, axis=1, keepdims=True)
        n = np.divide(n, norm, out=np.zeros_like(n), where=norm > 0)
        rec = np.zeros(len(tri), dtype=[("n", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")])
        rec["n"], rec["v"] = n, p
        header = (comment or "facepetsc").encode("ascii", "replace")[:80].ljust(80, b" ")
        if header.lower().startswith(b"solid"):         # some readers take "solid" for ASCII STL
            header = b"facepetsc " + header[:70]
        return header + struct.pack("<I", len(tri)) + rec.tobytes()
    raise InputError(f"--format {fmt!r}: choose one of {', '.join(MESH_FORMATS)}")


def export_prefix(path, out):
    """The file-name prefix: DIR/<result name> for a folder, the --out text, or the result's path."""
    stem = os.path.splitext(os.path.basename(os.fspath(path)))[0]
    if out is None:
        return os.path.splitext(os.fspath(path))[0]
    if os.path.isdir(out) or str(out).endswith(os.sep):
        return os.path.join(out, stem)
    return os.fspath(out)


def export_paths(path, out, fmt, skull=False, bone=False):
    """{key: file path} for skin_before, skin_after (+ bone_* or skull_*)."""
    prefix = export_prefix(path, out)
    keys = ["skin_before", "skin_after"]
    if skull:
        keys += ["bone_before", "bone_after"] if bone else ["skull_before", "skull_after"]
    return {k: f"{prefix}_{k}.{fmt}" for k in keys}


def export_result(source: str | os.PathLike | Result, fmt: str, step: int | None = None, out: str | None = None,
                  skull: bool = False) -> dict[str, str]:
    """Write the meshes; returns {key: path}. source: a result path (step: 1-based, default the
    last) or a loaded step.Result."""
    fmt = str(fmt).lower()
    if fmt not in FORMATS:
        raise InputError(f"--format {fmt!r}: choose one of {', '.join(FORMATS)}")
    if fmt in FORMATS_3D:
        return export_3d(source, fmt, step=step, out=out, bone=skull)
    result = as_result(source, step, skull=skull)
    meshes = {"skin_before": (result.skin_before, result.triangles),
              "skin_after": (result.skin_after, result.triangles)}
    if skull:
        kind, before, after, triangles, _ = result.skull_meshes()
        meshes[f"{kind}_before"] = (before, triangles)
        meshes[f"{kind}_after"] = (after, triangles)
    paths = export_paths(result.path, out, fmt, skull, bone=result.bone is not None)
    dmag = np.linalg.norm(result.displacement, axis=1)
    base = os.path.basename(result.path)
    frame_name, frame_words = result.coordinate_frame
    for key, target in paths.items():
        surface, when = key.split("_")
        label = "initial" if when == "before" else f"step {result.step}"
        # the frame's name early: an STL header keeps 80 characters
        comment = (f"facepetsc {surface} {when} surgery ({label}), {frame_name} mm, from {base}; "
                   f"coordinates {frame_name}: {frame_words}")
        scalars = dmag if (fmt == "ply" and key == "skin_after") else None
        points, tri = meshes[key]
        atomic_write_bytes(target, mesh_bytes(fmt, points, tri, comment, scalars))
        log.info("wrote %s (%d vertices, %d triangles)", target, len(points), len(tri))
    return paths

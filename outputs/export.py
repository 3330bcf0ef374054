"""`facepetsc export`: skin (and skull) before and after as PLY (binary), OBJ (text)
or STL (binary), single precision, the result's triangles."""
from __future__ import annotations

import os
import struct

import numpy as np

from facepetsc.errors import InputError
from facepetsc.log import get_logger
from facepetsc.schema import atomic_write_bytes

from .step import load_step

log = get_logger(__name__)

FORMATS = ("ply", "obj", "stl")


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
    raise InputError(f"--format {fmt!r}: choose one of {', '.join(FORMATS)}")


def export_paths(path, out, fmt, skull=False):
    """{key: file path} for skin_before, skin_after (+ skull_before, skull_after)."""
    stem = os.path.splitext(os.path.basename(os.fspath(path)))[0]
    if out is None:
        prefix = os.path.splitext(os.fspath(path))[0]
    elif os.path.isdir(out) or str(out).endswith(os.sep):
        prefix = os.path.join(out, stem)
    else:
        prefix = os.fspath(out)
    keys = ["skin_before", "skin_after"] + (["skull_before", "skull_after"] if skull else [])
    return {k: f"{prefix}_{k}.{fmt}" for k in keys}


def export_result(path: str | os.PathLike, fmt: str, step: int | None = None, out: str | None = None,
                  skull: bool = False) -> dict[str, str]:
    """Write the meshes; returns {key: path}."""
    fmt = str(fmt).lower()
    if fmt not in FORMATS:
        raise InputError(f"--format {fmt!r}: choose one of {', '.join(FORMATS)}")
    data = load_step(path, step, skull=skull)
    paths = export_paths(path, out, fmt, skull)
    dmag = np.linalg.norm(data["displacement"], axis=1)
    base = os.path.basename(os.fspath(path))
    for key, target in paths.items():
        surface, when = key.split("_")
        label = "initial" if when == "before" else f"step {data['step']}"
        comment = f"facepetsc {surface} {when} surgery ({label}) from {base}, mm, CT coordinates"
        scalars = dmag if (fmt == "ply" and key == "skin_after") else None
        atomic_write_bytes(target, mesh_bytes(fmt, data[key], data["triangles"], comment, scalars))
        log.info("wrote %s (%d vertices, %d triangles)", target, len(data[key]), len(data["triangles"]))
    return paths

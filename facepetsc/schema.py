"""The HDF5 contract between preprocess and solvers (see docs/schema.md).

Both halves use these helpers: names and version live here, nowhere else.
"""
from __future__ import annotations

import contextlib
import datetime
import hashlib
import json
import os
import shutil
import sys
from typing import Any, Iterator

import h5py
import numpy as np

from . import __version__
from .errors import InputError

MODEL_FORMAT = "facepetsc-model"
RESULT_FORMAT = "facepetsc-result"
BASIS_FORMAT = "facepetsc-basis"   # facepetsc basis (solvers/surface/basis.py; docs/schema.md, "basis.h5")
FORMAT_VERSION = 1

# dataset name -> (units, description); the writer refuses unknown names so the
# schema document and the code cannot drift apart silently.
MODEL_DATASETS = {
    "mesh/uv": ("mm", "parameter coordinates (u = R*theta, v = z) of the skin vertices"),
    "mesh/triangles": ("1", "vertex indices, counter-clockwise in (u, v)"),
    "skin/vertices": ("mm", "skin points x_s in the file's coordinate frame (x, y, z)"),
    "skin/normals": ("1", "outward unit vertex normals"),
    "skull/vertices": ("mm", "main-spring attachment x_b of each skin vertex: its nearest point on the bone surface"),
    "skull/hit": ("1", "1 where bone lies within the maximum spring length, 0 for a miss"),
    "skull/normals": ("1", "outward unit normal of the bone surface at each attachment"),
    "skull/teeth": ("1", "1 where the attachment lies on a tooth (the tissue there may slide)"),
    "bone/vertices": ("mm", "bone surface (flying edges of the bone threshold, smoothed) vertices"),
    "bone/triangles": ("1", "bone surface triangles (indices into bone/vertices), normals out of the bone"),
    "bone/teeth": ("1", "1 where the bone vertex is tooth (within a few mm of enamel)"),
    "springs/skin_vertex": ("1", "skin end i of each spring"),
    "springs/skull_vertex": ("1", "skull end j of each spring (index into skull/vertices)"),
    "springs/stiffness": ("relative", "series stiffness c_k of each spring through the soft tissue up to the "
                                      "bone entry; 0 for a miss"),
    "springs/length": ("mm", "length l_k of each spring from the skin to the bone entry"),
    "range/theta": ("rad", "ray angles of the range maps"),
    "range/z": ("mm", "z of the range-map rows"),
    "range/skin": ("mm", "skin range r(theta, z) after spike filtering"),
    "tissue/names": ("1", "tissue class names"),
    "tissue/stiffness": ("relative", "spring stiffness per tissue class"),
    "tissue/thresholds": ("HU", "upper intensity bound of each class but the last"),
    "tissue/labels": ("1", "tissue class per CT voxel (z, y, x): index into tissue/names"),
    "labels/volume": ("1", "the --labels map on the CT grid (z, y, x; ct_affine): 0 none, N > 0 label N"),
    "skull/label": ("1", "label of the labelled voxel nearest each attachment point (0: none within reach)"),
    "bone/label": ("1", "label of the labelled voxel nearest each bone surface vertex (0: none within reach)"),
    "bone/part": ("1", "the bone part of each bone surface vertex: 0 none, 1 skull (cranium, maxilla, spine), "
                       "2 mandible, 3 other bone (hyoid, loose fragments); preprocess/bone_landmarks.py"),
    "bone/part_voxels": ("1", "the bone part per CT voxel (z, y, x; ct_affine): that of the nearest bone voxel "
                              "within 4 mm, 0 beyond; plan segments' `part` reads it"),
    "landmarks/bone_names": ("1", "the bone landmarks' names (docs/landmarks.md)"),
    "landmarks/bone_positions": ("mm", "each bone landmark's position (NaN: not found)"),
    "landmarks/bone_confidence": ("1", "each bone landmark's confidence in [0, 1] (0: not found)"),
    "landmarks/bone_status": ("1", "'ok', or 'not found: ' and the reason"),
}
# Datasets holding positions and directions: written in the file's coordinate frame (root attribute
# coordinate_frame; docs/schema.md), mapped there from preprocess's internal frame on writing.
# basis.h5 (`facepetsc basis`): the response basis of a plan's segments (docs/schema.md)
# the nonlinear volume model's contact nodes (`--teeth contact`, `--lips slit`), in /volume
# (solvers/volume/simulate.py writes them when there is contact; docs/schema.md)
CONTACT_DATASETS = {
    "contact_node": ("1", "(n, 3) node (k, j, i) of each contact node of the voxel grid"),
    "contact_kind": ("1", "1: tissue node on teeth (--teeth contact), 2: a node of the lip slit (--lips slit) and "
                          "its copy"),
    "contact_gap": ("mm", "normal gap of the last step: teeth n.(u - u_bone), n out of the bone; slit "
                          "e_z.(u_copy - u_node); < 0 in contact (the penalty's penetration), > 0 separated"),
    "contact_pressure": ("relative", "normal contact pressure of the last step, the penalty force over the "
                                     "node's voxel face (voxel_mm^2), Young's modulus units; 0 where separated"),
    "slit_displacement": ("mm", "(n_slit, 3) displacement of the slit nodes' copies (the +z side's elements, "
                                "the lower lip), grid frame, in contact_node's order of kind 2"),
}
BASIS_DATASETS = {
    "mesh/uv": ("mm", "parameter coordinates of the skin vertices"),
    "mesh/triangles": ("1", "skin triangles: vertex indices, counter-clockwise in (u, v)"),
    "initial/skin": ("mm", "skin vertex positions before surgery"),
    "initial/skull": ("mm", "skull attachment points before surgery"),
    "initial/dofs": ("mm", "initial DOF vector a_init, columns x, y, z"),
    "free/vertex": ("1", "1 where the vertex has free DOFs in the basis (its free region)"),
    "bone/vertices": ("mm", "bone surface vertices before surgery (copied from model.h5)"),
    "bone/triangles": ("1", "bone surface triangles (indices into bone/vertices)"),
    "bone/teeth": ("1", "1 where the bone vertex is tooth"),
    "bone/segment": ("1", "index of the plan segment that carries the bone vertex, -1 = fixed bone"),
    "basis/segment_names": ("1", "(nseg,) the segments the basis covers (the basis plan's moving segments)"),
    "basis/segment_index": ("1", "(nseg,) each basis segment's place in the basis plan's [[segment]] list"),
    "basis/centers": ("mm", "(nseg, 3) each segment's centre c (mean of its attachment points): "
                            "T(p) - p = E (p - c) + t'"),
    "basis/member": ("1", "(nv,) the basis segment carrying each skull attachment point, -1 none"),
    "basis/dofs": ("mm", "(nseg, 12, ndof, 3) the DOF displacement of each unit coefficient: "
                         "E[0,0], E[0,1], ..., E[2,2], t'[0], t'[1], t'[2]"),
}

MODEL_POSITIONS = ("skin/vertices", "skull/vertices", "bone/vertices", "landmarks/bone_positions")
# root attributes of the clinical frame (preprocess/clinical_frame.py), in the file's frame like the positions
CLINICAL_FRAME_ATTRS = ("clinical_origin_mm", "clinical_anterior", "clinical_superior", "clinical_left",
                        "clinical_frame_source", "mid_sagittal_point_mm", "mid_sagittal_normal", "mid_sagittal_rms_mm")
MODEL_DIRECTIONS = ("skin/normals", "skull/normals", "bone/normals")
# the root attribute coordinate_frame's values, in words a file of another tool can carry (docs/schema.md)
COORDINATE_FRAMES = {
    "LPS": "the scanner's patient coordinates in mm (+x the patient's left, +y posterior, +z superior)",
    "CT-index-mm": "mm along the CT's index axes (x = column, y = row, z = slice, each times its spacing; "
                   "origin at voxel (0, 0, 0))",
}
DEFAULT_COORDINATE_FRAME = "CT-index-mm"   # files written before the attribute existed


def coordinate_frame(attrs: Any) -> tuple[str, str]:
    """(name, words) of a file's coordinate frame from its root attributes."""
    name = attrs.get("coordinate_frame", DEFAULT_COORDINATE_FRAME)
    name = name.decode() if isinstance(name, bytes) else str(name)
    return name, COORDINATE_FRAMES.get(name, f"{name} (a frame this version does not describe)")


MODEL_REQUIRED = ["mesh/uv", "mesh/triangles", "skin/vertices", "skull/vertices",
                  "springs/skin_vertex", "springs/skull_vertex", "springs/stiffness"]


class SchemaError(InputError):
    """A file does not follow docs/schema.md."""


def software_versions():
    """Versions of the libraries that shaped a file, as a dict."""
    versions = {"python": sys.version.split()[0], "numpy": np.__version__, "facepetsc": __version__}
    for name in ("h5py", "cv2", "petsc4py", "mpi4py", "pydicom"):
        mod = sys.modules.get(name)
        if mod is not None:
            versions[name] = getattr(mod, "__version__", "unknown")
    return versions


def sha256_file(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(chunk), b""):
            h.update(block)
    return h.hexdigest()


def write_root_attrs(h5: h5py.File, fmt: str, parameters: Any, **extra: Any) -> None:
    """Common root attributes: format, version, time, software, parameters."""
    h5.attrs["format"] = fmt
    h5.attrs["format_version"] = FORMAT_VERSION
    h5.attrs["created"] = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    h5.attrs["software"] = json.dumps(software_versions())
    h5.attrs["parameters"] = json.dumps(parameters, default=_json_default, sort_keys=True)
    for key, value in extra.items():
        h5.attrs[key] = value


def _json_default(obj):
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    return str(obj)


def write_dataset(h5: h5py.Group, name: str, data: Any, units: str | None = None,
                  description: str | None = None, table: dict = MODEL_DATASETS, data_options: dict | None = None,
                  **attrs: Any) -> h5py.Dataset:
    """Create dataset `name` with its units and description attributes.

    data_options: extra h5py create_dataset arguments (compression, chunks)."""
    if name in table:
        units = units if units is not None else table[name][0]
        description = description if description is not None else table[name][1]
    if units is None or description is None:
        raise SchemaError(f"dataset {name!r} is not in the schema and has no units/description")
    data = np.asarray(data)
    if data.dtype.kind == "U":
        dset = h5.create_dataset(name, data=data.astype(object), dtype=h5py.string_dtype())
    else:
        dset = h5.create_dataset(name, data=data, **(data_options or {}))
    dset.attrs["units"] = units
    dset.attrs["description"] = description
    for key, value in attrs.items():
        dset.attrs[key] = value
    return dset


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[str]:
    """Yield a temporary path next to `path`; rename onto it only on success.

    The one atomic-write helper: the caller writes a file (or creates a
    directory) at the temporary path; on an error nothing is left behind and
    an existing `path` is untouched. An existing empty directory at `path`
    is replaced by a written directory. The folder must exist: it is never
    created (facepetsc.paths, the output policy)."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    tmp = os.path.join(folder, f".{os.path.basename(os.path.abspath(path))}.tmp{os.getpid()}")
    try:
        yield tmp
        if os.path.isdir(tmp) and os.path.isdir(path):
            os.rmdir(path)
        os.replace(tmp, path)
    finally:
        if os.path.isdir(tmp):
            shutil.rmtree(tmp)
        elif os.path.exists(tmp):
            os.remove(tmp)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write `data` to `path` atomically (atomic_path)."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def check_format(h5: h5py.File, fmt: str, path: str = "file") -> None:
    """Raise SchemaError unless `h5` is a `fmt` file of a version we read."""
    got = h5.attrs.get("format")
    if isinstance(got, bytes):
        got = got.decode()
    if got != fmt:
        raise SchemaError(f"{path}: not a {fmt} file (format attribute is {got!r})")
    version = int(h5.attrs.get("format_version", -1))
    if version != FORMAT_VERSION:
        raise SchemaError(f"{path}: format_version {version}, this facepetsc reads {FORMAT_VERSION}")


def open_h5(path: str | os.PathLike) -> h5py.File:
    """h5py.File(path, 'r'), with a clear InputError for a missing or non-HDF5 file."""
    if not os.path.exists(path):
        raise InputError(f"{path}: no such file")
    try:
        return h5py.File(path, "r")
    except OSError as exc:
        raise InputError(f"{path}: not a readable HDF5 file ({exc})") from None


def read_model(path: str | os.PathLike) -> dict[str, Any]:
    """Read a model.h5 into a dict of arrays (+ 'attrs', 'range_attrs'), validated."""
    with open_h5(path) as h5:
        check_format(h5, MODEL_FORMAT, path)
        missing = [name for name in MODEL_REQUIRED if name not in h5]
        if missing:
            raise SchemaError(f"{path}: missing datasets {missing}")
        model = {name: h5[name][()] for name in MODEL_DATASETS if name in h5}
        model["attrs"] = dict(h5.attrs)
        model["range_attrs"] = dict(h5["range"].attrs) if "range" in h5 else {}
        model["mesh_attrs"] = dict(h5["mesh"].attrs)
    nv = model["mesh/uv"].shape[0]
    tri = model["mesh/triangles"]
    if tri.ndim != 2 or tri.shape[1] != 3 or tri.min() < 0 or tri.max() >= nv:
        raise SchemaError(f"{path}: mesh/triangles must be (nt, 3) indices into {nv} vertices")
    for name in ("skin/vertices", "skull/vertices"):
        if model[name].shape != (nv, 3):
            raise SchemaError(f"{path}: {name} has shape {model[name].shape}, expected ({nv}, 3)")
    if "bone/triangles" in model:
        nb, bt = len(model.get("bone/vertices", ())), model["bone/triangles"]
        if bt.ndim != 2 or bt.shape[1] != 3 or (bt.size and (bt.min() < 0 or bt.max() >= nb)):
            raise SchemaError(f"{path}: bone/triangles must be (mb, 3) indices into {nb} bone vertices")
    return model


def clinical_frame(attrs: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, str]:
    """(origin, anterior, superior, left, source) of a model's or result's clinical frame (root attributes
    CLINICAL_FRAME_ATTRS; preprocess/clinical_frame.py). A file without them (written before they existed, or
    by hand) gets its `anterior`/`superior` (the npz convention -y, -z when absent), left = superior x
    anterior, origin 0, said in `source`."""
    def vec(name, default):
        v = np.asarray(attrs.get(name, default), float).ravel()
        if v.shape != (3,) or not np.all(np.isfinite(v)):
            raise SchemaError(f"root attribute {name} must be a finite 3-vector")
        return v
    if "clinical_anterior" in attrs:
        src = attrs.get("clinical_frame_source", "")
        src = src.decode() if isinstance(src, bytes) else str(src)
        a, s, lf = (vec(f"clinical_{n}", None) for n in ("anterior", "superior", "left"))
        return vec("clinical_origin_mm", (0.0, 0.0, 0.0)), a, s, lf, src
    a = vec("anterior", (0.0, -1.0, 0.0))
    a = a / np.linalg.norm(a)
    s = vec("superior", (0.0, 0.0, -1.0))
    s = s - (s @ a) * a
    s = s / np.linalg.norm(s)
    return np.zeros(3), a, s, np.cross(s, a), "the file's anterior/superior (no clinical frame stored)"

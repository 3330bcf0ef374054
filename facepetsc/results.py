"""result.h5: written step by step by `facepetsc simulate`, read through ResultFile.

Layout in docs/schema.md. While a run is going the file is `<out>.partial`;
each finished step is flushed before the next starts, so `--resume` can go on
from the last one; the file is closed and then renamed to its final name only
when the last step is written. An XDMF file beside it lets ParaView open the
steps (written once, at the end: rewriting it every step made output quadratic
in the step count). A live run holds an exclusive lock on `<out>.lock`
(OutputLock): a second run on the same `--out` is refused, never interleaved.

Conventions shared by every model (surface and volume): root attribute
`model` ("surface" or "volume"), `/free/vertex` always, per step
`displacement` (nv, 3) always; the C1 DOF vector `dofs` only for the surface
model. A step's skin positions are initial skin + displacement (not stored).
The volume model adds the group `/volume` (ResultWriter.write_volume), its
voxel grid, with `<out>_volume.xdmf` beside the result.
"""
from __future__ import annotations

import fcntl
import html
import json
import os
import socket
import weakref
from typing import Any, Mapping

import h5py
import numpy as np

from .element import ELEMENTS
from .errors import InputError
from .schema import (
    RESULT_FORMAT,
    atomic_write_text,
    check_format,
    coordinate_frame,
    open_h5,
    write_dataset,
    write_root_attrs,
)

MODEL_KINDS = ("surface", "volume")

RESULT_DATASETS = {
    "mesh/uv": ("mm", "parameter coordinates of the skin vertices (surface model)"),
    "mesh/triangles": ("1", "skin triangles: vertex indices, counter-clockwise in (u, v)"),
    "initial/skin": ("mm", "skin vertex positions before surgery"),
    "initial/skull": ("mm", "skull attachment points before surgery"),
    "initial/dofs": ("mm", "initial DOF vector a_init, columns x, y, z (surface model)"),
    "free/vertex": ("1", "1 where the vertex has free DOFs (non-rigid)"),
    "bone/vertices": ("mm", "bone surface vertices before surgery (model.h5's: an external link to its "
                            "/bone/vertices when the run could reference it, else a copy)"),
    "bone/triangles": ("1", "bone surface triangles (indices into bone/vertices; linked like bone/vertices)"),
    "bone/teeth": ("1", "1 where the bone vertex is tooth"),
    "bone/segment": ("1", "index of the plan segment that carries the bone vertex, -1 = fixed bone"),
}
STEP_DATASETS = {
    "displacement": ("mm", "skin vertex displacement from the initial skin"),
    "skull": ("mm", "moved skull attachment points"),
    "dofs": ("mm", "C1 DOF vector after this step, columns x, y, z (surface model)"),
    "segment_transforms": ("mm", "(nseg, 4, 4) rigid transform of each plan segment at this step: a bone "
                                 "vertex of segment s moves to (T[s] @ (vertex, 1))[:3]"),
    "newton_history": ("1", "(n, 4) the step's Newton iterations (volume model, --material neo-hookean): per row "
                            "the fraction of the plan its load increment goes to, the iteration (0: the predictor), "
                            "the residual norm, 1 if that increment converged (0: it was cut)"),
}

# /band (simulate --band N, solvers/surface/band.py): the prediction band, per skin vertex
BAND_DATASETS = {
    "band/radius_90": ("mm", "per skin vertex: the 90th percentile over the band's members of |u_member - u_default|"),
    "band/radius_90_total": ("mm", "per skin vertex: sqrt(radius_90^2 + d^2), d the stated model-discrepancy term "
                                   "(attribute model_discrepancy_mm; docs/planning.md, Calibration)"),
    "band/p05": ("mm", "per skin vertex and component: the 5th percentile of the members' displacement"),
    "band/p95": ("mm", "per skin vertex and component: the 95th percentile of the members' displacement"),
    "band/std": ("mm", "per skin vertex and component: the standard deviation of the members' displacement"),
    "band/default": ("mm", "the default member's displacement u_default (the plan's parameters, on one rank group)"),
    "band/members": ("mm", "(N, nv, 3) float32: each member's skin displacement (the landmark intervals)"),
}

# model.h5 root attributes a result carries over (the anatomical and coordinate frame)
FRAME_ATTRS = ("anterior", "superior", "coordinate_frame", "ct_affine")
# the volume model's /volume group: its voxel grid (units, meaning, stored type)
VOLUME_DATASETS = {
    "labels": ("1", "tissue class per voxel (label_names), after coarsening", np.uint8),
    "element": ("1", "1 where the voxel is a tissue element of the model", np.uint8),
    "young": ("relative", "Young's modulus per voxel (0: no element)", np.float32),
    "displacement": ("mm", "node displacement of the last step, grid frame", np.float32),
    "prescribed": ("1", "1 where the node's displacement is prescribed", np.uint8),
    "carries": ("1", "1 where the node touches tissue or bone (interpolation weights)", np.uint8),
    "green_strain": ("1", "(nez, ney, nex, 6) Green-Lagrange strain E = (F^T F - I)/2 of the last step per "
                          "element, mean of its 2x2x2 Gauss points; xx yy zz xy yz zx (tensor components), grid "
                          "frame; 0 where no element", np.float32),
    "jacobian": ("1", "volume ratio J per element of the last step (its mean of det F); 1 where no element",
                 np.float32),
}
VOLUME_ATTRS = ("origin_mm", "voxel_mm", "rotation", "translation_mm", "label_names")
VOLUME_DESCRIPTION = ("voxel grid of the volumetric model, in the CT's index-aligned frame "
                      "q = R^T (p - t): node (k, j, i) at origin + (i, j, k) * voxel_mm")
# the bone surface's datasets a result references in its model (external links) rather than copies
BONE_LINKED = ("bone/vertices", "bone/triangles")
# the per-vertex bone datasets a result stores itself (small once compressed: runs of one value)
BONE_STORAGE = {"chunks": True, "compression": "gzip", "compression_opts": 1, "shuffle": True}
VOLUME_STORAGE = {"chunks": True, "compression": "gzip", "compression_opts": 4, "shuffle": True}


def partial_path(path: str | os.PathLike) -> str:
    return os.fspath(path) + ".partial"


def xdmf_paths(path: str | os.PathLike, model: str = "surface") -> list[str]:
    """The XDMF files written beside a result: `<stem>.xdmf` (the skin's steps) and,
    for the volume model, `<stem>_volume.xdmf` (its voxel grid)."""
    stem = os.path.splitext(os.fspath(path))[0]
    return [stem + ".xdmf"] + ([stem + "_volume.xdmf"] if model == "volume" else [])


def step_name(k: int) -> str:
    return f"steps/{k:04d}"


# writers and locks of this process, closed by close_open_writers() before an abort
_OPEN = weakref.WeakSet()


def close_open_writers() -> None:
    """Close every open result file and release every output lock of this process
    (the CLI calls it before MPI_Abort: the `.partial` stays consistent, resumable)."""
    for obj in list(_OPEN):
        try:
            obj.close()
        except Exception:  # pragma: no cover - best effort on the way out
            pass


class OutputLock:
    """Exclusive lock (flock) on `<out>.lock` for the life of a run; the lock file
    holds the owner's pid and host. The kernel drops the lock when the process
    dies, so a killed run never blocks the next one."""

    def __init__(self, out: str | os.PathLike):
        self.out = os.fspath(out)
        self.path = self.out + ".lock"
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                holder = os.pread(fd, 200, 0).decode(errors="replace").strip() or "unknown"
                os.close(fd)
                raise InputError(f"{self.out} is being written by another run (pid/host {holder}); "
                                 "wait for it to end or choose another --out") from None
            # the file may have been removed by its last owner between our open and flock
            try:
                same = os.path.samestat(os.fstat(fd), os.stat(self.path))
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()} {socket.gethostname()}\n".encode(), 0)
        self.fd = fd
        _OPEN.add(self)

    def close(self) -> None:
        """Release the lock and remove the lock file (unlinked while still held)."""
        if self.fd is None:
            return
        try:
            os.remove(self.path)
        except FileNotFoundError:
            pass
        os.close(self.fd)
        self.fd = None
        _OPEN.discard(self)

    release = close


def _attr_value(value: Any) -> Any:
    return json.dumps(value) if isinstance(value, (dict, list, tuple)) else value


def model_bone_source(root_attrs: Mapping[str, Any], initial: Mapping[str, np.ndarray]) -> str | None:
    """The model file whose /bone/vertices and /bone/triangles the result can reference
    instead of copying (its absolute path), or None: the root attributes name the model
    (model_path, model_sha256) and its datasets have the shapes of the ones to write and
    agree with them on a first, middle and last row."""
    path, sha = root_attrs.get("model_path"), root_attrs.get("model_sha256")
    if not path or not sha or not os.path.isabs(str(path)) or any(n not in initial for n in BONE_LINKED):
        return None
    try:
        with h5py.File(path, "r") as model:
            for name in BONE_LINKED:
                data = np.asarray(initial[name])
                if name not in model or model[name].shape != data.shape or not len(data):
                    return None
                rows = sorted({0, len(data) // 2, len(data) - 1})
                if not np.array_equal(model[name][rows], data[rows]):
                    return None
    except OSError:
        return None
    return str(path)


def check_bone_reference(h5: h5py.File, path: str) -> None:
    """A result whose bone surface is its model's (external links, BONE_LINKED): that model
    must be where the run read it and unchanged (its sha256), else an InputError."""
    link = h5.get("bone/vertices", getlink=True)
    if not isinstance(link, h5py.ExternalLink):
        return
    from .schema import sha256_file
    # HDF5 opens the link's absolute path, else the file of that name in the result's folder (a case
    # folder moved whole keeps working): check the one it will read
    source = link.filename
    beside = os.path.join(os.path.dirname(os.path.abspath(path)), os.path.basename(source))
    if not os.path.exists(source) and os.path.exists(beside):
        source = beside
    if not os.path.exists(source):
        raise InputError(f"{path}: its bone surface is its model's, {source}, which is gone (a result reads the "
                         "bone from the model it was run on: keep the model where it was, or beside the result)")
    sha = h5["bone"].attrs.get("model_sha256")
    sha = sha.decode() if isinstance(sha, bytes) else sha
    if sha is not None and sha256_file(source) != str(sha):
        raise InputError(f"{path}: its bone surface is its model's, {source}, which has changed since the run "
                         "(sha256 differs): run simulate again")


class ResultWriter:
    """Rank-0 writer of a result file; use create() or resume()."""

    def __init__(self, path: str | os.PathLike, h5: h5py.File):
        self.path = os.fspath(path)
        self.h5 = h5
        self.volume_written = False   # write_volume ran: finish writes its XDMF too
        _OPEN.add(self)

    @classmethod
    def create(cls, path: str | os.PathLike, initial: Mapping[str, np.ndarray], root_attrs: Mapping[str, Any],
               parameters: Mapping[str, Any], model: str = "surface") -> ResultWriter:
        """New `<path>.partial` with the mesh and the initial state.

        initial: dict with the RESULT_DATASETS names (free/vertex required)."""
        if model not in MODEL_KINDS:
            raise InputError(f"result model kind {model!r}: one of {MODEL_KINDS}")
        if "free/vertex" not in initial:
            raise InputError("a result file needs free/vertex")
        tmp = partial_path(path)
        source = model_bone_source(root_attrs, initial)
        h5 = h5py.File(tmp, "w")
        write_root_attrs(h5, RESULT_FORMAT, parameters, steps_done=0, model=model, **root_attrs)
        for name, data in initial.items():
            if source is not None and name in BONE_LINKED:
                h5.require_group("bone")
                h5[name] = h5py.ExternalLink(source, "/" + name)
                continue
            write_dataset(h5, name, data, table=RESULT_DATASETS,
                          data_options=BONE_STORAGE if name.startswith("bone/") and np.size(data) > 1 else None)
        if source is not None:
            h5["bone"].attrs.update({"model_path": source, "model_sha256": root_attrs["model_sha256"],
                                     "description": "vertices and triangles are the model's (external links), "
                                                    "segment and teeth this run's"})
        h5.create_group("steps")
        h5.flush()
        return cls(path, h5)

    @classmethod
    def resume(cls, path: str | os.PathLike, steps: int | None = None,
               expect: Mapping[str, Any] | None = None) -> tuple[ResultWriter, int]:
        """Re-open `<path>.partial`; returns (writer, steps_done). steps: the plan's
        step count (steps_done beyond it is refused); expect: root attributes that
        must match (the model's checksum, the plan). Checked read-only first: a
        refused resume leaves the file untouched."""
        tmp = partial_path(path)
        if not os.path.exists(tmp):
            raise InputError(f"--resume: no unfinished run at {tmp}")
        cls._check_resumable(tmp, steps, expect or {})
        h5 = h5py.File(tmp, "a")
        done = int(h5.attrs["steps_done"])
        # a step group beyond steps_done was cut short: drop it
        for key in list(h5["steps"].keys()):
            if not key.isdigit() or int(key) > done:
                del h5["steps"][key]
        return cls(path, h5), done

    @staticmethod
    def _check_resumable(tmp: str, steps: int | None, expect: Mapping[str, Any]) -> None:
        try:
            h5 = h5py.File(tmp, "r")
        except OSError as exc:
            raise InputError(f"--resume: {tmp} is damaged and cannot be continued ({exc}); "
                             "start again with --overwrite") from None
        try:
            check_format(h5, RESULT_FORMAT, tmp)
            done = h5.attrs.get("steps_done")
            if isinstance(done, np.ndarray) or not isinstance(done, (int, np.integer)):
                raise InputError(f"--resume: {tmp}: steps_done is {done!r}, not a step count")
            done = int(done)
            if done < 0 or (steps is not None and done > steps):
                raise InputError(f"--resume: {tmp}: steps_done = {done} is outside 0..{steps}")
            if "steps" not in h5 or "initial/dofs" not in h5 or "initial/skull" not in h5:
                raise InputError(f"--resume: {tmp} lacks its initial state or its steps group; "
                                 "start again with --overwrite")
            missing = [k for k in range(1, done + 1)
                       if step_name(k) not in h5 or "dofs" not in h5[step_name(k)] or "skull" not in h5[step_name(k)]]
            if missing:
                raise InputError(f"--resume: {tmp} says {done} steps are done but step {missing[0]} is "
                                 "missing; start again with --overwrite")
            for key, value in expect.items():
                if h5.attrs.get(key) != value:
                    raise InputError(f"--resume: {tmp} was started from another model or plan ({key} differs)")
        finally:
            h5.close()

    def last_step(self) -> tuple[np.ndarray, np.ndarray]:
        """(dofs, skull) of the last finished step, or of the initial state (surface model)."""
        done = int(self.h5.attrs["steps_done"])
        if done == 0:
            return self.h5["initial/dofs"][()], self.h5["initial/skull"][()]
        g = self.h5[step_name(done)]
        return g["dofs"][()], g["skull"][()]

    def write_step(self, k: int, data: Mapping[str, np.ndarray], attrs: Mapping[str, Any]) -> None:
        """Write step k (1-based) and mark it finished (flushed to disk).

        data: `displacement` (required) and optionally `skull`, `dofs`."""
        if "displacement" not in data:
            raise InputError("a result step needs its displacement")
        g = self.h5.create_group(step_name(k))
        for name, values in data.items():
            write_dataset(g, name, values, table=STEP_DATASETS)
        for key, value in attrs.items():
            g.attrs[key] = _attr_value(value)
        self.h5.attrs["steps_done"] = k
        self.h5.flush()

    def set_attrs(self, **attrs: Any) -> None:
        for key, value in attrs.items():
            self.h5.attrs[key] = _attr_value(value)

    def write_volume(self, grid: Mapping[str, Any], fields: Mapping[str, np.ndarray]) -> None:
        """The volume model's `/volume` group (replaced if present), docs/schema.md.

        Args:
            grid: its attributes, VOLUME_ATTRS (origin_mm (x, y, z) of node (0, 0, 0),
                voxel_mm, rotation R and translation_mm t of q = R^T (p - t), label_names).
            fields: every dataset of VOLUME_DATASETS (voxel or node arrays), stored as its type.
        """
        missing = [k for k in (*VOLUME_ATTRS, *VOLUME_DATASETS) if k not in grid and k not in fields]
        if missing:
            raise InputError(f"the /volume group needs {missing}")
        if "volume" in self.h5:
            del self.h5["volume"]
        g = self.h5.create_group("volume")
        for key in VOLUME_ATTRS:
            g.attrs[key] = _attr_value(grid[key])
        g.attrs["description"] = VOLUME_DESCRIPTION
        for name, (_, _, dtype) in VOLUME_DATASETS.items():
            write_dataset(g, name, np.asarray(fields[name]).astype(dtype), table=VOLUME_DATASETS,
                          data_options=VOLUME_STORAGE)
        self.volume_written = True

    def finish(self) -> None:
        """The XDMF files beside the result (xdmf_paths: the skin's, and the voxel grid's
        after write_volume), then close (flushed) and rename to the final name."""
        write_xdmf(self.path, self.h5)
        if self.volume_written:
            write_volume_xdmf(self.path, self.h5)
        self.h5.close()
        _OPEN.discard(self)
        os.replace(partial_path(self.path), self.path)

    def close(self) -> None:
        """Close the `.partial` (flushed; a later --resume continues it)."""
        if self.h5.id.valid:
            self.h5.close()
        _OPEN.discard(self)


def write_xdmf(path: str | os.PathLike, h5: h5py.File) -> None:
    """XDMF 3 temporal collection of the skin beside `path`, for ParaView.

    Time 0 is the initial skin with a zero displacement; each finished step
    follows at its `fraction` of the planned move (k / steps when a step
    lacks it). A step's geometry is the XDMF function initial skin +
    displacement. Point fields on every time: `displacement_mm`, `free` (1 =
    non-rigid) when /free/vertex is stored, `skull_displacement_mm` (the
    attachment points' movement) when the steps store the attachment points.
    The positions' frame (root attribute coordinate_frame) is stated in an
    Information element of the collection, in words."""
    nt = h5["mesh/triangles"].shape[0]
    nv = h5["initial/skin"].shape[0]
    fname = os.path.basename(os.fspath(path))
    done = int(h5.attrs["steps_done"])
    planned = int(h5.attrs.get("steps", done) or done or 1)

    def item(name, dims=f"{nv} 3", kind='NumberType="Float" Precision="8"'):
        return f'<DataItem Dimensions="{dims}" {kind} Format="HDF">{fname}:/{name}</DataItem>'

    def function(expr, *items):
        return f'<DataItem ItemType="Function" Function="{expr}" Dimensions="{nv} 3">{"".join(items)}</DataItem>'

    def vector(name, data):
        return f'<Attribute Name="{name}" AttributeType="Vector" Center="Node">{data}</Attribute>'

    steps = [step_name(k) for k in range(1, done + 1)]
    skull = "initial/skull" in h5 and all(f"{s}/skull" in h5 for s in steps)
    free = ""
    if "free/vertex" in h5:
        free = ('<Attribute Name="free" AttributeType="Scalar" Center="Node">'
                + item("free/vertex", str(nv), 'NumberType="UChar" Precision="1"') + "</Attribute>")
    zero = function("0 * $0", item("initial/skin"))
    grids = []
    for k in range(done + 1):
        if k == 0:
            time, geom, disp = 0.0, item("initial/skin"), zero
            skull_disp = function("0 * $0", item("initial/skull")) if skull else ""
        else:
            g = h5[steps[k - 1]]
            time = float(g.attrs.get("fraction", k / planned))
            disp = item(f"{steps[k - 1]}/displacement")
            geom = function("$0 + $1", item("initial/skin"), disp)
            skull_disp = function("$1 - $0", item("initial/skull"), item(f"{steps[k - 1]}/skull")) if skull else ""
        fields = vector("displacement_mm", disp) + free
        if skull:
            fields += vector("skull_displacement_mm", skull_disp)
        grids.append(
            f'<Grid Name="step{k}" GridType="Uniform"><Time Value="{time:.17g}"/>'
            f'<Topology TopologyType="Triangle" NumberOfElements="{nt}">'
            f'<DataItem Dimensions="{nt} 3" NumberType="Int" Precision="8" Format="HDF">'
            f'{fname}:/mesh/triangles</DataItem>'
            f'</Topology><Geometry GeometryType="XYZ">{geom}</Geometry>{fields}</Grid>')
    frame = html.escape(": ".join(coordinate_frame(h5.attrs)), quote=True)
    text = ('<?xml version="1.0" ?>\n<Xdmf Version="3.0"><Domain>'
            '<Grid Name="skin" GridType="Collection" CollectionType="Temporal">'
            f'<Information Name="coordinate_frame" Value="{frame}"/>'
            + "".join(grids) + "</Grid></Domain></Xdmf>\n")
    atomic_write_text(xdmf_paths(path)[0], text)


def write_volume_xdmf(path: str | os.PathLike, h5: h5py.File) -> None:
    """XDMF (3DCoRectMesh) of `/volume` beside `path`, `<stem>_volume.xdmf`: the label
    per voxel, the displacement per node (grid frame)."""
    g = h5["volume"]
    nn = g["displacement"].shape[:3]
    ne = g["labels"].shape
    origin = g.attrs["origin_mm"]           # x y z
    h = float(g.attrs["voxel_mm"])
    fname = os.path.basename(os.fspath(path))
    text = (
        '<?xml version="1.0" ?>\n<Xdmf Version="3.0"><Domain><Grid Name="volume" GridType="Uniform">'
        f'<Topology TopologyType="3DCoRectMesh" Dimensions="{nn[0]} {nn[1]} {nn[2]}"/>'
        '<Geometry GeometryType="ORIGIN_DXDYDZ">'
        f'<DataItem Dimensions="3" Format="XML">{origin[2]} {origin[1]} {origin[0]}</DataItem>'
        f'<DataItem Dimensions="3" Format="XML">{h} {h} {h}</DataItem></Geometry>'
        '<Attribute Name="displacement_mm" AttributeType="Vector" Center="Node">'
        f'<DataItem Dimensions="{nn[0]} {nn[1]} {nn[2]} 3" NumberType="Float" Precision="4" Format="HDF">'
        f'{fname}:/volume/displacement</DataItem></Attribute>'
        '<Attribute Name="label" AttributeType="Scalar" Center="Cell">'
        f'<DataItem Dimensions="{ne[0]} {ne[1]} {ne[2]}" NumberType="UChar" Precision="1" Format="HDF">'
        f'{fname}:/volume/labels</DataItem></Attribute>'
        + ('<Attribute Name="green_strain" AttributeType="Tensor6" Center="Cell">'
           f'<DataItem Dimensions="{ne[0]} {ne[1]} {ne[2]} 6" NumberType="Float" Precision="4" Format="HDF">'
           f'{fname}:/volume/green_strain</DataItem></Attribute>'
           '<Attribute Name="J" AttributeType="Scalar" Center="Cell">'
           f'<DataItem Dimensions="{ne[0]} {ne[1]} {ne[2]}" NumberType="Float" Precision="4" Format="HDF">'
           f'{fname}:/volume/jacobian</DataItem></Attribute>' if "green_strain" in g else '')
        + '</Grid></Domain></Xdmf>\n')
    atomic_write_text(xdmf_paths(path, "volume")[1], text)


class ResultFile:
    """Read-only, validated view of a result.h5 (finished, or a `.partial` one).

    The one reader of result files: outputs, inspect, bench and tests use it.
    Use as a context manager; arrays are read on access."""

    def __init__(self, path: str | os.PathLike):
        self.path = os.fspath(path)
        self.h5 = open_h5(self.path)
        try:
            check_format(self.h5, RESULT_FORMAT, self.path)
            for name in ("mesh/triangles", "initial/skin"):
                if name not in self.h5:
                    raise InputError(f"{self.path}: missing dataset /{name}")
            self.attrs: dict[str, Any] = dict(self.h5.attrs)
            kind = self.attrs.get("model", "surface")
            kind = kind.decode() if isinstance(kind, bytes) else str(kind)
            # before the surface/volume convention `model` held the model file's path
            self.model_kind = kind if kind in MODEL_KINDS else "surface"
            # the C1 element the DOFs belong to: evaluate them with its basis, nothing else
            element = self.attrs.get("element", "paper")
            self.element = element.decode() if isinstance(element, bytes) else str(element)
            if self.model_kind == "surface" and self.element not in ELEMENTS:
                raise InputError(f"{self.path}: element {self.element!r} is not one of {sorted(ELEMENTS)}")
            check_bone_reference(self.h5, self.path)
            self.initial_skin = self.h5["initial/skin"][()].astype(float)
            self.triangles = self.h5["mesh/triangles"][()].astype(np.int64)
            nv = len(self.initial_skin)
            tri = self.triangles
            if tri.ndim != 2 or tri.shape[1] != 3 or tri.size == 0 or tri.min() < 0 or tri.max() >= nv:
                raise InputError(f"{self.path}: /mesh/triangles must be (nt, 3) indices into {nv} vertices")
            self.written: list[int] = sorted(int(k) for k in self.h5["steps"].keys()) if "steps" in self.h5 else []
            self.steps_done = int(self.attrs.get("steps_done", max(self.written, default=0)))
            # finished steps (a .partial file may hold a step cut short beyond steps_done)
            self.steps: list[int] = [k for k in self.written if k <= self.steps_done] or self.written
        except BaseException:
            self.h5.close()
            raise

    def __enter__(self) -> ResultFile:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self.h5.close()

    @property
    def nv(self) -> int:
        return len(self.initial_skin)

    def dataset(self, name: str) -> np.ndarray | None:
        """A root dataset (RESULT_DATASETS name) or None when absent."""
        return self.h5[name][()] if name in self.h5 else None

    @property
    def free(self) -> np.ndarray | None:
        f = self.dataset("free/vertex")
        return None if f is None else f.astype(bool)

    def step(self, k: int | None = None, skull: bool = False) -> dict[str, Any]:
        """Step k (1-based; default the last finished): displacement, skin, dofs
        (None for the volume model), skull (with skull=True; an InputError when absent), attrs."""
        if not self.steps:
            raise InputError(f"{self.path}: the result holds no step yet")
        k = self.steps[-1] if k is None else int(k)
        if k not in self.steps:
            raise InputError(f"{self.path}: step {k} out of range (steps {self.steps[0]}..{self.steps[-1]})")
        g = self.h5[step_name(k)]
        if "displacement" not in g:
            raise InputError(f"{self.path}: missing dataset /{step_name(k)}/displacement")
        out = {"step": k, "attrs": dict(g.attrs), "fraction": g.attrs.get("fraction"),
               "displacement": g["displacement"][()].astype(float),
               "dofs": g["dofs"][()] if "dofs" in g else None}
        out["skin"] = self.initial_skin + out["displacement"]
        if skull:
            for name in ("initial/skull", f"{step_name(k)}/skull"):
                if name not in self.h5:
                    raise InputError(f"{self.path}: --skull: missing dataset /{name}")
            out["skull_before"] = self.h5["initial/skull"][()].astype(float)
            out["skull"] = g["skull"][()].astype(float)
        for key in ("displacement", "skull_before", "skull"):
            if key in out:
                a = out[key]
                if a.shape != (self.nv, 3):
                    raise InputError(f"{self.path}: {key} has shape {a.shape}, expected ({self.nv}, 3)")
                if not np.all(np.isfinite(a)):
                    raise InputError(f"{self.path}: {key} of step {k} holds NaN/Inf")
        return out

"""One step of a result file, loaded once: what the outputs show of it, read
through facepetsc.results.ResultFile and checked.

render, export (and mesh3d), landmarks, profile, compare, report and inspect
take a loaded Result (as_result) or a result path (then they load it here), so
a command that draws several pictures and tables of one result (report) opens
it once and computes its landmarks once.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np

from facepetsc.errors import InputError
from facepetsc.results import ResultFile, step_name
from facepetsc.schema import coordinate_frame

from . import landmarks as lm

# the bone surface the pictures and exports show by default: at most this many triangles
# (Bone.display); `export --full-bone` writes the whole surface
DISPLAY_TRIANGLES = 50_000


def _text(value: Any) -> str:
    return value.decode(errors="replace") if isinstance(value, bytes) else str(value or "")


@dataclass(frozen=True, eq=False)
class Bone:
    """The bone surface a result holds (/bone) and where the step's segment transforms put it."""
    vertices: np.ndarray            # (nb, 3) mm, before surgery
    triangles: np.ndarray           # (mb, 3) int64
    segment: np.ndarray | None      # (nb,) int64 plan segment carrying each vertex (-1 fixed); None: not stored
    transforms: Any                 # the step's segment_transforms (array or JSON text), None: not stored
    moved: np.ndarray               # (nb, 3) mm after the step

    @cached_property
    def display(self) -> Bone:
        """This surface with at most DISPLAY_TRIANGLES triangles, for pictures and exports: VTK's
        quadric clustering keeping input vertices (each kept vertex has its own segment and
        movement, exactly); itself when it is that small already."""
        keep, triangles = decimated(self.vertices, self.triangles, DISPLAY_TRIANGLES)
        if keep is None:
            return self
        return Bone(self.vertices[keep], triangles, None if self.segment is None else self.segment[keep],
                    self.transforms, self.moved[keep])


def decimated(vertices: np.ndarray, triangles: np.ndarray, max_triangles: int):
    """(kept vertex indices, triangles into them) of a surface cut to at most max_triangles
    by vtkQuadricClustering on input points (cells sized from the surface's area, shrunk
    until the count fits); (None, triangles) when the surface is that small already."""
    if len(triangles) <= max_triangles:
        return None, triangles
    from scipy.spatial import cKDTree
    from vtkmodules.util.numpy_support import numpy_to_vtk, numpy_to_vtkIdTypeArray, vtk_to_numpy
    from vtkmodules.vtkCommonCore import vtkPoints
    from vtkmodules.vtkCommonDataModel import vtkCellArray, vtkPolyData
    from vtkmodules.vtkFiltersCore import vtkQuadricClustering
    poly = vtkPolyData()
    pts = vtkPoints()
    pts.SetData(numpy_to_vtk(np.ascontiguousarray(vertices, float), deep=True))
    poly.SetPoints(pts)
    cells = vtkCellArray()
    cells.SetData(numpy_to_vtkIdTypeArray(np.arange(0, 3 * len(triangles) + 1, 3, dtype=np.int64), deep=True),
                  numpy_to_vtkIdTypeArray(np.ascontiguousarray(triangles, np.int64).ravel(), deep=True))
    poly.SetPolys(cells)
    e = vertices[triangles]
    area = 0.5 * np.linalg.norm(np.cross(e[:, 1] - e[:, 0], e[:, 2] - e[:, 0]), axis=1).sum()
    extent = np.maximum(np.ptp(vertices, axis=0), 1e-9)
    h = np.sqrt(2.0 * area / max_triangles)   # a cell of side h cut by the surface: about 2 triangles
    for _ in range(8):
        q = vtkQuadricClustering()
        q.SetInputData(poly)
        q.AutoAdjustNumberOfDivisionsOff()
        q.SetNumberOfDivisions(*[max(2, int(np.ceil(x / h))) for x in extent])
        q.UseInputPointsOn()
        q.Update()
        out = q.GetOutput()
        n = out.GetNumberOfCells()
        if 0 < n <= max_triangles:
            break
        h *= 1.05 * np.sqrt(max(n, 1) / max_triangles)
    points = vtk_to_numpy(out.GetPoints().GetData()).astype(float)
    conn = vtk_to_numpy(out.GetPolys().GetConnectivityArray()).reshape(-1, 3).astype(np.int64)
    _, keep = cKDTree(vertices).query(points)   # input points: each is one of the surface's own
    return keep.astype(np.int64), conn


@dataclass(frozen=True, eq=False)
class Result:
    """One step of a result file, as read once (load_result, read_result).

    Positions are in mm in the file's coordinates (`coordinate_frame`: (name,
    words), schema.coordinate_frame); `frame` is the anatomical (anterior,
    superior, lateral) of landmarks.anatomical_frame (views, landmark detection);
    `move_frame` the one movements are said in (landmarks.movement_frame: the
    clinical frame when the file stores one)."""
    path: str
    model_kind: str                 # "surface" or "volume"
    attrs: dict[str, Any]           # the root attributes
    step: int                       # 1-based, the step loaded
    steps: list[int]                # the finished steps
    steps_done: int
    fraction: Any                   # the step's fraction of the planned move (None when not stored)
    triangles: np.ndarray           # (nt, 3) skin triangles
    skin_before: np.ndarray         # (nv, 3)
    displacement: np.ndarray        # (nv, 3) of the step
    skin_after: np.ndarray          # (nv, 3) skin_before + displacement
    free: np.ndarray | None         # (nv,) bool, None when not stored
    frame: tuple[np.ndarray, np.ndarray, np.ndarray]
    coordinate_frame: tuple[str, str]
    plan: str                       # the plan's TOML text
    model_path: str                 # the model file the result was made from ("" when not stored)
    bone: Bone | None               # the bone surface, None when the result holds none
    attach: tuple[np.ndarray, np.ndarray] | None    # the spring attachment points before, after the step
    full_bone: bool = False         # pictures and exports show the whole bone surface, not its display mesh

    @property
    def shown_bone(self) -> Bone | None:
        """The bone surface the pictures and exports show: its display mesh (Bone.display,
        <= DISPLAY_TRIANGLES triangles), the whole one with full_bone; None without one."""
        if self.bone is None or self.full_bone:
            return self.bone
        return self.bone.display

    @cached_property
    def move_frame(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(anterior, superior, lateral) the moves and landmark movements are said in (landmarks.movement_frame)."""
        return lm.movement_frame(self.attrs)

    @cached_property
    def landmarks(self) -> tuple[list[dict], dict]:
        """(rows, info) of landmarks.step_landmarks, computed on first use, once."""
        return lm.step_landmarks(self)

    def skull_meshes(self) -> tuple[str, np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
        """(kind, before, after, triangles, per-vertex segment or None) of the skull as the pictures
        and exports show it: the bone surface ("bone"), or without one the spring attachment points
        on the skin's triangles ("skull"); an InputError when the result holds neither."""
        if self.bone is not None:
            b = self.shown_bone
            return "bone", b.vertices, b.moved, b.triangles, b.segment
        if self.attach is None:
            raise InputError(f"{self.path}: --skull: the result holds neither a bone surface nor the "
                             f"attachment points of step {self.step}")
        return "skull", self.attach[0], self.attach[1], self.triangles, None


def read_result(res: ResultFile, step: int | None = None, skull: bool | None = False,
                full_bone: bool = False) -> Result:
    """The Result of one step of an open result file (default the last finished step).

    full_bone: pictures and exports show the whole bone surface (else its display mesh).

    skull: True: the skull is wanted (render/export --skull): without a bone
    surface the attachment points are read checked, an InputError when absent;
    None: the same when the result holds them; False: the attachment points
    as stored (the landmarks' bone movement without a bone surface)."""
    has_bone = "bone/vertices" in res.h5 and "bone/triangles" in res.h5
    st = res.step(step, skull=bool(skull) and not has_bone)
    g = res.h5[step_name(st["step"])]
    stored = "initial/skull" in res.h5 and "skull" in g
    if skull is None and stored and not has_bone:
        st = res.step(st["step"], skull=True)
    if "skull" in st:
        attach = (st["skull_before"], st["skull"])
    elif stored:
        attach = (res.h5["initial/skull"][()].astype(float), g["skull"][()].astype(float))
    else:
        attach = None
    bone = None
    if has_bone:
        bv = res.h5["bone/vertices"][()].astype(float)
        seg = res.h5["bone/segment"][()].astype(np.int64) if "bone/segment" in res.h5 else None
        transforms = g["segment_transforms"][()] if "segment_transforms" in g else g.attrs.get("segment_transforms")
        bone = Bone(bv, res.h5["bone/triangles"][()].astype(np.int64), seg, transforms,
                    lm.moved_bone(bv, seg, transforms))
    return Result(path=res.path, model_kind=res.model_kind, attrs=res.attrs, step=st["step"], steps=list(res.steps),
                  steps_done=res.steps_done, fraction=st["fraction"], triangles=res.triangles,
                  skin_before=res.initial_skin, displacement=st["displacement"], skin_after=st["skin"],
                  free=res.free, frame=lm.anatomical_frame(res.attrs), coordinate_frame=coordinate_frame(res.attrs),
                  plan=_text(res.attrs.get("plan", "")), model_path=_text(res.attrs.get("model_path", "")),
                  bone=bone, attach=attach, full_bone=full_bone)


def load_result(path: str | os.PathLike, step: int | None = None, skull: bool | None = False,
                full_bone: bool = False) -> Result:
    """read_result of the result file at `path` (opened and closed here)."""
    with ResultFile(path) as res:
        return read_result(res, step, skull, full_bone)


def as_result(source: str | os.PathLike | Result, step: int | None = None, skull: bool | None = False) -> Result:
    """`source` itself when it is a loaded Result (its step and skull were chosen when it was
    loaded), else load_result(source, step, skull)."""
    if isinstance(source, Result):
        if step is not None and int(step) != source.step:
            raise ValueError(f"{source.path}: step {source.step} is loaded, not step {step}")
        return source
    return load_result(source, step, skull)

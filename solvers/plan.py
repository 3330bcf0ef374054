"""The surgical plan (TOML): bone segments and their rigid moves, teeth, boundary
conditions, materials, loading. Validated completely before any work, and read
once into typed tables (frozen dataclasses): Segment and Region ([[segment]],
[[teeth]]), Boundary, Material, Loading, in a Plan.

Every key is declared once, as its table's field (`key`): its TOML form, default,
unit, allowed values and meaning side by side. One reader (`read_table`) checks
every table from those declarations, each failure one line naming the key, and
the reference docs/plan.md is generated from them (`plan_reference`:
``python -m facepetsc.solvers.plan > docs/plan.md``; tests/test_plan.py keeps the
two equal, so no key goes undocumented), as is the key list of `facepetsc simulate
--help` (`plan_epilog`).

Example (run/plans/*.toml)::

    [[segment]]
    name = "mandible"
    box_min_mm = [0, 0, 170]          # the model's coordinates (mm, x y z: LPS or CT-index-mm)
    box_max_mm = [256, 120, 230]
    halfspaces = [{point_mm = [0, 0, 175], normal = [0, 0, 1]}]  # keep (p - point).normal >= 0
    # label = 3                       # bone the --labels map labels 3 (alone, or cut by the box/halfspaces)
    translation_mm = [0, -8, 0]
    rotation_deg = 0.0
    rotation_axis = [1, 0, 0]
    rotation_center_mm = [128, 100, 180]

    [boundary]
    mode = "auto"          # or "map"
    margin_mm = 20.0       # auto: free = skin whose springs reach moving bone, plus this margin
    # map = "bc.png"       # map: red non-rigid, blue rigid (docs/outputs.md)

    [material]
    alpha = 0.01           # or [a11, a12, a22]; scalar a means [a, 0, a]
    beta = 0.02            # or [b11, b12, b22]; scalar b means [b, 2b, b] (thin-plate form)
    # alpha_map = {file = "alpha.png", variation = 0.1}

    [[teeth]]                          # optional: attachments in here slide (besides the
    box_min_mm = [0, 0, 140]           # model's enamel-detected teeth); box and/or halfspaces
    box_max_mm = [256, 60, 175]        # and/or label = 7 (bone the --labels map labels 7)

    [loading]
    steps = 1
    spring_model = "tissue"    # or "coupled" (isotropic, the previous default), "paper" (the seed's one-way forces)
    force_scale = 5e-4         # k_c (default per model: DEFAULT_FORCE_SCALE)
    transverse_ratio = 0.1     # tissue: transverse / axial spring stiffness
    sliding_teeth = true       # tissue: springs ending on teeth act only along the tooth's normal
    ray_share = 0.75           # tissue: share of a free vertex's stiffness on rays to all the bone it sees
    ray_half_angle_deg = 70    # tissue: the rays' cone about the inward skin normal
    ray_reach_mm = 120         # tissue: a ray meeting no bone within this is no spring
    poisson = 0.45             # tissue: nu of the tissue columns (0: the springs alone)
    stiffening = 1.0           # strain stiffening of the surface between steps
    initialisation = "lsq"     # or "seed", "range"
    element = "paper"          # or "hct"
"""
from __future__ import annotations

import dataclasses
import math
import os
import textwrap
import tomllib
from dataclasses import MISSING, dataclass, field, fields
from typing import Any, Callable

import numpy as np

from facepetsc.errors import InputError
from facepetsc.log import get_logger

from .osteotomy import PIVOTS, PRESETS, resolve_text, segment_report

__all__ = ["Plan", "Segment", "Region", "Halfspace", "Boundary", "Material", "MaterialMap", "Loading", "Param",
           "Kind", "TABLES", "PARTS", "PartMap", "parse_plan", "load_plan", "resolve_plan", "LANDMARK_NAMES",
           "read_table", "plan_reference", "plan_epilog",
           "coefficient_triple", "SPRING_MODELS", "MAX_STEPS", "DEFAULT_FORCE_SCALE", "DEFAULT_TRANSVERSE_RATIO",
           "DEFAULT_RAY_SHARE", "DEFAULT_RAY_HALF_ANGLE_DEG", "DEFAULT_RAY_REACH_MM", "MAX_RAY_REACH_MM",
           "CLINICAL_TRANSLATION_MM", "CLINICAL_ROTATION_DEG"]

log = get_logger(__name__)

# each step is a factorisation and a stored state (~100 B per skin vertex): 1000 covers any stepped loading
MAX_STEPS = 1000
SPRING_MODELS = ("tissue", "coupled", "paper")

# k_c per spring model; how each default was measured: docs/surgery.md, "The defaults of loading.force_scale"
DEFAULT_FORCE_SCALE = {"tissue": 5e-4, "coupled": 1.0, "paper": 8.2e-8}
# tissue: transverse / axial stiffness of a spring; fitted with k_c (0.35 and 1 fit worse). It is
# G / M of a laterally confined layer, (1 - 2 nu) / (2 (1 - nu)) = 0.09 at nu = 0.45.
DEFAULT_TRANSVERSE_RATIO = 0.1
# tissue: distributed attachment (solvers/surface/tissue_rays.py). The share of a free
# vertex's stiffness on rays through the tissue to all the bone it sees, the
# rays' cone and reach; fitted with k_c (docs/surgery.md). ray_share = 0 is the
# model with main springs and struts alone.
DEFAULT_RAY_SHARE = 0.75
# tissue: nu of the tissue columns (solvers/surface/tissue_columns.py), the volumetric reference's
# default; 0 turns the columns off (the springs alone: a block CG instead of GMRES on the coupled system)
DEFAULT_TISSUE_POISSON = 0.45
DEFAULT_RAY_HALF_ANGLE_DEG = 70.0
DEFAULT_RAY_REACH_MM = 120.0
MAX_RAY_REACH_MM = 400.0  # a ray is marched in RAY_STEP_MM steps: memory and time grow with the reach
# Beyond these a move is warned about, not refused: orthognathic moves are a few mm to about 15 mm
# (mandibular advancements up to 10-12 mm, large maxillary or distraction cases more) and rotations
# some degrees; a larger number is more often a typo (80 for 8) or a mistaken frame than a plan.
CLINICAL_TRANSLATION_MM = 20.0
CLINICAL_ROTATION_DEG = 30.0
# a segment's `part`: model.h5 /bone/part values 1, 2, 3 (preprocess/bone_landmarks.py PART_NAMES[1:])
PARTS = ("skull", "mandible", "other")
# the bone landmarks a pivot may name (preprocess/bone_landmarks.py NAMES; tests/test_plan_clinical.py keeps them equal)
LANDMARK_NAMES = ("nasion", "orbitale_right", "orbitale_left", "porion_right", "porion_left", "ans", "pns", "a_point",
                  "upper_incisal_tip", "lower_incisal_tip", "b_point", "pogonion", "gnathion", "menton",
                  "gonion_right", "gonion_left", "condylion_right", "condylion_left")


# ---------------------------------------------------------------- how a key is declared and read


@dataclass(frozen=True)
class Kind:
    """A key's TOML form: `name` in the docs, `read(value, at)` the field's value
    from the TOML value (an InputError naming the key, `at`, otherwise), `table` the class of
    a key whose value is a table or a list of tables."""
    name: str
    read: Callable[[Any, str], Any]
    table: type | None = None


def _is_number(x):
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _is_vec3(v):
    return isinstance(v, list) and len(v) == 3 and all(_is_number(x) for x in v)


def _number(v, at):
    if not _is_number(v) or not math.isfinite(v):
        raise InputError(f"plan: {at} must be a finite number, got {v!r}")
    return float(v)


def _integer(v, at):
    if not isinstance(v, int) or isinstance(v, bool):
        raise InputError(f"plan: {at} must be an integer, got {v!r}")
    return v


def _instance(kind):
    def read(v, at):
        if not isinstance(v, kind):
            raise InputError(f"plan: {at} must be a {kind.__name__}, got {v!r}")
        return v
    return read


def _vec3(v, at):
    if not _is_vec3(v):
        raise InputError(f"plan: {at} must be a list of 3 numbers, got {v!r}")
    arr = np.asarray(v, dtype=float)
    if not np.all(np.isfinite(arr)):
        raise InputError(f"plan: {at} contains NaN/Inf")
    return arr


def _coefficient(v, at):
    if not (_is_number(v) or _is_vec3(v)):
        raise InputError(f"plan: {at} must be a number or a list of 3 numbers, got {v!r}")
    arr = np.atleast_1d(np.asarray(v, dtype=float))
    if not np.all(np.isfinite(arr)) or np.any(arr < 0):
        raise InputError(f"plan: {at} must be finite and non-negative, got {v!r}")
    return arr


NUMBER = Kind("number", _number)
INTEGER = Kind("integer", _integer)
TEXT = Kind("string", _instance(str))
BOOLEAN = Kind("true or false", _instance(bool))
VEC3 = Kind("[x, y, z]", _vec3)
COEFFICIENT = Kind("number or [c11, c12, c22]", _coefficient)


def table_of(cls):
    """The kind of a key whose value is one `cls` table ({key = value, ...})."""
    return Kind("table", lambda v, at: read_table(cls, v, at), cls)


def tables_of(cls):
    """The kind of a key whose value is a list of `cls` tables ([{...}, ...])."""
    def read(v, at):
        if not isinstance(v, list):
            raise InputError(f"plan: {at} must be a list, got {v!r}")
        return tuple(read_table(cls, t, f"{at}[{i}]") for i, t in enumerate(v))
    return Kind("list of tables", read, cls)


@dataclass(frozen=True)
class Param:
    """A key's declaration, beside its table's field (`key`).

    kind: its TOML form (Kind); meaning: one line for the docs; unit: of its number(s);
    within: the allowed range, checked and quoted: ">= 0", "[0, 1]", "(0, 90]" (floats),
    "1..1000" (integers); choices: the allowed strings; noun: what the range's message
    calls a value ("a label value"); why: the range's message ends with it;
    default_text: the docs' default where the field's default is computed."""
    kind: Kind
    meaning: str
    unit: str = ""
    within: str = ""
    choices: tuple = ()
    noun: str = ""
    why: str = ""
    default_text: str = ""

    def allowed(self) -> str:
        """The allowed values in words ("in [0, 1]", ">= 0", "'auto' or 'map'"); "" for any value of the kind."""
        if self.choices:
            quoted = [repr(c) for c in self.choices]
            return " or ".join([", ".join(quoted[:-1]), quoted[-1]] if len(quoted) > 1 else quoted)
        if not self.within:
            return ""
        text = self.within if self.within[0] in "<>" else f"in {self.within}"
        return f"{self.noun} {text}" if self.noun else text

    def admits(self, v) -> bool:
        """Whether a value of the kind is allowed."""
        if self.choices:
            return v in self.choices
        w = self.within
        if not w:
            return True
        if w.startswith(">="):
            return v >= float(w[2:])
        if w.startswith(">"):
            return v > float(w[1:])
        if ".." in w:
            low, high = (int(x) for x in w.split(".."))
            return low <= v <= high
        low, high = (float(x) for x in w[1:-1].split(","))
        return (low < v if w[0] == "(" else low <= v) and (v < high if w[-1] == ")" else v <= high)


REQUIRED = MISSING


def key(kind: Kind, default: Any, meaning: str, **param: Any):
    """A plan key as a table's field: its kind, default (REQUIRED: none), meaning and the
    rest of its Param (unit, within, choices, ...)."""
    return field(default=default, metadata={"param": Param(kind, meaning, **param)})


def _check_keys(table, allowed, where):
    if not isinstance(table, dict):
        raise InputError(f"plan: [{where}] must be a table")
    unknown = sorted(set(table) - set(allowed))
    if unknown:
        raise InputError(f"plan: unknown key(s) {unknown} in [{where}]; allowed: {sorted(allowed)}")


def read_table(cls, table, where, **defaults):
    """A plan table (dict from the TOML) read as `cls`, a table dataclass: unknown keys
    refused, every declared key read by its kind and checked against its range, a
    required one missing refused, then the table's own rules between its keys
    (cls.check). `defaults` replace declared defaults (a segment's name: its place).
    Every refusal is one InputError line naming the key as `where.key`."""
    declared = {f.name: f for f in fields(cls)}
    _check_keys(table, declared, where)
    values = dict(defaults)
    for name, f in declared.items():
        p = f.metadata["param"]
        if name not in table:
            if f.default is REQUIRED and name not in values:
                raise InputError(f"plan: {where} needs {name}")
            continue
        at = f"{where}.{name}"
        v = p.kind.read(table[name], at)
        if not p.admits(v):
            raise InputError(f"plan: {at} must be {p.allowed()}, got {v!r}" + (f" {p.why}" if p.why else ""))
        values[name] = v
    obj = cls(**values)
    obj.check(where)
    return obj


class _Table:
    """A plan table: a frozen dataclass whose fields are its keys, each declared by `key`."""

    def __post_init__(self):
        for f in fields(self):  # a [x, y, z] default (a tuple: immutable) as the array a read value is
            value = getattr(self, f.name)
            if f.metadata["param"].kind is VEC3 and value is not None:
                object.__setattr__(self, f.name, np.asarray(value, dtype=float))

    def check(self, where):
        """The table's rules between its keys (InputError naming `where`); none by default."""


# ---------------------------------------------------------------- the tables


@dataclass(frozen=True, eq=False)
class Halfspace(_Table):
    """A half-space: the points p with (p - point_mm).normal >= 0."""
    point_mm: np.ndarray = key(VEC3, REQUIRED, "a point on its plane", unit="mm")
    normal: np.ndarray = key(VEC3, REQUIRED, "its plane's normal, towards the side kept (any length but zero)")

    def check(self, where):
        if np.linalg.norm(self.normal) == 0:
            raise InputError(f"plan: {where} needs point_mm and a non-zero normal")

    @property
    def unit_normal(self):
        return self.normal / np.linalg.norm(self.normal)


@dataclass(frozen=True, eq=False)
class Region(_Table):
    """A region of the model's space: what a box, half-spaces and a label of the
    model's label map all contain (those given, at least one). A [[teeth]] region:
    the bone attachments in it slide on the teeth (besides the model's
    enamel-detected teeth)."""
    box_min_mm: np.ndarray | None = key(VEC3, None, "the box's lower corner, in the model's coordinates "
                                        "(x y z: LPS, or CT-index-mm for .npz/.h5 CTs)", unit="mm")
    box_max_mm: np.ndarray | None = key(VEC3, None, "the box's upper corner", unit="mm")
    halfspaces: tuple[Halfspace, ...] = key(tables_of(Halfspace), (), "half-spaces it lies in, each "
                                            "{point_mm = [...], normal = [...]}")
    label: int | None = key(INTEGER, None, "the bone the --labels map labels so (preprocess --labels)",
                            within="1..65535", noun="a label value")

    @property
    def what(self):
        return "a [[teeth]] region"

    def check(self, where):
        if self.box_min_mm is None and self.box_max_mm is None and not self.halfspaces and self.label is None:
            raise InputError(f"plan: {where} has no region (label, box_min_mm/box_max_mm or halfspaces)")

    def contains(self, points, labels=None):
        """Which points lie in the region; `labels` (one per point, from the model's label map) is
        needed when the region names a label."""
        p = np.asarray(points, dtype=float)
        inside = np.ones(len(p), dtype=bool)
        if self.label is not None:
            if labels is None:
                raise InputError(f"plan: {self.what} names label {self.label}, but the model has no "
                                 f"label map (preprocess --labels)")
            inside &= np.asarray(labels) == self.label
        if self.box_min_mm is not None:
            inside &= np.all(p >= self.box_min_mm, axis=1)
        if self.box_max_mm is not None:
            inside &= np.all(p <= self.box_max_mm, axis=1)
        for h in self.halfspaces:
            inside &= (p - h.point_mm) @ h.unit_normal >= 0.0
        return inside


class PartMap:
    """The model's bone part per CT voxel (model.h5 /bone/part_voxels: 1 skull, 2 mandible, 3 other, 0 no bone
    within reach; preprocess/bone_landmarks.py part_voxels) read at points of the model's space (the voxel
    holding each)."""

    def __init__(self, voxels, frame):
        self.voxels = np.asarray(voxels)
        self.frame = frame

    @classmethod
    def of_model(cls, model):
        """The model's part map, None when it has none (written before part maps were)."""
        if "bone/part_voxels" not in model or "spacing_mm" not in model.get("attrs", {}):
            return None
        from facepetsc.ct_frame import CTFrame
        return cls(model["bone/part_voxels"], CTFrame.from_attrs(model["attrs"]))

    def at(self, points):
        """The part (PARTS index + 1, 0 none) at each point (n, 3) of the model's space."""
        idx = self.frame.voxel_index(np.asarray(points, float).reshape(-1, 3))
        ok = np.all((idx >= 0) & (idx < self.voxels.shape), axis=1)
        out = np.zeros(len(idx), dtype=np.uint8)
        out[ok] = self.voxels[tuple(idx[ok].T)]
        return out


@dataclass(frozen=True, eq=False)
class Segment(Region):
    """A bone segment: a region (a box, half-spaces and/or a label, as a [[teeth]]
    region's, and/or a bone part; a bone point belongs to the first segment containing
    it) and the rigid move of its bone: the rotation about rotation_axis through
    rotation_center_mm, then the translation."""
    part: str | None = key(TEXT, None, "the bone part it holds, as preprocess told the jaws apart (model.h5 "
                           "/bone/part_voxels, docs/landmarks.md): skull (cranium, maxilla, spine), mandible, or "
                           "other (the hyoid, loose fragments), read at each point's CT voxel; with a box/halfspaces/"
                           "label: that part's bone in them. The presets set it; needs a model with the part map",
                           choices=PARTS)
    name: str | None = key(TEXT, None, "its name in messages and outputs", default_text="segment<N>, N its place")
    translation_mm: np.ndarray = key(VEC3, (0.0, 0.0, 0.0), "the translation, in the model's coordinates (raw; "
                                     "or advance_mm, impact_mm, shift_mm)", unit="mm")
    rotation_deg: float = key(NUMBER, 0.0, "the rotation's angle, right-handed about rotation_axis (raw; or "
                              "pitch_deg, yaw_deg, roll_deg)", unit="degree")
    rotation_axis: np.ndarray = key(VEC3, (1.0, 0.0, 0.0), "the rotation's axis (any length but zero)")
    rotation_center_mm: np.ndarray | None = key(VEC3, None, "a point of the rotation's axis (needed with a rotation)",
                                                unit="mm")
    preset: str | None = key(TEXT, None, "an osteotomy whose cutting planes the model's bone landmarks place "
                             "(docs/plan.md, Presets); the segment's own box/halfspaces/label narrow it",
                             choices=tuple(PRESETS))
    cut_mm: float | None = key(NUMBER, None, "the preset's cut, overriding its rule of thumb: lefort1 the height "
                               "above the upper incisal tip, bsso the split plane's distance in front of the gonia, "
                               "genioplasty the height above the menton", unit="mm", within=">= 0",
                               default_text="lefort1 25, bsso 12, genioplasty 10")
    back_mm: float | None = key(NUMBER, None, "the preset's back plane, overriding its rule: lefort1 behind the upper "
                                "incisal tip (default: through the PNS, or 50 without one), genioplasty behind the "
                                "pogonion", unit="mm", within=">= 0", default_text="lefort1 PNS or 50, genioplasty 25")
    advance_mm: float = key(NUMBER, 0.0, "forward along the clinical anterior (the Frankfort horizontal, porion to "
                            "orbitale); negative: set back", unit="mm")
    impact_mm: float = key(NUMBER, 0.0, "up along the clinical superior (an impaction of the maxilla); negative: "
                           "down (a down-graft)", unit="mm")
    shift_mm: float = key(NUMBER, 0.0, "to the patient's left; negative: to the right", unit="mm")
    pitch_deg: float = key(NUMBER, 0.0, "about the patient's left-right axis through the pivot; positive: "
                           "counter-clockwise seen from the patient's right with the face to the right (the front "
                           "up; about the condyles the chin goes forward and up)", unit="degree")
    yaw_deg: float = key(NUMBER, 0.0, "about the clinical superior through the pivot; positive: the front turns "
                         "towards the patient's left", unit="degree")
    roll_deg: float = key(NUMBER, 0.0, "about the clinical anterior through the pivot; positive: the patient's right "
                          "side goes down", unit="degree")
    pivot: str | None = key(TEXT, None, "the rotations' centre: a bone landmark (docs/landmarks.md), 'condyles' "
                            "(the condylia's midpoint) or 'incisors' (the incisal tips' midpoint)",
                            choices=tuple(LANDMARK_NAMES) + PIVOTS)
    pivot_mm: np.ndarray | None = key(VEC3, None, "the rotations' centre in the model's coordinates (instead of "
                                      "pivot)", unit="mm")
    resolved: bool = key(BOOLEAN, False, "written by the job: the raw keys are what the preset and the clinical "
                         "moves became on the model (solvers/osteotomy.py); not resolved again")

    _part_map = None    # the model's PartMap, set by Plan.on_model for a segment naming a part

    @property
    def what(self):
        return f"segment {self.name!r}"

    def contains(self, points, labels=None):
        """Which points lie in the segment's region (Region.contains) and, naming a part, in that bone part
        (the model's PartMap, which Plan.on_model gives it: refused without)."""
        inside = super().contains(points, labels)
        if self.part is not None:
            if self._part_map is None:
                raise InputError(f"plan: {self.what} names part {self.part!r}, which needs the model's bone parts "
                                 f"(model.h5 /bone/part_voxels): the plan was read without its model")
            inside &= self._part_map.at(points) == PARTS.index(self.part) + 1
        return inside

    @property
    def angle(self):
        """The rotation in radians."""
        return math.radians(self.rotation_deg)

    @property
    def axis(self):
        """The rotation's unit axis."""
        return self.rotation_axis / np.linalg.norm(self.rotation_axis)

    def check(self, where):
        if self.part is None and (self.preset is None or self.resolved):
            super().check(where)
        if np.linalg.norm(self.rotation_axis) == 0:
            raise InputError(f"plan: {where}.rotation_axis must not be zero")
        if self.rotation_deg != 0.0 and self.rotation_center_mm is None:
            raise InputError(f"plan: {where} rotates but has no rotation_center_mm")

    def transform(self, points, fraction=1.0):
        """Points moved by `fraction` of the rotation (about axis through center) then translation."""
        p = np.asarray(points, dtype=float)
        angle = fraction * self.angle
        if angle != 0.0:
            k = self.axis
            kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
            rot = np.eye(3) + math.sin(angle) * kx + (1 - math.cos(angle)) * (kx @ kx)
            p = (p - self.rotation_center_mm) @ rot.T + self.rotation_center_mm
        return p + fraction * self.translation_mm

    def moves(self):
        return bool(np.any(self.translation_mm != 0.0) or self.angle != 0.0)

    @property
    def unresolved(self):
        """Whether a preset or a clinical move still waits for the model (resolve_plan)."""
        clinical = self.preset is not None or any(getattr(self, k) != 0.0 for k in (
            "advance_mm", "impact_mm", "shift_mm", "pitch_deg", "yaw_deg", "roll_deg"))
        return clinical and not self.resolved

    def matrix(self, fraction=1.0):
        """4x4 rigid transform of `fraction` of the move: transform(p) = (M @ [p, 1])[:3]."""
        origin = self.transform(np.zeros((1, 3)), fraction)
        m = np.eye(4)
        m[:3, :3] = (self.transform(np.eye(3), fraction) - origin).T
        m[:3, 3] = origin[0]
        return m


@dataclass(frozen=True)
class Boundary(_Table):
    """Which skin is free (solvers/free_skin.py); the rest is rigid."""
    mode: str = key(TEXT, "auto", "auto: the skin whose springs reach moving bone, grown by margin_mm; "
                    "map: the painted map", choices=("auto", "map"))
    margin_mm: float = key(NUMBER, 20.0, "auto: how far the free skin reaches beyond (3-D distance); the "
                           "volume model's margin too (--margin-mm)", unit="mm", within=">= 0")
    map: str | None = key(TEXT, None, "map: a PNG over (u, v), red free, blue rigid (docs/outputs.md), "
                          "relative to the plan's folder")

    def check(self, where):
        if self.mode == "map" and self.map is None:
            raise InputError("plan: boundary.mode = 'map' needs boundary.map (a PNG)")


@dataclass(frozen=True)
class MaterialMap(_Table):
    """A coefficient varied over the surface: times 1 + variation (2 g - 1) per triangle,
    g in [0, 1] the map's grey at its centroid (solvers/maps.py)."""
    file: str = key(TEXT, REQUIRED, "a PNG over (u, v), relative to the plan's folder")
    variation: float = key(NUMBER, 0.1, "the factor's half range (mid grey: 1)")


def coefficient_triple(arr, bending):
    """Scalar a -> (a, 0, a) for alpha, (b, 2b, b) for beta; triples as given."""
    if len(arr) == 3:
        return arr
    a = float(arr[0])
    return np.array([a, 2 * a if bending else 0.0, a])


@dataclass(frozen=True, eq=False)
class Material(_Table):
    """The surface's stiffness, per triangle (before its stiffening with strain)."""
    alpha: np.ndarray = key(COEFFICIENT, 0.01, "the stretching stiffness [a11, a12, a22]; a number a: [a, 0, a]")
    beta: np.ndarray = key(COEFFICIENT, 0.02, "the bending stiffness [b11, b12, b22]; a number b: [b, 2b, b] "
                           "(the thin-plate form)")
    alpha_map: MaterialMap | None = key(table_of(MaterialMap), None, "alpha varied by a painted map")
    beta_map: MaterialMap | None = key(table_of(MaterialMap), None, "beta varied by a painted map")

    def __post_init__(self):
        super().__post_init__()
        for name, bending in (("alpha", False), ("beta", True)):
            value = np.atleast_1d(np.asarray(getattr(self, name), dtype=float))
            object.__setattr__(self, name, coefficient_triple(value, bending))


@dataclass(frozen=True)
class Loading(_Table):
    """How the moves are applied: steps, springs, element, initial surface."""
    steps: int = key(INTEGER, 1, "loading steps, each 1/steps more of the moves", within=f"1..{MAX_STEPS}",
                     why="(each step is a solve and a stored state)")
    spring_model: str = key(TEXT, "tissue", "tissue: axial + transverse springs through the soft tissue, "
                            "sliding on teeth; coupled: isotropic; paper: the seed's one-way forces "
                            "(docs/surgery.md)", choices=SPRING_MODELS)
    initialisation: str = key(TEXT, "lsq", "the initial C1 DOFs: a least-squares fit of the skin vertices, the "
                              "seed's estimate or the range map's (both need the model's range maps)",
                              choices=("lsq", "seed", "range"))
    element: str = key(TEXT, "paper", "the C1 element: the seed's, or Hsieh-Clough-Tocher",
                       choices=("paper", "hct"))
    force_scale: float = key(NUMBER, None, "k_c, the springs' stiffness scale (docs/surgery.md: how each "
                             "default was measured)", within=">= 0", default_text="per spring_model: " + ", ".join(
                                 f"{model} {value:g}" for model, value in DEFAULT_FORCE_SCALE.items()))
    stiffening: float = key(NUMBER, 1.0, "gamma: between steps each triangle's alpha and beta times "
                            "1 + gamma (A/A0 - 1)^2, A its 3-D area", within=">= 0")
    transverse_ratio: float = key(NUMBER, DEFAULT_TRANSVERSE_RATIO, "tissue: a spring's transverse / axial "
                                  "stiffness", within="[0, 1]")
    sliding_teeth: bool = key(BOOLEAN, True, "tissue: springs ending on teeth act only along the tooth's normal")
    ray_share: float = key(NUMBER, DEFAULT_RAY_SHARE, "tissue: the share of a free vertex's stiffness on rays "
                           "to all the bone it sees (0: main springs and struts alone)", within="[0, 1]")
    ray_half_angle_deg: float = key(NUMBER, DEFAULT_RAY_HALF_ANGLE_DEG, "tissue: the rays' cone about the inward "
                                    "skin normal", unit="degree", within="(0, 90]")
    ray_reach_mm: float = key(NUMBER, DEFAULT_RAY_REACH_MM, "tissue: a ray meeting no bone within this is no "
                              "spring", unit="mm", within=f"(0, {MAX_RAY_REACH_MM:g}]")
    poisson: float = key(NUMBER, DEFAULT_TISSUE_POISSON, "tissue: nu of the tissue columns, which keep their "
                         "volume as the skin stretches (0: the springs alone, cheaper; docs/surgery.md)",
                         within="[0, 0.5)")

    def __post_init__(self):
        super().__post_init__()
        if self.force_scale is None:
            object.__setattr__(self, "force_scale", DEFAULT_FORCE_SCALE[self.spring_model])


# the plan's tables: (TOML name, class, an array of tables [[name]] or one [name])
TABLES = (("segment", Segment, True), ("teeth", Region, True), ("boundary", Boundary, False),
          ("material", Material, False), ("loading", Loading, False))
ARRAY_MESSAGES = {"segment": "segments are given as [[segment]] tables",
                  "teeth": "teeth regions are given as [[teeth]] tables"}


@dataclass(frozen=True, eq=False)
class Plan:
    """A plan read: its tables, and the text and folder it came from."""
    segments: tuple[Segment, ...]
    boundary: Boundary
    material: Material
    loading: Loading
    text: str = ""
    folder: str = "."
    teeth: tuple[Region, ...] = ()
    # what each segment holds (osteotomy.segment_report: lines, problems), found by load_plan with the model;
    # the job says it before the first step (solvers/job.py ResultJob.create), once its inputs have passed
    report: tuple[tuple[str, ...], tuple[str, ...]] = ((), ())

    def say_report(self):
        """Log the segments' report: a line each, a warning for each problem."""
        lines, problems = self.report
        for line in lines:
            log.info("plan: %s", line)
        for problem in problems:
            log.warning("plan: %s", problem)

    def on_model(self, model):
        """The plan with every segment naming a part given the model's part map (PartMap; the segments are
        bound in place); refused when the model has none."""
        named = [seg.name for seg in self.segments if seg.part is not None]
        if not named:
            return self
        parts = PartMap.of_model(model)
        if parts is None:
            raise InputError(f"plan: segment(s) {', '.join(map(repr, named))} name a bone part (part = ...), but "
                             f"the model has no /bone/part_voxels (preprocess it again with this version)")
        for seg in self.segments:
            if seg.part is not None:
                object.__setattr__(seg, "_part_map", parts)
        return self

    def resolve(self, path):
        """A path from the plan, relative to the plan's folder."""
        return path if os.path.isabs(path) else os.path.join(self.folder, path)

    def segment_of(self, points, labels=None):
        """Index of the first segment containing each point (n,), -1 for none. A segment
        that names a label is skipped without `labels` (its bone is not known)."""
        segment = np.full(len(points), -1, dtype=np.int64)
        for s, seg in enumerate(self.segments):
            if seg.label is not None and labels is None:
                continue
            segment[seg.contains(points, labels) & (segment < 0)] = s
        return segment

    def teeth_at(self, points, labels=None, skip_unlabelled=False):
        """Which points lie in a [[teeth]] region (n,) bool; a region that names a
        label needs `labels` (refused without), or is skipped with skip_unlabelled."""
        teeth = np.zeros(len(points), dtype=bool)
        for region in self.teeth:
            if not (skip_unlabelled and region.label is not None and labels is None):
                teeth |= region.contains(points, labels)
        return teeth

    def check_moves(self):
        """What a job asks of its plan before any work: InputError when no segment moves
        (the prediction would be the face as it is), a warning for each move beyond the
        clinical range (CLINICAL_TRANSLATION_MM, CLINICAL_ROTATION_DEG)."""
        if not any(seg.moves() for seg in self.segments):
            if not self.segments:
                raise InputError("plan: no [[segment]]: nothing moves, so there is nothing to predict")
            names = ", ".join(repr(seg.name) for seg in self.segments)
            raise InputError(f"plan: segment(s) {names} move nothing (translation_mm zero, no rotation_deg): "
                             "there is nothing to predict; give the segment a translation or a rotation")
        for seg in self.segments:
            shift = float(np.linalg.norm(seg.translation_mm))
            if shift > CLINICAL_TRANSLATION_MM:
                log.warning("plan: segment %r translates %.1f mm, beyond the clinical range of %g mm "
                            "(check the number and the frame: docs/surgery.md)", seg.name, shift,
                            CLINICAL_TRANSLATION_MM)
            if abs(math.degrees(seg.angle)) > CLINICAL_ROTATION_DEG:
                log.warning("plan: segment %r rotates %.1f degrees, beyond the clinical range of %g degrees "
                            "(docs/surgery.md)", seg.name, abs(math.degrees(seg.angle)), CLINICAL_ROTATION_DEG)

    def bone_surface(self, model):
        """The model's bone surface with each vertex's segment (-1 fixed), as both
        models write it to their results: {} when the model has none."""
        if "bone/vertices" not in model or "bone/triangles" not in model:
            return {}
        vertices = np.asarray(model["bone/vertices"], float)
        out = {"bone/vertices": vertices, "bone/triangles": np.asarray(model["bone/triangles"], np.int64),
               "bone/segment": self.segment_of(vertices, model.get("bone/label"))}
        if "bone/teeth" in model:
            out["bone/teeth"] = np.asarray(model["bone/teeth"]).astype(np.uint8)
        return out


def _array_of_tables(data, name):
    tables = data.get(name, [])
    if not isinstance(tables, list):
        raise InputError(f"plan: {ARRAY_MESSAGES[name]}")
    return tables


def parse_plan(text, folder="."):
    """A plan's TOML text read into a Plan (every table by read_table); `folder` resolves its paths."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"plan: not valid TOML: {exc}") from None
    except RecursionError:
        raise InputError("plan: tables or arrays nested too deeply to be a plan") from None
    _check_keys(data, [name for name, _, _ in TABLES], "plan")
    segments = tuple(read_table(Segment, table, f"segment {n + 1}", name=f"segment{n + 1}")
                     for n, table in enumerate(_array_of_tables(data, "segment")))
    teeth = tuple(read_table(Region, table, f"teeth {n + 1}")
                  for n, table in enumerate(_array_of_tables(data, "teeth")))
    boundary, material, loading = (read_table(cls, data.get(name, {}), name) for name, cls, _ in TABLES[2:])
    return Plan(segments, boundary, material, loading, text, folder, teeth)


def resolve_plan(plan, model):
    """The plan with its presets and clinical moves resolved on the model (solvers/osteotomy.py): a new Plan
    whose text holds what was asked and what it became (the plan itself when nothing needs resolving), its
    segments' parts read from the model's part map (Plan.on_model)."""
    if any(seg.unresolved for seg in plan.segments):
        plan = parse_plan(resolve_text(plan.text, model), plan.folder)
    return plan.on_model(model)


def load_plan(path, model=None):
    """The plan of a job, from its file: parsed, its presets and clinical moves resolved on `model`
    (resolve_plan; refused without one), its segments' bone found (osteotomy.segment_report: Plan.report), and
    checked to move something (Plan.check_moves; parse_plan alone takes a plan that moves nothing, which
    the solvers' tests use)."""
    try:
        with open(path, "rb") as f:
            text = f.read().decode("utf-8")
    except OSError as exc:
        raise InputError(f"plan: cannot read {path}: {exc.strerror}") from None
    plan = parse_plan(text, os.path.dirname(os.path.abspath(path)))
    if model is not None:
        plan = resolve_plan(plan, model)
    waiting = [seg.name for seg in plan.segments if seg.unresolved]
    if waiting:
        raise InputError(f"plan: segment(s) {', '.join(map(repr, waiting))} give a preset or clinical move, which "
                         f"needs the model to resolve")
    plan.check_moves()
    if model is not None and plan.segments:
        lines, problems = segment_report(plan, model)
        plan = dataclasses.replace(plan, report=(tuple(lines), tuple(problems)))
    return plan


# ---------------------------------------------------------------- the reference, from the declarations


def _toml(value):
    """A default as the plan file would write it."""
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, tuple):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    return str(value)


def _default(f):
    p = f.metadata["param"]
    if p.default_text:
        return p.default_text
    if f.default is REQUIRED:
        return "required"
    return "none" if f.default is None else _toml(f.default)


def _doc(cls):
    return " ".join(textwrap.dedent(cls.__doc__).split())


def plan_reference() -> str:
    """docs/plan.md: every table and key of a plan, generated from the tables' declarations."""
    lines = ["# The plan (TOML)", "",
             "Generated from the declarations in `solvers/plan.py` (`python -m facepetsc.solvers.plan > "
             "docs/plan.md`; `tests/test_plan.py` checks the two agree). Examples: `run/plans/`; the method: "
             "`docs/surgery.md`. Every value is checked before any work: a wrong type, NaN, a value out of "
             "its range or an unknown key is refused in one line naming the key.", ""]
    documented = set()

    def section(title, cls):
        documented.add(cls)
        lines.extend([f"## {title}", "", _doc(cls), "", "| key | value | default | unit | allowed | meaning |",
                      "|---|---|---|---|---|---|"])
        inner = {}  # the tables some of its keys hold, documented next: class -> those keys
        for f in fields(cls):
            p = f.metadata["param"]
            lines.append(f"| `{f.name}` | {p.kind.name} | {_default(f)} | {p.unit} | {p.allowed()} | {p.meaning} |")
            if p.kind.table is not None and p.kind.table not in documented:
                inner.setdefault(p.kind.table, []).append(f"`{f.name}`")
        lines.append("")
        for sub, names in inner.items():
            section(f"{' and '.join(names)} of {title}: {sub.__name__}", sub)

    for name, cls, many in TABLES:
        section(f"[[{name}]]" if many else f"[{name}]", cls)
    lines += _clinical_reference()
    return "\n".join(lines)


def _clinical_reference():
    """docs/plan.md's sections on the clinical frame, the moves' signs and the presets (solvers/osteotomy.py)."""
    from . import osteotomy
    doc = textwrap.dedent(osteotomy.__doc__)
    moves, presets = doc.split("\nPresets (`preset`)", 1)
    paragraphs = moves.split("\n\n", 1)[1]
    out = ["## Moves in the patient's terms: the clinical frame and the signs", "",
           " ".join(paragraphs.split("\n- ")[0].split()), ""]
    for item in paragraphs.split("\n- ")[1:]:
        out.append("- " + " ".join(item.split()))
    out += ["", "A raw move (translation_mm, rotation_*) is in the model's coordinates and is taken as it is; a "
            "segment gives its move one way or the other. Example, written by `facepetsc plan new MODEL --preset "
            "lefort1 --advance 5 --impact 2 --out plan.toml`:", "", "```toml", "[[segment]]", 'name = "maxilla"',
            'preset = "lefort1"', "advance_mm = 5.0", "impact_mm = 2.0", "```", "",
            "## Presets", "", "Presets " + " ".join(("(`preset`)" + presets.split("\n- ")[0]).split()), "",
            "| preset | region | needs | cut_mm | back_mm |", "|---|---|---|---|---|"]
    for name, (rule, needs, cut, back) in osteotomy.PRESETS.items():
        out.append(f"| `{name}` | {rule} | {', '.join(needs)} | {cut:g} | {'' if back is None else f'{back:g}'} |")
    out.append("| `bimax` | `plan new` only: a `lefort1` and a `bsso` segment | both's | | |")
    out += [""] + [" ".join(p.split()) for p in presets.split("\n\n") if p.startswith("On a model without")]
    out += ["", "Each preset's placement is a rule of thumb (the numbers above, from the teeth's typical root "
            "lengths); check it on the picture `facepetsc plan show MODEL PLAN --out plan.png` and move it with "
            "cut_mm / back_mm or narrow it with the segment's own box, halfspaces or label (a preset's segment names "
            "its bone part, `part`; a `part` given replaces it). Before the solve the "
            "job logs each segment's bone volume and the bone parts it holds, and warns of a segment holding no "
            "bone or bone of more than one part (a box catching the hyoid, the other jaw).", "",
            "Each preset on the shipped CT (`run/plans/cthead_*` plans; `plan show`):", "",
            "![Le Fort I](plan_lefort1_cthead.png)", "", "![BSSO](plan_bsso_cthead.png)", "",
            "![Genioplasty](plan_genioplasty_cthead.png)", ""]
    return out


def plan_epilog() -> str:
    """The plan's tables and keys for `facepetsc simulate --help`."""
    lines = ["plan (TOML; every key with its default, unit, range and sign, the presets and the clinical frame: "
             "docs/plan.md):"]
    for name, cls, many in TABLES:
        table = f"[[{name}]]" if many else f"[{name}]"
        lines += textwrap.wrap(f"{table} " + ", ".join(f.name for f in fields(cls)), 100,
                               initial_indent="  ", subsequent_indent="      ")
    return "\n".join(lines)


if __name__ == "__main__":
    print(plan_reference(), end="")

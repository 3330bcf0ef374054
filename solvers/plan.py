"""The surgical plan (TOML): bone segments and their rigid moves, boundary
conditions, materials, loading. Validated completely before any work.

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
    stiffening = 1.0           # strain stiffening of the surface between steps
    initialisation = "lsq"     # or "seed", "range"
    element = "paper"          # or "hct"
"""
import math
import os
import tomllib

import numpy as np

from facepetsc.errors import InputError
from facepetsc.log import get_logger

__all__ = ["Plan", "Segment", "Region", "parse_plan", "load_plan", "coefficient_triple", "SPRING_MODELS", "MAX_STEPS",
           "DEFAULT_FORCE_SCALE", "DEFAULT_TRANSVERSE_RATIO", "DEFAULT_RAY_SHARE", "DEFAULT_RAY_HALF_ANGLE_DEG",
           "DEFAULT_RAY_REACH_MM", "MAX_RAY_REACH_MM", "CLINICAL_TRANSLATION_MM", "CLINICAL_ROTATION_DEG"]

log = get_logger(__name__)

SEGMENT_KEYS = {"name": str, "box_min_mm": "vec3", "box_max_mm": "vec3", "halfspaces": list, "label": int,
                "translation_mm": "vec3", "rotation_deg": float, "rotation_axis": "vec3",
                "rotation_center_mm": "vec3"}
BOUNDARY_KEYS = {"mode": str, "margin_mm": float, "map": str}
MATERIAL_KEYS = {"alpha": "coef", "beta": "coef", "alpha_map": dict, "beta_map": dict}
LOADING_KEYS = {"steps": int, "force_scale": float, "spring_model": str, "stiffening": float,
                "initialisation": str, "element": str, "transverse_ratio": float, "sliding_teeth": bool,
                "ray_share": float, "ray_half_angle_deg": float, "ray_reach_mm": float}
REGION_KEYS = {"box_min_mm": "vec3", "box_max_mm": "vec3", "halfspaces": list, "label": int}
# each step is a factorisation and a stored state (~100 B per skin vertex): 1000 covers any stepped loading
MAX_STEPS = 1000
TOP_KEYS = {"segment", "teeth", "boundary", "material", "loading"}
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
DEFAULT_RAY_HALF_ANGLE_DEG = 70.0
DEFAULT_RAY_REACH_MM = 120.0
MAX_RAY_REACH_MM = 400.0  # a ray is marched in RAY_STEP_MM steps: memory and time grow with the reach
# Beyond these a move is warned about, not refused: orthognathic moves are a few mm to about 15 mm
# (mandibular advancements up to 10-12 mm, large maxillary or distraction cases more) and rotations
# some degrees; a larger number is more often a typo (80 for 8) or a mistaken frame than a plan.
CLINICAL_TRANSLATION_MM = 20.0
CLINICAL_ROTATION_DEG = 30.0


class Segment:
    """A bone segment: a region of the model's space and/or a label of its label map, and a rigid transform."""

    def __init__(self, name, box_min, box_max, halfspaces, translation, angle_deg, axis, center, label=None):
        self.name = name
        self.label = label
        self.box_min, self.box_max = box_min, box_max
        self.halfspaces = halfspaces
        self.what = f"segment {name!r}"
        self.translation = translation
        self.angle = math.radians(angle_deg)
        self.axis = axis / np.linalg.norm(axis)
        self.center = center

    def contains(self, points, labels=None):
        """Which points lie in the segment; `labels` (one per point, from the model's label map) is
        needed when the segment names a label."""
        p = np.asarray(points, dtype=float)
        inside = np.ones(len(p), dtype=bool)
        if self.label is not None:
            if labels is None:
                raise InputError(f"plan: {self.what} names label {self.label}, but the model has no "
                                 f"label map (preprocess --labels)")
            inside &= np.asarray(labels) == self.label
        if self.box_min is not None:
            inside &= np.all(p >= self.box_min, axis=1)
        if self.box_max is not None:
            inside &= np.all(p <= self.box_max, axis=1)
        for point, normal in self.halfspaces:
            inside &= (p - point) @ normal >= 0.0
        return inside

    def transform(self, points, fraction=1.0):
        """Points moved by `fraction` of the rotation (about axis through center) then translation."""
        p = np.asarray(points, dtype=float)
        angle = fraction * self.angle
        if angle != 0.0:
            k = self.axis
            kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
            rot = np.eye(3) + math.sin(angle) * kx + (1 - math.cos(angle)) * (kx @ kx)
            p = (p - self.center) @ rot.T + self.center
        return p + fraction * self.translation

    def moves(self):
        return bool(np.any(self.translation != 0.0) or self.angle != 0.0)

    def matrix(self, fraction=1.0):
        """4x4 rigid transform of `fraction` of the move: transform(p) = (M @ [p, 1])[:3]."""
        origin = self.transform(np.zeros((1, 3)), fraction)
        m = np.eye(4)
        m[:3, :3] = (self.transform(np.eye(3), fraction) - origin).T
        m[:3, 3] = origin[0]
        return m


class Region:
    """A region of the model's space (box, half-spaces and/or a label of the model's
    label map), e.g. where the plan names teeth."""

    def __init__(self, box_min, box_max, halfspaces, label=None):
        self.name, self.label, self.what = "teeth", label, "a [[teeth]] region"
        self.box_min, self.box_max, self.halfspaces = box_min, box_max, halfspaces

    contains = Segment.contains


class Plan:
    def __init__(self, segments, boundary, material, loading, text, folder, teeth=()):
        self.segments = segments
        self.teeth = list(teeth)
        self.boundary = boundary
        self.material = material
        self.loading = loading
        self.text = text
        self.folder = folder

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
            shift = float(np.linalg.norm(seg.translation))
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


def _check_keys(table, allowed, where):
    if not isinstance(table, dict):
        raise InputError(f"plan: [{where}] must be a table")
    unknown = sorted(set(table) - set(allowed))
    if unknown:
        raise InputError(f"plan: unknown key(s) {unknown} in [{where}]; allowed: {sorted(allowed)}")


def _is_number(x):
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _is_vec3(v):
    return isinstance(v, list) and len(v) == 3 and all(_is_number(x) for x in v)


def _value(table, key, kind, where, default=None):
    if key not in table:
        return default
    v = table[key]
    name = f"{where}.{key}"
    if kind == "vec3":
        if not _is_vec3(v):
            raise InputError(f"plan: {name} must be a list of 3 numbers, got {v!r}")
        arr = np.asarray(v, dtype=float)
        if not np.all(np.isfinite(arr)):
            raise InputError(f"plan: {name} contains NaN/Inf")
        return arr
    if kind == "coef":
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            arr = np.asarray([v], dtype=float)
        elif _is_vec3(v):
            arr = np.asarray(v, dtype=float)
        else:
            raise InputError(f"plan: {name} must be a number or a list of 3 numbers, got {v!r}")
        if not np.all(np.isfinite(arr)) or np.any(arr < 0):
            raise InputError(f"plan: {name} must be finite and non-negative, got {v!r}")
        return arr
    if kind is float:
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
            raise InputError(f"plan: {name} must be a finite number, got {v!r}")
        return float(v)
    if kind is int:
        if not isinstance(v, int) or isinstance(v, bool):
            raise InputError(f"plan: {name} must be an integer, got {v!r}")
        return v
    if not isinstance(v, kind):
        raise InputError(f"plan: {name} must be a {kind.__name__}, got {v!r}")
    return v


def coefficient_triple(arr, bending):
    """Scalar a -> (a, 0, a) for alpha, (b, 2b, b) for beta; triples as given."""
    if len(arr) == 3:
        return arr
    a = float(arr[0])
    return np.array([a, 2 * a if bending else 0.0, a])


def _label(table, where):
    """A table's `label` (a value of the model's label map, 1..65535), or None."""
    label = _value(table, "label", int, where)
    if label is not None and not 0 < label <= 65535:
        raise InputError(f"plan: {where}.label must be a label value 1..65535, got {label}")
    return label


def _region(table, where):
    """(box_min, box_max, halfspaces) of a [[segment]] or [[teeth]] table; None, None, [] when it has none."""
    halfspaces = []
    for h, hs in enumerate(_value(table, "halfspaces", list, where, [])):
        hwhere = f"{where}.halfspaces[{h}]"
        _check_keys(hs, {"point_mm", "normal"}, hwhere)
        point = _value(hs, "point_mm", "vec3", hwhere)
        normal = _value(hs, "normal", "vec3", hwhere)
        if point is None or normal is None or np.linalg.norm(normal) == 0:
            raise InputError(f"plan: {hwhere} needs point_mm and a non-zero normal")
        halfspaces.append((point, normal / np.linalg.norm(normal)))
    return _value(table, "box_min_mm", "vec3", where), _value(table, "box_max_mm", "vec3", where), halfspaces


def parse_plan(text, folder="."):
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"plan: not valid TOML: {exc}") from None
    except RecursionError:
        raise InputError("plan: tables or arrays nested too deeply to be a plan") from None
    _check_keys(data, TOP_KEYS, "plan")
    raw_segments = data.get("segment", [])
    if not isinstance(raw_segments, list):
        raise InputError("plan: segments are given as [[segment]] tables")
    segments = []
    for n, seg in enumerate(raw_segments):
        where = f"segment {n + 1}"
        _check_keys(seg, SEGMENT_KEYS, where)
        box_min, box_max, halfspaces = _region(seg, where)
        label = _label(seg, where)
        if box_min is None and box_max is None and not halfspaces and label is None:
            raise InputError(f"plan: {where} has no region (label, box_min_mm/box_max_mm or halfspaces)")
        axis = _value(seg, "rotation_axis", "vec3", where, np.array([1.0, 0.0, 0.0]))
        if np.linalg.norm(axis) == 0:
            raise InputError(f"plan: {where}.rotation_axis must not be zero")
        angle = _value(seg, "rotation_deg", float, where, 0.0)
        center = _value(seg, "rotation_center_mm", "vec3", where)
        if angle != 0.0 and center is None:
            raise InputError(f"plan: {where} rotates but has no rotation_center_mm")
        segments.append(Segment(_value(seg, "name", str, where, f"segment{n + 1}"), box_min, box_max, halfspaces,
                                _value(seg, "translation_mm", "vec3", where, np.zeros(3)), angle, axis,
                                np.zeros(3) if center is None else center, label))
    raw_teeth = data.get("teeth", [])
    if not isinstance(raw_teeth, list):
        raise InputError("plan: teeth regions are given as [[teeth]] tables")
    teeth = []
    for n, table in enumerate(raw_teeth):
        where = f"teeth {n + 1}"
        _check_keys(table, REGION_KEYS, where)
        region = _region(table, where)
        label = _label(table, where)
        if region[0] is None and region[1] is None and not region[2] and label is None:
            raise InputError(f"plan: {where} has no region (label, box_min_mm/box_max_mm or halfspaces)")
        teeth.append(Region(*region, label))
    boundary = data.get("boundary", {})
    _check_keys(boundary, BOUNDARY_KEYS, "boundary")
    mode = _value(boundary, "mode", str, "boundary", "auto")
    if mode not in ("auto", "map"):
        raise InputError(f"plan: boundary.mode must be 'auto' or 'map', got {mode!r}")
    margin = _value(boundary, "margin_mm", float, "boundary", 20.0)
    if margin < 0:
        raise InputError("plan: boundary.margin_mm must be >= 0")
    bmap = _value(boundary, "map", str, "boundary")
    if mode == "map" and bmap is None:
        raise InputError("plan: boundary.mode = 'map' needs boundary.map (a PNG)")
    material = data.get("material", {})
    _check_keys(material, MATERIAL_KEYS, "material")
    alpha = coefficient_triple(_value(material, "alpha", "coef", "material", np.array([0.01])), bending=False)
    beta = coefficient_triple(_value(material, "beta", "coef", "material", np.array([0.02])), bending=True)
    maps = {}
    for key in ("alpha_map", "beta_map"):
        m = _value(material, key, dict, "material")
        if m is not None:
            _check_keys(m, {"file", "variation"}, f"material.{key}")
            f = _value(m, "file", str, f"material.{key}")
            if f is None:
                raise InputError(f"plan: material.{key} needs file")
            maps[key] = (f, _value(m, "variation", float, f"material.{key}", 0.1))
    loading = data.get("loading", {})
    _check_keys(loading, LOADING_KEYS, "loading")
    steps = _value(loading, "steps", int, "loading", 1)
    if not 1 <= steps <= MAX_STEPS:
        raise InputError(f"plan: loading.steps must be in 1..{MAX_STEPS}, got {steps} (each step is a solve "
                         "and a stored state)")
    model = _value(loading, "spring_model", str, "loading", "tissue")
    if model not in SPRING_MODELS:
        raise InputError(f"plan: loading.spring_model must be one of {list(SPRING_MODELS)}, got {model!r}")
    init = _value(loading, "initialisation", str, "loading", "lsq")
    if init not in ("lsq", "seed", "range"):
        raise InputError(f"plan: loading.initialisation must be 'lsq', 'seed' or 'range', got {init!r}")
    element = _value(loading, "element", str, "loading", "paper")
    if element not in ("paper", "hct"):
        raise InputError(f"plan: loading.element must be 'paper' or 'hct', got {element!r}")
    force_scale = _value(loading, "force_scale", float, "loading", DEFAULT_FORCE_SCALE[model])
    if force_scale < 0:
        raise InputError("plan: loading.force_scale must be >= 0")
    stiffening = _value(loading, "stiffening", float, "loading", 1.0)
    if stiffening < 0:
        raise InputError("plan: loading.stiffening must be >= 0")
    transverse = _value(loading, "transverse_ratio", float, "loading", DEFAULT_TRANSVERSE_RATIO)
    if not 0.0 <= transverse <= 1.0:
        raise InputError(f"plan: loading.transverse_ratio must be in [0, 1], got {transverse!r}")
    sliding = _value(loading, "sliding_teeth", bool, "loading", True)
    ray_share = _value(loading, "ray_share", float, "loading", DEFAULT_RAY_SHARE)
    if not 0.0 <= ray_share <= 1.0:
        raise InputError(f"plan: loading.ray_share must be in [0, 1], got {ray_share!r}")
    half_angle = _value(loading, "ray_half_angle_deg", float, "loading", DEFAULT_RAY_HALF_ANGLE_DEG)
    if not 0.0 < half_angle <= 90.0:
        raise InputError(f"plan: loading.ray_half_angle_deg must be in (0, 90], got {half_angle!r}")
    reach = _value(loading, "ray_reach_mm", float, "loading", DEFAULT_RAY_REACH_MM)
    if not 0.0 < reach <= MAX_RAY_REACH_MM:
        raise InputError(f"plan: loading.ray_reach_mm must be in (0, {MAX_RAY_REACH_MM:g}], got {reach!r}")
    loading = {"steps": steps, "spring_model": model, "initialisation": init, "element": element,
               "force_scale": force_scale, "stiffening": stiffening, "transverse_ratio": transverse,
               "sliding_teeth": sliding, "ray_share": ray_share, "ray_half_angle_deg": half_angle,
               "ray_reach_mm": reach}
    return Plan(segments, {"mode": mode, "margin_mm": margin, "map": bmap},
                {"alpha": alpha, "beta": beta, "maps": maps}, loading, text, folder, teeth)


def load_plan(path):
    """The plan of a job, from its file: parsed, and checked to move something (Plan.check_moves;
    parse_plan alone takes a plan that moves nothing, which the solvers' tests use)."""
    try:
        with open(path, "rb") as f:
            text = f.read().decode("utf-8")
    except OSError as exc:
        raise InputError(f"plan: cannot read {path}: {exc.strerror}") from None
    plan = parse_plan(text, os.path.dirname(os.path.abspath(path)))
    plan.check_moves()
    return plan

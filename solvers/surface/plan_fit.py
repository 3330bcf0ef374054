"""Inverse planning from a response basis (docs/planning.md, "plan fit"): the rigid bone
move per segment that best gives soft-tissue targets.

Each allowed segment moves rigidly: a rotation vector r (degrees, about the segment's
pivot, the basis centre c) and a translation t (mm), 6 parameters; the map is
p -> R(r) (p - c) + c + t. A target is a point of the skin (a landmark: fixed weights of
mesh vertices; or one vertex) with a wanted displacement g and a weight w; the residual

    sqrt(w) (u(r, t) - g),    u = weights . (a_init's values - skin0 + sum c phi)

is the movement `facepetsc landmarks` reports on the simulated result. u is linear in
(R - I, t) but not in r, so the problem is a small nonlinear least squares problem:
scipy.optimize.least_squares, trust-region reflective ("trf": bounds on the parameters
are native to it; the Jacobian by finite differences is 6 x nseg columns of a
millisecond evaluation), with a small damping residual sqrt(DAMPING) x parameters
(mm, degrees) so that targets that do not fix every parameter (one landmark gives 3
equations for 6 unknowns) pick the smallest move that meets them.

Targets are given in the model's frame (dx, dy, dz) or in the patient's clinical frame
(facepetsc.schema.clinical_frame: forward along the anterior A, up along the superior S,
to the patient's left L, the signs of a plan's advance_mm/impact_mm/shift_mm): g = a A +
s S + l L, exact (an orthonormal frame); `target_frame` gives the 3x3 [A S L].
"""
from __future__ import annotations

import math
import re
import tomllib
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from facepetsc.errors import InputError, NumericalError

from ..osteotomy import toml_value

__all__ = ["Target", "Fit", "parse_targets", "fit_plan", "write_fitted_plan", "rigid_move", "target_frame",
           "FRAMES", "DAMPING"]

FRAMES = ("clinical", "model")     # plan fit --frame

DAMPING = 1e-8   # per squared mm / degree of move, against the targets' squared mm
_TARGET = re.compile(r"^\s*(?P<name>[^=@]+?)\s*=\s*(?P<vec>[^@]+?)\s*(@\s*(?P<w>[^@]+))?\s*$")


@dataclass
class Target:
    """A soft-tissue target: `name`, mesh `vertices` and `weights` (the point is
    weights @ skin[vertices]), the wanted displacement `vector` (mm) and `weight`."""
    name: str
    vertices: np.ndarray
    weights: np.ndarray
    vector: np.ndarray
    weight: float = 1.0
    given: np.ndarray | None = None     # the vector as given, in `frame` (None: the model's frame)
    frame: str = "model"


def target_frame(attrs, frame=None):
    """(name, 3x3 or None) of the frame targets are given in: columns [A S L] of the file's clinical
    frame for "clinical", None (the model's coordinates) for "model"; frame None: clinical when the
    file stores one, else model. "clinical" without one stored: an InputError."""
    if frame is None:
        frame = "clinical" if "clinical_anterior" in attrs else "model"
    if frame not in FRAMES:
        raise InputError(f"--frame {frame!r}: expected one of {', '.join(FRAMES)}")
    if frame == "model":
        return "model", None
    if "clinical_anterior" not in attrs:
        raise InputError("--frame clinical: the basis stores no clinical frame (a model preprocessed before "
                         "it existed): recompute the basis from a new model, or give --frame model")
    from facepetsc.schema import clinical_frame
    _, a, s, left, _ = clinical_frame(attrs)
    m = np.column_stack([a, s, left])
    if not np.allclose(m.T @ m, np.eye(3), atol=1e-6):
        raise InputError("the basis's clinical frame (clinical_anterior/superior/left) is not orthonormal")
    return "clinical", m


def parse_targets(texts, points, nv, frame=None):
    """Targets from `NAME=dx,dy,dz[@w]` texts. NAME: a landmark of `points` ({name: (vertices,
    weights)}, each by its abbreviation and its CSV name) or `vertex:INDEX`. frame: (name, 3x3)
    of target_frame (the vector given is (forward, up, left) there; None: the model's frame);
    each Target's `vector` is in the model's frame."""
    frame_name, to_model = frame if frame is not None else ("model", None)
    out = []
    for text in texts:
        m = _TARGET.match(text)
        if m is None:
            raise InputError(f"--target {text!r}: expected NAME=dx,dy,dz (mm) with an optional @WEIGHT")
        name = m["name"]
        try:
            vec = np.array([float(v) for v in m["vec"].split(",")])
            weight = 1.0 if m["w"] is None else float(m["w"])
        except ValueError:
            raise InputError(f"--target {text!r}: the displacement must be three numbers dx,dy,dz (mm)") from None
        if vec.shape != (3,) or not np.all(np.isfinite(vec)):
            raise InputError(f"--target {text!r}: the displacement must be three finite numbers dx,dy,dz (mm)")
        if not (math.isfinite(weight) and weight > 0):
            raise InputError(f"--target {text!r}: the weight must be > 0")
        given, vec = vec, (vec if to_model is None else to_model @ vec)
        if name.lower().startswith("vertex:"):
            try:
                index = int(name.split(":", 1)[1])
            except ValueError:
                raise InputError(f"--target {text!r}: vertex:INDEX needs an integer index") from None
            if not 0 <= index < nv:
                raise InputError(f"--target {text!r}: vertex {index} is outside 0..{nv - 1}")
            out.append(Target(name, np.array([index]), np.array([1.0]), vec, weight, given, frame_name))
            continue
        if name not in points:
            known = ", ".join(sorted(points))
            raise InputError(f"--target {text!r}: no landmark {name!r} on this face (found: {known})")
        verts, w = points[name]
        out.append(Target(name, np.asarray(verts), np.asarray(w, float), vec, weight, given, frame_name))
    if not out:
        raise InputError("plan fit: no --target given")
    return out


def rigid_move(params, pivot):
    """4x4 of p -> R (p - pivot) + pivot + t, params = (rotation vector in degrees, t in mm)."""
    R = Rotation.from_rotvec(np.radians(params[:3])).as_matrix()
    m = np.eye(4)
    m[:3, :3] = R
    m[:3, 3] = pivot - R @ pivot + params[3:6]
    return m


@dataclass
class Fit:
    """A fitted move: per segment name (rotation vector deg, translation mm, 4x4), the
    targets' residual vectors (mm), the optimiser's report."""
    segments: dict
    targets: list
    residuals: np.ndarray
    achieved: np.ndarray
    result: object

    def summary_lines(self):
        lines = []
        for name, (rot, t, _) in self.segments.items():
            lines.append(f"plan fit: {name}: rotation {np.linalg.norm(rot):.3f} deg about "
                         f"[{', '.join(f'{v:.3f}' for v in rot / max(np.linalg.norm(rot), 1e-300))}], "
                         f"translation [{', '.join(f'{v:.3f}' for v in t)}] mm")
        for tg, r, got in zip(self.targets, self.residuals, self.achieved):
            clinical = f" (clinical forward, up, left [{', '.join(f'{v:.2f}' for v in tg.given)}])" \
                if tg.frame == "clinical" and tg.given is not None else ""
            lines.append(f"plan fit: {tg.name}: wanted [{', '.join(f'{v:.2f}' for v in tg.vector)}]{clinical}, "
                         f"gets [{', '.join(f'{v:.2f}' for v in got)}] mm in the model's frame "
                         f"(residual {np.linalg.norm(r):.3f} mm)")
        return lines


def fit_plan(basis, targets, segments=None, max_translation_mm=None, max_rotation_deg=None, damping=DAMPING):
    """The rigid moves of `segments` (default: all the basis's) best giving `targets`."""
    names = list(basis.names) if not segments else list(segments)
    for n in names:
        basis.index(n)  # InputError naming the basis's segments
    nv = len(basis.skin0)
    for t in targets:
        if not basis.free[t.vertices].any():
            raise InputError(f"--target {t.name}: it lies on skin the basis holds rigid (outside its free region): "
                             "no bone move reaches it")
    rows = np.concatenate([t.vertices for t in targets])
    W = np.zeros((len(targets), len(rows)))
    k = 0
    for i, t in enumerate(targets):
        W[i, k:k + len(t.vertices)] = t.weights
        k += len(t.vertices)
    offset = W @ (basis.a_init[0:3 * nv:3][rows] - basis.skin0[rows])        # the movement at no move
    phi = basis.skin_basis[:, :, rows, :]                                      # (nseg, 12, nrows, 3)
    phi_t = np.einsum("tr,skrc->sktc", W, phi)                                # per target (nseg, 12, nt, 3)
    goal = np.array([t.vector for t in targets])
    sw = np.sqrt([t.weight for t in targets])[:, None]
    pivots = {n: basis.centers[basis.index(n)] for n in names}

    def moves(x):
        return {n: rigid_move(x[6 * i:6 * i + 6], pivots[n]) for i, n in enumerate(names)}

    def movement(x):
        c = basis.coefficients(moves(x))
        return offset + np.einsum("sk,sktc->tc", c, phi_t)

    def residual(x):
        return np.concatenate([(sw * (movement(x) - goal)).ravel(), math.sqrt(damping) * x])

    lo = np.full(6 * len(names), -np.inf)
    hi = np.full(6 * len(names), np.inf)
    for i in range(len(names)):
        if max_rotation_deg is not None:
            lo[6 * i:6 * i + 3], hi[6 * i:6 * i + 3] = -max_rotation_deg, max_rotation_deg
        if max_translation_mm is not None:
            lo[6 * i + 3:6 * i + 6], hi[6 * i + 3:6 * i + 6] = -max_translation_mm, max_translation_mm
    x0 = np.zeros(6 * len(names))
    res = least_squares(residual, x0, bounds=(lo, hi), method="trf", x_scale=1.0, xtol=1e-12, ftol=1e-12,
                        gtol=1e-12, max_nfev=2000)
    if not np.all(np.isfinite(res.x)):
        raise NumericalError("plan fit: the optimiser returned non-finite parameters")
    got = movement(res.x)
    segs = {n: (res.x[6 * i:6 * i + 3].copy(), res.x[6 * i + 3:6 * i + 6].copy(), m)
            for i, (n, m) in enumerate(moves(res.x).items())}
    return Fit(segs, list(targets), got - goal, got, res)


def fitted_plan_text(basis, fit):
    """The basis plan's text with the fitted moves in its segments (the others unmoved)."""
    data = tomllib.loads(basis.attrs["plan"])
    segs = data.get("segment", [])
    index = {int(s): str(n) for s, n in zip(basis.arrays["basis/segment_index"], basis.names)}
    lines = ["# written by `facepetsc plan fit` from a response basis (docs/planning.md)"]
    for tg, r in zip(fit.targets, fit.residuals):
        given = (f" (clinical forward, up, left [{', '.join(f'{v:g}' for v in tg.given)}])"
                 if tg.frame == "clinical" and tg.given is not None else "")
        lines.append(f"# target {tg.name}: [{', '.join(f'{v:g}' for v in tg.vector)}] mm in the model's frame"
                     f"{given}, residual {np.linalg.norm(r):.4f} mm")
    for i, seg in enumerate(segs):
        seg = {k: v for k, v in seg.items() if k not in ("translation_mm", "rotation_deg", "rotation_axis",
                                                        "rotation_center_mm")}
        name = index.get(i)
        if name in fit.segments:
            rot, t, m = fit.segments[name]
            angle = float(np.linalg.norm(rot))
            pivot = basis.centers[basis.index(name)]
            seg["translation_mm"] = [float(v) for v in t]
            if angle > 0:
                seg["rotation_deg"] = angle
                seg["rotation_axis"] = [float(v) for v in rot / angle]
                seg["rotation_center_mm"] = [float(v) for v in pivot]
        lines.append("\n[[segment]]")
        lines += [f"{k} = {toml_value(v)}" for k, v in seg.items()]
    for table, body in data.items():
        if table == "segment":
            continue
        if isinstance(body, list):
            for item in body:
                lines.append(f"\n[[{table}]]")
                lines += [f"{k} = {toml_value(v)}" for k, v in item.items()]
        else:
            lines.append(f"\n[{table}]")
            lines += [f"{k} = {toml_value(v)}" for k, v in body.items() if not isinstance(v, dict)]
            for k, v in body.items():
                if isinstance(v, dict):
                    lines.append(f"{k} = {toml_value(v)}")
    text = "\n".join(lines) + "\n"
    if "loading" in data and data["loading"].get("steps", 1) != 1:
        text = re.sub(r"(?m)^steps = \d+$", "steps = 1", text)
    return text


def write_fitted_plan(path, basis, fit):
    """plan.toml of the fit, written atomically (an ordinary plan: it parses as one)."""
    from facepetsc.schema import atomic_write_text

    from ..plan import parse_plan
    text = fitted_plan_text(basis, fit)
    parse_plan(text)  # it is a plan
    atomic_write_text(path, text)
    return text

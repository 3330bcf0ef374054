"""`facepetsc plan show MODEL PLAN`: the plan on the skull before the job is run.

Two views in the clinical frame (docs/plan.md): the profile seen from the patient's right with the
face to the right (anterior to the right, superior up; a positive pitch is counter-clockwise here)
and the frontal view (the patient's right on the picture's left, as one facing the patient sees
it). The bone surface's vertices are drawn coloured by the segment that carries them (grey:
fixed), the cut planes as their traces in the view's plane through their point, the pivot as a
star, and each segment's move as arrows from its landmarks (or its centre) to where the move takes
them, at true scale. The plan's resolution (which vertex each segment holds, the planes, the moves)
is done by the caller (the cli; outputs do not import the solvers): PlanPicture holds it.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from facepetsc.schema import atomic_path

COLOURS = ("tab:red", "tab:blue", "tab:green", "tab:orange", "tab:purple", "tab:cyan")
MAX_POINTS = 60000


@dataclass
class SegmentPicture:
    """What one segment shows: its name, the words of its move, its planes ((point, normal) pairs),
    its pivot (or None) and arrows ((from, to) pairs), in the model's coordinates."""
    name: str
    words: str
    planes: list = field(default_factory=list)
    pivot: np.ndarray | None = None
    arrows: list = field(default_factory=list)


@dataclass
class PlanPicture:
    """The bone surface's vertices, the segment of each (-1 fixed), the clinical frame (origin, anterior,
    superior, left), the segments, the landmarks to label ({name: position}) and a title."""
    vertices: np.ndarray
    segment: np.ndarray
    frame: tuple
    segments: list
    landmarks: dict
    title: str = ""


def _view(v, frame, view):
    """A vector's (x, y) in a view: profile (anterior, superior), frontal (the patient's left, superior: the
    face as one facing the patient sees it, the patient's right on the left)."""
    _, ant, sup, left = frame[:4]
    return (v @ ant, v @ sup) if view == "profile" else (v @ left, v @ sup)


def _trace(point, normal, frame, view, extent):
    """The two ends of a plane's trace in a view (its cut with the view's plane through `point`), or None when
    the plane is parallel to the view."""
    nx, ny = _view(np.asarray(normal, float), frame, view)
    px, py = _view(np.asarray(point, float) - frame[0], frame, view)
    c = nx * px + ny * py
    (x0, x1), (y0, y1) = extent
    if max(abs(nx), abs(ny)) < 1e-6:
        return None
    if abs(ny) >= abs(nx):
        xs = np.array([x0, x1])
        return xs, (c - nx * xs) / ny
    ys = np.array([y0, y1])
    return (c - ny * ys) / nx, ys


def draw_plan(picture: PlanPicture, out: str, dpi: int = 110) -> None:
    """Write the picture (PNG) atomically."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    origin, ant, sup, left = picture.frame[:4]
    d = np.asarray(picture.vertices, float) - origin
    a, h, lt = d @ ant, d @ sup, d @ left
    rng = np.random.default_rng(0)
    keep = rng.permutation(len(a))[:MAX_POINTS]
    seg = np.asarray(picture.segment)
    fig, axes = plt.subplots(1, 2, figsize=(14, 7.4), gridspec_kw={"width_ratios": [1.15, 1]})
    views = (("profile", a, h, lt, "anterior (mm)", "the profile, seen from the patient's right"),
             ("frontal", lt, h, a, "the patient's left (mm)", "the front (the patient's right on the left)"))
    for ax, (view, x, y, depth, xlabel, title) in zip(axes, views):
        # drawn from the far side to the near one: the profile looks from the right (-left), the front from ahead
        order = keep[np.argsort(depth[keep])] if view == "frontal" else keep[np.argsort(-depth[keep])]
        colours = np.array(["0.75"] * len(order), dtype=object)
        for s in range(len(picture.segments)):
            colours[seg[order] == s] = COLOURS[s % len(COLOURS)]
        ax.scatter(x[order], y[order], s=0.6, c=list(colours), linewidths=0, rasterized=True)
        extent = ((x.min() - 5, x.max() + 5), (y.min() - 5, y.max() + 5))
        for s, sp in enumerate(picture.segments):
            colour = COLOURS[s % len(COLOURS)]
            for point, normal in sp.planes:
                tr = _trace(np.asarray(point, float), np.asarray(normal, float), picture.frame, view, extent)
                if tr is not None:
                    ax.plot(*tr, "--", color=colour, lw=1.2)
            if sp.pivot is not None:
                px, py = _view(np.asarray(sp.pivot, float) - origin, picture.frame, view)
                ax.plot(px, py, "*", ms=16, color=colour, mec="k")
            for p0, p1 in sp.arrows:
                xy0 = _view(np.asarray(p0, float) - origin, picture.frame, view)
                xy1 = _view(np.asarray(p1, float) - origin, picture.frame, view)
                ax.annotate("", xy=xy1, xytext=xy0, arrowprops={"arrowstyle": "-|>", "color": "k", "lw": 1.6,
                                                                 "shrinkA": 0, "shrinkB": 0})
        for name, p in picture.landmarks.items():
            px, py = _view(np.asarray(p, float) - origin, picture.frame, view)
            ax.plot(px, py, "o", ms=3, color="k")
            ax.annotate(name, (px, py), fontsize=6, xytext=(3, 2), textcoords="offset points")
        ax.set_xlim(*extent[0])
        ax.set_ylim(*extent[1])
        ax.set_aspect("equal")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("superior (mm)")
        ax.set_title(title, fontsize=10)
        ax.grid(True, alpha=0.3)
    handles = [plt.Line2D([], [], marker="o", ls="", color=COLOURS[s % len(COLOURS)],
                          label=f"{sp.name}: {sp.words}") for s, sp in enumerate(picture.segments)]
    handles.append(plt.Line2D([], [], marker="o", ls="", color="0.75",
                              label="fixed bone" if picture.segments else "bone surface"))
    if picture.segments:
        handles.append(plt.Line2D([], [], ls="--", color="k", label="cut planes"))
        handles.append(plt.Line2D([], [], marker="*", ls="", color="k", ms=10, label="pivot"))
    fig.legend(handles=handles, loc="lower center", ncol=2, fontsize=9, frameon=False)
    fig.suptitle(picture.title, fontsize=11)
    fig.tight_layout(rect=(0, 0.1, 1, 0.96))
    with atomic_path(out) as tmp:
        fig.savefig(tmp, dpi=dpi, format="png")
    plt.close(fig)

"""`facepetsc render`: a result.h5 made visible.

One PNG (docs/outputs.md): a header with the plan's name and moves, a grid
of panels, and on the right the mid-sagittal profile before/after with the
landmarks' movements (and the scan's body outline where the model holds the
CT's tissue labels: the chin-throat contour below the mesh).

Grid columns: before, after (step K; the pre-operative outline drawn on
both), and the signed distance of the after skin from the before skin in mm
(positive = forward/outward; diverging colour map, symmetric range, a colour
bar on every row). Rows: profile (camera on the lateral side), frontal
(camera in front of the face); with --skull a third row: the bone surface
before / after with the moving segments coloured / the bone's displacement,
or, when the result holds no bone surface, the spring attachment points
(labelled as such). All panels of a row share one camera (parallel
projection, screen up = superior), so before and after are
pixel-comparable. Views follow the file's anatomical frame (root attributes
`anterior`, `superior`). pyvista/VTK off-screen, smooth shading, light kit.
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import cv2
import numpy as np

from facepetsc.errors import InputError
from facepetsc.log import get_logger
from facepetsc.texture import write_rgb

from .compare import plan_summary
from .step import Result, as_result
from .views import frame_axes, polydata, pyvista, signed_distance

log = get_logger(__name__)

SKIN_RGB = (0.93, 0.76, 0.66)
BONE_RGB = (0.94, 0.92, 0.84)
SEGMENT_RGB = [(0.85, 0.33, 0.10), (0.13, 0.47, 0.71), (0.17, 0.63, 0.17), (0.58, 0.40, 0.74)]
BACKGROUND = (1.0, 1.0, 1.0)
OUTLINE_RGB = (0.15, 0.3, 0.85)
COLUMNS = ("before", "after", "signed_distance")
SIGNED_CMAP = "RdBu_r"          # red forward/outward, blue backward/inward, white no change
HEADER = 0.06                   # fraction of the image height for the plan line
PROFILE_WIDTH = 0.22            # fraction of the image width for the profile plot


def parse_size(text: str) -> tuple[int, int]:
    """'WIDTHxHEIGHT' -> (width, height) in pixels."""
    try:
        w, h = (int(x) for x in str(text).lower().split("x"))
    except ValueError:
        raise InputError(f"--size {text!r}: expected WIDTHxHEIGHT, e.g. 1800x1200") from None
    if not (64 <= w <= 8192 and 64 <= h <= 8192):
        raise InputError(f"--size {text!r}: width and height must be 64 … 8192 pixels")
    return w, h


# ---------------------------------------------------------------- render

class Layout:
    """Where each panel is in the image, and where a world point lands in it.

    box = (x0, y0, x1, y1): the part of the image the grid fills (default the
    whole image). panels[(row_name, column_name)] = (x0, y0, x1, y1) pixel
    box (y = 0 the top of the image, x1/y1 exclusive); cameras[(row, column)]
    = (focal, right, up, pixels per mm) of its parallel camera; extra[name] =
    pixel box of the other parts (header, profile plot)."""

    def __init__(self, size, rows, columns, box=None):
        self.size = size
        self.rows = list(rows)
        self.columns = list(columns)
        self.box = tuple(box) if box is not None else (0, 0, size[0], size[1])
        self.panels = {}
        self.cameras = {}
        self.extra = {}
        bx0, by0, bx1, by1 = self.box
        w, h = bx1 - bx0, by1 - by0
        nr, nc = len(self.rows), len(self.columns)
        for i, r in enumerate(self.rows):
            for j, c in enumerate(self.columns):
                self.panels[(r, c)] = (bx0 + int(round(w * j / nc)), by0 + int(round(h * i / nr)),
                                       bx0 + int(round(w * (j + 1) / nc)), by0 + int(round(h * (i + 1) / nr)))

    def panel_size(self):
        """(width, height) in pixels of the first panel (the others' to a pixel)."""
        x0, y0, x1, y1 = self.panels[(self.rows[0], self.columns[0])]
        return x1 - x0, y1 - y0

    def project(self, row, column, points):
        """(col, row) pixel coordinates (float) of world points in that panel."""
        x0, y0, x1, y1 = self.panels[(row, column)]
        focal, right, up, scale = self.cameras[(row, column)]
        d = np.asarray(points, dtype=float) - focal
        cx, cy = (x0 + x1) / 2.0, (y0 + y1) / 2.0
        return np.stack([cx + d @ right * scale, cy - d @ up * scale], axis=-1)


def _camera(points, direction, up, aspect, margin=1.2, hmargin=1.35):
    """focal, right, up, half-height (mm) of a parallel camera framing `points`."""
    right = np.cross(-direction, up)
    lo, hi = points.min(axis=0), points.max(axis=0)
    focal = (lo + hi) / 2.0
    d = points - focal
    half_w = np.abs(d @ right).max()
    half_h = np.abs(d @ up).max()
    half = max(half_h * margin, half_w / aspect * hmargin)
    # room for the title: the object sits a little below the panel centre
    focal = focal + up * 0.06 * half
    return focal, right, up, max(half, 1e-6)


def _title_size(title, pw, ph):
    # ~4.5 % of the panel height, shrunk to fit the panel width
    # (measured: VTK draws a size-s font ~1.9 s pixels tall, ~0.85 s wide per character)
    return max(4, min(int(round(ph * 0.024)), int(pw * 0.95 / (0.9 * max(len(title), 1)))))


@dataclass(eq=False)
class PanelRow:
    """What one row of the grid shows: a surface before and after, and a scalar on the after one
    (the coloured column). after_rgb: per-vertex colours of the after panel (the moving segments),
    else it is drawn in `colour` like the before panel."""
    name: str                       # "profile", "frontal", "skull"
    view: str                       # the camera (views.VIEWS)
    before: np.ndarray
    after: np.ndarray
    triangles: np.ndarray
    titles: dict[str, str]          # column -> panel title
    scalar_name: str                # the coloured panel's point array and colour bar title (unique per row)
    scalar: np.ndarray
    cmap: str
    clim: tuple[float, float]
    colour: tuple[float, float, float]
    after_rgb: np.ndarray | None = None


def step_label(result: Result) -> str:
    """'step K' with its fraction of the planned move, as the titles say it: 'step 2 (100%)'."""
    label = f"step {result.step}"
    if result.fraction is not None:
        label += f" ({float(result.fraction):.0%})"
    return label


def skin_row(result: Result, view: str, sd: np.ndarray, stepname: str) -> PanelRow:
    """The skin row of one view: before, after, and the signed distance sd (mm) on a symmetric range."""
    smax = max(float(np.abs(sd).max()) if sd.size else 0.0, 1e-6)
    titles = {"before": "before", "after": f"after, {stepname}", "signed_distance": "signed distance mm, + forward"}
    return PanelRow(view, view, result.skin_before, result.skin_after, result.triangles,
                    {col: f"{view}: {text}" for col, text in titles.items()},
                    f"{view} mm", sd, SIGNED_CMAP, (-smax, smax), SKIN_RGB)


def skull_row(result: Result, stepname: str) -> PanelRow:
    """The third row, seen in profile: the bone surface before / after with the moving segments
    coloured / its displacement (mm), or without a bone surface the spring attachment points."""
    kind, before, after, triangles, segment = result.skull_meshes()
    moved = np.linalg.norm(after - before, axis=1)
    if kind == "bone":
        titles = {"before": "bone before", "after": f"bone after, {stepname}, moving in colour",
                  "signed_distance": f"bone displacement, max {moved.max():.2f} mm"}
    else:
        titles = {"before": "spring attachment points (no bone surface) before",
                  "after": f"attachment points after, {stepname}",
                  "signed_distance": f"attachment displacement, max {moved.max():.2f} mm"}
    rgb = None
    if segment is not None and np.any(segment >= 0):
        colours = np.tile(np.array(BONE_RGB), (len(segment), 1))
        moving = segment >= 0
        colours[moving] = np.array(SEGMENT_RGB)[segment[moving] % len(SEGMENT_RGB)]
        rgb = (255 * colours).astype(np.uint8)
    return PanelRow("skull", "profile", before, after, triangles, titles, "bone mm", moved, "viridis",
                    (0.0, max(moved.max(), 1e-9)), BONE_RGB, rgb)


def picture_layout(size: tuple[int, int], rows: list[str], profile: bool) -> Layout:
    """The picture's Layout: the header band on top, the grid of `rows` x COLUMNS below it, and on
    the right the profile plot (when `profile`). The grid takes a whole number of pixels per panel
    (VTK's viewports are fractions of the window: a fractional panel edge would shift the after
    panel by a sub-pixel against the before one)."""
    w, h = size
    header = int(round(HEADER * h))
    header += (h - header) % len(rows)
    gw = w - (int(round(PROFILE_WIDTH * w)) if profile else 0)
    gw -= gw % len(COLUMNS)
    layout = Layout(size, rows, COLUMNS, box=(0, header, gw, h))
    layout.extra["header"] = (0, 0, w, header)
    if profile:
        layout.extra["profile_plot"] = (gw, header, w, h)
    return layout


def draw_grid(rows: list[PanelRow], frame, layout: Layout, depth: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
    """(RGB (h, w, 3) uint8, depth buffer or None) of the grid box of `layout`, one PanelRow per row
    (off-screen, parallel cameras: every panel of a row shares one, framed on what the row shows);
    fills layout.cameras."""
    pv = pyvista()
    gx0, gy0, gx1, gy1 = layout.box
    pw, ph = layout.panel_size()
    aspect = pw / ph
    font = max(6, int(round(ph * 0.03)))
    plotter = pv.Plotter(off_screen=True, window_size=(gx1 - gx0, gy1 - gy0), shape=(len(rows), len(COLUMNS)),
                         border=False, lighting="light_kit")
    plotter.set_background(BACKGROUND)
    for i, row in enumerate(rows):
        direction, up = frame_axes(frame, row.view)
        allpts = np.vstack([row.before, row.after])
        focal0, right, up, half = _camera(allpts, direction, up, aspect)
        for j, col in enumerate(COLUMNS):
            # the coloured panel: zoomed out 1.25x, the object centred at 40 % of the width,
            # clear of the colour bar at 80 %
            coloured = col == "signed_distance"
            scale = 1.25 if coloured else 1.0
            focal = focal0 + right * (0.2 * scale * half * aspect if coloured else 0.0)
            layout.cameras[(row.name, col)] = (focal, right, up, (ph / 2.0) / (scale * half))
            plotter.subplot(i, j)
            _draw_panel(plotter, row, col, pw, ph, font)
            cam = plotter.camera
            cam.SetParallelProjection(True)
            cam.SetFocalPoint(*focal)
            cam.SetPosition(*(focal + direction * 10.0 * (half + np.ptp(allpts, axis=0).max())))
            cam.SetViewUp(*up)
            cam.SetParallelScale(scale * half)
            plotter.renderer.ResetCameraClippingRange()
    grid = plotter.screenshot(return_img=True)
    zbuffer = plotter.get_image_depth(fill_value=np.nan) if depth else None
    plotter.close()
    if grid.shape[:2] != (gy1 - gy0, gx1 - gx0):
        raise RuntimeError(f"renderer returned {grid.shape[1]}x{grid.shape[0]}, asked for {gx1 - gx0}x{gy1 - gy0}")
    return grid[..., :3], zbuffer


def _draw_panel(plotter, row, col, pw, ph, font):
    """Column `col` of a PanelRow into the plotter's current subplot (pw x ph pixels): the mesh,
    coloured by the row's scalar with a colour bar in the signed-distance column, and the title."""
    kw = dict(smooth_shading=True, specular=0.25, specular_power=20, ambient=0.12, diffuse=0.85)
    mesh = polydata(row.before if col == "before" else row.after, row.triangles)
    if col == "signed_distance":
        bar = dict(vertical=True, position_x=0.80, position_y=0.08, width=0.07, height=0.66,
                   title_font_size=font, label_font_size=font, n_labels=5, fmt="%.1f", color="black")
        mesh.point_data[row.scalar_name] = row.scalar     # one bar per row: pyvista keys its bars by title
        plotter.add_mesh(mesh, scalars=row.scalar_name, cmap=row.cmap, clim=row.clim,
                         scalar_bar_args=dict(title=row.scalar_name, **bar), **kw)
    elif col == "after" and row.after_rgb is not None:
        mesh.point_data["rgb"] = row.after_rgb
        plotter.add_mesh(mesh, scalars="rgb", rgb=True, **kw)
    else:
        plotter.add_mesh(mesh, color=row.colour, **kw)
    title = row.titles[col]
    tsize = _title_size(title, pw, ph)
    plotter.add_text(title, position=(0.02, 1.0 - 2.4 * tsize / ph), viewport=True, font_size=tsize, color="black")


def render_result(source: str | os.PathLike | Result, out: str | os.PathLike, step: int | None = None,
                  size: tuple[int, int] = (1800, 1200), skull: bool = False, outline: bool = True,
                  profile: bool = True) -> Layout:
    """Render one step into the PNG `out` (atomically); returns the Layout.

    source: a result path (step: 1-based, default the last) or a loaded step.Result."""
    result = as_result(source, step, skull=skull)
    w, h = size
    rows = ["profile", "frontal"] + (["skull"] if skull else [])
    layout = picture_layout(size, rows, profile)
    stepname = step_label(result)
    sd = signed_distance(result.skin_before, result.triangles, result.skin_after)
    panels = [skin_row(result, view, sd, stepname) for view in ("profile", "frontal")]
    if skull:
        panels.append(skull_row(result, stepname))
    grid, depth = draw_grid(panels, result.frame, layout, depth=outline)
    gx0, gy0, gx1, gy1 = layout.box
    img = np.full((h, w, 3), 255, np.uint8)
    img[gy0:gy1, gx0:gx1] = grid
    if outline:
        full = np.full((h, gx1), np.nan)
        full[gy0:] = depth
        _draw_outlines(img, full, layout, [r for r in rows if r != "frontal"],
                       max(1, int(round(layout.panel_size()[1] / 250))))
    _draw_header(img, layout.extra["header"], result, stepname)
    if profile:
        _draw_profile(img, layout.extra["profile_plot"], result)
    write_rgb(out, img)
    dmax = float(np.linalg.norm(result.displacement, axis=1).max()) if len(result.triangles) else 0.0
    log.info("wrote %s (%dx%d, step %d of %d, max |displacement| %.3g mm, signed distance %.3g..%.3g mm)",
             out, w, h, result.step, result.steps_done, dmax, sd.min(), sd.max())
    return layout


def _draw_header(img, box, result, stepname):
    """The plan's name and moves, and the step, in the header band."""
    x0, y0, x1, y1 = box
    name, moves = plan_summary(result.plan, result.move_frame, short=True)
    lines = [f"plan: {name} ({stepname})", "moves: " + ("; ".join(moves) or "none")]
    lines = [text.replace("°", " deg") for text in lines]          # Hershey fonts are ASCII
    height = max(y1 - y0, 1)
    for k, text in enumerate(lines):
        # Hershey simplex: ~22 px tall at scale 1; shrunk to fit the width
        width1 = max(cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 1.0, 1)[0][0], 1)
        s = min(height / 3.4 / 22.0, (x1 - x0) * 0.98 / width1)
        cv2.putText(img, text, (x0 + int(0.01 * (x1 - x0)), y0 + int(height * (0.40 + 0.42 * k))),
                    cv2.FONT_HERSHEY_SIMPLEX, s, (0, 0, 0), 1, cv2.LINE_AA)


def _draw_profile(img, box, result):
    """The mid-sagittal profile plot (outputs/profile.py) pasted into `box`."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .profile import draw_profile
    x0, y0, x1, y1 = box
    dpi = 100
    font = float(np.clip((x1 - x0) / 45.0, 4.0, 9.0))       # points: the plot is narrow in small images
    with plt.rc_context({"font.size": font, "legend.fontsize": font * 0.9}):
        fig, ax = plt.subplots(figsize=((x1 - x0) / dpi, (y1 - y0) / dpi), dpi=dpi)
        try:
            rows, info = result.landmarks
            note = draw_profile(ax, rows, info, result.skin_after, result.model_path, font=font)
            ax.set_title("mid-sagittal profile" + (f"\n({note})" if note else ""), fontsize=font)
        except InputError as exc:
            ax.set_axis_off()
            ax.text(0.5, 0.5, f"no profile:\n{exc}", ha="center", va="center", wrap=True)
        fig.tight_layout()
        fig.canvas.draw()
        rgba = np.asarray(fig.canvas.buffer_rgba())
        plt.close(fig)
    ph, pw = min(rgba.shape[0], y1 - y0), min(rgba.shape[1], x1 - x0)
    img[y0:y0 + ph, x0:x0 + pw] = rgba[:ph, :pw, :3]


def _draw_outlines(img, depth, layout, rows, thickness):
    """The before panel's outer contour (from the depth buffer: where the surface
    is) drawn on the before and after panels of `rows`, in OUTLINE_RGB: where
    the face moved, the after panel shows the old outline beside the new one;
    where it did not, both panels stay identical."""
    colour = tuple(int(round(255 * c)) for c in OUTLINE_RGB)
    for row in rows:
        x0, y0, x1, y1 = layout.panels[(row, "before")]
        mask = np.isfinite(depth[y0:y1, x0:x1]).astype(np.uint8)
        mask[:int(0.08 * (y1 - y0))] = 0            # the title band
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        for col in ("before", "after"):
            a0, b0, a1, b1 = layout.panels[(row, col)]
            ww, hh = min(a1 - a0, x1 - x0), min(b1 - b0, y1 - y0)
            panel = np.ascontiguousarray(img[b0:b0 + hh, a0:a0 + ww])
            cv2.drawContours(panel, contours, -1, colour, thickness, lineType=cv2.LINE_AA)
            img[b0:b0 + hh, a0:a0 + ww] = panel


def read_band(path: str | os.PathLike) -> dict | None:
    """The result's /band datasets (simulate --band N) as arrays, None when it has none."""
    import h5py
    with h5py.File(path, "r") as h5:
        if "band" not in h5:
            return None
        return {**{k: h5["band"][k][()] for k in h5["band"]}, "members_count": int(h5["band"].attrs["members"])}


def render_band(source: str | os.PathLike | Result, out: str | os.PathLike, size: tuple[int, int] = (1500, 700)):
    """The band map (PNG): the skin in profile and frontal views, before, the prediction, and
    coloured by the band's radius_90 (mm: 90 % of the ensemble's members lie within it of
    the default member). InputError when the result has no band."""
    result = as_result(source)
    band = read_band(result.path)
    if band is None:
        raise InputError(f"{result.path}: no /band (simulate --band N)")
    radius = np.asarray(band["radius_90"], float)
    rmax = max(float(radius.max()), 1e-6)
    rows = []
    for view in ("profile", "frontal"):
        titles = {"before": f"{view}: before", "after": f"{view}: prediction",
                  "signed_distance": f"{view}: band radius_90 mm ({band['members_count']} members)"}
        rows.append(PanelRow(view, view, result.skin_before, result.skin_after, result.triangles, titles,
                             f"{view} band mm", radius, "magma_r", (0.0, rmax), SKIN_RGB))
    layout = picture_layout(size, ["profile", "frontal"], False)
    grid, _ = draw_grid(rows, result.frame, layout, depth=False)
    w, h = size
    gx0, gy0, gx1, gy1 = layout.box
    img = np.full((h, w, 3), 255, np.uint8)
    img[gy0:gy1, gx0:gx1] = grid
    _draw_header(img, layout.extra["header"], result, step_label(result))
    write_rgb(out, img)
    return layout

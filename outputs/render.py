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

import cv2
import numpy as np

from facepetsc.errors import InputError
from facepetsc.log import get_logger
from facepetsc.texture import write_rgb

from . import landmarks as lm
from .compare import plan_summary
from .step import load_step
from .views import frame_axes, pyvista, signed_distance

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

    def project(self, row, column, points):
        """(col, row) pixel coordinates (float) of world points in that panel."""
        x0, y0, x1, y1 = self.panels[(row, column)]
        focal, right, up, scale = self.cameras[(row, column)]
        d = np.asarray(points, dtype=float) - focal
        cx, cy = (x0 + x1) / 2.0, (y0 + y1) / 2.0
        return np.stack([cx + d @ right * scale, cy - d @ up * scale], axis=-1)


def _polydata(points, triangles):
    pv = pyvista()
    faces = np.hstack([np.full((len(triangles), 1), 3, np.int64), triangles]).ravel()
    return pv.PolyData(np.asarray(points, dtype=float), faces)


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


def _skull_row(data, stepname):
    """(before points, after points, triangles, per-vertex segment or None,
    scalar (mm), titles) of the third row: bone surface, or attachment points."""
    if data.get("bone") is not None:
        b = data["bone"]
        moved = np.linalg.norm(b["moved"] - b["vertices"], axis=1)
        return (b["vertices"], b["moved"], b["triangles"], b["segment"], moved,
                {"before": "bone before", "after": f"bone after, {stepname}, moving in colour",
                 "signed_distance": f"bone displacement, max {moved.max():.2f} mm"})
    smag = np.linalg.norm(data["skull_after"] - data["skull_before"], axis=1)
    return (data["skull_before"], data["skull_after"], data["triangles"], None, smag,
            {"before": "spring attachment points (no bone surface) before",
             "after": f"attachment points after, {stepname}",
             "signed_distance": f"attachment displacement, max {smag.max():.2f} mm"})


def render_result(path: str | os.PathLike, out: str | os.PathLike, step: int | None = None,
                  size: tuple[int, int] = (1800, 1200), skull: bool = False, outline: bool = True,
                  profile: bool = True) -> Layout:
    """Render one step into the PNG `out` (atomically); returns the Layout."""
    data = load_step(path, step, skull=skull)
    pv = pyvista()
    w, h = size
    rows = ["profile", "frontal"] + (["skull"] if skull else [])
    # the grid a whole number of pixels per panel (VTK's viewports are fractions of the window:
    # a fractional panel edge would shift the after panel by a sub-pixel against the before one)
    header = int(round(HEADER * h))
    header += (h - header) % len(rows)
    gw = w - (int(round(PROFILE_WIDTH * w)) if profile else 0)
    gw -= gw % len(COLUMNS)
    layout = Layout(size, rows, COLUMNS, box=(0, header, gw, h))
    layout.extra["header"] = (0, 0, w, header)
    if profile:
        layout.extra["profile_plot"] = (gw, header, w, h)
    tri = data["triangles"]
    frame = data["frame"]
    sd = signed_distance(data["skin_before"], tri, data["skin_after"])
    smax = max(float(np.abs(sd).max()) if sd.size else 0.0, 1e-6)
    dmax = float(np.linalg.norm(data["displacement"], axis=1).max()) if len(tri) else 0.0
    stepname = f"step {data['step']}"
    if data.get("fraction") is not None:
        stepname += f" ({float(data['fraction']):.0%})"
    # each row framed on what it shows (skin rows on the skin, the bone row on the bone)
    framed = {"profile": np.vstack([data["skin_before"], data["skin_after"]])}
    framed["frontal"] = framed["profile"]
    if skull:
        sk_before, sk_after, sk_tri, sk_seg, sk_mag, sk_titles = _skull_row(data, stepname)
        framed["skull"] = np.vstack([sk_before, sk_after])
    x0, y0, x1, y1 = layout.panels[(rows[0], COLUMNS[0])]
    pw, ph = x1 - x0, y1 - y0
    aspect = pw / ph
    font = max(6, int(round(ph * 0.03)))

    plotter = pv.Plotter(off_screen=True, window_size=(gw, h - header), shape=(len(rows), len(COLUMNS)),
                         border=False, lighting="light_kit")
    plotter.set_background(BACKGROUND)
    titles = {"before": "before", "after": f"after, {stepname}",
              "signed_distance": "signed distance mm, + forward"}
    kw = dict(smooth_shading=True, specular=0.25, specular_power=20, ambient=0.12, diffuse=0.85)
    for i, row in enumerate(rows):
        view = "profile" if row == "skull" else row
        direction, up = frame_axes(frame, view)
        allpts = framed[row]
        focal0, right, up, half = _camera(allpts, direction, up, aspect)
        for j, col in enumerate(COLUMNS):
            # the coloured panel: zoomed out 1.25x, the object centred at 40 % of the width,
            # clear of the colour bar at 80 %
            coloured = col == "signed_distance"
            scale = 1.25 if coloured else 1.0
            focal = focal0 + right * (0.2 * scale * half * aspect if coloured else 0.0)
            layout.cameras[(row, col)] = (focal, right, up, (ph / 2.0) / (scale * half))
            plotter.subplot(i, j)
            bar = dict(vertical=True, position_x=0.80, position_y=0.08, width=0.07, height=0.66,
                       title_font_size=font, label_font_size=font, n_labels=5, fmt="%.1f", color="black")
            if row == "skull":
                pts = sk_before if col == "before" else sk_after
                title = sk_titles[col]
                mesh = _polydata(pts, sk_tri)
                if coloured:
                    mesh.point_data["bone mm"] = sk_mag
                    plotter.add_mesh(mesh, scalars="bone mm", cmap="viridis", clim=(0.0, max(sk_mag.max(), 1e-9)),
                                     scalar_bar_args=dict(title="bone mm", **bar), **kw)
                elif col == "after" and sk_seg is not None and np.any(sk_seg >= 0):
                    colours = np.tile(np.array(BONE_RGB), (len(sk_seg), 1))
                    moving = sk_seg >= 0
                    colours[moving] = np.array(SEGMENT_RGB)[sk_seg[moving] % len(SEGMENT_RGB)]
                    mesh.point_data["rgb"] = (255 * colours).astype(np.uint8)
                    plotter.add_mesh(mesh, scalars="rgb", rgb=True, **kw)
                else:
                    plotter.add_mesh(mesh, color=BONE_RGB, **kw)
            else:
                pts = data["skin_before"] if col == "before" else data["skin_after"]
                title = f"{view}: {titles[col]}"
                mesh = _polydata(pts, tri)
                if coloured:
                    label = f"{view} mm"            # one bar per row: pyvista keys its bars by title
                    mesh.point_data[label] = sd
                    plotter.add_mesh(mesh, scalars=label, cmap=SIGNED_CMAP, clim=(-smax, smax),
                                     scalar_bar_args=dict(title=label, **bar), **kw)
                else:
                    plotter.add_mesh(mesh, color=SKIN_RGB, **kw)
            tsize = _title_size(title, pw, ph)
            plotter.add_text(title, position=(0.02, 1.0 - 2.4 * tsize / ph), viewport=True,
                             font_size=tsize, color="black")
            cam = plotter.camera
            cam.SetParallelProjection(True)
            cam.SetFocalPoint(*focal)
            cam.SetPosition(*(focal + direction * 10.0 * (half + np.ptp(allpts, axis=0).max())))
            cam.SetViewUp(*up)
            cam.SetParallelScale(scale * half)
            plotter.renderer.ResetCameraClippingRange()
    grid = plotter.screenshot(return_img=True)
    depth = plotter.get_image_depth(fill_value=np.nan) if outline else None
    plotter.close()
    if grid.shape[:2] != (h - header, gw):
        raise RuntimeError(f"renderer returned {grid.shape[1]}x{grid.shape[0]}, asked for {gw}x{h - header}")
    img = np.full((h, w, 3), 255, np.uint8)
    img[header:, :gw] = grid[..., :3]
    if outline:
        full = np.full((h, gw), np.nan)
        full[header:] = depth
        _draw_outlines(img, full, layout, [r for r in rows if r != "frontal"], max(1, int(round(ph / 250))))
    _draw_header(img, layout.extra["header"], data, stepname)
    if profile:
        _draw_profile(img, layout.extra["profile_plot"], path, data)
    write_rgb(out, img)
    log.info("wrote %s (%dx%d, step %d of %d, max |displacement| %.3g mm, signed distance %.3g..%.3g mm)",
             out, w, h, data["step"], data["steps_done"], dmax, sd.min(), sd.max())
    return layout


def _draw_header(img, box, data, stepname):
    """The plan's name and moves, and the step, in the header band."""
    x0, y0, x1, y1 = box
    name, moves = plan_summary(data.get("plan", ""), data.get("frame"), short=True)
    lines = [f"plan: {name} ({stepname})", "moves: " + ("; ".join(moves) or "none")]
    lines = [text.replace("°", " deg") for text in lines]          # Hershey fonts are ASCII
    height = max(y1 - y0, 1)
    for k, text in enumerate(lines):
        # Hershey simplex: ~22 px tall at scale 1; shrunk to fit the width
        width1 = max(cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 1.0, 1)[0][0], 1)
        s = min(height / 3.4 / 22.0, (x1 - x0) * 0.98 / width1)
        cv2.putText(img, text, (x0 + int(0.01 * (x1 - x0)), y0 + int(height * (0.40 + 0.42 * k))),
                    cv2.FONT_HERSHEY_SIMPLEX, s, (0, 0, 0), 1, cv2.LINE_AA)


def _draw_profile(img, box, path, data):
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
            rows, info = lm.result_landmarks(path, data["step"])
            note = draw_profile(ax, rows, info, data["skin_after"], data.get("model_path"), font=font)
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

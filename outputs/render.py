"""`facepetsc render`: a result.h5 made visible.

One PNG, a grid of panels (docs/outputs.md). Columns: before, after
(step K), after coloured by |displacement| with a colour bar in mm. Rows:
profile (camera on the +x side), frontal (camera in front of the face, on the
−y side); with --skull a third row, the skull in profile before / after /
coloured by its own displacement. All panels of a row share one camera
(parallel projection, screen up = −z), so the before and after panels are
pixel-comparable. pyvista/VTK off-screen, smooth shading, light kit.
"""
from __future__ import annotations

import os

import cv2
import numpy as np

from facepetsc.errors import InputError
from facepetsc.log import get_logger
from facepetsc.texture import write_rgb

from .step import load_step

log = get_logger(__name__)

SKIN_RGB = (0.93, 0.76, 0.66)
BONE_RGB = (0.94, 0.92, 0.84)
BACKGROUND = (1.0, 1.0, 1.0)
OUTLINE_RGB = (0.15, 0.3, 0.85)
COLUMNS = ("before", "after", "displacement")
VIEWS = {
    # name: (direction from the focal point to the camera, screen up)
    "profile": (np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, -1.0])),
    "frontal": (np.array([0.0, -1.0, 0.0]), np.array([0.0, 0.0, -1.0])),
}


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

    panels[(row_name, column_name)] = (x0, y0, x1, y1) pixel box (row 0 = top
    of the image, x1/y1 exclusive); cameras[(row_name, column_name)] =
    (focal, right, up, pixels per mm) of its parallel camera."""

    def __init__(self, size, rows, columns):
        self.size = size
        self.rows = list(rows)
        self.columns = list(columns)
        self.panels = {}
        self.cameras = {}
        w, h = size
        nr, nc = len(self.rows), len(self.columns)
        for i, r in enumerate(self.rows):
            for j, c in enumerate(self.columns):
                self.panels[(r, c)] = (int(round(w * j / nc)), int(round(h * i / nr)),
                                       int(round(w * (j + 1) / nc)), int(round(h * (i + 1) / nr)))

    def project(self, row, column, points):
        """(col, row) pixel coordinates (float) of world points in that panel."""
        x0, y0, x1, y1 = self.panels[(row, column)]
        focal, right, up, scale = self.cameras[(row, column)]
        d = np.asarray(points, dtype=float) - focal
        cx, cy = (x0 + x1) / 2.0, (y0 + y1) / 2.0
        return np.stack([cx + d @ right * scale, cy - d @ up * scale], axis=-1)


def _polydata(points, triangles, scalars=None):
    pv = _pyvista()
    faces = np.hstack([np.full((len(triangles), 1), 3, np.int64), triangles]).ravel()
    mesh = pv.PolyData(np.asarray(points, dtype=float), faces)
    if scalars is not None:
        mesh.point_data["displacement_mm"] = scalars
    return mesh


def _camera(points, view, aspect, margin=1.2, hmargin=1.35):
    """focal, right, up, half-height (mm) of a parallel camera framing `points`."""
    direction, up = VIEWS[view]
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


def _pyvista():
    """pyvista, off-screen; VTK's "bad X server connection" warning silenced
    (it falls back to off-screen rendering, which is what we want)."""
    # imported here, not at the top: pyvista/VTK take about a second to import, and
    # every command of the CLI imports this module
    import pyvista as pv
    try:
        from vtkmodules.vtkCommonCore import vtkLogger
        vtkLogger.SetStderrVerbosity(vtkLogger.VERBOSITY_ERROR)
    except Exception:  # pragma: no cover - older VTK
        pass
    pv.OFF_SCREEN = True
    return pv


def render_result(path: str | os.PathLike, out: str | os.PathLike, step: int | None = None,
                  size: tuple[int, int] = (1800, 1200), skull: bool = False, outline: bool = True) -> Layout:
    """Render the panels of one step into the PNG `out` (atomically); returns the Layout."""
    data = load_step(path, step, skull=skull)
    pv = _pyvista()
    w, h = size
    rows = ["profile", "frontal"] + (["skull"] if skull else [])
    layout = Layout(size, rows, COLUMNS)
    tri = data["triangles"]
    dmag = np.linalg.norm(data["displacement"], axis=1)
    dmax = float(dmag.max()) if dmag.size else 0.0
    geom = [data["skin_before"], data["skin_after"]]
    if skull:
        geom += [data["skull_before"], data["skull_after"]]
        smag = np.linalg.norm(data["skull_after"] - data["skull_before"], axis=1)
    allpts = np.vstack(geom)
    x0, y0, x1, y1 = layout.panels[(rows[0], COLUMNS[0])]
    pw, ph = x1 - x0, y1 - y0
    aspect = pw / ph
    font = max(6, int(round(ph * 0.03)))

    plotter = pv.Plotter(off_screen=True, window_size=(w, h), shape=(len(rows), len(COLUMNS)),
                         border=False, lighting="light_kit")
    plotter.set_background(BACKGROUND)
    stepname = f"step {data['step']}"
    if data.get("fraction") is not None:
        stepname += f" ({float(data['fraction']):.0%})"
    titles = {"before": "before", "after": f"after, {stepname}",
              "displacement": f"displacement, max {dmax:.2f} mm"}
    for i, row in enumerate(rows):
        view = "profile" if row == "skull" else row
        focal0, right, up, half = _camera(allpts, view, aspect)
        for j, col in enumerate(COLUMNS):
            # the coloured panel: object left of centre, the colour bar on the right
            focal = focal0 + right * (0.12 * half * aspect if col == "displacement" else 0.0)
            layout.cameras[(row, col)] = (focal, right, up, (ph / 2.0) / half)
            plotter.subplot(i, j)
            if row == "skull":
                pts = data["skull_before"] if col == "before" else data["skull_after"]
                scal, cmax, label, colour = smag, float(smag.max()), "mm (skull)", BONE_RGB
                title = {"before": "skull before", "after": f"skull after, {stepname}",
                         "displacement": f"skull displacement, max {cmax:.2f} mm"}[col]
            else:
                pts = data["skin_before"] if col == "before" else data["skin_after"]
                scal, cmax, label, colour = dmag, dmax, "mm", SKIN_RGB
                title = f"{view}: {titles[col]}"
            mesh = _polydata(pts, tri)
            kw = dict(smooth_shading=True, specular=0.25, specular_power=20, ambient=0.12, diffuse=0.85)
            if col == "displacement":
                mesh.point_data[label] = scal
                show_bar = row in ("frontal", "skull")
                plotter.add_mesh(mesh, scalars=label, cmap="viridis", clim=(0.0, max(cmax, 1e-9)),
                                 show_scalar_bar=show_bar, **kw,
                                 scalar_bar_args=dict(title=label, vertical=True, position_x=0.80,
                                                      position_y=0.08, width=0.07, height=0.66,
                                                      title_font_size=font, label_font_size=font,
                                                      n_labels=5, fmt="%.1f", color="black"))
            else:
                plotter.add_mesh(mesh, color=colour, **kw)
            # title font: ~4.5 % of the panel height, shrunk to fit the panel width
            # (measured: VTK draws a size-s font ~1.9 s pixels tall, ~0.85 s wide per character)
            tsize = max(4, min(int(round(ph * 0.024)), int(pw * 0.95 / (0.9 * len(title)))))
            plotter.add_text(title, position=(0.02, 1.0 - 2.4 * tsize / ph), viewport=True,
                             font_size=tsize, color="black")
            cam = plotter.camera
            cam.SetParallelProjection(True)
            cam.SetFocalPoint(*focal)
            cam.SetPosition(*(focal + VIEWS[view][0] * 10.0 * (half + np.ptp(allpts, axis=0).max())))
            cam.SetViewUp(*up)
            cam.SetParallelScale(half)
            plotter.renderer.ResetCameraClippingRange()
    img = plotter.screenshot(return_img=True)
    depth = plotter.get_image_depth(fill_value=np.nan) if outline else None
    plotter.close()
    if img.shape[:2] != (h, w):
        raise RuntimeError(f"renderer returned {img.shape[1]}x{img.shape[0]}, asked for {w}x{h}")
    img = np.ascontiguousarray(img[..., :3])
    if outline:
        _draw_outlines(img, depth, layout, [r for r in rows if r != "frontal"], max(1, int(round(ph / 250))))
    write_rgb(out, img)
    log.info("wrote %s (%dx%d, step %d of %d, max |displacement| %.3g mm)",
             out, w, h, data["step"], data["steps_done"], dmax)
    return layout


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

"""`facepetsc render` and `facepetsc export`: a result.h5 made visible and usable.

render: one PNG, a grid of panels (docs/outputs.md). Columns: before, after
(step K), after coloured by |displacement| with a colour bar in mm. Rows:
profile (camera on the +x side), frontal (camera in front of the face, on the
−y side); with --skull a third row, the skull in profile before / after /
coloured by its own displacement. All panels of a row share one camera
(parallel projection, screen up = −z), so the before and after panels are
pixel-comparable. pyvista/VTK off-screen, smooth shading, light kit.

export: skin (and skull) before and after as PLY (binary), OBJ (text) or
STL (binary), single precision, the result's triangles.
"""
import os
import struct

import numpy as np

from .errors import InputError
from .log import get_logger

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


# ---------------------------------------------------------------- reading

def load_step(path, step=None, skull=False):
    """What render/export need from a result file, validated.

    step: 1-based step number, default the last one written. Returns a dict:
    triangles, skin_before, skin_after, displacement, step, steps_done,
    free (or None), skull_before/skull_after (when skull)."""
    from .results import step_name
    from .schema import RESULT_FORMAT, check_format, open_h5
    path = os.fspath(path)
    h5 = open_h5(path)
    with h5:
        check_format(h5, RESULT_FORMAT, path)
        for name in ("mesh/triangles", "initial/skin"):
            if name not in h5:
                raise InputError(f"{path}: missing dataset /{name}")
        steps = sorted(int(k) for k in h5["steps"].keys()) if "steps" in h5 else []
        if not steps:
            raise InputError(f"{path}: the result holds no step yet")
        done = int(h5.attrs.get("steps_done", max(steps)))
        steps = [k for k in steps if k <= done] or steps
        if step is None:
            step = steps[-1]
        step = int(step)
        if step not in steps:
            raise InputError(f"{path}: step {step} out of range (steps {steps[0]}..{steps[-1]})")
        g = h5[step_name(step)]
        if "skin" not in g:
            raise InputError(f"{path}: missing dataset /{step_name(step)}/skin")
        out = {
            "triangles": h5["mesh/triangles"][()].astype(np.int64),
            "skin_before": h5["initial/skin"][()].astype(float),
            "skin_after": g["skin"][()].astype(float),
            "step": step, "steps_done": done,
            "free": h5["free/vertex"][()].astype(bool) if "free/vertex" in h5 else None,
            "fraction": g.attrs.get("fraction"),
        }
        out["displacement"] = (g["displacement"][()].astype(float) if "displacement" in g
                               else out["skin_after"] - out["skin_before"])
        if skull:
            for name in ("initial/skull", f"{step_name(step)}/skull"):
                if name not in h5:
                    raise InputError(f"{path}: --skull: missing dataset /{name}")
            out["skull_before"] = h5["initial/skull"][()].astype(float)
            out["skull_after"] = g["skull"][()].astype(float)
    nv = out["skin_before"].shape[0]
    tri = out["triangles"]
    if tri.ndim != 2 or tri.shape[1] != 3 or tri.size == 0 or tri.min() < 0 or tri.max() >= nv:
        raise InputError(f"{path}: /mesh/triangles must be (nt, 3) indices into {nv} vertices")
    for key in ("skin_before", "skin_after", "displacement", "skull_before", "skull_after"):
        if key in out:
            a = out[key]
            if a.shape != (nv, 3):
                raise InputError(f"{path}: {key} has shape {a.shape}, expected ({nv}, 3)")
            if not np.all(np.isfinite(a)):
                raise InputError(f"{path}: {key} of step {step} holds NaN/Inf")
    return out


def parse_size(text):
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
    import pyvista as pv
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
    try:
        from vtkmodules.vtkCommonCore import vtkLogger
        vtkLogger.SetStderrVerbosity(vtkLogger.VERBOSITY_ERROR)
    except Exception:  # pragma: no cover - older VTK
        pass
    import pyvista as pv
    pv.OFF_SCREEN = True
    return pv


def render_result(path, out, step=None, size=(1800, 1200), skull=False, outline=True):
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
    from .texture import write_rgb
    write_rgb(out, img)
    log.info("wrote %s (%dx%d, step %d of %d, max |displacement| %.3g mm)",
             out, w, h, data["step"], data["steps_done"], dmax)
    return layout


def _draw_outlines(img, depth, layout, rows, thickness):
    """The before panel's outer contour (from the depth buffer: where the surface
    is) drawn on the before and after panels of `rows`, in OUTLINE_RGB: where
    the face moved, the after panel shows the old outline beside the new one;
    where it did not, both panels stay identical."""
    import cv2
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


# ---------------------------------------------------------------- export

FORMATS = ("ply", "obj", "stl")


def _atomic_write(path, data):
    from .texture import _atomic_write_bytes
    _atomic_write_bytes(path, data)


def mesh_bytes(fmt, points, triangles, comment="", scalars=None):
    """The file content of a triangle mesh in `fmt` (single precision)."""
    pts = np.asarray(points, dtype="<f4")
    tri = np.asarray(triangles, dtype=np.int64)
    comment = " ".join(comment.split())
    if fmt == "ply":
        head = ["ply", "format binary_little_endian 1.0", f"comment {comment}" if comment else None,
                "comment quality = |displacement| in mm" if scalars is not None else None,
                f"element vertex {len(pts)}", "property float x", "property float y", "property float z"]
        vdtype = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
        if scalars is not None:
            # "quality": the per-vertex scalar MeshLab and CloudCompare show
            head.append("property float quality")
            vdtype.append(("quality", "<f4"))
        head += [f"element face {len(tri)}", "property list uchar int vertex_indices", "end_header"]
        v = np.empty(len(pts), dtype=vdtype)
        v["x"], v["y"], v["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
        if scalars is not None:
            v["quality"] = scalars
        f = np.empty(len(tri), dtype=[("n", "u1"), ("i", "<i4", 3)])
        f["n"], f["i"] = 3, tri
        return ("\n".join(x for x in head if x is not None) + "\n").encode() + v.tobytes() + f.tobytes()
    if fmt == "obj":
        lines = [f"# {comment}"] if comment else []
        lines.append(f"# {len(pts)} vertices, {len(tri)} triangles, mm")
        body = "\n".join(lines) + "\n"
        body += "".join(f"v {x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in pts.astype(float))
        body += "".join(f"f {a} {b} {c}\n" for a, b, c in tri + 1)
        return body.encode()
    if fmt == "stl":
        p = pts.astype(float)[tri]                                    # (nt, 3, 3)
        n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
        norm = np.linalg.norm(n, axis=1, keepdims=True)
        n = np.divide(n, norm, out=np.zeros_like(n), where=norm > 0)
        rec = np.zeros(len(tri), dtype=[("n", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")])
        rec["n"], rec["v"] = n, p
        header = (comment or "facepetsc").encode("ascii", "replace")[:80].ljust(80, b" ")
        if header.lower().startswith(b"solid"):         # some readers take "solid" for ASCII STL
            header = b"facepetsc " + header[:70]
        return header + struct.pack("<I", len(tri)) + rec.tobytes()
    raise InputError(f"--format {fmt!r}: choose one of {', '.join(FORMATS)}")


def export_paths(path, out, fmt, skull=False):
    """{key: file path} for skin_before, skin_after (+ skull_before, skull_after)."""
    stem = os.path.splitext(os.path.basename(os.fspath(path)))[0]
    if out is None:
        prefix = os.path.splitext(os.fspath(path))[0]
    elif os.path.isdir(out) or str(out).endswith(os.sep):
        prefix = os.path.join(out, stem)
    else:
        prefix = os.fspath(out)
    keys = ["skin_before", "skin_after"] + (["skull_before", "skull_after"] if skull else [])
    return {k: f"{prefix}_{k}.{fmt}" for k in keys}


def export_result(path, fmt, step=None, out=None, skull=False):
    """Write the meshes; returns {key: path}."""
    fmt = str(fmt).lower()
    if fmt not in FORMATS:
        raise InputError(f"--format {fmt!r}: choose one of {', '.join(FORMATS)}")
    data = load_step(path, step, skull=skull)
    paths = export_paths(path, out, fmt, skull)
    dmag = np.linalg.norm(data["displacement"], axis=1)
    base = os.path.basename(os.fspath(path))
    for key, target in paths.items():
        surface, when = key.split("_")
        label = "initial" if when == "before" else f"step {data['step']}"
        comment = f"facepetsc {surface} {when} surgery ({label}) from {base}, mm, CT coordinates"
        scalars = dmag if (fmt == "ply" and key == "skin_after") else None
        _atomic_write(target, mesh_bytes(fmt, data[key], data["triangles"], comment, scalars))
        log.info("wrote %s (%d vertices, %d triangles)", target, len(data[key]), len(data["triangles"]))
    return paths


# ---------------------------------------------------------------- commands

def cmd_render(args):
    render_result(args.file, args.out, step=args.step, size=parse_size(args.size), skull=args.skull)
    return 0


def cmd_export(args):
    export_result(args.file, args.format, step=args.step, out=args.out, skull=args.skull)
    return 0


def register(subparsers):
    p = subparsers.add_parser("render", help="PNG of the face before/after (profile, frontal) and the displacement")
    p.add_argument("file", help="result.h5")
    p.add_argument("--out", required=True, help="PNG to write (e.g. prediction.png)")
    p.add_argument("--step", type=int, default=None, help="step K (1-based; default the last)")
    p.add_argument("--size", default="1800x1200", help="image WIDTHxHEIGHT in pixels (default 1800x1200)")
    p.add_argument("--skull", action="store_true", help="add a row with the skull before/after")
    p.set_defaults(func=cmd_render)

    p = subparsers.add_parser("export", help="skin (and skull) before/after as PLY, OBJ or STL")
    p.add_argument("file", help="result.h5")
    p.add_argument("--format", required=True, choices=FORMATS)
    p.add_argument("--step", type=int, default=None, help="step K (1-based; default the last)")
    p.add_argument("--out", default=None,
                   help="folder (existing, or ending in /) or file-name prefix; default beside the result")
    p.add_argument("--skull", action="store_true", help="the skull attachment surfaces too")
    p.set_defaults(func=cmd_export)

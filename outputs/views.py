"""Mesh helpers shared by the pictures and exports: VTK polydata, outward
normals, the signed distance between two skins, and panels of a scalar on
a mesh with a colour bar on every panel.

pyvista/VTK are imported inside the functions: they take ~1 s to load and
only the commands that draw or export need them.
"""
import os

import numpy as np

VIEWS = {
    # name: (direction from the object to the camera, screen up), in the anatomical frame
    "profile": ("lateral", "superior"),
    "frontal": ("anterior", "superior"),
}


def pyvista():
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


def polydata(points, triangles, **point_data):
    """pyvista.PolyData of a triangle mesh with optional point arrays."""
    pv = pyvista()
    tri = np.asarray(triangles, dtype=np.int64)
    faces = np.hstack([np.full((len(tri), 1), 3, np.int64), tri]).ravel()
    mesh = pv.PolyData(np.asarray(points, dtype=float), faces)
    for name, values in point_data.items():
        mesh.point_data[name] = np.asarray(values)
    return mesh


def outward_triangles(points, triangles):
    """The triangles, reordered if needed so their normals point away from the
    mesh's centroid on average (outward for a head or a face)."""
    p = np.asarray(points, float)[triangles]
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    side = np.sum(n * (p.mean(axis=1) - np.asarray(points, float).mean(axis=0)))
    return triangles if side >= 0 else np.asarray(triangles)[:, ::-1]


def signed_distance(before, triangles, after):
    """Signed distance (mm) of each `after` point from the `before` surface:
    positive outside (in front of the face), negative inside. VTK's
    vtkImplicitPolyDataDistance, with the before surface's triangles
    oriented outward."""
    from vtkmodules.util.numpy_support import numpy_to_vtk, vtk_to_numpy
    from vtkmodules.vtkFiltersCore import vtkImplicitPolyDataDistance
    mesh = polydata(before, outward_triangles(before, triangles))
    mesh = mesh.compute_normals(cell_normals=True, point_normals=True, auto_orient_normals=False,
                                consistent_normals=False, split_vertices=False)
    imp = vtkImplicitPolyDataDistance()
    imp.SetInput(mesh)
    pts = numpy_to_vtk(np.ascontiguousarray(np.asarray(after, dtype=float)), deep=True)
    values = numpy_to_vtk(np.zeros(len(after)), deep=True)
    imp.FunctionValue(pts, values)
    return vtk_to_numpy(values).astype(float).copy()


def frame_axes(frame, view):
    """(camera direction, screen up) unit vectors of a view in the anatomical frame."""
    ant, sup, lat = frame
    axes = {"anterior": ant, "superior": sup, "lateral": lat}
    d, u = VIEWS[view]
    return axes[d], axes[u]


def render_views(meshes, frame, views, panel=(600, 600), margin=1.15):
    """RGB images (h, w, 3) uint8 of the same meshes from each view, all
    framed alike (parallel projection, one scale for every view).

    meshes: [(pyvista mesh, dict of add_mesh keywords)]."""
    pv = pyvista()
    pts = np.vstack([np.asarray(m.points) for m, _ in meshes])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    focal = (lo + hi) / 2.0
    w, h = panel
    images = []
    for view in views:
        direction, up = frame_axes(frame, view)
        right = np.cross(-direction, up)
        d = pts - focal
        half = max(np.abs(d @ up).max() * margin, np.abs(d @ right).max() * margin * h / w, 1e-6)
        plotter = pv.Plotter(off_screen=True, window_size=(w, h), lighting="light_kit")
        plotter.set_background((1.0, 1.0, 1.0))
        for mesh, kw in meshes:
            plotter.add_mesh(mesh, **{"smooth_shading": True, "specular": 0.2, "ambient": 0.15, **kw})
        cam = plotter.camera
        cam.SetParallelProjection(True)
        cam.SetFocalPoint(*focal)
        cam.SetPosition(*(focal + direction * 10.0 * (np.ptp(pts, axis=0).max() + 1.0)))
        cam.SetViewUp(*up)
        cam.SetParallelScale(half)
        plotter.renderer.ResetCameraClippingRange()
        img = plotter.screenshot(return_img=True)
        plotter.close()
        images.append(np.ascontiguousarray(img[..., :3]))
    return images


def render_scalar_panels(out, points, triangles, values, frame, size=(1500, 700), cmap="viridis",
                         clim=None, bar_title="mm", title="", views=("profile", "frontal")):
    """PNG `out`: a scalar on a mesh from each view, a colour bar beside every panel."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import Normalize
    clim = (float(np.min(values)), float(np.max(values))) if clim is None else clim
    mesh = polydata(points, triangles, value=values)
    panel = (int(size[0] / len(views) * 0.8), int(size[1] * 0.85))
    kw = dict(scalars="value", cmap=cmap, clim=clim, show_scalar_bar=False)
    images = render_views([(mesh, kw)], frame, views, panel=panel)
    dpi = 100
    fig, axes = plt.subplots(1, len(views), figsize=(size[0] / dpi, size[1] / dpi), dpi=dpi)
    axes = np.atleast_1d(axes)
    for ax, img, view in zip(axes, images, views):
        ax.imshow(img)
        ax.set_axis_off()
        ax.set_title(view)
        sm = plt.cm.ScalarMappable(norm=Normalize(*clim), cmap=cmap)
        fig.colorbar(sm, ax=ax, fraction=0.046, pad=0.02, label=bar_title)
    if title:
        fig.suptitle(title, fontsize=10)
        fig.subplots_adjust(top=1.0 - 0.05 * (title.count("\n") + 2) * 700 / size[1])
    save_figure(fig, out)


def save_figure(fig, out):
    """Write a matplotlib figure as PNG atomically, then close it."""
    import matplotlib.pyplot as plt

    from facepetsc.schema import atomic_path
    out = os.fspath(out)
    with atomic_path(out) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)

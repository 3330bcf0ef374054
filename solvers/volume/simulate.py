"""`facepetsc simulate model.h5 --plan plan.toml --model volume --out ref.h5`.

The volumetric reference (solvers/volume/scene.py) run as a batch job under
mpirun: every rank reads the model's label volume and the plan, the voxel
system is distributed, rank 0 writes the result. The result has the surface
model's schema (per step `displacement` at the skin vertices, `free/vertex`,
root attribute `model = "volume"`) plus `/volume`: the voxel grid's labels and
the node displacement of the last step, with `<out>_volume.xdmf` for ParaView.
"""
from __future__ import annotations

import json
import os
import resource
import time

import h5py
import numpy as np
from petsc4py import PETSc

from facepetsc.ct_frame import CTFrame
from facepetsc.errors import InputError
from facepetsc.log import get_logger
from facepetsc.paths import claim_result
from facepetsc.results import ResultWriter
from facepetsc.schema import atomic_write_text, open_h5, read_model, sha256_file

from ..checks import check_solver_options, options_in_effect
from ..free_skin import surface_free_vertices
from ..log_stages import log_stage
from ..mpi import collective, on_root
from ..plan import load_plan
from .scene import LABEL_NAMES, SOFT_CLASSES, VolumeScene

log = get_logger(__name__)

FRAME_ATTRS = ("anterior", "superior", "coordinate_frame", "ct_affine")
MODULI_CHOICES = ("table", "homogeneous")


def read_labels(path):
    """(labels (nz, ny, nx) u1, class names) from a model.h5."""
    with open_h5(path) as h5:
        if "tissue/labels" not in h5:
            raise InputError(f"{path}: no tissue label volume (/tissue/labels); preprocess it again "
                             "with this version to use --model volume")
        labels = h5["tissue/labels"][()]
        names = h5["tissue/labels"].attrs.get("names")
        if names is None:
            names = h5["tissue/names"][()]
        names = [n.decode() if isinstance(n, bytes) else str(n) for n in names]
    if labels.ndim != 3:
        raise InputError(f"{path}: /tissue/labels must be 3-D, got shape {labels.shape}")
    if labels.size and labels.max() >= len(names):
        raise InputError(f"{path}: /tissue/labels holds class {labels.max()} but only {len(names)} names")
    return labels, names


def young_moduli(model, kind):
    """Young's modulus per soft class: the model's stiffness table or all equal."""
    if kind not in MODULI_CHOICES:
        raise InputError(f"--moduli must be one of {MODULI_CHOICES}, got {kind!r}")
    if kind == "homogeneous":
        return {name: 1.0 for name in SOFT_CLASSES}
    names = [n.decode() if isinstance(n, bytes) else str(n) for n in model.get("tissue/names", [])]
    stiffness = np.asarray(model.get("tissue/stiffness", []), dtype=float)
    table = dict(zip(names, stiffness))
    missing = [n for n in SOFT_CLASSES if n not in table or not np.isfinite(table[n]) or table[n] <= 0]
    if missing:
        raise InputError(f"model: the stiffness table lacks positive values for {missing}")
    return {n: float(table[n]) for n in SOFT_CLASSES}


def slip_teeth_points(model, plan):
    """The bone-surface points --teeth slip treats as teeth: those the model flags
    (/bone/teeth) and those in the plan's [[teeth]] regions, as the surface
    model's springs take them; None without a bone surface."""
    if "bone/vertices" not in model:
        return None
    vertices = np.asarray(model["bone/vertices"], float)
    teeth = plan.teeth_at(vertices, model.get("bone/label"))
    if "bone/teeth" in model:
        teeth |= np.asarray(model["bone/teeth"]).astype(bool)
    return vertices[teeth]


def volume_xdmf(path, h5):
    """XDMF (3DCoRectMesh) of /volume beside `path`: labels per voxel, displacement per node."""
    g = h5["volume"]
    nn = g["displacement"].shape[:3]
    ne = g["labels"].shape
    origin = g.attrs["origin_mm"]           # x y z
    h = float(g.attrs["voxel_mm"])
    fname = os.path.basename(os.fspath(path))
    text = (
        '<?xml version="1.0" ?>\n<Xdmf Version="3.0"><Domain><Grid Name="volume" GridType="Uniform">'
        f'<Topology TopologyType="3DCoRectMesh" Dimensions="{nn[0]} {nn[1]} {nn[2]}"/>'
        '<Geometry GeometryType="ORIGIN_DXDYDZ">'
        f'<DataItem Dimensions="3" Format="XML">{origin[2]} {origin[1]} {origin[0]}</DataItem>'
        f'<DataItem Dimensions="3" Format="XML">{h} {h} {h}</DataItem></Geometry>'
        '<Attribute Name="displacement_mm" AttributeType="Vector" Center="Node">'
        f'<DataItem Dimensions="{nn[0]} {nn[1]} {nn[2]} 3" NumberType="Float" Precision="4" Format="HDF">'
        f'{fname}:/volume/displacement</DataItem></Attribute>'
        '<Attribute Name="label" AttributeType="Scalar" Center="Cell">'
        f'<DataItem Dimensions="{ne[0]} {ne[1]} {ne[2]}" NumberType="UChar" Precision="1" Format="HDF">'
        f'{fname}:/volume/labels</DataItem></Attribute>'
        '</Grid></Domain></Xdmf>\n')
    atomic_write_text(os.path.splitext(os.fspath(path))[0] + "_volume.xdmf", text)


def write_volume(writer, scene, u):
    """The voxel grid and the last step's node field into the open result file."""
    h5 = writer.h5
    if "volume" in h5:
        del h5["volume"]
    g = h5.create_group("volume")
    g.attrs.update({"origin_mm": scene.lo, "voxel_mm": scene.h, "rotation": scene.frame.rotation,
                    "translation_mm": scene.frame.translation, "label_names": json.dumps(list(LABEL_NAMES)),
                    "description": "voxel grid of the volumetric model, in the CT's index-aligned frame "
                                   "q = R^T (p - t): node (k, j, i) at origin + (i, j, k) * voxel_mm"})
    opts = {"compression": "gzip", "compression_opts": 4, "shuffle": True}
    d = g.create_dataset("labels", data=scene.label, chunks=True, **opts)
    d.attrs.update({"units": "1", "description": "tissue class per voxel (label_names), after coarsening"})
    d = g.create_dataset("element", data=(scene.young > 0).astype(np.uint8), chunks=True, **opts)
    d.attrs.update({"units": "1", "description": "1 where the voxel is a tissue element of the model"})
    d = g.create_dataset("young", data=scene.young.astype(np.float32), chunks=True, **opts)
    d.attrs.update({"units": "relative", "description": "Young's modulus per voxel (0: no element)"})
    d = g.create_dataset("displacement", data=u.astype(np.float32), chunks=True, **opts)
    d.attrs.update({"units": "mm", "description": "node displacement of the last step, grid frame"})
    d = g.create_dataset("prescribed", data=scene.prescribed.astype(np.uint8), chunks=True, **opts)
    d.attrs.update({"units": "1", "description": "1 where the node's displacement is prescribed"})
    d = g.create_dataset("carries", data=(scene.tissue_node | scene.bone_node).astype(np.uint8), chunks=True, **opts)
    d.attrs.update({"units": "1", "description": "1 where the node touches tissue or bone (interpolation weights)"})


def volume_outputs(out):
    """The files a volume run writes beside its result: `<stem>.xdmf`, `<stem>_volume.xdmf`."""
    stem = os.path.splitext(os.fspath(out))[0]
    return [stem + ".xdmf", stem + "_volume.xdmf"]


def run_volume_simulation(model_path, plan_path, out, voxel_mm=2.0, poisson=0.45, margin_mm=None,
                          teeth="bonded", moduli="table", cut="fixed", quiet=True, comm=None, overwrite=False):
    """The batch job; returns (skin displacement (nv, 3) after the last step, scene info) on every rank.

    The output follows the surface job's policy (facepetsc.paths.claim_result, on rank 0
    before the voxel model is built): a second live run on `out` is refused (lock), an
    existing result or unfinished `.partial` is kept unless overwrite; a failed run
    removes only the files it wrote itself."""

    def say(message):
        if not quiet:
            log.info(message)

    pcomm = comm or PETSc.COMM_WORLD
    mpicomm = pcomm.tompi4py()
    t_start = time.perf_counter()
    with log_stage("facepetsc: input"):
        model = collective(mpicomm, read_model, model_path)
        labels, names = collective(mpicomm, read_labels, model_path)
        plan = collective(mpicomm, load_plan, plan_path)
    with log_stage("facepetsc: start-up"):
        # CG + GAMG unless the options say otherwise (solvers/volume/elasticity.py)
        collective(mpicomm, check_solver_options, mpicomm.size, "", default_pc="gamg", default_package=None)
        margin = plan.boundary["margin_mm"] if margin_mm is None else float(margin_mm)
        table = collective(mpicomm, young_moduli, model, moduli)
        if cut not in ("fixed", "free"):
            raise InputError(f"--cut must be 'fixed' or 'free', got {cut!r}")
        claim = on_root(mpicomm, claim_result, out, [model_path, plan_path], side=volume_outputs(out),
                        overwrite=overwrite, resumable=False)
    try:
        return _run_volume(model_path, plan_path, out, voxel_mm, poisson, margin, teeth, moduli, cut, say,
                           pcomm, mpicomm, t_start, model, labels, names, plan, table, claim)
    finally:
        if claim is not None:
            claim.close()


def _run_volume(model_path, plan_path, out, voxel_mm, poisson, margin, teeth, moduli, cut, say,
                pcomm, mpicomm, t_start, model, labels, names, plan, table, claim):
    with log_stage("facepetsc: scene"):
        frame = CTFrame.from_attrs(model["attrs"])
        teeth_points = collective(mpicomm, slip_teeth_points, model, plan) if teeth == "slip" else None
        free = surface_free_vertices(model, plan)
        scene = collective(mpicomm, VolumeScene, labels, names, frame, plan, model["skin/vertices"], free,
                           voxel_mm=voxel_mm, poisson=poisson, margin_mm=margin, moduli=table, teeth=teeth,
                           teeth_points=teeth_points, fixed_faces=cut == "fixed",
                           segment_labels=model.get("labels/volume"), comm=pcomm)
        bone = plan.bone_surface(model)
    t_scene = time.perf_counter() - t_start
    say(f"simulate (volume): {scene.young.shape[::-1]} voxels of {voxel_mm:g} mm from {scene.lo.round(1)} mm, "
        f"{scene.solver.nelements} tissue elements ({scene.dropped} unattached dropped), "
        f"{3 * scene.nfree_nodes} free DOFs, {mpicomm.size} rank(s), teeth {teeth}, moduli {moduli}")
    writer = None

    def open_writer():
        nonlocal writer
        initial = {"mesh/uv": model["mesh/uv"], "mesh/triangles": model["mesh/triangles"],
                   "initial/skin": model["skin/vertices"], "initial/skull": model["skull/vertices"],
                   "free/vertex": free.astype(np.uint8), **bone}
        frame_attrs = {k: model["attrs"][k] for k in FRAME_ATTRS if k in model["attrs"]}
        params = {"plan": plan_path, "voxel_mm": voxel_mm, "poisson": poisson, "margin_mm": margin,
                  "teeth": teeth, "moduli": moduli, "cut": cut, "young_moduli": table}
        writer = ResultWriter.create(out, initial, {
            **frame_attrs, "model_path": os.path.abspath(model_path), "model_sha256": sha256_file(model_path),
            "plan": plan.text, "petsc_options": json.dumps(options_in_effect()), "ranks": mpicomm.size,
            "steps": plan.loading["steps"], "voxel_mm": voxel_mm, "poisson": poisson, "margin_mm": margin,
            "teeth": teeth, "moduli": moduli, "cut": cut, "region_origin_mm": scene.lo,
            "region_voxels": np.array(scene.young.shape[::-1]), "elements": scene.solver.nelements,
            "free_dofs": 3 * scene.nfree_nodes, "dropped_elements": scene.dropped,
            "scene_s": t_scene}, params, model="volume")

    with log_stage("facepetsc: output"):
        on_root(mpicomm, open_writer)
    steps = plan.loading["steps"]
    skin = None
    try:
        for k in range(1, steps + 1):
            scene.solver.announce = lambda line, k=k: say(f"  step {k}/{steps}: {line}")   # say: nothing when quiet
            u, skin = scene.solve(k / steps)
            s = scene.solver
            info = {"fraction": k / steps, "ksp_reason": json.dumps([s.reason]), "ksp_iterations": s.iterations,
                    "true_residual": s.residual, "assemble_s": s.timings.get("assemble_s", 0.0),
                    "pc_setup_s": s.timings["pc_setup_s"], "solve_s": s.timings["ksp_solve_s"]}
            say(f"  step {k}/{steps}: max skin displacement {np.linalg.norm(skin, axis=1).max():.3f} mm, "
                f"{s.iterations} iterations ({s.reason}, true residual {s.residual:.1e}), assemble "
                f"{info['assemble_s']:.2f} s, PC set-up {info['pc_setup_s']:.2f} s, solve {info['solve_s']:.2f} s")
            transforms = np.array([seg.matrix(k / steps) for seg in plan.segments]).reshape(-1, 4, 4)
            with log_stage("facepetsc: output"):
                on_root(mpicomm, lambda: writer.write_step(k, {"displacement": skin,
                                                               "segment_transforms": transforms}, info))
        with log_stage("facepetsc: output"):
            peak_mb = mpicomm.allgather(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0)
            # the options as the solver set itself up (defaults included)
            petsc_options = options_in_effect(scene.solver.ksp)
            on_root(mpicomm, lambda: (write_volume(writer, scene, u), volume_xdmf(out, writer.h5),
                                      writer.set_attrs(total_s=time.perf_counter() - t_start,
                                                       peak_rss_mb=np.array(peak_mb), petsc_options=petsc_options),
                                      writer.finish()))
    except BaseException:  # an interrupted volume run cannot be resumed: its .partial goes too
        if mpicomm.rank == 0 and writer is not None:
            with_h5 = getattr(writer, "h5", None)
            if isinstance(with_h5, h5py.File) and with_h5.id.valid:
                with_h5.close()
        if claim is not None:
            # only what this run wrote (it holds the lock): never another run's files
            claim.discard_written()
        raise
    finally:
        with log_stage("facepetsc: output"):
            scene.destroy()
    say(f"simulate (volume): wrote {out} (and {os.path.splitext(out)[0]}.xdmf, _volume.xdmf) "
        f"in {time.perf_counter() - t_start:.1f} s")
    return skin, scene

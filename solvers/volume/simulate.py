"""`facepetsc simulate model.h5 --plan plan.toml --model volume --out ref.h5`.

The volumetric reference (solvers/volume/scene.py) run as a batch job under
mpirun: every rank reads the model's label volume and the plan, the voxel
system is distributed, rank 0 writes the result (solvers/job.py, the surface
job's output path). The result has the surface model's schema (per step
`displacement` at the skin vertices, `free/vertex`, root attribute
`model = "volume"`) plus `/volume`: the voxel grid's labels and the node
displacement of the last step, with `<out>_volume.xdmf` for ParaView
(facepetsc/results.py, docs/schema.md).
"""
from __future__ import annotations

import json
import os
import resource
import time

import numpy as np
from petsc4py import PETSc

from facepetsc.ct_frame import CTFrame
from facepetsc.errors import InputError
from facepetsc.log import get_logger, status_lines
from facepetsc.schema import CONTACT_DATASETS, open_h5, write_dataset

from ..checks import check_solver_options
from ..free_skin import surface_free_vertices
from ..job import ResultJob, read_inputs
from ..log_stages import log_stage
from ..mpi import collective
from .hyperelastic import element_strains
from .scene import LABEL_NAMES, SOFT_CLASSES, VolumeScene

__all__ = ["run_volume_simulation", "newton_history", "read_labels", "young_moduli", "slip_teeth_points",
           "MODULI_CHOICES"]

log = get_logger(__name__)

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


def write_volume(writer, scene, u, contact=None):
    """The voxel grid and the last step's node field u (grid frame) into the open result file;
    contact: the model's contact_state() (its nodes into /volume/contact_*), or None."""
    strain, jbar = element_strains(u, scene.young > 0, scene.h)
    if scene.slit_node is not None and len(scene.solver.dup_nodes):      # the slit's +z side sees the copies
        below = np.zeros(scene.young.shape, dtype=bool)
        below[scene.slit_level:] = True
        strain_b, jbar_b = element_strains(scene.copy_side_field(u), (scene.young > 0) & below, scene.h)
        strain = np.where(below[..., None], strain_b, strain)
        jbar = np.where(below, jbar_b, jbar)
    writer.write_volume(
        {"origin_mm": scene.lo, "voxel_mm": scene.h, "rotation": scene.frame.rotation,
         "translation_mm": scene.frame.translation, "label_names": list(LABEL_NAMES)},
        {"labels": scene.label, "element": scene.young > 0, "young": scene.young, "displacement": u,
         "prescribed": scene.prescribed, "carries": scene.tissue_node | scene.bone_node,
         "green_strain": strain, "jacobian": jbar})
    parts = [(kind, part) for kind, part in ((1, (contact or {}).get("teeth")), (2, (contact or {}).get("slit")))
             if part is not None]
    if parts:
        group = writer.h5["volume"]
        data = {"contact_node": np.concatenate([p[0] for _, p in parts]).astype(np.int32),
                "contact_kind": np.concatenate([np.full(len(p[0]), k) for k, p in parts]).astype(np.uint8),
                "contact_gap": np.concatenate([p[1] for _, p in parts]).astype(np.float32),
                "contact_pressure": (np.concatenate([p[2] for _, p in parts]) / scene.h ** 2).astype(np.float32)}
        if (contact or {}).get("slit") is not None:
            data["slit_displacement"] = scene.solver.dup_state.astype(np.float32)
        for name, values in data.items():
            write_dataset(group, name, values, table=CONTACT_DATASETS)


def newton_history(history):
    """The Newton iterations of a step's load increments (VoxelHyperelastic.history) as rows
    (fraction of the plan the increment went to, iteration, residual norm, converged 1/0)."""
    rows = [(r["fraction"], k, res, r["reason"].startswith("CONVERGED"))
            for r in history for k, res in enumerate(r["residuals"])]
    return np.array(rows, dtype=float).reshape(-1, 4)


def run_volume_simulation(model_path, plan_path, out, voxel_mm=2.0, poisson=0.45, margin_mm=None,
                          teeth="bonded", moduli="table", cut="fixed", quiet=True, comm=None, overwrite=False,
                          material="linear", lips="fused"):
    """The batch job (collective: call it on every rank).

    The model is checked first, as the surface job checks it (solvers/inputs.py: one
    line naming the dataset, not NaN in the result or a traceback). The output
    follows the surface job's path (solvers/job.py, claimed on rank 0 before the
    voxel model is built): a second live run on `out` is refused (lock), an existing
    result or unfinished `.partial` is kept unless overwrite; a failed run removes
    only the files it wrote itself (a volume run cannot be resumed).

    Args:
        model_path, plan_path: model.h5 (with its label volume) and plan.toml.
        out: result.h5.
        voxel_mm, poisson, margin_mm, teeth, moduli, cut, material, lips: the model's options
            (`simulate --model volume --help`; margin_mm None: the plan's boundary.margin_mm).
        quiet: no status lines (else rank 0 logs them).
        comm: the PETSc or mpi4py communicator (default: PETSc.COMM_WORLD).
        overwrite: replace an existing result or unfinished `.partial`.

    Returns:
        (skin displacement (nv, 3) after the last step, the VolumeScene), on every rank.
    """
    say = status_lines(log, quiet)
    pcomm = comm or PETSc.COMM_WORLD
    mpicomm = pcomm.tompi4py()
    t_start = time.perf_counter()
    model, plan = read_inputs(mpicomm, model_path, plan_path)
    with log_stage("facepetsc: input"):
        labels, names = collective(mpicomm, read_labels, model_path)
    with log_stage("facepetsc: start-up"):
        # CG + GAMG unless the options say otherwise (solvers/volume/elasticity.py)
        collective(mpicomm, check_solver_options, mpicomm.size, "", default_pc="gamg", default_package=None)
        options = {"voxel_mm": voxel_mm, "poisson": poisson,
                   "margin_mm": plan.boundary.margin_mm if margin_mm is None else float(margin_mm),
                   "teeth": teeth, "moduli": moduli, "cut": cut, "material": material, "lips": lips}
        table = collective(mpicomm, young_moduli, model, moduli)
        if cut not in ("fixed", "free"):
            raise InputError(f"--cut must be 'fixed' or 'free', got {cut!r}")
        job = ResultJob(mpicomm, out, model_path, plan_path, model="volume", overwrite=overwrite)
    try:
        scene, free, bone = _scene(model, labels, names, plan, options, table, pcomm, mpicomm)
        try:
            skin = _steps(scene, model, plan, free, bone, options, table, job, say, t_start)
        finally:
            with log_stage("facepetsc: output"):
                scene.destroy()
    except BaseException:
        job.abandon()
        raise
    finally:
        job.close()
    say(f"simulate (volume): wrote {job.out} (and {os.path.splitext(job.out)[0]}.xdmf, _volume.xdmf) "
        f"in {time.perf_counter() - t_start:.1f} s")
    return skin, scene


def _scene(model, labels, names, plan, options, table, pcomm, mpicomm):
    """The voxel model of the plan (VolumeScene), the free skin (the surface model's) and
    the bone surface with its segments (Plan.bone_surface)."""
    with log_stage("facepetsc: scene"):
        frame = CTFrame.from_attrs(model["attrs"])
        needs_teeth = options["teeth"] in ("slip", "contact") or options["lips"] == "slit"
        teeth_points = collective(mpicomm, slip_teeth_points, model, plan) if needs_teeth else None
        free = surface_free_vertices(model, plan)
        scene = collective(mpicomm, VolumeScene, labels, names, frame, plan, model["skin/vertices"], free,
                           voxel_mm=options["voxel_mm"], poisson=options["poisson"], margin_mm=options["margin_mm"],
                           moduli=table, teeth=options["teeth"], teeth_points=teeth_points,
                           fixed_faces=options["cut"] == "fixed", segment_labels=model.get("labels/volume"),
                           comm=pcomm, material=options["material"], lips=options["lips"],
                           anterior=model["attrs"].get("anterior", (0.0, -1.0, 0.0)))
        bone = plan.bone_surface(model)
    return scene, free, bone


def _steps(scene, model, plan, free, bone, options, table, job, say, t_start):
    """The result file, the steps (each a solve, rank 0 writing it) and the finish:
    returns the skin displacement (nv, 3) of the last step."""
    mpicomm = job.mpicomm
    scene_s = time.perf_counter() - t_start
    say(f"simulate (volume): {scene.young.shape[::-1]} voxels of {options['voxel_mm']:g} mm from "
        f"{scene.lo.round(1)} mm, {scene.solver.nelements} tissue elements ({scene.dropped} unattached dropped), "
        f"{3 * scene.nfree_nodes} free DOFs, {mpicomm.size} rank(s), teeth {options['teeth']}, "
        f"moduli {options['moduli']}, lips {options['lips']}")
    if scene.bridging:
        say(f"simulate (volume): {scene.bridging} tissue elements between bones that move against each other left "
            f"out ({scene.thin_layer} of them in thin layers the plan shears > -facepetsc_bridge_shear, "
            f"{scene.hanging} the tissue those leave hanging)")
    if scene.slit_node is not None:
        say(f"simulate (volume): lip slit at z = {scene.slit_z_mm:.1f} mm (grid), node level {scene.slit_level}: "
            f"{int(scene.slit_face.sum())} voxel faces, {int(scene.slit_node.sum())} nodes duplicated")
    initial = {"mesh/uv": model["mesh/uv"], "mesh/triangles": model["mesh/triangles"],
               "initial/skin": model["skin/vertices"], "initial/skull": model["skull/vertices"],
               "free/vertex": free.astype(np.uint8), **bone}
    job.create(model, plan, initial, {
        **options, "region_origin_mm": scene.lo, "region_voxels": np.array(scene.young.shape[::-1]),
        "elements": scene.solver.nelements, "free_dofs": 3 * scene.nfree_nodes, "dropped_elements": scene.dropped,
        "scene_s": scene_s}, {"plan": job.plan_path, **options, "young_moduli": table})
    steps = plan.loading.steps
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
        data = {"displacement": skin}
        if scene.material != "linear":
            data["newton_history"] = newton_history(s.history)
            info.update(increments=len(s.history), newton_iterations=sum(r["iterations"] for r in s.history),
                        snes_reason=s.reason,
                        newton_retries=sum(r.get("tangent", "exact") != "exact" for r in s.history),
                        # the answer's smallest J: over the increments kept, not those cut and retried
                        min_j=min(r["min_j"] for r in s.history if r.get("accepted", True)))
            say(f"  step {k}/{steps}: {len(s.history)} load increment(s) ({info['newton_retries']} retried with "
                f"-facepetsc_newton_retry), {info['newton_iterations']} Newton iterations ({s.reason}), smallest J "
                f"{info['min_j']:.3f}")
            contact = s.contact_state()
            for kind, part in contact.items():
                if part is not None:
                    info[f"{kind}_contact_nodes"] = int(np.sum(part[1] < 0.0))
                    info[f"{kind}_max_penetration_mm"] = float(max(0.0, -part[1].min())) if len(part[1]) else 0.0
                    say(f"  step {k}/{steps}: {kind} contact: {info[f'{kind}_contact_nodes']} of {len(part[1])} "
                        f"nodes in contact, penetration up to {info[f'{kind}_max_penetration_mm']:.3g} mm")
        job.write_step(k, data, info)
    with log_stage("facepetsc: output"):
        peak_mb = mpicomm.allgather(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0)
    contact = scene.solver.contact_state() if scene.material != "linear" else None
    job.finish(add=lambda writer: write_volume(writer, scene, u, contact), ksps=(scene.solver.ksp,),
               total_s=time.perf_counter() - t_start, peak_rss_mb=np.array(peak_mb))
    return skin

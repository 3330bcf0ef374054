"""The clinical frame follows the head, not the scanner: the shipped CT turned 10 degrees about each axis gives
the same frame (turned with it) and the same clinical move (advance, impact, shift, pitch about the condyles)
moves the bone by the same vector in the clinical frame."""
import math
import os

import numpy as np
import pytest
from scipy import ndimage as ndi

from facepetsc.preprocess import bone_landmarks as bl
from facepetsc.preprocess.clinical_frame import FRANKFORT
from facepetsc.solvers.plan import parse_plan, resolve_plan

CTHEAD = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data", "cthead.npz")
pytestmark = pytest.mark.skipif(not os.path.exists(CTHEAD), reason="shipped CT not found")
ANTERIOR, SUPERIOR = np.array([0.0, -1.0, 0.0]), np.array([0.0, 0.0, -1.0])
MOVE = 'advance_mm = 5\nimpact_mm = 2\nshift_mm = 1\npitch_deg = 3\npivot = "condyles"\n'


def _rotation(axis, deg):
    k = np.zeros(3)
    k[axis] = 1.0
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    t = math.radians(deg)
    return np.eye(3) + math.sin(t) * kx + (1 - math.cos(t)) * kx @ kx


def _model(found):
    """What resolution reads of a model: the clinical frame and the landmarks (internal mm = the model's here)."""
    f = found.frame
    names = [n for n in bl.NAMES if found.found(n)]
    return {"attrs": {"clinical_origin_mm": f.origin, "clinical_anterior": f.anterior, "clinical_superior": f.superior,
                      "clinical_left": f.left}, "landmarks/bone_names": np.array(names),
            "landmarks/bone_positions": np.array([found.positions[n] for n in names])}


def _move_in_clinical(found, point):
    """The bone displacement of `point` under MOVE resolved on `found`, in its clinical frame (a, s, l)."""
    seg = resolve_plan(parse_plan("[[segment]]\nbox_min_mm = [-1e4, -1e4, -1e4]\n" + MOVE), _model(found)).segments[0]
    d = seg.transform(point[None])[0] - point
    f = found.frame
    return np.array([d @ f.anterior, d @ f.superior, d @ f.left])


@pytest.fixture(scope="module")
def ct():
    d = np.load(CTHEAD)
    hu = d["volume"].astype(np.float32) - 1024.0
    spacing = d["spacing_mm"]
    return hu, spacing, bl.find_bone_landmarks(hu, spacing, 300.0, ANTERIOR, SUPERIOR)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_turned_head_same_frame_same_move(ct, axis):
    hu, spacing, found = ct
    assert found.frame_source == FRANKFORT
    rot = _rotation(axis, 10.0)
    centre = np.array([128.0, 128.0, 113.0])                       # mm (x, y, z): the volume's middle
    m = np.diag(1 / spacing) @ rot.T[::-1, ::-1] @ np.diag(spacing)
    c = centre[::-1] / spacing
    turned_hu = ndi.affine_transform(hu, m, offset=c - m @ c, order=1, cval=-1024.0)
    turned = bl.find_bone_landmarks(turned_hu, spacing, 300.0, ANTERIOR, SUPERIOR)
    assert turned.frame_source == FRANKFORT
    for mine, theirs in ((found.frame.anterior, turned.frame.anterior), (found.frame.superior, turned.frame.superior),
                         (found.frame.left, turned.frame.left)):
        # a frame bound to the scanner would be 10 degrees off; 3.5: a 2 mm slice is 1.4 degrees on the 80 mm
        # porion-orbitale line, at either end
        assert math.degrees(math.acos(np.clip((rot @ mine) @ theirs, -1, 1))) < 3.5
    # the same clinical move moves the chin by the same vector in the clinical frame, within 0.6 mm
    pog = found.positions["pogonion"]
    here = _move_in_clinical(found, pog)
    there = _move_in_clinical(turned, centre + rot @ (pog - centre))
    assert np.linalg.norm(here) > 5.0
    assert np.linalg.norm(here - there) <= 0.6, (here, there)


def test_feet_first_and_head_first_dicom_same_movement_in_the_clinical_frame(tmp_path):
    """The skull phantom written as a head-first and as a feet-first DICOM series: the same clinical frame and
    landmarks in LPS, and the same preset and move (Le Fort I, advance 4, impact 1.5) give the same soft-tissue
    movement in the clinical frame."""
    from ct_inputs import VARIANTS, phantom_affine, variant
    from mpi4py import MPI
    from skull_phantom import SkullPhantom

    from facepetsc import cli
    from facepetsc.preprocess.dicom import write_dicom
    from facepetsc.results import ResultFile
    from facepetsc.schema import clinical_frame, read_model
    rank = MPI.COMM_WORLD.rank
    sp = SkullPhantom()
    hu = np.round(sp.volume()).astype(np.int16)
    a0 = phantom_affine(sp.ph.spacing)
    plan = tmp_path / "plan.toml"
    plan.write_text('[[segment]]\nname = "maxilla"\npreset = "lefort1"\nadvance_mm = 4\nimpact_mm = 1.5\n'
                    '[boundary]\nmode = "auto"\nmargin_mm = 15.0\n[loading]\nspring_model = "coupled"\n')
    moved, frames, marks = {}, {}, {}
    for name in ("axial feet-to-head HFS (usual DICOM order)", "axial FFS"):
        tag = "ffs" if "FFS" in name else "hfs"
        v, a = variant(hu, a0, *VARIANTS[name])
        write_dicom(tmp_path / tag, v, a)
        model_path, out = str(tmp_path / f"{tag}.h5"), str(tmp_path / f"{tag}_result.h5")
        assert cli.main(["preprocess", str(tmp_path / tag), "--out", model_path, "--triangles", "1200", "-q"]) == 0
        assert cli.main(["simulate", model_path, "--plan", str(plan), "--out", out, "-q", "--overwrite"]) == 0
        model = read_model(model_path)
        frames[tag] = clinical_frame(model["attrs"])
        marks[tag] = model["landmarks/bone_positions"]
        if rank == 0:                          # the job writes its result on rank 0
            with ResultFile(out) as r:
                d = r.step(r.steps[-1])["displacement"]
            _, ant, sup, left, _ = frames[tag]
            moved[tag] = np.column_stack([d @ ant, d @ sup, d @ left])
    assert frames["hfs"][4] == frames["ffs"][4] == FRANKFORT
    for x, y in zip(frames["hfs"][:4], frames["ffs"][:4]):
        assert np.allclose(x, y, atol=1e-9)
    assert np.allclose(np.nan_to_num(marks["hfs"], nan=-1), np.nan_to_num(marks["ffs"], nan=-1), atol=1e-9)
    if rank == 0:
        assert np.max(np.abs(moved["hfs"][:, 0])) > 1.0                     # the face moved forward
        assert np.max(np.abs(moved["hfs"] - moved["ffs"])) <= 1e-6

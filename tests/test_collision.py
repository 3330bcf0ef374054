"""Bone-bone collision (solvers/collision.py): a plan that drives bone into bone is refused
before the solve, by both models."""
import os

import numpy as np
import pytest
from petsc4py import PETSc

from facepetsc.ct_frame import CTFrame
from facepetsc.solvers.collision import FIXED, bone_collisions
from facepetsc.solvers.plan import parse_plan


def two_blocks():
    """Bone: an upper block (z 0..9 voxels, fixed) and a lower one (z 11..20) under a 1 mm gap."""
    bone = np.zeros((24, 30, 30), dtype=bool)
    bone[0:10, 5:25, 5:25] = True
    bone[11:21, 5:25, 5:25] = True
    return bone, CTFrame((1.0, 1.0, 1.0))


def plan_moving(t, extra=""):
    return parse_plan(f"""
[[segment]]
name = "lower"
box_min_mm = [0.0, 0.0, 10.5]
box_max_mm = [40.0, 40.0, 40.0]
translation_mm = {list(t)}
{extra}""")


def test_bone_driven_into_bone_is_found_as_deep_as_it_goes():
    bone, frame = two_blocks()
    found = bone_collisions(bone, frame, plan_moving([0.0, 0.0, -7.0]))
    assert len(found) == 1 and found[0]["a"] == 0 and found[0]["b"] == FIXED
    # 7 mm up across a 1 mm gap: 6 mm deep (sampled in eighths of the plan, plus the surface layer)
    assert 4.5 <= found[0]["depth_mm"] <= 7.0, found
    assert found[0]["fraction"] == 1.0
    deeper = bone_collisions(bone, frame, plan_moving([0.0, 0.0, -9.0]))
    assert deeper[0]["depth_mm"] > found[0]["depth_mm"] + 1.0


@pytest.mark.parametrize("t", [[0.0, 8.0, 0.0], [5.0, -3.0, 0.0], [0.0, 0.0, 6.0], [0.0, 0.0, -0.9]],
                         ids=["slide", "slide-oblique", "away", "into-the-gap"])
def test_bone_sliding_past_or_moving_away_collides_with_nothing(t):
    bone, frame = two_blocks()
    assert bone_collisions(bone, frame, plan_moving(t)) == []


def test_two_moving_segments_collide_with_each_other_only_when_they_meet():
    bone, frame = two_blocks()
    upper = """
[[segment]]
name = "upper"
box_min_mm = [0.0, 0.0, 0.0]
box_max_mm = [40.0, 40.0, 10.4]
translation_mm = {t}
"""
    together = bone_collisions(bone, frame, plan_moving([0.0, 3.0, -5.0], upper.format(t=[0.0, 3.0, -5.0])))
    assert together == []
    meet = bone_collisions(bone, frame, plan_moving([0.0, 0.0, -4.0], upper.format(t=[0.0, 0.0, 4.0])))
    assert {(c["a"], c["b"]) for c in meet} == {(0, 1), (1, 0)}
    assert meet[0]["depth_mm"] > 4.0


def test_a_segment_naming_a_part_moves_that_part_alone():
    """A box over both blocks moves them together (nothing collides); the same box naming the lower block's part
    (the model's part map: upper skull, lower mandible) moves the lower one alone, into the fixed upper one."""
    bone, frame = two_blocks()
    parts = np.where(bone, 1, 0).astype(np.uint8)
    parts[11:21] = np.where(bone[11:21], 2, 0)
    model = {"bone/part_voxels": parts, "attrs": {"spacing_mm": np.array([1.0, 1.0, 1.0])}}
    both = "box_min_mm = [0.0, 0.0, 0.0]\nbox_max_mm = [40.0, 40.0, 40.0]\ntranslation_mm = [0.0, 0.0, -7.0]\n"
    assert bone_collisions(bone, frame, parse_plan("[[segment]]\n" + both).on_model(model)) == []
    lower = parse_plan('[[segment]]\npart = "mandible"\n' + both).on_model(model)
    found = bone_collisions(bone, frame, lower)
    assert found and found[0]["a"] == 0 and found[0]["b"] == FIXED and not found[0]["at_cut"]
    assert 4.5 <= found[0]["depth_mm"] <= 7.0, found


def joined_block():
    """Bone: one block (z 0..20 voxels) that a plan's box cuts at z = 10.5 mm; the first
    rows of the lower part flagged as teeth-like voxels in the second case."""
    bone = np.zeros((24, 30, 30), dtype=bool)
    bone[0:21, 5:25, 5:25] = True
    return bone, CTFrame((1.0, 1.0, 1.0))


def test_overlap_at_the_cut_is_told_apart_from_bone_driven_across_a_gap():
    """An impaction through the cut (the two parts were joined there): overlap at the cut,
    as deep as the move, never a collision; the same move across a 1 mm gap is a collision."""
    bone, frame = joined_block()
    at_cut = bone_collisions(bone, frame, plan_moving([0.0, 0.0, -5.0]))
    assert at_cut and all(c["at_cut"] for c in at_cut), at_cut
    assert 4.0 <= at_cut[0]["depth_mm"] <= 7.0
    gap, frame = two_blocks()
    across = bone_collisions(gap, frame, plan_moving([0.0, 0.0, -7.0]))
    assert across and not any(c["at_cut"] for c in across), across
    # teeth are not cut faces: the same joined block with its cut rows flagged as teeth collides
    teeth = np.zeros_like(bone)
    teeth[8:14] = True
    tooth = bone_collisions(bone, frame, plan_moving([0.0, 0.0, -5.0]), teeth=teeth)
    assert any(not c["at_cut"] and c["depth_mm"] >= 4.0 for c in tooth), tooth


def test_a_rotation_that_passes_through_bone_between_steps_is_caught():
    """Bone swung a full turn, through the other block and home again by the last step: the check visits
    eighths of the plan, not the steps alone."""
    bone = np.zeros((30, 40, 40), dtype=bool)
    bone[10:20, 25:35, 15:25] = True      # a fixed block
    bone[10:20, 5:15, 15:25] = True       # the arm that swings
    plan = parse_plan("""
[[segment]]
name = "arm"
box_min_mm = [0.0, 0.0, 0.0]
box_max_mm = [40.0, 20.0, 30.0]
rotation_deg = 360.0
rotation_axis = [1.0, 0.0, 0.0]
rotation_center_mm = [20.0, 20.0, 15.0]
translation_mm = [0.0, 0.0, 0.0]
[loading]
steps = 1
""")
    found = bone_collisions(bone, CTFrame((1.0, 1.0, 1.0)), plan)
    assert found and found[0]["depth_mm"] > 4.0 and found[0]["fraction"] < 1.0
    assert bone_collisions(bone, CTFrame((1.0, 1.0, 1.0)), plan, fractions=[1.0]) == []


COLLIDING_PLAN = """
[[segment]]
name = "mandible"
box_min_mm = [0.0, 0.0, 66.0]
box_max_mm = [96.0, 47.5, 96.0]
translation_mm = [0.0, -2.0, -12.0]
[boundary]
margin_mm = 15.0
"""


@pytest.mark.parametrize("model", ["surface", "volume"])
def test_simulate_refuses_a_plan_that_drives_bone_into_bone(model_path, tmp_path, capsys, model):
    """The phantom's lower bone pushed 12 mm up into the fixed bone above its 2 mm gap: one line
    naming both bodies and the depth, exit 2, no output, for both models."""
    from facepetsc import cli
    plan = tmp_path / "plan.toml"
    plan.write_text(COLLIDING_PLAN)
    out = tmp_path / "r.h5"
    extra = ["--model", "volume", "--voxel-mm", "4"] if model == "volume" else []
    assert cli.main(["simulate", model_path, "--plan", str(plan), "--out", str(out)] + extra) == 2
    err = capsys.readouterr().err
    if PETSc.COMM_WORLD.rank == 0:
        lines = err.strip().splitlines()
        assert len(lines) == 1 and "Traceback" not in err, err
        assert "bone-bone collision" in lines[0] and "'mandible'" in lines[0] and "fixed bone" in lines[0]
        depth = float(lines[0].split(" mm into")[0].split()[-1])
        assert 4.5 < depth <= 12.5, lines[0]
    assert not out.exists() and not os.path.exists(str(out) + ".partial")

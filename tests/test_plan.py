"""The plan's reference is its declarations: docs/plan.md is generated from the
tables of solvers/plan.py, so a key cannot be added undocumented, and every key
carries its meaning."""
import os
from dataclasses import fields

from facepetsc.solvers.plan import TABLES, Param, parse_plan, plan_epilog, plan_reference

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_docs_plan_md_is_the_generated_reference():
    with open(os.path.join(ROOT, "docs", "plan.md")) as f:
        assert f.read() == plan_reference(), "docs/plan.md is stale: python -m facepetsc.solvers.plan > docs/plan.md"


def test_every_key_is_declared_with_its_meaning_and_documented():
    reference, epilog = plan_reference(), plan_epilog()
    for name, cls, _ in TABLES:
        assert name in epilog
        for f in fields(cls):
            param = f.metadata.get("param")
            assert isinstance(param, Param) and param.meaning, (cls.__name__, f.name)
            assert f"| `{f.name}` |" in reference and f.name in epilog, (cls.__name__, f.name)


def test_the_defaults_are_the_declared_ones():
    """A plan of one segment takes every other key's declared default (force_scale's per spring model)."""
    plan = parse_plan("[[segment]]\nlabel = 1\n[loading]\nspring_model = \"coupled\"\n")
    assert plan.loading.force_scale == 1.0 and plan.loading.steps == 1 and plan.boundary.mode == "auto"
    assert plan.segments[0].name == "segment1" and list(plan.material.beta) == [0.02, 0.04, 0.02]


def test_every_spring_model_the_plan_takes_has_its_class():
    from facepetsc.solvers.plan import SPRING_MODELS
    from facepetsc.solvers.surface.springs import SPRING_MODEL
    assert sorted(SPRING_MODEL) == sorted(SPRING_MODELS)
    assert all(SPRING_MODEL[name].name == name for name in SPRING_MODELS)

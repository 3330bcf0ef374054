"""Imports go one way, down (README.md, Layout): the ground floor facepetsc/ <
preprocess/, solvers/, outputs/ (never each other) < bench/ < cli/. Inside
solvers/, its two wings surface/ and volume/ (one model each) stand on the
modules both use and never import each other.

Every module of the tree is parsed with `ast` (nothing is imported), each
import is resolved to an installed module name (facepetsc.solvers.surface.api ...),
and an import of a higher layer or of a sibling room fails the test.
"""
import ast
import os

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# folder -> (installed package, layer); rooms on one layer must not import each other
ROOMS = {
    "facepetsc": ("facepetsc", 0),
    "preprocess": ("facepetsc.preprocess", 1),
    "solvers": ("facepetsc.solvers", 1),
    "outputs": ("facepetsc.outputs", 1),
    "bench": ("facepetsc.bench", 2),
    "cli": ("facepetsc.cli", 3),
}
# a room's wings: sub-packages side by side on the room's own modules (what they share),
# which never import a wing; the wings never import each other
WINGS = ("facepetsc.solvers.surface", "facepetsc.solvers.volume")
# names the folders had before they were installed under facepetsc
OLD_TOP_LEVEL = {"preprocess", "solvers", "outputs", "bench", "cli"}


def room_of(module):
    """(package, layer) of an installed module name, or None outside facepetsc."""
    best = None
    for package, layer in ROOMS.values():
        if module == package or module.startswith(package + "."):
            if best is None or len(package) > len(best[0]):
                best = (package, layer)
    return best


def wing_of(module):
    """The wing (a package of WINGS) a module belongs to, or None."""
    return next((w for w in WINGS if module == w or module.startswith(w + ".")), None)


def imports_of(source, module, is_package):
    """The absolute module names a module's source imports (relative ones resolved)."""
    names = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            names += [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                parts = module.split(".")
                base = parts if is_package else parts[:-1]
                base = base[:len(base) - (node.level - 1)]
                prefix = ".".join(base)
                target = f"{prefix}.{node.module}" if node.module else prefix
                names += [target] if node.module else [f"{prefix}.{a.name}" for a in node.names]
            else:
                names.append(node.module)
                names += [f"{node.module}.{a.name}" for a in node.names]
    return names


def violations(source, module, is_package=False):
    """Messages for each import of `module` that goes up or sideways."""
    here = room_of(module)
    found = []
    for name in imports_of(source, module, is_package):
        top = name.split(".")[0]
        if top in OLD_TOP_LEVEL:
            found.append(f"{module} imports {name}: not installed under that name (use facepetsc.{name})")
            continue
        there = room_of(name)
        if there is None or here is None:
            continue
        if there[0] == here[0]:
            mine, theirs = wing_of(module), wing_of(name)
            if theirs is not None and theirs != mine:
                found.append(f"{module} imports {name} from the other wing {theirs} (the wings never import "
                             "each other)" if mine else f"{module} imports {name} from the wing {theirs}, which "
                             "stands on it (what the wings share never imports them)")
            continue
        if there[1] > here[1]:
            found.append(f"{module} (layer {here[1]}) imports {name} from a higher layer ({there[1]})")
        elif there[1] == here[1]:
            found.append(f"{module} imports {name} from its sibling room {there[0]}")
    return found


def tree_modules():
    """(path, module name, is package) of every module in the rooms' folders and their sub-packages."""
    out = []
    for folder, (package, _) in ROOMS.items():
        for here, dirs, files in os.walk(os.path.join(ROOT, folder)):
            dirs[:] = sorted(d for d in dirs if os.path.exists(os.path.join(here, d, "__init__.py")))
            sub = os.path.relpath(here, os.path.join(ROOT, folder))
            pkg = package if sub == "." else ".".join([package, *sub.split(os.sep)])
            for name in sorted(files):
                if name.endswith(".py"):
                    stem = name[:-3]
                    is_pkg = stem == "__init__"
                    out.append((os.path.join(here, name), pkg if is_pkg else f"{pkg}.{stem}", is_pkg))
    return out


def test_every_room_is_a_package():
    for folder in ROOMS:
        assert os.path.exists(os.path.join(ROOT, folder, "__init__.py")), folder
    for wing in WINGS:
        assert os.path.exists(os.path.join(ROOT, *wing.split(".")[1:], "__init__.py")), wing


def test_the_walk_finds_the_wings():
    modules = {module for _, module, _ in tree_modules()}
    for wing in WINGS:
        assert wing in modules and any(m.startswith(wing + ".") for m in modules), wing


def test_imports_only_go_down():
    modules = tree_modules()
    assert len(modules) > 30  # the walk found the tree
    problems = []
    for path, module, is_pkg in modules:
        with open(path, encoding="utf-8") as f:
            problems += violations(f.read(), module, is_pkg)
    assert not problems, "\n".join(problems)


@pytest.mark.parametrize("module, source, needle", [
    ("facepetsc.outputs.render", "from facepetsc.solvers import api\n", "sibling"),
    ("facepetsc.preprocess.pipeline", "import facepetsc.outputs.export\n", "sibling"),
    ("facepetsc.schema", "from facepetsc.preprocess.defaults import PARAMETERS\n", "higher layer"),
    ("facepetsc.solvers.surface.scene", "from facepetsc.bench import plate\n", "higher layer"),
    ("facepetsc.bench.plate", "from facepetsc.cli import main\n", "higher layer"),
    ("facepetsc.mesh", "from .cli import main\n", "higher layer"),
    ("facepetsc.bench.surgery", "from solvers.simulate import run_simulation\n", "not installed"),
    ("facepetsc.outputs.render", "from ..solvers import api\n", "sibling"),
    # the two wings of solvers/ never import each other, and what they share never imports them
    ("facepetsc.solvers.surface.scene", "from facepetsc.solvers.volume.scene import VolumeScene\n", "other wing"),
    ("facepetsc.solvers.volume.simulate", "from ..surface.assembly import FEMSystem\n", "other wing"),
    ("facepetsc.solvers.checks", "from .surface.structure import check_structure\n", "stands on"),
    ("facepetsc.solvers.plan", "import facepetsc.solvers.volume.scene\n", "stands on"),
])
def test_the_check_catches_upward_and_sideways_imports(module, source, needle):
    found = violations(source, module)
    assert found and needle in found[0], found


@pytest.mark.parametrize("module, source", [
    ("facepetsc.cli.cmd_simulate", "from facepetsc.solvers.surface.simulate import run_simulation\n"),
    ("facepetsc.bench.plate", "from facepetsc.solvers.surface.assembly import FEMSystem\nfrom .tables import emit\n"),
    ("facepetsc.solvers.surface.scene",
     "from facepetsc.cylinder import CylinderSurface\nfrom ..maps import read_map\n"),
    ("facepetsc.outputs", "from . import render\n"),
    # a wing imports itself and the modules both wings share
    ("facepetsc.solvers.volume.scene", "from ..mpi import collective\nfrom .elasticity import VoxelElasticity\n"),
    ("facepetsc.solvers.surface", "from . import scene\nfrom .. import checks\n"),
    ("facepetsc.bench.volume", "from facepetsc.solvers.volume.scene import interpolate_nodes\n"
                               "from facepetsc.solvers.surface.scene import Scene\n"),
])
def test_downward_and_same_room_imports_pass(module, source):
    assert violations(source, module, is_package=module in ("facepetsc.outputs", "facepetsc.solvers.surface")) == []

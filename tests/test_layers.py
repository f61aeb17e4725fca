"""The floors of the package (README "Layout"): each may import only what lies below it, and no import hides in a
function to dodge a loop. Read from the source (ast), every module-level and nested import of a project module."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PROJECT = ("runtime", "firmware_bridge", "export", "tools")

# floor: the floors it may import besides its own (lowest first; a module's floor is the longest prefix that fits)
FLOORS: dict[str, set[str]] = {
    "runtime.core": set(),  # vehicle, state, kinematics, integrators, dataset, cost, actuators, CLI helpers: numpy
    "firmware_bridge": {"runtime.core"},  # the MAVLink link and the board's firmware
    "tools.sim": {"runtime.core"},  # the simulator: the plant of the board and of datagen
    "runtime": {"runtime.core", "firmware_bridge"},  # the vehicle daemon: MPPI, missions, config, ground station
    "export": {"runtime.core"},  # torch: the PINN, its training, evaluation and ONNX export
    "tools": {"runtime.core", "firmware_bridge", "tools.sim", "runtime", "export"},  # the workflow's tools
    "tools.study": {"runtime.core", "firmware_bridge", "tools.sim", "runtime", "export", "tools"},
    "tools.bench": {"runtime.core", "firmware_bridge", "tools.sim", "runtime", "export", "tools", "tools.study"},
}

# nested imports that are there to keep a heavy or optional dependency out of a light path (not a loop); each with
# the module that imports it and why
LAZY = {
    ("tools.board_emulator", "runtime.onnx_model"): "onnxruntime only for a board whose --vehicle is a model",
    ("tools.eigen", "export.checkpoint"): "torch only when a model is given",
}


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def floor_of(module: str) -> str:
    return max((f for f in FLOORS if module == f or module.startswith(f + ".")), key=len)


def project_imports(path: Path) -> list[tuple[str, bool]]:
    """(imported module, nested in a function or class) of every import of a project module in the file."""
    tree = ast.parse(path.read_text())
    top = {id(n) for n in tree.body}
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module]
        else:
            continue
        found += [(n, id(node) not in top) for n in names if n.split(".")[0] in PROJECT]
    return found


def sources() -> list[Path]:
    return sorted(p for pkg in PROJECT for p in (ROOT / pkg).rglob("*.py"))


def test_every_module_imports_only_its_own_floor_and_those_below() -> None:
    wrong = []
    for path in sources():
        me = module_name(path)
        mine = floor_of(me)
        for imported, _ in project_imports(path):
            theirs = floor_of(imported)
            if theirs != mine and theirs not in FLOORS[mine]:
                wrong.append(f"{me} ({mine}) imports {imported} ({theirs})")
    assert not wrong, "\n".join(wrong)


def test_no_project_import_hides_in_a_function_but_the_lazy_ones() -> None:
    nested = {(module_name(p), imported) for p in sources() for imported, inner in project_imports(p) if inner}
    assert nested == set(LAZY), f"unexpected: {sorted(nested - set(LAZY))}; gone: {sorted(set(LAZY) - nested)}"


def test_the_floors_are_each_below_the_next() -> None:
    """The table is an order: no two floors may import each other."""
    for floor, below in FLOORS.items():
        for other in below:
            assert floor not in FLOORS[other], f"{floor} and {other} import each other"


def test_the_checker_sees_a_wrong_import(tmp_path: Path) -> None:
    bad = tmp_path / "x.py"
    bad.write_text("import numpy\nfrom tools.datagen import generate\n\ndef f():\n    from export.model import Pinn\n")
    assert project_imports(bad) == [("tools.datagen", False), ("export.model", True)]
    assert floor_of("runtime.core.vehicle") == "runtime.core" and floor_of("runtime.daemon") == "runtime"
    assert floor_of("tools.sim.simulator") == "tools.sim" and floor_of("tools.train") == "tools"

"""The house rules (docs/architecture.md), checked on the source: which package
may import which. A new import that crosses a wall fails here, naming the file."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
#: The three processes: none imports another.
ROOMS = ("remote_site", "channel", "operator_site")
#: The shared floor: plumbing and the models both sites know.
FLOOR = "tp_common"
#: The pure numerical core.
CORE = "estimator"
#: The top floor: it may use everything, nothing imports it.
LAB = "tp_lab"
PROJECT = (*ROOMS, FLOOR, CORE, LAB, "tp_config")
#: Libraries the pure core must not touch: I/O, networking, display, simulation.
IO_LIBRARIES = (
    "zenoh", "rerun", "pybullet", "pybullet_data", "msgpack", "socket", "subprocess",
    "threading", "multiprocessing", "logging", "time", "os", "tomllib", "json", "csv",
)  # fmt: skip


def _imports(path: Path) -> list[tuple[int, str]]:
    """Every module ``path`` imports (absolute names), with its line."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.append((node.lineno, node.module))
    return out


def _violations(package: str, allowed: tuple[str, ...], forbidden_libs: tuple[str, ...] = ()):
    """``file:line imports X`` for each import of ``package`` outside ``allowed``."""
    bad = []
    for path in sorted((ROOT / package).rglob("*.py")):
        for line, module in _imports(path):
            top = module.split(".")[0]
            if (top in PROJECT and top != package and top not in allowed) or top in forbidden_libs:
                bad.append(f"{path.relative_to(ROOT)}:{line} imports {module}")
    return bad


@pytest.mark.parametrize("room", ROOMS)
def test_a_process_room_imports_no_other_room_and_not_the_lab(room: str) -> None:
    assert _violations(room, allowed=(FLOOR, CORE, "tp_config")) == []


def test_the_shared_floor_imports_no_room() -> None:
    assert _violations(FLOOR, allowed=(CORE, "tp_config")) == []


def test_the_estimator_is_pure() -> None:
    assert _violations(CORE, allowed=(), forbidden_libs=IO_LIBRARIES) == []


def test_nothing_imports_the_lab() -> None:
    others = [p for p in PROJECT if p != LAB]
    bad = [v for p in others for v in _violations(p, allowed=tuple(o for o in PROJECT if o != LAB))]
    assert bad == []


def test_the_rules_see_every_package() -> None:
    """A package the rules do not know would escape them."""
    packages = {p.parent.name for p in ROOT.glob("*/__init__.py")}
    assert packages - {"config", "tests", "benchmarks"} <= set(PROJECT), packages


def test_the_checker_catches_a_crossing(tmp_path: Path) -> None:
    bad = tmp_path / "x.py"
    bad.write_text("from remote_site.safety import CommandGate\nimport zenoh\n")
    assert _imports(bad) == [(1, "remote_site.safety"), (2, "zenoh")]


def _registered_names() -> set[str]:
    from operator_site.estimators import ESTIMATORS
    from operator_site.shown import DISPLAYS
    from operator_site.sources import SOURCES

    return set(ESTIMATORS) | set(SOURCES) | set(DISPLAYS)


def test_the_config_loader_holds_no_name_lists() -> None:
    """The estimators, command sources and display modes are their rooms'
    tables: a tuple, list, set or dict of their names in the loader would be a
    copy that drifts (the operator checks the names at its start)."""
    path = ROOT / "tp_common" / "config.py"
    names = _registered_names()
    bad = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Tuple | ast.List | ast.Set | ast.Dict):
            items = node.keys if isinstance(node, ast.Dict) else node.elts
            listed = {i.value for i in items if isinstance(i, ast.Constant)}
            if listed & names and len(listed) > 1:
                bad.append(f"config.py:{node.lineno} lists {sorted(listed & names)}")
        elif isinstance(node, ast.Name) and node.id in (
            "ESTIMATOR_NAMES", "COMMAND_SOURCES", "DISPLAY_MODES", "TASK_DRIVERS"
        ):  # fmt: skip
            bad.append(f"config.py:{node.lineno} names {node.id}")
    assert bad == []


def _module_path(module: str) -> Path | None:
    base = ROOT.joinpath(*module.split("."))
    for p in (base.with_suffix(".py"), base / "__init__.py"):
        if p.exists():
            return p
    return None


def _reachable(module: str) -> dict[str, str]:
    """Every module an import of ``module`` may load, lazy imports in functions
    included, each with the project module that imports it first."""
    seen: dict[str, str] = {module: ""}
    todo = [module]
    while todo:
        mod = todo.pop()
        path = _module_path(mod)
        if path is None:
            continue
        for _, imported in _imports(path):
            parts = imported.split(".")
            # Importing a.b.c loads a and a.b first.
            for i in range(1, len(parts) + 1):
                name = ".".join(parts[:i])
                if name not in seen:
                    seen[name] = mod
                    todo.append(name)
    return seen


def test_the_operator_loop_loads_no_simulator() -> None:
    """The operator's loop is numerics and geometry: nothing it imports, even
    lazily, reaches pybullet (the robot's simulation and the renderer own it)."""
    reach = _reachable("operator_site.loop")
    bad = {m: by for m, by in reach.items() if m.split(".")[0] in ("pybullet", "pybullet_data")}
    assert bad == {}


def test_the_reach_checker_follows_lazy_imports() -> None:
    assert "pybullet" in _reachable("tp_common.model.room")


def test_the_config_loader_does_not_import_the_task_module() -> None:
    """The task module builds on the loader (its boxes are config types) and adds
    the task's room itself: the loader, even lazily, does not import it back."""
    assert "tp_common.task" not in _reachable("tp_common.config")
    assert "tp_common.config" in _reachable("tp_common.task")


def test_no_module_imports_a_private_name_of_another() -> None:
    bad = []
    for package in PROJECT:
        for path in sorted((ROOT / package).rglob("*.py")):
            tree = ast.parse(path.read_text(), str(path))
            for node in ast.walk(tree):
                if (
                    isinstance(node, ast.ImportFrom)
                    and node.module
                    and node.level == 0
                    and node.module.split(".")[0] in PROJECT
                ):
                    private = [a.name for a in node.names if a.name.startswith("_")]
                    if private:
                        bad.append(f"{path.relative_to(ROOT)}:{node.lineno} imports {private}")
    assert bad == []

"""The package's layers: imports only run downwards, and there are no import cycles.

Data flows one way (files -> demonstration set -> policy -> scores -> handling -> files and
report), and so do the imports: docs/architecture.md draws the layers below.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "src" / "demoscrub"

#: Every top-level module or package of demoscrub and its layer: a unit imports from itself and
#: from units of lower layers only.
LAYERS = {
    0: ("errors",),
    1: ("atomic", "fits", "progress", "serial"),
    2: ("data", "nao", "handling", "metrics"),
    3: ("influence", "valuation"),
    4: ("policies",),
    5: ("detectors",),
    6: ("pipeline",),
    7: ("experiments", "robot"),
    8: ("report", "review"),
    9: ("cli",),
    10: ("__main__",),
}
LAYER = {unit: layer for layer, units in LAYERS.items() for unit in units}


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports(path: Path) -> set[str]:
    """The demoscrub modules ``path`` imports, at the top or inside functions."""
    tree = ast.parse(path.read_text())
    found = set()
    name = module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.split(".")[0] == "demoscrub"}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            if name.split(".")[0] == "demoscrub":
                # ``from demoscrub.x import y`` imports the module x.y when there is one.
                found |= {f"{name}.{a.name}" for a in node.names} | {name}
    return found


def graph() -> dict[str, set[str]]:
    modules = {module_name(p): p for p in PACKAGE.rglob("*.py")}
    edges = {}
    for name, path in modules.items():
        found = imports(path)
        targets = set()
        for target in found:
            if any(other.startswith(target + ".") and other in modules for other in found):
                continue  # the package only leads to the module named after it
            while target not in modules and "." in target:
                target = target.rpartition(".")[0]
            if target in modules and target != name:
                targets.add(target)
        edges[name] = targets
    return edges


def unit(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else parts[0]


def test_every_unit_has_a_layer():
    units = {unit(m) for m in graph()} - {"demoscrub"}
    assert units <= set(LAYER), f"give these a layer: {sorted(units - set(LAYER))}"


def test_imports_never_run_from_a_lower_layer_to_a_higher_one():
    upward = [
        f"{source} -> {target}"
        for source, targets in graph().items()
        for target in targets
        if unit(source) in LAYER and unit(target) in LAYER
        and LAYER[unit(target)] > LAYER[unit(source)]
    ]
    assert upward == []


def test_units_of_one_layer_do_not_import_each_other():
    across = [
        f"{source} -> {target}"
        for source, targets in graph().items()
        for target in targets
        if unit(source) != unit(target) and unit(source) in LAYER and unit(target) in LAYER
        and LAYER[unit(target)] == LAYER[unit(source)]
    ]
    assert across == []


def test_there_is_no_import_cycle():
    edges = graph()
    state: dict[str, int] = {}
    cycles = []

    def visit(node: str, path: list[str]) -> None:
        state[node] = 1
        for target in sorted(edges[node]):
            if state.get(target) == 1:
                cycles.append(" -> ".join(path[path.index(target):] + [target]))
            elif target not in state:
                visit(target, path + [target])
        state[node] = 2

    for node in sorted(edges):
        if node not in state:
            visit(node, [node])
    assert cycles == []


@pytest.mark.parametrize("layer", sorted(LAYERS))
def test_every_named_unit_exists(layer):
    for name in LAYERS[layer]:
        assert (PACKAGE / name).is_dir() or (PACKAGE / f"{name}.py").exists(), name

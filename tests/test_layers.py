"""The package's imports point down its layers, lazy imports inside functions included."""

import ast
from pathlib import Path

import bitnav

PKG = Path(bitnav.__file__).parent
# lowest first; a module may import its own layer and the ones below it
LAYERS = [("errors", "io", "configs", "_version", "plotting"), ("features", "queries", "losses"), ("data",),
          ("models",), ("memory", "bridge"), ("evaluation",), ("training",), ("bench",), ("cli", "__main__")]
RANK = {name: i for i, names in enumerate(LAYERS) for name in names}


def _imports(path: Path):
    rel = path.relative_to(PKG).parts
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.level:
            base = list(rel[:-1])[: len(rel) - node.level] if node.level > 1 else list(rel[:-1])
            target = base + (node.module.split(".") if node.module else [])
            yield node.lineno, (target[0].removesuffix(".py") if target else "__init__")
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("bitnav."):
            yield node.lineno, node.module.split(".")[1]
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("bitnav."):
                    yield node.lineno, a.name.split(".")[1]


def test_every_module_belongs_to_a_layer():
    tops = {p.relative_to(PKG).parts[0].removesuffix(".py") for p in PKG.rglob("*.py")} - {"__init__"}
    assert tops <= set(RANK), sorted(tops - set(RANK))


def test_imports_only_point_down():
    upward = []
    for path in sorted(PKG.rglob("*.py")):
        me = path.relative_to(PKG).parts[0].removesuffix(".py")
        if me == "__init__":
            continue  # the package's face re-exports
        for line, other in _imports(path):
            if other == "__init__" or (other != me and RANK[other] > RANK[me]):
                upward.append(f"{path.relative_to(PKG)}:{line} -> {other}")
    assert not upward, upward

"""The package's imports run one way: a lower layer never imports a higher one (any import, lazy ones too)."""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "src" / "sadgs"
LAYERS = [
    {"__init__", "config", "errors", "io", "runs", "training", "typed"},
    {"scene"},
    {"gaussians", "render", "runtime"},
    {"geometry", "priors"},
    {"semantic"},
    {"query"},
    {"evaluation"},
    {"synthetic"},
    {"pipeline", "viewer"},
    {"cli", "doctor", "__main__"},
]
"""scene → gaussians/render → geometry/priors → semantic → query → evaluation → (synthetic) → pipeline/viewer → cli, over the
shared base (config, errors, io, runs). A module may import its own layer and those below."""


def layer_of(top: str) -> int:
    return next(i for i, names in enumerate(LAYERS) if top in names)


def imported_tops(path: Path) -> set[str]:
    tops = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level:  # relative: resolve against the module's package
                parts = path.relative_to(PACKAGE).parts
                base = parts[: len(parts) - node.level]
                module = ".".join([*base, *(node.module.split(".") if node.module else [])])
                tops.add(module.split(".")[0] if module else parts[0])
            elif node.module and node.module.split(".")[0] == "sadgs":
                tops.add(node.module.split(".")[1] if "." in node.module else "__init__")
        elif isinstance(node, ast.Import):
            tops |= {a.name.split(".")[1] for a in node.names if a.name.startswith("sadgs.")}
    return tops


def test_every_module_is_in_a_layer():
    tops = {p.relative_to(PACKAGE).parts[0].removesuffix(".py") for p in PACKAGE.rglob("*.py")}
    unknown = sorted(t for t in tops if not any(t in names for names in LAYERS))
    assert not unknown


def test_no_module_imports_a_higher_layer():
    violations = []
    for path in sorted(PACKAGE.rglob("*.py")):
        own = path.relative_to(PACKAGE).parts[0].removesuffix(".py")
        for top in imported_tops(path):
            if layer_of(top) > layer_of(own):
                violations.append(f"{path.relative_to(PACKAGE)} imports sadgs.{top}")
    assert not violations, violations

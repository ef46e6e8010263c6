"""The package's imports run one way: a lower layer never imports a higher one (any import, lazy ones too)."""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "src" / "sadgs"
LAYERS = [
    {"__init__", "config", "errors", "io", "provenance", "run_folder", "training", "typed"},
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
shared base (config, errors, io, provenance, run_folder). A module may import its own layer and those below."""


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



def module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imported_modules(path: Path, root: Path, modules: set[str]) -> set[str]:
    """The package's modules a file imports, lazily or for types too (`from a.b import c` is a.b.c when that
    is a module, else a.b)."""
    own = module_name(path, root)
    package = own if path.name == "__init__.py" else own.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, *([base] if base else [])])
            found |= {f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names}
        elif isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
    return {m for m in found if m in modules and m != own}


def import_cycles(root: Path) -> list[str]:
    """Each import cycle between the modules of the package at `root`, as "a -> b -> a"."""
    paths = {module_name(p, root): p for p in root.rglob("*.py")}
    graph = {name: imported_modules(path, root, set(paths)) for name, path in paths.items()}
    cycles: list[str] = []
    state: dict[str, str] = {}

    def visit(name: str, chain: list[str]) -> None:
        state[name] = "open"
        for target in sorted(graph[name]):
            if state.get(target) == "open":
                cycles.append(" -> ".join(chain[chain.index(target):] + [target]))
            elif target not in state:
                visit(target, chain + [target])
        state[name] = "done"

    for name in sorted(graph):
        if name not in state:
            visit(name, [name])
    return cycles


def test_no_two_modules_import_each_other_through_any_chain():
    """One job per module, run one way: no import cycle between modules, lazy and type-only imports included."""
    assert not import_cycles(PACKAGE)


def test_the_cycle_check_finds_a_type_only_cycle_and_passes_a_chain(tmp_path):
    root = tmp_path / "pkg"
    (root / "sub").mkdir(parents=True)
    (root / "__init__.py").write_text("")
    (root / "sub" / "__init__.py").write_text("")
    (root / "a.py").write_text("from pkg.sub.b import thing\n")
    (root / "sub" / "b.py").write_text("from typing import TYPE_CHECKING\nfrom . import c\n"
                                       "if TYPE_CHECKING:\n    from pkg import a\n")
    (root / "sub" / "c.py").write_text("import os\n")
    assert import_cycles(root) == ["pkg.a -> pkg.sub.b -> pkg.a"]
    (root / "sub" / "b.py").write_text("from . import c\n")
    assert import_cycles(root) == []

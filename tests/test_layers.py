"""The package's layering, checked from the source (docs/architecture.md, 'Layers').

Every ``import`` of ``hilens_infer`` is read with ``ast``: at module level, inside functions and under
``if TYPE_CHECKING`` alike. The test fails on an import of a layer a package may not use, on any cycle
of modules (function-local imports included, so no cycle hides behind a lazy import), on a
``hilens_infer`` import inside a function outside ``cli/``, ``workflows/`` (the two top layers: one command's
optional branches import their layers when taken, which keeps every ``hilens`` call's start-up short) and the
root's PEP 562 ``__getattr__``, and on a
``_name`` imported from another module (by the package or by the tests).
"""
from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "hilens_infer"

# The bottom layer: modules every package may import (acyclic among themselves).
INFRASTRUCTURE = {
    "_version", "errors", "constants", "settings", "paths", "validate", "schema", "outputs", "random",
    "caching", "jaxcache", "units", "cosmology", "sky", "simset", "observe",
}
# What each package may import besides itself and the infrastructure, in the order of the data flow.
MAY_IMPORT = {
    "hi": set(),
    "lens": set(),
    "emulator": set(),
    "raytrace": {"lens", "hi"},
    "images": {"lens", "raytrace"},
    "sources": {"lens", "raytrace", "images", "hi"},
    "simulate": {"sources", "images", "raytrace", "lens", "hi"},
    "infer": {"emulator", "hi"},
    "calibration": {"simulate", "sources", "images", "raytrace", "lens", "hi", "emulator", "infer"},
    "systematics": {"calibration", "simulate", "sources", "images", "raytrace", "lens", "hi", "emulator", "infer"},
    "population": {"calibration", "simulate", "sources", "images", "raytrace", "lens", "hi", "emulator", "infer"},
}
MAY_IMPORT["plots"] = set(MAY_IMPORT) | {"systematics", "population"}
MAY_IMPORT["survey"] = MAY_IMPORT["plots"] | {"plots"}
MAY_IMPORT["workflows"] = MAY_IMPORT["survey"] | {"survey"}
MAY_IMPORT["cli"] = MAY_IMPORT["workflows"] | {"workflows", "<root>"}
MAY_IMPORT["__main__"] = {"cli"}
MAY_IMPORT["<root>"] = {"simulate"}   # the lazy Magnifier in __getattr__


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _imports(path: Path, modules: set[str]):
    """(target module, imported name or None, where, line) for each hilens_infer import in a file."""
    mod = _module_name(path) if path.is_relative_to(PACKAGE) else ""
    is_pkg = path.name == "__init__.py"
    found = []

    def visit(node, where):
        for child in ast.iter_child_nodes(node):
            w = where
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
                w = "function:" + getattr(child, "name", "lambda") if where == "module" else where
            elif isinstance(child, ast.If) and "TYPE_CHECKING" in ast.unparse(child.test):
                w = "TYPE_CHECKING"
            if isinstance(child, ast.Import):
                for alias in child.names:
                    if alias.name.split(".")[0] == "hilens_infer":
                        found.append((alias.name, None, w, child.lineno))
            elif isinstance(child, ast.ImportFrom):
                if child.level:
                    base = mod.split(".") if is_pkg else mod.split(".")[:-1]
                    base = base[: len(base) - (child.level - 1)]
                    target = ".".join(base + ([child.module] if child.module else []))
                else:
                    target = child.module or ""
                if target.split(".")[0] == "hilens_infer":
                    for alias in child.names:
                        sub = f"{target}.{alias.name}"
                        if sub in modules:   # `from pkg import submodule`
                            found.append((sub, None, w, child.lineno))
                        else:
                            found.append((target, alias.name, w, child.lineno))
            visit(child, w)

    visit(ast.parse(path.read_text(), filename=str(path)), "module")
    return found


def _group(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "<root>"


def _package_files():
    return sorted(PACKAGE.rglob("*.py"))


def _graph():
    files = _package_files()
    modules = {_module_name(p) for p in files}
    return files, modules, {p: _imports(p, modules) for p in files}


def test_every_module_has_a_layer():
    _, modules, _ = _graph()
    unknown = sorted(m for m in modules
                     if _group(m) not in INFRASTRUCTURE and _group(m) not in MAY_IMPORT)
    assert not unknown, f"modules with no layer (add them to MAY_IMPORT or INFRASTRUCTURE): {unknown}"


def test_no_upward_imports():
    files, _, imports = _graph()
    bad = []
    for path in files:
        src = _group(_module_name(path))
        for target, _, _, line in imports[path]:
            dst = _group(target)
            if dst == src or (dst in INFRASTRUCTURE and src != "<root>") or dst == "_version":
                continue
            if src in INFRASTRUCTURE or dst not in MAY_IMPORT.get(src, set()):
                bad.append(f"{path.relative_to(REPO)}:{line} ({src}) imports {target} ({dst})")
    assert not bad, "imports against the layers:\n" + "\n".join(bad)


def test_no_module_cycles():
    files, modules, imports = _graph()
    graph = defaultdict(set)
    for path in files:
        src = _module_name(path)
        for target, _, _, _ in imports[path]:
            # importing `a.b.c` runs a/__init__, a/b/__init__ first
            parts = target.split(".")
            for k in range(2, len(parts) + 1):
                dst = ".".join(parts[:k])
                if dst in modules and dst != src and not src.startswith(dst + "."):
                    graph[src].add(dst)
    # Tarjan's strongly connected components
    index, low, stack, on, comps, counter = {}, {}, [], set(), [], [0]

    def strong(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                strong(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                comps.append(sorted(comp))

    for v in sorted(modules):
        if v not in index:
            strong(v)
    assert not comps, "import cycles:\n" + "\n".join(" <-> ".join(c) for c in comps)


def test_imports_at_module_level():
    files, _, imports = _graph()
    bad = []
    for path in files:
        mod = _module_name(path)
        for target, _, where, line in imports[path]:
            if where == "module":
                continue
            if _group(mod) in ("cli", "workflows") or (mod == "hilens_infer" and where == "function:__getattr__"):
                continue
            bad.append(f"{path.relative_to(REPO)}:{line} imports {target} ({where})")
    assert not bad, "hilens_infer imports outside module level (allowed only in cli/ and workflows/):\n" + "\n".join(bad)


@pytest.mark.parametrize("where", ["package", "tests"])
def test_no_private_names_across_modules(where):
    files = _package_files() if where == "package" else sorted((REPO / "tests").rglob("*.py"))
    modules = {_module_name(p) for p in _package_files()}
    bad = []
    for path in files:
        for target, name, _, line in _imports(path, modules):
            if name and name.startswith("_") and not name.startswith("__"):
                bad.append(f"{path.relative_to(REPO)}:{line} takes {target}.{name}")
    assert not bad, "private names imported from another module:\n" + "\n".join(bad)

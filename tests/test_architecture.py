"""The layers contract of the package (``docs/architecture.md``), read from the code with ``ast``:

* a module imports only modules of its own layer or of lower layers;
* there is no import cycle (every import counted, at module level or inside a function);
* no module imports a granjax module inside a function (such an import hides a cycle; lazy
  imports are only for optional heavy dependencies such as matplotlib and scipy);
* no module of granjax or benchmarks uses another module's underscore names;
* ``equinox.internal`` is imported by one module only, and nothing imports ``jax._src`` or
  diffrax's private modules.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "granjax"

LAYERS = [
    # 1. physics, closed forms and plumbing that imports no other granjax module above it
    ("physics", ["granjax.model", "granjax.exact", "granjax.observables", "granjax.system",
                 "granjax.provenance", "granjax.progress", "granjax.cache", "granjax.programs",
                 "granjax.draws"]),
    # 2. the integrators of Eq. (7) and the pieces the full model shares
    ("integrators", ["granjax.integrators"]),
    # 3. validated parameters and run settings (RunSpec maps method names to integrators)
    ("params", ["granjax.params"]),
    # 4. running: drivers, results, devices, checkpoints, ramps
    ("runs", ["granjax.results", "granjax.checkpoint", "granjax.sharding", "granjax.resources",
              "granjax.drivers", "granjax.ramp"]),
    # 5. studies built on the runs
    ("studies", ["granjax.full", "granjax.sensitivity", "granjax.fits", "granjax.plots",
                 "granjax.figdata"]),
    # 6. applications
    ("applications", ["granjax.reproduce", "granjax.cli", "granjax.internal",
                      "granjax.__main__"]),
]

ROOT_MODULE = "granjax"  # the package's __init__ re-exports the public API from every layer


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _modules(folder: Path):
    return {(_module_name(p)): p for p in sorted(folder.rglob("*.py"))}


def _resolve(module: str, is_pkg: bool, node: ast.ImportFrom) -> str:
    if node.level == 0:
        return node.module or ""
    base = module.split(".")
    base = base if is_pkg else base[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


MODULES = _modules(PKG)


def _imports(module: str, path: Path):
    """(imported module, line, inside a function?) for every granjax import of ``module``."""
    tree = ast.parse(path.read_text(), str(path))
    is_pkg = path.name == "__init__.py"
    out = []

    def visit(node, in_func):
        for child in ast.iter_child_nodes(node):
            f = in_func or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            if isinstance(child, ast.Import):
                out.extend((a.name, child.lineno, in_func) for a in child.names)
            elif isinstance(child, ast.ImportFrom):
                target = _resolve(module, is_pkg, child)
                for a in child.names:
                    # "from pkg import sub" imports the submodule pkg.sub when it is one
                    sub = f"{target}.{a.name}"
                    out.append((sub if sub in MODULES else target, child.lineno, in_func))
            visit(child, f)

    visit(tree, False)
    return out


def _owner(name: str, modules) -> str | None:
    """The known module ``name`` belongs to (longest prefix), or None for other packages."""
    while name:
        if name in modules:
            return name
        name = name.rpartition(".")[0]
    return None


def _layer(module: str) -> int:
    for i, (_, prefixes) in enumerate(LAYERS):
        if any(module == p or module.startswith(p + ".") for p in prefixes):
            return i
    raise AssertionError(f"{module} is in no layer of tests/test_architecture.py: add it")


def _graph():
    edges = {}
    for mod, path in MODULES.items():
        deps = set()
        for name, line, in_func in _imports(mod, path):
            dep = _owner(name, MODULES)
            if dep and dep != mod and not mod.startswith(dep + "."):
                deps.add((dep, line, in_func))
        edges[mod] = deps
    return edges


EDGES = _graph()


def test_every_module_has_a_layer():
    for mod in MODULES:
        if mod != ROOT_MODULE:
            _layer(mod)


def test_no_module_imports_a_higher_layer():
    bad = []
    for mod, deps in EDGES.items():
        if mod == ROOT_MODULE:
            continue
        for dep, line, _ in deps:
            if dep != ROOT_MODULE and _layer(dep) > _layer(mod):
                bad.append(f"{mod}:{line} imports {dep} ({LAYERS[_layer(mod)][0]} -> "
                           f"{LAYERS[_layer(dep)][0]})")
            if dep == ROOT_MODULE and mod.count(".") >= 1:
                bad.append(f"{mod}:{line} imports the package root (import the module itself)")
    assert not bad, "\n".join(bad)


def test_no_import_cycle():
    graph = {m: {d for d, _, _ in deps} for m, deps in EDGES.items() if m != ROOT_MODULE}
    index, low, stack, on, cycles, n = {}, {}, [], set(), [], [0]

    def strong(v):  # Tarjan
        index[v] = low[v] = n[0]
        n[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w == ROOT_MODULE:
                continue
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
                cycles.append(sorted(comp))

    for v in graph:
        if v not in index:
            strong(v)
    assert not cycles, f"import cycles: {cycles}"


def test_no_function_local_import_of_granjax():
    bad = [f"{mod}:{line} imports {dep} inside a function"
           for mod, deps in EDGES.items() for dep, line, in_func in deps if in_func]
    assert not bad, "\n".join(sorted(bad))


def _private_uses(folder: Path, known):
    """``from X import _y`` and ``X._y`` where X is another known module."""
    found = []
    for mod, path in _modules(folder).items():
        tree = ast.parse(path.read_text(), str(path))
        is_pkg = path.name == "__init__.py"
        aliases = {}
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                target = _resolve(mod, is_pkg, node)
                for a in node.names:
                    full = f"{target}.{a.name}"
                    if full in known:
                        aliases[a.asname or a.name] = full
                    elif a.name.startswith("_") and not a.name.startswith("__") and target in known \
                            and target != mod:
                        found.append(f"{mod}:{node.lineno} from {target} import {a.name}")
            elif isinstance(node, ast.Import):
                for a in node.names:
                    if a.name in known and a.asname:
                        aliases[a.asname] = a.name
        for node in ast.walk(tree):
            if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) \
                    and node.value.id in aliases and node.attr.startswith("_") \
                    and not node.attr.startswith("__") and aliases[node.value.id] != mod:
                found.append(f"{mod}:{node.lineno} {node.value.id}.{node.attr}")
    return found


@pytest.mark.parametrize("folder", ["granjax", "benchmarks"])
def test_no_private_name_across_modules(folder):
    known = set(MODULES) | set(_modules(ROOT / "benchmarks"))
    found = _private_uses(ROOT / folder, known)
    assert not found, "\n".join(found)


def test_unstable_upstream_internals_behind_one_seam():
    users = []
    for mod, path in list(MODULES.items()) + list(_modules(ROOT / "benchmarks").items()):
        for name, line, _ in _imports(mod, path):
            if name.startswith("equinox.internal"):
                users.append(mod)
            assert not name.startswith("jax._src"), f"{mod}:{line} imports {name}"
            assert not name.startswith("diffrax._"), f"{mod}:{line} imports {name}"
    assert set(users) <= {"granjax.integrators.loops"}, sorted(set(users))

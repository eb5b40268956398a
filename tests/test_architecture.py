"""The shape of the package: an acyclic import graph, private modules kept private, lazy optional imports, hints."""

from __future__ import annotations

import ast
import importlib
import inspect
import subprocess
import sys
from pathlib import Path

import networkx as nx
import pytest

ROOT = Path(__file__).resolve().parent.parent / "optloc"


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for p in ROOT.rglob("*.py")}


def _imports(name: str, path: Path, known: set[str]):
    """``(imported module, imported names)`` for every import statement, lazy ones included."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("optloc"):
                    yield a.name, []
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            if not mod.startswith("optloc"):
                continue
            names = [a.name for a in node.names]
            subs = [f"{mod}.{n}" for n in names if f"{mod}.{n}" in known]
            yield mod, [n for n in names if f"{mod}.{n}" not in known]
            for s in subs:
                yield s, []


def _graph() -> nx.DiGraph:
    mods = _modules()
    g = nx.DiGraph()
    g.add_nodes_from(mods)
    for name, path in mods.items():
        for mod, _ in _imports(name, path, set(mods)):
            if mod != name:
                g.add_edge(name, mod)
    return g


def _without_package_inits(g: nx.DiGraph) -> nx.DiGraph:
    """Importing ``a.b.c`` runs ``a.b``'s ``__init__`` first; that is not an import of the package's contents."""
    return g.subgraph(n for n in g if not (ROOT.parent / n.replace(".", "/") / "__init__.py").exists() or n == "optloc")


def test_import_graph_has_no_cycle():
    g = _without_package_inits(_graph())
    cycles = list(nx.simple_cycles(g))
    assert cycles == [], f"import cycles: {cycles[:5]}"


#: Layers from the bottom: a module may import only from its own layer or below.
LAYERS = [
    ("optloc.exceptions", "optloc.data_types", "optloc._utils"),
    ("optloc.geometry", "optloc.network", "optloc.measurements"),
    ("optloc.constraints", "optloc.system"),
    ("optloc.linalg",),
    ("optloc.solvers",),
    ("optloc.accuracy", "optloc.localizability", "optloc.distributed", "optloc.generators", "optloc.io"),
    ("optloc.pipeline", "optloc.methods"),
    ("optloc.cli", "optloc._cli_methods", "optloc"),
]


def _layer(module: str) -> int:
    best = None
    for k, group in enumerate(LAYERS):
        for prefix in group:
            if (module == prefix or module.startswith(prefix + ".")) and (best is None or len(prefix) > best[1]):
                best = (k, len(prefix))
    assert best is not None, module
    return best[0]


#: Upward imports allowed: none (the engine's former command line, which read problem files, is now
#: ``optloc solve --engine``).
KNOWN_UPWARD: set[str] = set()


def test_no_module_imports_a_higher_layer():
    """linalg below solvers below localizability: the numerical core never reaches up (no upward import)."""
    g = _graph()
    up = {f"{a} -> {b}" for a, b in g.edges if _layer(b) > _layer(a)}
    assert up == KNOWN_UPWARD


def test_no_private_module_or_name_of_another_package_is_imported():
    mods = _modules()
    bad = []
    for name, path in mods.items():
        for mod, names in _imports(name, path, set(mods)):
            parts = mod.split(".")
            for k, part in enumerate(parts):
                if part.startswith("_") and not part.startswith("__"):
                    owner = ".".join(parts[:k])  # a private module is visible inside its parent package
                    if not (name == owner or name.startswith(owner + ".")):
                        bad.append(f"{name} imports {mod}")
                    break
            if mod != name and not mod.startswith(name.rpartition(".")[0] + "._"):
                bad += [f"{name} imports {mod}.{n}" for n in names if n.startswith("_") and not n.startswith("__")]
    assert bad == []


def test_importing_optloc_does_not_import_cvxpy():
    code = "import sys, optloc, optloc.cli, optloc.methods; print('cvxpy' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"


def test_cvxpy_layer_still_reachable_from_the_top_level():
    import optloc

    assert callable(optloc.solve_cvxpy) and callable(optloc.formulate) and "Formulation" in dir(optloc)
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        optloc.nope  # noqa: B018


def _public_callables():
    for name in sorted(_modules()):
        if any(p.startswith("_") for p in name.split(".")):
            continue
        mod = importlib.import_module(name)
        for attr in getattr(mod, "__all__", []):
            obj = getattr(mod, attr)
            if getattr(obj, "__module__", None) != name:
                continue  # checked where it is defined
            if inspect.isfunction(obj):
                yield f"{name}.{attr}", obj
            elif inspect.isclass(obj):
                for meth_name, meth in vars(obj).items():
                    if inspect.isfunction(meth) and (not meth_name.startswith("_") or meth_name == "__init__"):
                        yield f"{name}.{attr}.{meth_name}", meth


def test_every_public_parameter_has_a_type_hint():
    missing = []
    for qual, fn in _public_callables():
        sig = inspect.signature(fn)
        for p in sig.parameters.values():
            if p.name in ("self", "cls"):
                continue
            if p.annotation is inspect.Parameter.empty:
                missing.append(f"{qual}({p.name})")
    assert missing == [], f"{len(missing)} unannotated parameters: {missing[:40]}"

"""The package layout is the data flow: no import cycle, and no layer imports one above it.

The graph counts every import statement, those inside functions too, read
from the source with :mod:`ast` (the import-linter contract in
pyproject.toml checks the same layers with its own parser in ``make test``).
"""

import ast
from pathlib import Path

import isotrack

PACKAGE = Path(isotrack.__file__).parent
#: Bottom to top; a module may import its own layer and those below it.
LAYERS = ("core", "io", "scenes", "viz", "experiments", "cli")


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def import_graph() -> dict[str, set[str]]:
    """``module -> isotrack modules it imports`` (``from pkg import mod`` counts mod)."""
    modules = {_module_name(p): p for p in PACKAGE.rglob("*.py")}
    graph = {}
    for name, path in modules.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        out = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")
                    base = base[: len(base) - node.level + 1]
                    stem = ".".join(base + ([node.module] if node.module else []))
                else:
                    stem = node.module or ""
                targets = [stem] + [f"{stem}.{a.name}" for a in node.names]
            else:
                continue
            out |= {t for t in targets if t in modules and t != name}
        graph[name] = out
    return graph


def _cycles(graph):
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, comps, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = set()
            while True:
                w = stack.pop()
                on.discard(w)
                comp.add(w)
                if w == v:
                    break
            if len(comp) > 1:
                comps.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    return comps


def _layer(module: str):
    parts = module.split(".")
    return LAYERS.index(parts[1]) if len(parts) > 1 and parts[1] in LAYERS else None


def test_graph_sees_imports_inside_functions():
    g = import_graph()
    # isotrack.core.tracker imports the parallel scheduler only inside Tracker.fields
    assert "isotrack.core.parallel" in g["isotrack.core.tracker"]
    assert "isotrack.core.grid" in g["isotrack.core.band"]


def test_no_import_cycle():
    cycles = _cycles(import_graph())
    assert not cycles, f"import cycles: {cycles}"


def test_no_layer_imports_one_above_it():
    bad = [(m, t) for m, targets in import_graph().items() for t in targets
           if _layer(m) is not None and _layer(t) is not None and _layer(t) > _layer(m)]
    assert not bad, f"imports upward: {bad}"


def test_the_cycle_check_can_fail():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


HEAVY = ("matplotlib", "pyvista", "vtk", "dask", "distributed", "cupy", "cupyx", "zarr",
         "trimesh", "pxr")


def _module_level_imports(path: Path) -> set[str]:
    """Top-level names imported when the module loads (function bodies excluded)."""
    names, todo = set(), list(ast.parse(path.read_text()).body)
    while todo:
        node = todo.pop()
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and not node.level:
            names.add((node.module or "").split(".")[0])
        elif isinstance(node, (ast.If, ast.Try, ast.With)):  # still run at import
            todo += node.body + getattr(node, "orelse", []) + getattr(node, "finalbody", [])
            todo += [s for h in getattr(node, "handlers", []) for s in h.body]
    return names


def test_core_imports_no_plotting_dask_or_cupy_at_module_level():
    bad = {str(p.relative_to(PACKAGE)): sorted(_module_level_imports(p) & set(HEAVY))
           for p in (PACKAGE / "core").rglob("*.py")}
    assert not {k: v for k, v in bad.items() if v}


def test_import_isotrack_loads_no_upper_layer_or_heavy_package():
    import subprocess
    import sys

    code = ("import sys, isotrack; print(sorted(m for m in sys.modules if m.split('.')[0] in "
            f"{HEAVY!r} or m.startswith(('isotrack.viz', 'isotrack.experiments', "
            "'isotrack.scenes', 'isotrack.cli'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == "[]", out

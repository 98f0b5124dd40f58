"""The package's import graph has no circles (issue 14), and the CLI is its top.

Edges are read from the source with ``ast`` (nothing is imported): every ``import`` / ``from ... import``
statement of every ``.py`` file of ``warp_rheo`` and ``warp_rheo.kernels`` (the top-level ``kernels/`` folder,
mapped into the package by pyproject), relative imports resolved. Imports inside functions count as edges as
well as those at module level: a deferred import only hides a circle from the import machinery, the two modules
still need each other (the circles this test was written against, cli <-> stability and sweep <-> shard, were
both function-level). Imports under ``if TYPE_CHECKING:`` do not run and are not counted. An import of a
submodule does not count as an edge to its parent package's ``__init__`` (every re-exporting package would
otherwise be a circle with its own modules).
"""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

# The circles still being removed elsewhere, each as the set of modules of one strongly connected component.
# sim <-> integrators is the lead's (issue 14): empty this set when it is gone; the test below says when.
ALLOWED_KNOWN_CYCLES: set[frozenset[str]] = set()  # none: a new circle fails test_no_import_cycles

# the only module that may import the command line: `python -m warp_rheo`
CLI_IMPORTERS = {"warp_rheo.__main__"}


def package_files() -> dict[str, Path]:
    """Dotted module name -> file, for warp_rheo (with subpackages) and warp_rheo.kernels."""
    out = {}
    for base, prefix in ((ROOT / "warp_rheo", "warp_rheo"), (ROOT / "kernels", "warp_rheo.kernels")):
        for path in sorted(base.rglob("*.py")):
            parts = list(path.relative_to(base).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join([prefix, *parts])] = path
    return out


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _imports(tree: ast.AST):
    """Every Import / ImportFrom node that runs (skips `if TYPE_CHECKING:` bodies)."""
    stack = [tree]
    while stack:
        node = stack.pop()
        if isinstance(node, ast.Import | ast.ImportFrom):
            yield node
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            stack.extend(node.orelse)
            continue
        stack.extend(ast.iter_child_nodes(node))


def import_graph() -> dict[str, set[str]]:
    files = package_files()
    modules = set(files)
    graph: dict[str, set[str]] = {m: set() for m in modules}
    for name, path in files.items():
        is_pkg = path.name == "__init__.py"
        package = name if is_pkg else name.rpartition(".")[0]
        for node in _imports(ast.parse(path.read_text(encoding="utf-8"), str(path))):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            else:
                if node.level:
                    base_parts = package.split(".")
                    base_parts = base_parts[:len(base_parts) - (node.level - 1)]
                    base = ".".join(base_parts + ([node.module] if node.module else []))
                else:
                    base = node.module
                # `from pkg import mod` imports the module pkg.mod; `from mod import name` imports mod
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
            for t in targets:
                while t and t not in modules:  # `import warp_rheo.sim.x` -> the longest known prefix
                    t = t.rpartition(".")[0]
                if t and t != name:
                    graph[name].add(t)
    return graph


def strongly_connected(graph: dict[str, set[str]]) -> list[list[str]]:
    """Tarjan's components with more than one module."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def a_cycle(graph: dict[str, set[str]], component: list[str]) -> list[str]:
    """One circle through the component's first module, as a path a -> b -> ... -> a (breadth-first)."""
    comp = set(component)
    start = component[0]
    prev = {start: None}
    queue = [start]
    while queue:
        v = queue.pop(0)
        for w in sorted(graph[v] & comp):
            if w == start:
                path = [v]
                while prev[path[-1]] is not None:
                    path.append(prev[path[-1]])
                return [start, *reversed(path[:-1]), start]
            if w not in prev:
                prev[w] = v
                queue.append(w)
    raise AssertionError(f"no circle in {component}")  # pragma: no cover


def describe(graph, components) -> str:
    return "\n".join("  " + " -> ".join(a_cycle(graph, c)) for c in components)


def test_the_graph_is_read():
    g = import_graph()
    assert "warp_rheo.kernels.common" in g and "warp_rheo.haptics.cli" in g
    assert "warp_rheo.scene" in g["warp_rheo.cli"]
    assert {"warp_rheo.scene", "warp_rheo.haptics.session"} <= g["warp_rheo.haptics.cli"]  # absolute, relative
    assert "warp_rheo.kernels.common" in g["warp_rheo.sim"]  # kernels/ read as warp_rheo.kernels


def test_finder_sees_a_planted_circle():
    g = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    comps = strongly_connected(g)
    assert comps == [["a", "b", "c"]] and a_cycle(g, comps[0]) == ["a", "b", "c", "a"]


def test_no_import_cycles():
    g = import_graph()
    comps = strongly_connected(g)
    new = [c for c in comps if frozenset(c) not in ALLOWED_KNOWN_CYCLES]
    assert not new, "import cycles in the package:\n" + describe(g, new)


def test_allowed_cycles_still_exist():
    """An allowed circle that is gone must leave ALLOWED_KNOWN_CYCLES, so that it cannot come back unnoticed."""
    comps = {frozenset(c) for c in strongly_connected(import_graph())}
    gone = [sorted(c) for c in ALLOWED_KNOWN_CYCLES if c not in comps]
    assert not gone, f"these circles are gone: remove them from ALLOWED_KNOWN_CYCLES: {gone}"


def test_only_main_imports_the_cli():
    g = import_graph()
    importers = {m for m, targets in g.items() if "warp_rheo.cli" in targets}
    assert importers <= CLI_IMPORTERS, f"modules importing warp_rheo.cli (a lower module's job): {importers}"

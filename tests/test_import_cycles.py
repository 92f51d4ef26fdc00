"""No import cycles in ``src/unisafe_jax``, ``experiments/`` or ``benchmarks/`` (issue 33).

The import graph is built statically with :mod:`ast`: every ``import`` / ``from ... import``
statement counts, at module level or inside a function (a deferred import only hides a cycle from
the interpreter, not from the reader). Edges:

* ``import a.b.c`` -> ``a.b.c`` (the longest prefix that is a module of the graph);
* ``from P import n`` -> ``P.n`` where that is a module (a submodule), else ``P`` (its
  ``__init__``), with relative ``P`` resolved against the importing module's package;
* only modules of the scanned packages are nodes; a module importing itself is no cycle;
* imports inside a module-level ``def __getattr__`` (a PEP 562 lazy re-export, as
  ``unisafe_jax.filter`` offers ``saved_filter.load_filter``) draw no edge: the module's own code
  never runs them, and by the time a client's attribute access does, the module is fully imported.

Importing a submodule runs its parents' ``__init__`` first; those implicit edges are not drawn
(a package's own submodules would otherwise all form cycles with its ``__init__``). An explicit
``from pkg import name`` of a name defined in ``pkg/__init__.py`` is drawn, so a submodule that
reaches back into its package's ``__init__`` shows up as a cycle.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# (package name, directory): the scanned packages.
PACKAGES = (("unisafe_jax", ROOT / "src" / "unisafe_jax"), ("experiments", ROOT / "experiments"),
            ("benchmarks", ROOT / "benchmarks"))


def module_files(packages) -> dict[str, tuple[Path, bool]]:
    """{dotted module name: (file, is_package)} of every ``.py`` file under each package directory."""
    mods = {}
    for name, directory in packages:
        for path in sorted(Path(directory).rglob("*.py")):
            parts = path.relative_to(directory).with_suffix("").parts
            is_pkg = parts[-1] == "__init__"
            if is_pkg:
                parts = parts[:-1]
            mods[".".join((name,) + parts)] = (path, is_pkg)
    return mods


def _resolve_from(module: str, is_pkg: bool, level: int, target: str | None) -> str:
    """Absolute name of ``from <level dots><target> import ...`` written in ``module``."""
    if level == 0:
        return target or ""
    base = module.split(".") if is_pkg else module.split(".")[:-1]
    if level - 1 > len(base) - 1:
        raise ValueError(f"{module}: relative import beyond the top-level package (level {level})")
    base = base[:len(base) - (level - 1)]
    return ".".join(base + ([target] if target else []))


def import_graph(packages) -> dict[str, dict[str, int]]:
    """{module: {imported module: line of the first such import}} over the modules of ``packages``."""
    mods = module_files(packages)
    graph: dict[str, dict[str, int]] = {}
    for mod, (path, is_pkg) in mods.items():
        edges: dict[str, int] = {}

        def add(target: str, line: int):
            if target in mods and target != mod:
                edges.setdefault(target, line)

        tree = ast.parse(path.read_text(), filename=str(path))
        body = [stmt for stmt in tree.body if not (isinstance(stmt, ast.FunctionDef) and stmt.name == "__getattr__")]
        for node in (n for stmt in body for n in ast.walk(stmt)):
            if isinstance(node, ast.Import):
                for alias in node.names:
                    parts = alias.name.split(".")
                    for i in range(len(parts), 0, -1):  # the longest prefix that is a module here
                        if ".".join(parts[:i]) in mods:
                            add(".".join(parts[:i]), node.lineno)
                            break
            elif isinstance(node, ast.ImportFrom):
                base = _resolve_from(mod, is_pkg, node.level, node.module)
                for alias in node.names:
                    sub = f"{base}.{alias.name}"
                    add(sub if alias.name != "*" and sub in mods else base, node.lineno)
        graph[mod] = edges
    return graph


def find_cycles(graph: dict[str, dict[str, int]]) -> list[list[str]]:
    """One cycle ``[m0, m1, ..., m0]`` per strongly connected component of more than one module
    (Tarjan's algorithm, iterative), each starting at its component's smallest name; sorted."""
    index, low, on_stack, stack, sccs = {}, {}, set(), [], []
    counter = 0
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph.get(child, {})))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                comp = []
                while True:
                    m = stack.pop()
                    on_stack.discard(m)
                    comp.append(m)
                    if m == node:
                        break
                if len(comp) > 1:
                    sccs.append(set(comp))
    return sorted(_cycle_in(graph, comp) for comp in sccs)


def _cycle_in(graph, comp: set[str]) -> list[str]:
    """A shortest cycle through the smallest module of a strongly connected component (BFS)."""
    start = min(comp)
    prev, frontier = {start: None}, [start]
    while frontier:
        nxt = []
        for node in frontier:
            for child in sorted(graph[node]):
                if child == start:
                    path = [node]
                    while prev[path[-1]] is not None:
                        path.append(prev[path[-1]])
                    return path[::-1] + [start]
                if child in comp and child not in prev:
                    prev[child] = node
                    nxt.append(child)
        frontier = nxt
    raise AssertionError(f"no cycle through {start} in its component {sorted(comp)}")


def describe(graph, cycle: list[str]) -> str:
    """``a (line 3) -> b (line 9) -> a``: each arrow with the line of the import that draws it."""
    return " -> ".join(f"{a} (line {graph[a][b]})" for a, b in zip(cycle, cycle[1:])) + f" -> {cycle[-1]}"


def test_no_import_cycles():
    graph = import_graph(PACKAGES)
    assert len(graph) > 100 and "unisafe_jax.world_model.api" in graph  # the scan saw the packages
    cycles = find_cycles(graph)
    assert not cycles, "import cycles:\n" + "\n".join(describe(graph, c) for c in cycles)


# The detector itself, on small synthetic packages (it must be able to fail).

def _write(root: Path, files: dict[str, str]) -> Path:
    for rel, text in files.items():
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return root


def test_detector_finds_a_function_level_relative_cycle(tmp_path):
    pkg = _write(tmp_path / "pkg", {
        "__init__.py": "",
        "a.py": "from pkg.sub import b\n",
        "sub/__init__.py": "",
        "sub/b.py": "def f():\n    from ..a import x\n    return x\n",
        "c.py": "import pkg.a\n",  # reaches the cycle, is not on it
    })
    graph = import_graph((("pkg", pkg),))
    assert graph["pkg.a"] == {"pkg.sub.b": 1} and graph["pkg.sub.b"] == {"pkg.a": 2}
    assert graph["pkg.c"] == {"pkg.a": 1}
    cycles = find_cycles(graph)
    assert cycles == [["pkg.a", "pkg.sub.b", "pkg.a"]]
    assert describe(graph, cycles[0]) == "pkg.a (line 1) -> pkg.sub.b (line 2) -> pkg.a"


def test_detector_finds_a_cycle_through_a_package_init(tmp_path):
    # pkg/__init__ re-exports from m; m takes a name (not a submodule) from pkg: pkg <-> pkg.m.
    pkg = _write(tmp_path / "pkg", {
        "__init__.py": "from pkg.m import f\nHELPER = 1\n",
        "m.py": "from pkg import HELPER\nfrom . import n\n",
        "n.py": "",
    })
    graph = import_graph((("pkg", pkg),))
    assert graph["pkg.m"] == {"pkg": 1, "pkg.n": 2}
    assert find_cycles(graph) == [["pkg", "pkg.m", "pkg"]]


def test_detector_finds_a_three_module_cycle_and_separate_components(tmp_path):
    pkg = _write(tmp_path / "pkg", {
        "__init__.py": "",
        "a.py": "import pkg.b\n",
        "b.py": "if True:\n    import pkg.c as c\n",
        "c.py": "from pkg import a\n",
        "x.py": "from .y import *\n",
        "y.py": "from . import x\n",
    })
    cycles = find_cycles(import_graph((("pkg", pkg),)))
    assert cycles == [["pkg.a", "pkg.b", "pkg.c", "pkg.a"], ["pkg.x", "pkg.y", "pkg.x"]]


def test_detector_passes_an_acyclic_package(tmp_path):
    # Submodules importing siblings through their package, a package re-exporting them, external
    # imports and self-imports draw no cycle.
    pkg = _write(tmp_path / "pkg", {
        "__init__.py": "from pkg.a import f\nfrom pkg import b\n",
        "a.py": "import os\nimport numpy as np\nfrom pkg.b import g\nimport pkg.a\n",
        "b.py": "from . import c\n",
        "c.py": "",
    })
    graph = import_graph((("pkg", pkg),))
    assert graph["pkg"] == {"pkg.a": 1, "pkg.b": 2} and graph["pkg.a"] == {"pkg.b": 3}
    assert find_cycles(graph) == []


def test_a_lazy_reexport_in_module_getattr_draws_no_edge(tmp_path):
    # facade.__getattr__ re-exports impl.load (impl builds on facade); an import in any other
    # function of facade, or in a nested __getattr__, still counts.
    lazy = "def __getattr__(name):\n    from pkg import impl\n    return getattr(impl, name)\n"
    pkg = _write(tmp_path / "pkg", {
        "__init__.py": "",
        "facade.py": "X = 1\n" + lazy,
        "impl.py": "from pkg.facade import X\n",
        "other.py": "def helper():\n    from pkg import impl2\n" + lazy.replace("impl", "impl2"),
        "impl2.py": "import pkg.other\n",
        "nested.py": "class C:\n" + "".join("    " + line + "\n" for line in lazy.replace("impl", "impl3").splitlines()),
        "impl3.py": "from pkg import nested\n",
    })
    graph = import_graph((("pkg", pkg),))
    assert graph["pkg.facade"] == {} and graph["pkg.other"] == {"pkg.impl2": 2}
    assert find_cycles(graph) == [["pkg.impl2", "pkg.other", "pkg.impl2"], ["pkg.impl3", "pkg.nested", "pkg.impl3"]]


def test_relative_import_beyond_the_top_is_an_error():
    with pytest.raises(ValueError, match="beyond the top-level package"):
        _resolve_from("pkg.a", False, 3, "x")

"""The import graph of ``droid_rl`` has no cycle, and ``envs/`` never imports ``droid_rl``.

The graph is read statically (``ast``), not by importing, so a cycle that Python happens to
tolerate today (because the names are looked up late) is still found. Every import counts:
module-level ones and those inside functions (a deferred import that closes a cycle is still a
cycle of design: the two modules cannot be understood, or moved, apart). Imports under
``if TYPE_CHECKING:`` do not count, as they never run. Importing ``a.b.c`` also runs the packages
``a`` and ``a.b``, so an import is an edge to its module and to each of its parent packages that
is not a parent of the importer itself.

Two graphs are checked: the modules, and the top-level parts of the package (``droid_rl.stats``,
``droid_rl.evaluation``, ``droid_rl.training``, ...), where a cycle means two parts that each need
the other.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _modules(package: str, root: Path = ROOT) -> dict[str, tuple[Path, bool]]:
    """``{dotted name: (file, is_package)}`` for every ``.py`` file under ``root / package``."""
    mods = {}
    for path in sorted((root / package).rglob("*.py")):
        parts = list(path.relative_to(root).with_suffix("").parts)
        is_pkg = parts[-1] == "__init__"
        if is_pkg:
            parts = parts[:-1]
        mods[".".join(parts)] = (path, is_pkg)
    return mods


def _is_type_checking(node: ast.AST) -> bool:
    test = getattr(node, "test", None)
    return isinstance(node, ast.If) and (
        (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING")
        or (isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"))


def _imported_names(tree: ast.AST, module: str, is_pkg: bool) -> set[str]:
    """Every absolute dotted name imported anywhere in ``tree``, outside ``TYPE_CHECKING`` blocks.

    ``from x import y`` gives ``x.y``, which is the module ``x.y`` or a name defined in ``x``.
    """
    package = module if is_pkg else module.rpartition(".")[0]
    names: set[str] = set()
    stack = [tree]
    while stack:
        node = stack.pop()
        for child in ast.iter_child_nodes(node):
            if _is_type_checking(child):
                stack.extend(child.orelse)
                continue
            if isinstance(child, ast.Import):
                names.update(alias.name for alias in child.names)
            elif isinstance(child, ast.ImportFrom):
                if child.level:
                    base = package.split(".")[: len(package.split(".")) - (child.level - 1)]
                    source = ".".join(base + ([child.module] if child.module else []))
                else:
                    source = child.module or ""
                names.update(f"{source}.{alias.name}" for alias in child.names)
            stack.append(child)
    return names


def import_graph(package: str = "droid_rl", root: Path = ROOT) -> dict[str, set[str]]:
    """``{module: modules it imports}`` within ``package`` (see the module docstring)."""
    mods = _modules(package, root)

    def owner(name: str) -> str | None:
        # the longest prefix of ``name`` that is one of our modules
        while name and name not in mods:
            name = name.rpartition(".")[0]
        return name or None

    graph = {}
    for module, (path, is_pkg) in mods.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        own_parents = {".".join(module.split(".")[:i]) for i in range(1, module.count(".") + 1)}
        targets = set()
        for name in _imported_names(tree, module, is_pkg):
            target = owner(name)
            if target is None:
                continue
            parts = target.split(".")
            targets.add(target)
            targets.update(p for p in (".".join(parts[:i]) for i in range(1, len(parts)))
                           if p not in own_parents)
        targets.discard(module)
        graph[module] = targets
    return graph


def find_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One cycle (as ``[a, b, ..., a]``) per strongly connected component of more than one node
    (Tarjan's algorithm, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    components = []
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph.get(root, ()))))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = len(index)
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph.get(child, ())))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                component = set()
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.add(member)
                    if member == node:
                        break
                if len(component) > 1:
                    components.append(component)
    return [_cycle_through(graph, c) for c in components]


def _cycle_through(graph: dict[str, set[str]], component: set[str]) -> list[str]:
    """A shortest cycle inside ``component`` through its first node, found breadth-first."""
    start = min(component)
    paths = {start: [start]}
    frontier = [start]
    while frontier:
        nxt = []
        for node in frontier:
            for child in sorted(graph[node] & component):
                if child == start:
                    return [*paths[node], start]
                if child not in paths:
                    paths[child] = [*paths[node], child]
                    nxt.append(child)
        frontier = nxt
    raise AssertionError(f"no cycle through {start} in {sorted(component)}")


def part_graph(graph: dict[str, set[str]]) -> dict[str, set[str]]:
    """The module graph collapsed onto the top-level parts ``droid_rl.<part>``; the root package
    ``droid_rl`` itself (which only re-exports) is left out."""
    def part(module: str) -> str:
        return ".".join(module.split(".")[:2])

    parts: dict[str, set[str]] = {}
    for module, targets in graph.items():
        if module == "droid_rl":
            continue
        here = parts.setdefault(part(module), set())
        here.update(part(t) for t in targets if t != "droid_rl" and part(t) != part(module))
    return parts


def test_no_module_cycle():
    cycles = find_cycles(import_graph())
    assert not cycles, "import cycles: " + "; ".join(" -> ".join(c) for c in cycles)


def test_no_cycle_between_parts():
    cycles = find_cycles(part_graph(import_graph()))
    assert not cycles, "parts that import each other: " + "; ".join(" -> ".join(c) for c in cycles)


def test_the_walk_finds_a_cycle(tmp_path):
    """The walk sees relative, absolute and function-level imports and the parent packages."""
    pkg = tmp_path / "droid_rl"
    (pkg / "a").mkdir(parents=True)
    (pkg / "b").mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a" / "__init__.py").write_text("from .x import f\n")
    (pkg / "a" / "x.py").write_text("from droid_rl.b.y import g\n\ndef f():\n    pass\n")
    (pkg / "b" / "__init__.py").write_text("")
    (pkg / "b" / "y.py").write_text(
        "def g():\n    from ..a import x\n\n"
        "if TYPE_CHECKING:\n    import droid_rl.b.z\n")
    (pkg / "b" / "z.py").write_text("import droid_rl.b.y\n")
    graph = import_graph(root=tmp_path)
    assert graph["droid_rl.a.x"] == {"droid_rl.b.y", "droid_rl.b"}
    assert graph["droid_rl.b.y"] == {"droid_rl.a.x", "droid_rl.a"}
    assert find_cycles(graph) == [["droid_rl.a", "droid_rl.a.x", "droid_rl.b.y", "droid_rl.a"]]
    assert find_cycles(part_graph(graph)) == [["droid_rl.a", "droid_rl.b", "droid_rl.a"]]


def test_envs_never_import_droid_rl():
    offenders = sorted(module for module, (path, is_pkg) in _modules("envs").items()
                       if any(n == "droid_rl" or n.startswith("droid_rl.") for n in
                              _imported_names(ast.parse(path.read_text()), module, is_pkg)))
    assert not offenders, f"envs/ modules that import droid_rl: {offenders}"


def _third_party_imports() -> list[str]:
    """Every module outside ours that ``droid_rl`` and ``envs`` import at module level (what
    importing them loads; ``from x import y`` gives ``x``), sorted."""
    names = set()
    for package in ("droid_rl", "envs"):
        for path, _ in _modules(package).values():
            stack = list(ast.parse(path.read_text()).body)
            while stack:
                node = stack.pop()
                if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                    continue
                stack.extend(ast.iter_child_nodes(node))
                if isinstance(node, ast.Import):
                    names.update(alias.name for alias in node.names)
                elif isinstance(node, ast.ImportFrom) and not node.level and node.module:
                    names.add(node.module)
    return sorted(n for n in names if n.split(".")[0] not in {"droid_rl", "envs", "__future__"})


def test_importing_changes_no_environment_variable():
    """Importing the package (``droid_rl.protocol`` and every other module) leaves ``os.environ``
    as it was: settings such as ``OMP_NUM_THREADS`` are made at run time, by the entry point that
    needs them (:func:`droid_rl.protocol.run_protocol`), never as a side effect of an import.

    Some dependencies set variables of their own when they load (torch, tensordict, ...); they are
    imported first, so the comparison sees what our modules add.
    """
    import json
    import os
    import subprocess
    import sys

    modules = sorted(m for m in _modules("droid_rl") if m != "droid_rl.protocol")
    script = (
        "import importlib, json, os\n"
        f"for name in {_third_party_imports()!r}:\n"
        "    try:\n"
        "        importlib.import_module(name)\n"
        "    except Exception:\n"  # an optional extra not installed, or a name, not a module
        "        pass\n"
        "before = dict(os.environ)\n"
        "import droid_rl.protocol\n"
        "after_protocol = dict(os.environ)\n"
        f"for name in {modules!r}:\n"
        "    importlib.import_module(name)\n"
        "print(json.dumps([before, after_protocol, dict(os.environ)]))\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "OMP_NUM_THREADS"}
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
    done = subprocess.run([sys.executable, "-c", script], env=env, cwd=ROOT,
                          capture_output=True, text=True, timeout=300, check=False)
    assert done.returncode == 0, done.stderr[-3000:]
    before, after_protocol, after_all = json.loads(done.stdout.strip().splitlines()[-1])
    assert "OMP_NUM_THREADS" not in before
    for label, after in (("import droid_rl.protocol", after_protocol),
                         ("importing every droid_rl module", after_all)):
        changed = sorted(k for k in before.keys() | after.keys() if before.get(k) != after.get(k))
        assert not changed, f"{label} changed these environment variables: {changed}"


def _private_imports(path: Path) -> list[str]:
    """The private names (a ``_``-prefixed module or name) of ``droid_rl`` that ``path`` imports."""
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            pairs = [(alias.name, None) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and not node.level and node.module:
            pairs = [(node.module, alias.name) for alias in node.names]
        else:
            continue
        for module, name in pairs:
            parts = module.split(".")
            if parts[0] == "droid_rl" and (any(p.startswith("_") for p in parts)
                                           or (name or "").startswith("_")):
                found.append(f"{path.name}:{node.lineno}: {module}" + (f".{name}" if name else ""))
    return found


def test_scripts_import_only_public_names(tmp_path):
    """studies/, recipes/ and benchmarks/ are users of the library: they import what it publishes."""
    private = [hit for folder in ("studies", "recipes", "benchmarks")
               for path in sorted((ROOT / folder).glob("*.py")) for hit in _private_imports(path)]
    assert not private, f"private names imported: {private}"
    probe = tmp_path / "probe.py"
    probe.write_text("from droid_rl.cli import _eval_states\nfrom droid_rl.explain._common import x\n"
                     "import droid_rl.explain._common\nfrom droid_rl.explain import ranking\n")
    assert len(_private_imports(probe)) == 3


def test_no_module_is_over_600_lines():
    """One concept per module: none of droid_rl/ grows past 600 lines (split it by concept)."""
    long = {str(p.relative_to(ROOT)): n for p in sorted((ROOT / "droid_rl").rglob("*.py"))
            if (n := len(p.read_text().splitlines())) > 600}
    assert not long, f"modules over 600 lines: {long}"

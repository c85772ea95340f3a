"""The code's structure, computed from the code (ast over hil/, sim_fallback/,
calibration/; issue 22):

* every public top-level name is defined in one module only (a fact two
  modules share is defined once and imported; two different things have two
  names).  Before: 17 names were defined twice with different meanings or
  values (``Job``, ``Reset``, ``STATES``, ``PROTOCOLS``, ``BATTERY_LOW_RAW``
  2900 in the server, 2700 in the twin, ...);
* the module import graph, function-level (lazy) imports included, has no
  cycle.  Before: hil.builder <-> hil.fallback / hil.replay,
  hil.lab_config <-> hil.lab_convert, hil.held_links <-> hil.links, the
  controller / kernel modules (grf_controller <-> grf_tick, grf_kernel <->
  grf_kernel_jit / grf_kernel_aot).  The trial manager's modules name each
  other only under ``if TYPE_CHECKING:`` (annotations, not dependencies)."""
from __future__ import annotations

import ast
import collections
from pathlib import Path


ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("hil", "sim_fallback", "calibration")

# names a module defines by convention, each its own: allowed in many modules
ALLOWED_TWICE = {
    "main": "a module's command-line entry point (python -m MODULE)",
    "__all__": "a module's public names",
    "router": "each hil/routes module's FastAPI APIRouter (the resource it serves)",
}


def _modules() -> dict[str, tuple[Path, bool]]:
    out = {}
    for pkg in PACKAGES:
        for p in sorted((ROOT / pkg).rglob("*.py")):
            parts = list(p.relative_to(ROOT).with_suffix("").parts)
            is_pkg = parts[-1] == "__init__"
            if is_pkg:
                parts.pop()
            out[".".join(parts)] = (p, is_pkg)
    return out


def top_level_definitions(tree: ast.Module) -> list[str]:
    """Names a module defines at top level (classes, functions, assignments;
    not names it imports)."""
    names = []
    for n in tree.body:
        if isinstance(n, (ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            names.append(n.name)
        elif isinstance(n, ast.Assign):
            names += [t.id for t in n.targets if isinstance(t, ast.Name)]
        elif isinstance(n, ast.AnnAssign) and isinstance(n.target, ast.Name):
            names.append(n.target.id)
    return names


def defined_twice(modules: dict[str, ast.Module]) -> dict[str, list[str]]:
    where = collections.defaultdict(set)
    for mod, tree in modules.items():
        for name in top_level_definitions(tree):
            # a leading underscore: private to its module (tests/test_layers.py
            # forbids importing another package's private name)
            if not name.startswith("_") and name not in ALLOWED_TWICE:
                where[name].add(mod)
    return {n: sorted(m) for n, m in sorted(where.items()) if len(m) > 1}


def _imports(tree: ast.AST):
    """Every import statement, function-level ones included; not those under
    ``if TYPE_CHECKING:`` (never executed: an annotation's name, not a dependency)."""
    for n in ast.iter_child_nodes(tree):
        if isinstance(n, (ast.Import, ast.ImportFrom)):
            yield n
        elif isinstance(n, ast.If) and getattr(n.test, "id", getattr(n.test, "attr", None)) == "TYPE_CHECKING":
            for m in n.orelse:
                yield from _imports(ast.Module(body=[m], type_ignores=[]))
        else:
            yield from _imports(n)


def import_graph(modules: dict[str, tuple[Path, bool]]) -> dict[str, set[str]]:
    """Module -> the modules of ours it imports (anywhere in it: function-level imports count)."""
    def resolve(name: str) -> str | None:
        while name and name not in modules:
            name = name.rpartition(".")[0]
        return name or None

    graph = {m: set() for m in modules}
    for mod, (path, is_pkg) in modules.items():
        base = mod if is_pkg else mod.rpartition(".")[0]
        for n in _imports(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(n, ast.Import):
                targets = [a.name for a in n.names]
            elif isinstance(n, ast.ImportFrom):
                b = base
                for _ in range(max(0, n.level - 1)):
                    b = b.rpartition(".")[0]
                src = ".".join(x for x in (b, n.module) if x) if n.level else n.module
                targets = [src] + [f"{src}.{a.name}" for a in n.names]
            for t in targets:
                if t and t.split(".")[0] in PACKAGES:
                    r = resolve(t)
                    if r is not None and r != mod:
                        graph[mod].add(r)
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan, iterative)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter[0]
        counter[0] += 1
        stack.append(root)
        on.add(root)
        while work:
            v, it = work[-1]
            for w in it:
                if w not in index:
                    index[w] = low[w] = counter[0]
                    counter[0] += 1
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                    break
                if w in on:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = []
                    while True:
                        w = stack.pop()
                        on.discard(w)
                        comp.append(w)
                        if w == v:
                            break
                    if len(comp) > 1:
                        out.append(sorted(comp))
    return sorted(out)


def test_every_public_top_level_name_means_one_thing():
    trees = {m: ast.parse(p.read_text(encoding="utf-8")) for m, (p, _) in _modules().items()}
    assert defined_twice(trees) == {}


def test_the_name_check_finds_a_name_defined_twice():
    trees = {"a": ast.parse("Job = 1\n_x = 1\nmain = 2\nclass Reset: pass\n"),
             "b": ast.parse("def Job(): pass\n_x = 2\nmain = 3\nfrom a import Reset\n")}
    assert defined_twice(trees) == {"Job": ["a", "b"]}


def test_the_module_import_graph_has_no_cycle():
    assert cycles(import_graph(_modules())) == []


def test_the_cycle_check_finds_a_cycle_through_a_function_level_import():
    g = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": set()}
    assert cycles(g) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []
    # lazy imports are edges: a function-level import in hil.fallback of hil.builder counts
    mods = _modules()
    graph = import_graph(mods)
    assert "hil.builder" in graph["hil.fallback"] and "hil.fallback_plant" in graph["hil.builder"]
    assert "hil.builder" not in graph["hil.fallback_plant"]
    tc = ast.parse("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    import a\nelse:\n    import b\n"
                   "def f():\n    import c\n")
    assert [n.names[0].name for n in _imports(tc) if isinstance(n, ast.Import)] == ["b", "c"]

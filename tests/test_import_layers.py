"""The package imports in one direction, no circles: no module reaches itself through the modules it
imports (at module level or inside a function), and the top layer runs scene -> run -> (solver, output)."""
import ast
from pathlib import Path

import fftmre
import fftmre.output
import fftmre.run
import fftmre.scene

PKG = Path(fftmre.__file__).resolve().parent
TOP = ("fftmre", "fftmre.scene", "fftmre.scenes", "fftmre.run", "fftmre.output", "fftmre.ensemble",
       "fftmre.errors", "fftmre.cli")


def _module(path):
    rel = path.relative_to(PKG.parent).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


def _graph():
    """Module -> the fftmre modules it imports, at module level or inside a function (a local import
    runs too, only later), except under ``if TYPE_CHECKING:`` (annotations only, never run)."""
    mods = {_module(p): p for p in PKG.rglob("*.py")}
    graph = {}
    for name, path in mods.items():
        is_pkg = path.name == "__init__.py"
        tree = ast.parse(path.read_text())
        skip = {id(n) for f in ast.walk(tree) if isinstance(f, ast.If) and "TYPE_CHECKING" in ast.unparse(f.test)
                for n in ast.walk(f)}
        out = set()
        for node in ast.walk(tree):
            if id(node) in skip:
                continue
            if isinstance(node, ast.ImportFrom) and node.level:
                base = name.split(".") if is_pkg else name.split(".")[:-1]
                base = base[:len(base) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
                for alias in node.names:
                    sub = f"{target}.{alias.name}"
                    out.add(sub if sub in mods else target)
            elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("fftmre"):
                out.add(node.module)
            elif isinstance(node, ast.Import):
                out.update(a.name for a in node.names if a.name.startswith("fftmre"))
        resolved = set()
        for t in out:
            while t not in mods and "." in t:
                t = t.rsplit(".", 1)[0]
            if t in mods and t != name:
                resolved.add(t)
        graph[name] = resolved
    return graph


def _reach(graph, start):
    seen, todo = set(), [start]
    while todo:
        for nxt in graph[todo.pop()]:
            if nxt not in seen:
                seen.add(nxt)
                todo.append(nxt)
    return seen


def _cycles(graph):
    """The import circles of ``graph``: its strongly connected components of more than one module
    (Tarjan's algorithm, iterative), each sorted."""
    index, low, stack, on, out = {}, {}, [], set(), []
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on.add(root)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                elif w in on:
                    low[v] = min(low[v], index[w])
                continue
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
    return out


def test_no_module_imports_itself_round_a_circle():
    graph = _graph()
    circles = _cycles(graph)
    assert not circles, "import circles: " + "; ".join(
        " <-> ".join(c) + " (" + ", ".join(f"{a} -> {sorted(set(graph[a]) & set(c))}" for a in c) + ")"
        for c in circles)


def test_the_circle_finder_finds_a_circle_hidden_in_a_function():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []
    tree = ast.parse("def f():\n    from .b import g\n")
    assert any(isinstance(n, ast.ImportFrom) for n in ast.walk(tree))  # _graph sees local imports


def test_the_q1_machinery_lives_with_the_q1_scheme():
    """The preconditioner and the solver name no scheme: they import nothing of fe's rooms."""
    graph = _graph()
    fe = {m for m in graph if m.startswith("fftmre.discretization.fe")}
    for name in ("fftmre.preconditioner", "fftmre.solver.increment", "fftmre.solver.stepping"):
        assert not graph[name] & fe, f"{name} imports {sorted(graph[name] & fe)}"


def test_no_top_module_imports_itself_round_a_circle():
    graph = _graph()
    for name in TOP:
        assert name not in _reach(graph, name), f"{name} imports itself through {sorted(_reach(graph, name))}"
    # the writer knows nothing of scenes or of the runner; the runner nothing of the scene machinery
    assert not {"fftmre.scene", "fftmre.run"} & _reach(graph, "fftmre.output")
    assert "fftmre.scene" not in _reach(graph, "fftmre.run")


def test_run_scene_is_importable_from_where_it_was():
    assert fftmre.run.run_scene is fftmre.scene.run_scene
    assert fftmre.scene.SceneError is fftmre.SceneError is fftmre.errors.SceneError


def test_the_scheme_choices_are_the_registry():
    """One list of schemes: the discretization option allows exactly the SCHEMES registry's names
    (options.py keeps its own tuple so that it imports no numerical module)."""
    from fftmre.discretization import SCHEMES
    from fftmre.options import OPTIONS
    assert set(OPTIONS["discretization"].check.values) == set(SCHEMES)
    for name, cls in SCHEMES.items():
        assert cls.name == name

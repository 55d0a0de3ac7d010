"""The package's top layer imports in one direction: scene -> run -> (solver, output), no circles."""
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
    """Module -> the fftmre modules it imports, at module level or inside a function, except the
    fftmre.output.run_scene alias (output.__getattr__), looked up only when asked for."""
    mods = {_module(p): p for p in PKG.rglob("*.py")}
    graph = {}
    for name, path in mods.items():
        is_pkg = path.name == "__init__.py"
        tree = ast.parse(path.read_text())
        skip = {id(n) for f in tree.body if isinstance(f, ast.FunctionDef) and f.name == "__getattr__"
                for n in ast.walk(f)} if name == "fftmre.output" else set()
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


def test_no_top_module_imports_itself_round_a_circle():
    graph = _graph()
    for name in TOP:
        assert name not in _reach(graph, name), f"{name} imports itself through {sorted(_reach(graph, name))}"
    # the writer knows nothing of scenes or of the runner; the runner nothing of the scene machinery
    assert not {"fftmre.scene", "fftmre.run"} & _reach(graph, "fftmre.output")
    assert "fftmre.scene" not in _reach(graph, "fftmre.run")


def test_run_scene_is_importable_from_where_it_was():
    assert fftmre.output.run_scene is fftmre.run.run_scene is fftmre.scene.run_scene
    assert fftmre.scene.SceneError is fftmre.SceneError is fftmre.errors.SceneError

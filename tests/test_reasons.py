"""Stop reasons: one list (fftmre.Reason) raised, stored and documented alike."""
import ast
import json
import re
import warnings
from pathlib import Path

import h5py
import pytest

import fftmre
from fftmre import Reason, output
from fftmre.scene import load_scene
from fftmre.solver.errors import ConvergenceError, NewtonFailure

ROOT = Path(__file__).resolve().parents[1]
VALUES = {r.value for r in Reason}

SCENE = """\
name = "stuck"
[rve]
kind = "lattice"
lattice = "sc"
volume_fraction = 0.2
n = 6
[materials.particle]
contrast = 10
[solver]
max_newton = 1
max_cutbacks = 0
[[steps]]
F = [["x", "x", "x"], [0, "x", "x"], [0, 0, 0.95]]
P = [[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]]
duration = 0.1
increments = 1
"""


def _reason_arguments():
    """(file:line, reason node) of every NewtonFailure / ConvergenceError the package constructs."""
    found = []
    for path in sorted((ROOT / "fftmre").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if not (isinstance(node, ast.Call) and isinstance(node.func, ast.Name)):
                continue
            where = f"{path.relative_to(ROOT)}:{node.lineno}"
            if node.func.id == "NewtonFailure":
                found.append((where, node.args[0] if node.args else None))
            elif node.func.id == "ConvergenceError":
                kw = {k.arg: k.value for k in node.keywords}
                found.append((where, kw.get("reason", node.args[1] if len(node.args) > 1 else None)))
    return found


def test_every_reason_the_package_raises_is_a_member():
    """A NewtonFailure takes Reason.X literally; a ConvergenceError passes a failure's reason on."""
    found = _reason_arguments()
    newton = [(w, a) for w, a in found if a is not None and not (isinstance(a, ast.Attribute)
                                                                  and a.attr == "reason")]
    assert len(newton) >= 8, found  # the raises of solver/increment.py
    for where, arg in newton:
        assert isinstance(arg, ast.Attribute) and isinstance(arg.value, ast.Name) \
            and arg.value.id == "Reason", f"{where}: the reason is not written as Reason.X"
        assert arg.attr in Reason.__members__, f"{where}: Reason.{arg.attr} is not a member"
    # every member is raised somewhere: the list names no reason that cannot occur
    assert {a.attr for _, a in newton} == set(Reason.__members__)
    passed_on = [w for w, a in found if isinstance(a, ast.Attribute) and a.attr == "reason"]
    assert passed_on, "the ConvergenceError of solver/stepping.py carries the failure's reason"


def test_an_unknown_reason_is_refused_naming_the_known_ones():
    with pytest.raises(ValueError, match="unknown stop reason 'divergence'; the reasons are nonfinite, "):
        NewtonFailure("divergence", "made up", 0)
    with pytest.raises(ValueError, match="wall_time"):
        ConvergenceError("made up", reason="diverged")
    assert NewtonFailure("stagnation", "forced", 1).reason is Reason.STAGNATION
    assert ConvergenceError("no reason given").reason == ""


def test_a_reason_is_its_string_everywhere():
    r = Reason.MAX_ITERATIONS
    assert r == "max_iterations" and isinstance(r, str) and hash(r) == hash("max_iterations")
    assert str(r) == f"{r}" == "%s" % r == "max_iterations"
    assert json.dumps({"reason": r}) == '{"reason": "max_iterations"}'
    assert {str(x) for x in Reason} == VALUES


def _listed(text):
    return set(re.findall(r'`"([a-z_]+)"`', text))


def test_the_documented_lists_are_the_enum():
    doc = Reason.__doc__
    assert set(re.findall(r'``"([a-z_]+)"``:', doc)) == VALUES
    readme = (ROOT / "README.md").read_text()
    start = readme.index("is one of\n  `fftmre.Reason`")
    assert _listed(readme[start:readme.index(". A load", start)]) == VALUES
    physics = (ROOT / "docs" / "physics").with_suffix(".md").read_text()
    start = physics.index("- **Failure** (`NewtonFailure` reasons")
    assert _listed(physics[start:physics.index("All but the last", start)]) == VALUES


def test_the_bench_list_is_derived_from_the_enum():
    from bench.cases import REASONS

    assert REASONS == tuple(r.value for r in Reason)


def test_a_failed_scene_run_stores_the_reason_in_the_result_and_the_file(tmp_path):
    """max_newton = 1 at tol 1e-8: one Newton step cannot converge, and there is no cut-back."""
    scene = load_scene(SCENE)
    out = tmp_path / "stuck.h5"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(fftmre.ConvergenceError) as err:
            scene.run(out, echo=lambda *a, **k: None)
    assert err.value.reason is Reason.MAX_ITERATIONS
    assert err.value.result.info["stop_reason"] is Reason.MAX_ITERATIONS
    attrs = output.read_attrs(out)
    assert attrs["status"] == "failed" and attrs["reason"] == "max_iterations"
    assert attrs["solver"]["info"]["stop_reason"] == "max_iterations"
    assert output.read_result(out).info["stop_reason"] is Reason.MAX_ITERATIONS
    with h5py.File(out, "r") as f:  # a plain string on disk, readable without fftmre
        assert isinstance(f.attrs["reason"], str)


def test_a_completed_scene_run_has_an_empty_reason(tmp_path):
    scene = load_scene(SCENE.replace("max_newton = 1", "max_newton = 30"))
    out = tmp_path / "ok.h5"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = scene.run(out, echo=lambda *a, **k: None)
    assert res.converged and "stop_reason" not in res.info
    assert output.read_attrs(out)["reason"] == ""

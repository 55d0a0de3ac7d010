"""LoadError carries the step and the Step field it is about; scenes use them, not the message."""
import pickle

import numpy as np
import pytest

import fftmre
from fftmre import LoadError, Step
from fftmre.loading import validate_steps
from fftmre.scene import SceneError, load_scene
from fftmre.solver.stepping import _check_fully_prescribed

X = "x"
FREE_F = [[X, X, X], [0, X, X], [0, 0, 0.9]]
FREE_P = [[0, 0, 0], [X, 0, 0], [X, X, X]]
GOOD = dict(F=FREE_F, P=FREE_P)


@pytest.mark.parametrize("bad, fragment, key, keys", [
    (dict(F=5), "F must be a 3x3 nested list", "F", ("F",)),
    (dict(P=[[0, 0, 0], [X, 0], [X, X, X]]), "P row 2 must have 3 entries", "P", ("P",)),
    (dict(P=[[0, 0, "a"], [X, 0, 0], [X, X, X]]), "P13 must be a number", "P", ("P",)),
    (dict(F=[[X, X, X], [0, X, X], [0, 0, float("inf")]]), "F33 = inf is not finite", "F", ("F",)),
    (dict(P=[[0, 0, 0], [X, 0, 0], [X, X, 0]]), "component 33 is prescribed twice", "F", ("F", "P")),
    (dict(F=[[X, X, X], [0, X, X], [0, 0, X]]), "component 33 is prescribed neither", "F", ("F", "P")),
    (dict(F=[[X, X, X], [X, X, X], [0, 0, 0.9]], P=[[0, 0, 0], [0, 0, 0], [X, X, X]]),
     "rigid rotation about axis 3", "F", ("F",)),
    (dict(F=[[X, X, X], [0, X, X], [0, 0, -0.5]]), "turns the cell inside out", "F", ("F",)),
    (dict(duration=0.0), "duration must be a positive number", "duration", ("duration",)),
    (dict(increments=0), "increments must be an integer", "increments", ("increments",)),
    (dict(B=[0, 0, 1], b=[0, 0, 1]), "at most one magnetic control, got B, b", "B", ("B", "b")),
    (dict(H=[0, 1]), "H must be a 3-vector", "H", ("H",)),
    (dict(b=[0, 0, float("nan")]), "b = ", "b", ("b",)),
])
def test_a_bad_step_names_its_index_and_field(bad, fragment, key, keys):
    steps = [Step(**GOOD), Step(**{**GOOD, **bad})]
    with pytest.raises(LoadError) as err:
        validate_steps(steps)
    e = err.value
    assert str(e).startswith("step 2: ") and fragment in str(e)
    assert (e.step, e.key, e.keys) == (1, key, keys)


def test_errors_of_the_load_as_a_whole_and_of_the_solver_check():
    with pytest.raises(LoadError) as err:
        validate_steps([])
    assert (err.value.step, err.value.key, err.value.keys) == (None, None, ())
    with pytest.raises(LoadError) as err:
        validate_steps([Step(**GOOD), {"F": FREE_F}])
    assert err.value.step == 1 and err.value.key is None
    # every component of F prescribed, det F != 1, on an incompressible cell: the third step
    steps = validate_steps([Step(**GOOD), Step(**GOOD), Step(F=[[1, 0, 0], [0, 1, 0], [0, 0, 0.9]])])
    with pytest.raises(LoadError, match="^step 3: every component of F") as err:
        _check_fully_prescribed(steps, [fftmre.Material(mu=1.0)], np.zeros((2, 2, 2), int))
    assert (err.value.step, err.value.key) == (2, "F")


def test_the_attributes_survive_pickling():
    """Ensemble workers send exceptions between processes."""
    e = pickle.loads(pickle.dumps(LoadError("step 4: made up", step=3, key="P", keys=("P", "F"))))
    assert (str(e), e.step, e.key, e.keys) == ("step 4: made up", 3, "P", ("P", "F"))


SCENE = """\
name = "two steps"
[rve]
kind = "lattice"
lattice = "sc"
volume_fraction = 0.2
n = 6
[[steps]]
F = [["x", "x", "x"], [0, "x", "x"], [0, 0, 0.95]]
P = [[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]]
duration = 1.0
[[steps]]
F = [["x", "x", "x"], [0, "x", "x"], [0, 0, 0.9]]
P = [[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]]
duration = 2.0
increments = 2
"""


def test_a_scene_reports_a_load_error_at_the_key_its_attributes_name(monkeypatch):
    """A message that names no field (nor the right step) still lands on steps[2].increments and its
    line: the scene reads .step and .key, not the text."""
    real = Step.validate

    def validate(self, step_no=1):
        if step_no == 2:
            raise LoadError("something about this step", step=step_no - 1, key="increments")
        return real(self, step_no)

    monkeypatch.setattr(Step, "validate", validate)
    with pytest.raises(SceneError) as err:
        load_scene(SCENE).validate()
    line = SCENE.splitlines().index("increments = 2") + 1
    assert err.value.problems == [("steps[2].increments", line, "something about this step")]


def test_a_component_prescribed_twice_points_at_both_lines():
    text = SCENE.replace('P = [[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]]\nduration = 2.0',
                         'P = [[0, 0, 0], ["x", 0, 0], ["x", "x", 0]]\nduration = 2.0')
    with pytest.raises(SceneError) as err:
        load_scene(text).validate()
    lines = text.splitlines()
    f_line = len(lines) - lines[::-1].index('F = [["x", "x", "x"], [0, "x", "x"], [0, 0, 0.9]]')
    p_line = f_line + 1
    (key, line, msg), = err.value.problems
    assert (key, line) == ("steps[2].F", f_line)
    assert msg.startswith("step 2: component 33 is prescribed twice") and msg.endswith(f"(P is on line {p_line})")

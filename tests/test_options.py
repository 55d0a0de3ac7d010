"""The one table of solve() options (fftmre.options): every bad value is refused before solving, by
solve, scenes and ensembles alike, and the table's defaults and "changes the answer" flags are the
ones solve, Scene.digest and the ensemble fingerprint use."""
import dataclasses
import functools
import importlib
import inspect
import math
import re
import warnings

import numpy as np
import pytest

import fftmre
from fftmre import options, scene
from fftmre.options import OPTIONS, OptionError, UnknownOptionError, check_option, validate_options
from fftmre.scene import SceneError, load_scene
from fftmre.solver import stepping
from fftmre.solver.increment import NewtonOptions

ens = importlib.import_module("fftmre.ensemble")  # the module (fftmre.ensemble is also the function)
pytestmark = pytest.mark.filterwarnings("ignore:.*voxelised volume fraction")

# the keywords fftmre.solve has always had: none may go
SOLVE_KEYWORDS = ("discretization", "tol", "tol_J", "max_newton", "max_krylov", "max_cutbacks", "threads",
                  "fft_backend", "planner", "fields", "verbose", "on_increment", "incompressibility", "penalty",
                  "viscous_update", "restart", "stress_measure", "coupling", "pressure_block", "reference_medium",
                  "max_wall_time", "particle_split", "pressure_filter", "krylov_growth", "rigid_particles",
                  "predictor", "imperfection", "pressure_stabilisation")

MATERIALS = [fftmre.Material(mu=1.0), fftmre.Material(mu=10.0)]
STEPS = [fftmre.Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, 0.97]], P=[[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]],
                     duration=1.0, increments=1)]

# (option, bad value, a fragment of what the error says is allowed)
BAD = [
    ("tol", 0, "finite number > 0"), ("tol", -1, "finite number > 0"), ("tol", math.nan, "finite number > 0"),
    ("tol", math.inf, "finite number > 0"), ("tol", "1e-6", "finite number > 0"),
    ("tol_J", 0.0, "finite number > 0"), ("tol_J", math.nan, "finite number > 0"),
    ("max_newton", 0, "integer >= 1"), ("max_newton", 2.5, "integer >= 1"), ("max_newton", True, "integer >= 1"),
    ("max_krylov", 0, "integer >= 1"), ("max_cutbacks", -1, "integer >= 0"),
    ("threads", 0, "integer >= 1 or None"), ("threads", 1.5, "integer >= 1 or None"),
    ("penalty", 0, "finite number > 0"), ("krylov_growth", 0.5, ">= 1"), ("krylov_growth", math.inf, ">= 1"),
    ("max_wall_time", 0, "> 0 or None"), ("max_wall_time", math.nan, "> 0 or None"),
    ("discretization", "fem", "one of 'fe', 'fourier'"), ("incompressibility", "exact", "one of"),
    ("viscous_update", "implicit", "one of"), ("stress_measure", "cauchy", "one of"),
    ("coupling", "weak", "one of"), ("pressure_block", "full", "one of"), ("reference_medium", "soft", "one of"),
    ("pressure_filter", 1, "one of 'auto', True, False"), ("pressure_filter", "on", "one of"),
    ("pressure_stabilisation", -0.1, "'auto' or a finite number >= 0"), ("pressure_stabilisation", "on", "'auto' or"),
    ("pressure_stabilisation", True, "'auto' or"),
    ("particle_split", "yes", "True or False"), ("fields", 1, "True or False"),
    ("verbose", 3, "0, 1 or 2"), ("on_increment", 5, "callable"), ("restart", [1, 2], "Result.checkpoint()"),
    ("fft_backend", "fftw", "one of 'auto', 'pyfftw', 'scipy'"), ("planner", "fast", "one of"),
]


@pytest.fixture
def no_solve(monkeypatch):
    """solve() may check its options but must not get as far as setting up the cell problem."""
    def boom(*a, **k):
        raise AssertionError("the solve started although an option is bad")

    monkeypatch.setattr(stepping, "_solve", boom)


@pytest.mark.parametrize("name,value,allowed", BAD, ids=[f"{b[0]}={b[1]!r}" for b in BAD])
def test_every_bad_value_is_an_error_before_solving(name, value, allowed, no_solve):
    with pytest.raises(OptionError) as e:
        fftmre.solve(fftmre.lattice("sc", 0.2, 6), MATERIALS, STEPS, **{name: value})
    err = e.value
    assert isinstance(err, ValueError)  # the CLI's bad-input exit code
    assert err.option == name and (err.value is value or err.value == value)
    msg = str(err)
    assert msg.startswith(f"{name} must be") and allowed in msg and f"got {value!r}" in msg


def test_the_four_rows_of_issue_20_name_what_to_change(no_solve):
    rve = fftmre.lattice("sc", 0.2, 6)
    for kw, text in ((dict(tol=0), "tol must be a finite number > 0, got 0"),
                     (dict(tol=-1), "tol must be a finite number > 0, got -1"),
                     (dict(threads=0), "threads must be an integer >= 1 or None, got 0"),
                     (dict(tol=math.nan), "tol must be a finite number > 0, got nan"),
                     (dict(max_newton=0), "max_newton must be an integer >= 1, got 0")):
        with pytest.raises(OptionError, match="^" + re.escape(text)):
            fftmre.solve(rve, MATERIALS, STEPS, **kw)


def test_good_values_reach_the_solve_normalised(monkeypatch):
    seen = {}
    monkeypatch.setattr(stepping, "_solve", lambda phase, size, materials, steps, opts, **k: seen.setdefault("o", opts))
    fftmre.solve(fftmre.lattice("sc", 0.2, 6), MATERIALS, STEPS, max_krylov=2e3, threads=np.int64(1), verbose=True,
                 tol=np.float32(1e-6), pressure_filter=np.bool_(False), planner="estimate", max_wall_time=math.inf)
    o = seen["o"]
    assert o.krylov.max_krylov == 2000 and type(o.krylov.max_krylov) is int
    assert o.run.threads == 1 and type(o.run.threads) is int
    assert o.run.verbose == 1 and type(o.run.verbose) is int
    assert o.newton.tol == pytest.approx(1e-6) and type(o.newton.tol) is float
    assert o.formulation.pressure_filter is False and o.run.planner == "estimate" and o.run.max_wall_time == math.inf
    # the rest at the table's defaults
    given = {"max_krylov", "threads", "verbose", "tol", "pressure_filter", "planner", "max_wall_time"}
    assert {k: v for k, v in o.as_dict().items() if k not in given} == \
        {k: v for k, v in options.defaults().items() if k not in given}


def test_groups_are_frozen_and_hold_every_option_once():
    o = validate_options(tol=1e-6, discretization="fourier")
    assert o.newton.tol == 1e-6 and o.formulation.discretization == "fourier"
    with pytest.raises(dataclasses.FrozenInstanceError):
        o.newton.tol = 1.0
    names = [f.name for g in (options.Formulation, options.Newton, options.Krylov, options.Run)
             for f in dataclasses.fields(g)]
    assert sorted(names) == sorted(set(names)) == sorted(OPTIONS) == sorted(SOLVE_KEYWORDS)
    assert validate_options() == options.SolverOptions()


def test_unknown_option_is_named():
    with pytest.raises(UnknownOptionError, match="unknown solver option 'tolerance'; the options of fftmre.solve"):
        validate_options(tolerance=1e-6)
    with pytest.raises(OptionError):
        check_option("maxnewton", 3)


# ---- defaults ----------------------------------------------------------------------------------

def test_solve_keeps_every_keyword_with_the_tables_default():
    sig = inspect.signature(fftmre.solve)
    kw = {n: p.default for n, p in sig.parameters.items() if p.kind is p.KEYWORD_ONLY}
    assert set(kw) == set(SOLVE_KEYWORDS)
    assert kw == options.defaults()
    for n, d in kw.items():  # and every default passes its own check unchanged
        assert check_option(n, d) == d or (d is None and check_option(n, d) is None), n


def test_newton_options_defaults_agree_with_the_table():
    """NewtonOptions (the Newton loop's own bag, used directly by benchmarks) starts from the same values."""
    no = NewtonOptions()
    d = options.defaults()
    assert (no.tol, no.tol_J, no.max_newton, no.max_krylov, no.coupling) == \
        (d["tol"], d["tol_J"], d["max_newton"], d["max_krylov"], d["coupling"])
    assert no.krylov_cap_max == int(d["krylov_growth"] * d["max_krylov"])


# ---- changes the answer: one flag for solve, scenes and ensembles ------------------------------

# a value other than the default for every option a scene or ensemble may carry
OTHER = dict(imperfection={"amplitude": 0.01, "seed": 2}, discretization="fourier", incompressibility="penalty", viscous_update="exponential",
             stress_measure="danas", pressure_filter=False, rigid_particles=False, tol=1e-6, tol_J=1e-5, max_newton=12, max_cutbacks=2,
             penalty=10.0, coupling="staggered", max_krylov=500, krylov_growth=1.0, pressure_block="spectral",
             reference_medium="tangent", particle_split=True, threads=2, fft_backend="scipy", planner="estimate",
             verbose=1, max_wall_time=100.0, predictor="none", pressure_stabilisation=0.0)


def test_other_values_are_valid_and_differ_from_the_defaults():
    d = options.defaults()
    for n, v in OTHER.items():
        assert check_option(n, v) == v and v != d[n], n
    assert set(OTHER) | set(options.SCENE_MANAGED) == set(OPTIONS)


def test_the_old_lists_are_derived_from_the_flag():
    for n, o in OPTIONS.items():
        assert (n in scene.NUMERICAL_CONTROLS) == (not o.changes_answer), n
        assert (n in ens._NON_PHYSICAL_OPTIONS) == (not o.changes_answer), n
        assert (n in options.ANSWER_OPTIONS) == o.changes_answer, n
        assert (n in scene.MANAGED_OPTIONS) == (not o.scene), n
    # the formulation group is the problem; the other groups are how it is solved
    assert set(options.ANSWER_OPTIONS) == {f.name for f in dataclasses.fields(options.Formulation)}


@pytest.mark.parametrize("name", sorted(OTHER))
def test_scene_digest_and_ensemble_fingerprint_follow_the_flag(name):
    changes = OPTIONS[name].changes_answer
    base = fftmre.scenes.uniaxial_compression()
    other = base.with_(solver=dict(base.solver, **{name: OTHER[name]}))
    assert (other.digest() != base.digest()) == changes
    gen = functools.partial(fftmre.random_spheres, 8, 3, 0.2)
    fp0 = ens._fingerprint(gen, MATERIALS, STEPS, {})
    fp1 = ens._fingerprint(gen, MATERIALS, STEPS, {name: OTHER[name]})
    assert (fp1 != fp0) == changes
    # a file written while the fingerprint still held every option resumes under a changed control
    stored = repr({"discretization": "fourier", name: OPTIONS[name].default})
    assert ens._same_physical_options(stored, repr({"discretization": "fourier", name: OTHER[name]})) == (not changes)


def test_a_control_option_leaves_the_solution_to_within_the_tolerance():
    """What the table calls a control (preconditioner, reference medium, Krylov bounds) reaches the same
    solution of the same problem; a formulation option (the scheme) changes it by far more."""
    rve = fftmre.lattice("sc", 0.2, 6)
    kw = dict(tol=1e-9, threads=1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref = fftmre.solve(rve, MATERIALS, STEPS, **kw).P[-1][2, 2]
        for name, value in (("pressure_block", "spectral"), ("reference_medium", "tangent"),
                            ("krylov_growth", 1.0), ("max_krylov", 300), ("max_newton", 60)):
            assert not OPTIONS[name].changes_answer
            P = fftmre.solve(rve, MATERIALS, STEPS, **kw, **{name: value}).P[-1][2, 2]
            assert abs(P - ref) <= 1e-6 * abs(ref), name
        assert OPTIONS["discretization"].changes_answer
        P = fftmre.solve(rve, MATERIALS, STEPS, discretization="fourier", **kw).P[-1][2, 2]
        assert abs(P - ref) > 1e-3 * abs(ref)


# ---- scenes and ensembles check through the same table -----------------------------------------

SCENE = """\
name = "tiny"
[rve]
kind = "lattice"
lattice = "sc"
volume_fraction = 0.2
n = 6

[[steps]]
F = [["x", "x", "x"], [0, "x", "x"], [0, 0, 0.97]]
P = [[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]]
duration = 1.0
increments = 1

[materials.matrix]
mu_v = 0.0
[materials.particle]
contrast = 10

[solver]
"""


@pytest.mark.parametrize("key,toml,value", [("tol", "0", 0), ("tol", "nan", math.nan), ("tol", "-1", -1),
                                            ("max_newton", "0", 0), ("threads", "0", 0),
                                            ("discretization", '"fem"', "fem"), ("pressure_filter", "1", 1),
                                            ("tol_J", "inf", math.inf)])
def test_a_bad_solver_value_in_a_scene_names_its_key_and_line(key, toml, value, tmp_path, monkeypatch):
    import fftmre.solver

    monkeypatch.setattr(fftmre.solver, "solve", lambda *a, **k: pytest.fail("solve must not be called"))
    f = tmp_path / "bad.toml"
    text = SCENE + f"{key} = {toml}\n"
    f.write_text(text)
    with pytest.raises(SceneError) as e:
        load_scene(f).run(echo=None)
    err = e.value
    line = next(i for i, ln in enumerate(text.splitlines(), 1) if ln.startswith(f"{key} ="))
    assert err.key == f"solver.{key}" and err.line == line
    # the same words as solve's own error
    with pytest.raises(OptionError) as api:
        check_option(key, value)
    assert str(err) == f"{f}:{line}: solver.{key}: {api.value.requirement}"


def test_ensemble_refuses_a_bad_option_before_running(tmp_path):
    out = tmp_path / "never.h5"
    for bad in ({"tol": 0}, {"max_newton": 0}, {"tolerance": 1e-6}):
        with pytest.raises(OptionError):
            fftmre.ensemble(functools.partial(fftmre.random_spheres, 8, 3, 0.2), MATERIALS, STEPS, realisations=1,
                            solve_options=bad, out=out)
    assert not out.exists()


# ---- the one set-up path -----------------------------------------------------------------------

def test_bench_builds_the_cell_problem_solve_solves(monkeypatch):
    """bench.core.build_problem and solve share fftmre.cell.build_cell_problem: the same options give
    the same residual, bit for bit, at the same (random) state."""
    from bench.core import build_problem
    from fftmre import cell

    calls = []
    monkeypatch.setattr(stepping, "build_cell_problem",
                        lambda *a, **k: calls.append((a, k)) or cell.build_cell_problem(*a, **k))
    rve = fftmre.lattice("sc", 0.2, 6)
    mats = [fftmre.Material(mu=1.0), fftmre.Material(mu=1e3)]
    fftmre.solve(rve, mats, STEPS, threads=1, penalty=20.0, max_newton=40)
    assert len(calls) == 1
    theirs = cell.build_cell_problem(*calls[0][0], **calls[0][1])  # what solve started from, afresh
    mine, sigma0 = build_problem(rve, mats, penalty=20.0, threads=1)
    assert sigma0 == theirs.model.scale == 1.0
    assert (mine.pfilter is None) == (theirs.pfilter is None) and mine.has_p == theirs.has_p
    u = np.random.default_rng(3).standard_normal(mine.u.shape) * 1e-3
    Fbar = np.diag([1.01, 1.01, 0.98])
    R1 = mine.evaluate(u, np.zeros_like(mine.p), Fbar)[0].copy()
    R2 = theirs.evaluate(u, np.zeros_like(theirs.p), Fbar)[0].copy()
    assert np.array_equal(R1, R2) and np.abs(R1).max() > 0

"""Scenes: TOML schema with key + line in every error, ready-made scenes, the active-physics decision."""
import math
import warnings
from pathlib import Path

import numpy as np
import pytest

import fftmre
from fftmre import scenes
from fftmre.microstructure import RVE
from fftmre.scene import Scene, SceneError, SceneStep, key_lines, load_scene

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"

BASE = """\
name = "tiny"
[rve]
kind = "lattice"
lattice = "sc"
volume_fraction = 0.2
n = 8

[materials.matrix]
mu_v = 0.0
[materials.particle]
contrast = 10

[[steps]]
F = [["x", "x", "x"],
     [0, "x", "x"],
     [0, 0, 0.9]]
P = [[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]]
duration = 1.0
increments = 1
"""


def line_of(text, start):
    return next(i for i, ln in enumerate(text.splitlines(), 1) if ln.startswith(start))


def sub(old, new):
    assert old in BASE
    return BASE.replace(old, new, 1)


@pytest.fixture(autouse=True)
def _quiet():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        yield


# ------------------------------------------------------------------------------- examples


def test_every_example_validates_and_matches_its_function():
    files = sorted(EXAMPLES.glob("*.toml"))
    made = {**scenes.all_scenes(False), **scenes.all_scenes(True)}
    assert {f.stem for f in files} == set(made), "examples/*.toml and fftmre.scenes are out of step"
    for f in files:
        s = load_scene(f)
        s.active_physics()
        ref = made[f.stem].validate()
        assert s.to_dict() == ref.to_dict(), f.name
        assert s.digest() == ref.digest(), f.name


def test_ready_made_scenes_follow_the_paper():
    uc = scenes.uniaxial_compression(strain=0.2, rate=0.1)
    st = uc.steps[0]
    assert st.F[2][2] == pytest.approx(0.8) and st.duration == pytest.approx(2.0)
    assert st.P[0] == [0, 0, 0] and st.P[1][1:] == [0, 0]          # eq. 34: stress-free lateral faces
    assert not uc.active_physics().magnetic and uc.active_physics().viscous

    ms = scenes.magnetostriction(b=15e-3, ramp_time=0.15)
    assert ms.steps[0].b == [0.0, 0.0, 15e-3] and sum(s.duration for s in ms.steps[1:]) == pytest.approx(15.0)
    assert ms.steps[0].F[2][2] == "x" and ms.steps[0].P[2][2] == 0       # eq. 35: all stresses free of load
    assert ms.active_physics().magnetic

    mr = scenes.magnetic_relaxation()
    assert mr.steps[0].F == [[1, 0, 0], [0, 1, 0], [0, 0, 1]]

    cr = scenes.compression_relaxation(strain=0.05, ramp_time=0.1, hold_time=2.0)
    ends = [r["t_end"] for r in cr.schedule()]
    assert ends == pytest.approx([0.1, 2.1])
    hold = cr.solver_steps()[1:]
    d = [s.duration for s in hold]
    assert sum(d) == pytest.approx(2.0) and d[0] == pytest.approx(0.025, rel=1e-3) and d[-1] > 5 * d[0]

    for period in (1.0, 0.1):
        cs = scenes.cyclic_shear(period=period, F_max=0.1, cycles=2, increments_per_period=8)
        steps = cs.solver_steps()
        shear = steps[len(steps) - 16:]
        t = np.cumsum([s.duration for s in shear])
        F23 = np.array([s.F[1][2] for s in shear])
        assert F23 == pytest.approx(0.1 * np.sin(2 * np.pi * t / period), abs=1e-12)
        assert all(s.b == [0.0, 0.0, 0.05] for s in steps)               # 50 mT held during the shear
    assert scenes.cyclic_shear(microstructure="random").steps[0].b[2] == pytest.approx(15e-3)

    ch = scenes.chain_alignment(tilt_deg=20)
    rve = ch.build_rve()
    c = rve.centres
    tilt = math.degrees(math.atan2(abs(c[-1, 0] - c[0, 0]), abs(c[-1, 2] - c[0, 2])))
    assert len(rve.radii) == 3 and tilt == pytest.approx(20, abs=1e-6)

    full = scenes.uniaxial_compression(full=True)
    assert full.materials[1].mu == fftmre.paper_materials()[1].mu and full.build_rve().shape[0] > 12


def test_digest_ignores_numerical_controls_only():
    s = scenes.uniaxial_compression().validate()
    assert s.with_(solver={"tol": 1e-6, "max_cutbacks": 9}).digest() == s.digest()
    assert s.with_(solver={"discretization": "fourier"}).digest() != s.digest()
    assert scenes.uniaxial_compression(rate=0.2).digest() != s.digest()


def test_toml_round_trip():
    for s in list(scenes.all_scenes().values())[:3]:
        s.validate()
        back = load_scene(s.to_toml())
        assert back.digest() == s.digest()


# --------------------------------------------------------------------------------- errors


BAD = [
    # (scene text, key, line marker, message fragment)
    (sub("increments = 1", "increments = 1\nincrement = 3"), "steps[1].increment", "increment = 3", "unknown key"),
    (BASE + "\n[solvr]\ntol = 1e-6\n", "solvr", "[solvr]", "unknown key"),
    (sub('["x", 0, 0], ["x", "x", "x"]]', '["x", 0], ["x", "x", "x"]]'), "steps[1].P", "P = ", "row 2 must have 3"),
    (sub('["x", 0, 0], ["x", "x", "x"]]', '["x", 0, 0], ["x", "x", 0]]'), "steps[1].F", "F = ",
     "prescribed twice"),
    (sub('[0, 0, 0.9]]', '[0, 0, "x"]]'), "steps[1].F", "F = ", "prescribed neither"),
    (sub("mu_v = 0.0", "mu_v = 0.0\nmu = -5"), "materials.matrix.mu", "mu = -5", "must be > 0"),
    (sub("mu_v = 0.0", "mu_v = -1.0"), "materials.matrix.mu_v", "mu_v = -1", "must be >= 0"),
    (sub("volume_fraction = 0.2", "volume_fraction = 1.3"), "rve.volume_fraction", "volume_fraction", "between 0 and 1"),
    (sub('lattice = "sc"', 'lattice = "hcp"'), "rve.lattice", "lattice = ", "unknown lattice"),
    (sub('kind = "lattice"', 'kind = "honeycomb"'), "rve.kind", "kind = ", "unknown rve kind"),
    (sub("volume_fraction = 0.2", "volume_fraction = 0.6"), "rve.volume_fraction", "volume_fraction", "touching"),
    (sub("n = 8", "n = 8\nnormal = 1"), "rve.normal", "normal = ", "unknown key for kind"),
    (sub("increments = 1", "increments = 0"), "steps[1].increments", "increments = 0", "increments"),
    (sub("duration = 1.0", 'duration = "long"'), "steps[1].duration", "duration = ", "number of seconds"),
    (sub("duration = 1.0", "duration = 1.0\nb = [0, 0.01]"), "steps[1].b", "b = ", "3-vector"),
    (sub("[materials.matrix]\nmu_v = 0.0\n[materials.particle]\ncontrast = 10",
         "[materials]\nmatrix = {mu_v = 0.0, kappa = -3}\nparticle = {contrast = 10}"),
     "materials.matrix.kappa", "matrix = {", "kappa must be > 0"),
    (sub("[materials.particle]", "[materials.filler]"), "materials.filler", "[materials.filler]", "unknown phase"),
    (BASE + "\n[solver]\ntol = -1\n", "solver.tol", "tol = -1", "> 0"),
    (BASE + "\n[solver]\nmagic = 2\n", "solver.magic", "magic = ", "unknown solver option"),
    (BASE + "\n[solver]\npressure_filter = 'on'\n", "solver.pressure_filter", "pressure_filter = ", "must be one of"),
    (BASE + "\n[solver]\npressure_filter = 1\n", "solver.pressure_filter", "pressure_filter = ", "must be one of"),
    (BASE + "\n[solver]\nkrylov_growth = 0.5\n", "solver.krylov_growth", "krylov_growth = ", ">= 1"),
    (BASE + "\n[output]\nfields = ['F', 'Q']\n", "output.fields", "fields = ", "unknown field"),
    (sub("duration = 1.0", "duration = 1.0\nwaveform = 'sine'"), "steps[1].period", "[[steps]]", "period"),
    (sub("volume_fraction = 0.2", "volum_fraction = 0.2"), "rve.volum_fraction", "volum_fraction",
     "(did you mean volume_fraction?)"),
    (sub('lattice = "sc"', 'lattic = "sc"'), "rve.lattic", "lattic", "(did you mean lattice?)"),
    (sub("[materials.particle]", "[materials.particles]"), "materials.particles", "[materials.particles]",
     "(did you mean particle?)"),
    (sub("[0, 0, 0.9]]", "[0, 0, -0.5]]"), "steps[1].F", "F = ", "F33 = -0.5 <= 0 turns the cell inside out"),
    (sub("[0, 0, 0.9]]", "[0, 0, 0]]"), "steps[1].F", "F = ", "F33 = 0 <= 0"),
    (sub("[0, 0, 0.9]]", "[0, 0, 0.01]]"), "steps[1].F", "F = ", "F33 = 0.01 is a stretch outside [0.05, 20]"),
]


@pytest.mark.parametrize("text,key,marker,fragment", BAD, ids=[b[1] + ":" + b[3] for b in BAD])
def test_bad_scene_names_key_and_line(text, key, marker, fragment, tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(SceneError) as e:
        load_scene(f)
    err = e.value
    assert err.key == key
    assert err.line == line_of(text, marker)
    assert fragment in str(err)
    assert str(err).startswith(f"{f}:{err.line}: {key}")


def test_syntax_error_has_the_line():
    text = sub("n = 8", "n = = 8")
    with pytest.raises(SceneError) as e:
        load_scene(text)
    assert e.value.line == line_of(text, "n = = 8") and "not valid TOML" in str(e.value)


def test_several_problems_reported_together():
    text = sub("mu_v = 0.0", "mu_v = -1.0").replace("increments = 1", "increments = 1\nfoo = 1")
    with pytest.raises(SceneError) as e:
        load_scene(text)
    keys = [p[0] for p in e.value.problems]
    assert "materials.matrix.mu_v" in keys and "steps[1].foo" in keys


def test_errors_come_before_any_solve(monkeypatch):
    import fftmre.solver

    def boom(*a, **k):
        raise AssertionError("solve must not be called")

    monkeypatch.setattr(fftmre.solver, "solve", boom)
    with pytest.raises(SceneError):
        load_scene(sub("volume_fraction = 0.2", "volume_fraction = 1.3")).run(echo=None)
    # a fully prescribed F with det != 1 on an incompressible RVE: caught by validation
    bad = BASE.replace('[["x", "x", "x"],\n     [0, "x", "x"],\n     [0, 0, 0.9]]',
                       "[[1, 0, 0], [0, 1, 0], [0, 0, 0.9]]").replace(
        'P = [[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]]', 'P = [["x", "x", "x"], ["x", "x", "x"], ["x", "x", "x"]]')
    with pytest.raises(SceneError, match="det F"):
        load_scene(bad)


def test_overrides():
    s = load_scene(BASE, overrides={"rve.n": "10", "steps[1].increments": 3, "materials.particle.contrast": 20})
    assert s.build_rve().shape == (10, 10, 10) and s.steps[0].increments == 3
    assert s.materials[1].mu == pytest.approx(20 * s.materials[0].mu)
    with pytest.raises(SceneError) as e:
        load_scene(BASE, overrides={"rve.volume_fraction": 2})
    assert "(--set)" in str(e.value)


def test_key_lines_scan():
    text = '''a = 1  # comment with = and [brackets]
s = "text with # and = and ["
ml = """first
x = 2
"""
[t]
arr = [
  1, 2,
  3]
inl = {p = 1, q = {r = 2}}
after = "y"
[[steps]]
F = 1
[[steps]]
F = 2
"dotted.key" = 3
d.e = 4
'''
    lines = key_lines(text)
    assert lines[("a",)] == 1 and lines[("s",)] == 2 and lines[("ml",)] == 3
    assert ("x",) not in lines                                 # inside a multi-line string
    assert lines[("t", "arr")] == 7 and lines[("t", "after")] == 11
    assert lines[("t", "inl", "p")] == 10 and lines[("t", "inl", "q", "r")] == 10
    assert lines[("steps", 0, "F")] == 13 and lines[("steps", 1, "F")] == 15
    assert lines[("steps", 1, "dotted.key")] == 16 and lines[("steps", 1, "d", "e")] == 17


# ---------------------------------------------------------------------------------- physics


def test_active_physics_decision():
    m, p = fftmre.paper_materials()
    F, P = scenes.uniaxial_F(0.9)
    rve = {"kind": "lattice", "lattice": "sc", "volume_fraction": 0.2, "n": 8}
    mech = Scene(rve=rve, materials=[m, p], steps=[SceneStep(F=F, P=P, duration=1.0)]).validate()
    ph = mech.active_physics()
    assert not ph.magnetic and ph.viscous and ph.viscous_phases == ("matrix",)
    assert ph.pressure_phases == ("matrix", "particle")
    assert "off" in ph.reasons["magnetic"] and "active physics" in ph.report()
    # effects the scene does not need are switched off in what solve receives
    assert mech.solver_materials()[1].chi == 0 and mech.solver_materials()[0].mu_v == m.mu_v

    qs = mech.with_(steps=[SceneStep(F=F, P=P, duration=math.inf, increments=2)]).validate()
    ph = qs.active_physics()
    assert not ph.viscous and "quasi-static" in ph.reasons["viscous"]
    assert qs.solver_materials()[0].mu_v == 0 and qs.solver_steps()[0].duration == 1.0

    zero = mech.with_(steps=[SceneStep(F=F, P=P, b=[0, 0, 0])]).validate()
    assert not zero.active_physics().magnetic and zero.solver_steps()[0].b is None

    field = mech.with_(steps=[SceneStep(F=F, P=P, b=[0, 0, 0.01])]).validate()
    assert field.active_physics().magnetic and field.solver_steps()[0].b == [0.0, 0.0, 0.01]
    assert field.solver_materials()[1].chi == p.chi                     # passed through unchanged

    comp = mech.with_(materials=[m.with_(kappa=1e6, mu_v=0.0), p.with_(kappa=1e9)]).validate()
    ph = comp.active_physics()
    assert ph.pressure_phases == () and not ph.viscous and "compressible" in ph.reasons["pressure"]


def test_sine_needs_known_start():
    F = [["x", "x", "x"], [0, "x", "x"], [0, 0, "x"]]
    P = [[0, 0, 0], ["x", 0, 0], ["x", "x", 0]]
    F2, P2 = scenes.simple_shear(0.1)
    text = Scene(rve={"kind": "lattice", "lattice": "sc", "volume_fraction": 0.2, "n": 8},
                 steps=[SceneStep(F=F, P=P), SceneStep(F=F2, P=P2, waveform="sine", period=1.0, increments=8,
                                                       duration=1.0)]).to_toml()
    with pytest.raises(SceneError, match="F13 is free at the end of step 1") as e:
        load_scene(text)
    assert e.value.line == text.splitlines().index("[[steps]]", text.splitlines().index("[[steps]]") + 1) + 2


def test_rve_kinds_and_phase_map_files(tmp_path):
    base = {"volume_fraction": 0.2, "n": 12}
    for spec in ({"kind": "single_sphere"}, {"kind": "laminate", "normal": 0},
                 {"kind": "random", "particles": 4, "seed": 3}, {"kind": "bcc_offset", "offset": [0.02, 0, 0]},
                 {"kind": "chain", "particles": 2, "volume_fraction": 0.05, "tilt_deg": 10}):
        s = Scene(rve={**base, **spec}, steps=[SceneStep(F=scenes.uniaxial_F(0.9)[0], P=scenes.uniaxial_F(0.9)[1])])
        assert s.validate().build_rve().shape == (12, 12, 12)
    phase = np.zeros((6, 6, 6), np.int8)
    phase[2:4, 2:4, 2:4] = 1
    np.save(tmp_path / "ph.npy", phase)
    text = sub('kind = "lattice"\nlattice = "sc"\nvolume_fraction = 0.2\nn = 8', 'kind = "file"\npath = "ph.npy"')
    (tmp_path / "s.toml").write_text(text)
    assert np.array_equal(load_scene(tmp_path / "s.toml").build_rve().phase, phase)
    (tmp_path / "t.toml").write_text(text.replace("ph.npy", "missing.npy"))
    with pytest.raises(SceneError) as e:
        load_scene(tmp_path / "t.toml")
    assert e.value.key == "rve.path" and e.value.line == line_of(text, "path = ")
    # a ready RVE object works from Python (not writable to TOML)
    s = Scene(rve=RVE(phase=phase), steps=[SceneStep(F=scenes.uniaxial_F(0.9)[0], P=scenes.uniaxial_F(0.9)[1])])
    assert s.validate().active_physics().pressure_phases == ("matrix", "particle")
    with pytest.raises(SceneError, match="kind = 'file'"):
        s.to_toml()


def test_switching_off_an_unneeded_effect_keeps_the_answer():
    """Quasi-static scene: the run drops the viscous branch; keeping it (fully relaxed) agrees."""
    F, P = scenes.uniaxial_F(0.95)
    m, p = fftmre.paper_materials()
    scene = Scene(rve={"kind": "lattice", "lattice": "sc", "volume_fraction": 0.2, "n": 8},
                  materials=[m, p.with_(mu=10 * m.mu)],
                  steps=[SceneStep(F=F, P=P, duration=math.inf, increments=2)]).validate()
    assert not scene.active_physics().viscous
    off = scene.run(echo=None)
    assert off.info["physics"] == ["mechanics", "incompressibility"]
    relaxed = 1e9 * m.tau_v / m.mu_v
    on = fftmre.solve(scene.build_rve(), [m, p.with_(mu=10 * m.mu, chi=0.0)],
                      [fftmre.Step(F=F, P=P, duration=relaxed, increments=2)])
    assert any("viscosity" in x for x in on.info["physics"])
    assert np.allclose(on.P, off.P, rtol=1e-7, atol=1e-7 * abs(off.P[-1, 2, 2]))


def test_validate_reports_the_contact_solve_would_warn_of():
    """SC 30 % (2 r / a = 0.83) with near-rigid particles compressed to F33 = 0.8: validation names the
    increment of contact, like solve's ContactWarning; soft particles or a milder load: nothing."""
    text = sub("volume_fraction = 0.2", "volume_fraction = 0.3").replace("contrast = 10", "contrast = 1e5")
    hard = Scene.from_toml(text.replace("[0, 0, 0.9]]", "[0, 0, 0.8]]").replace("increments = 1", "increments = 4"))
    msgs = hard.validate().build_warnings
    assert sum("near-rigid particles into contact at increment 4" in m for m in msgs) == 1
    hard.validate()  # validating again does not repeat it
    assert sum("into contact" in m for m in hard.build_warnings) == 1
    for mild in (text, sub("volume_fraction = 0.2", "volume_fraction = 0.3").replace("[0, 0, 0.9]]", "[0, 0, 0.8]]")):
        assert not any("into contact" in m for m in getattr(Scene.from_toml(mild).validate(), "build_warnings", []))


@pytest.mark.parametrize("old,new,missing", [("volume_fraction = 0.2", "volum_fraction = 0.2", "volume_fraction"),
                                             ('lattice = "sc"', 'lattic = "sc"', "lattice")])
def test_misspelt_required_rve_key_names_both_keys(old, new, missing):
    text = sub(old, new)
    with pytest.raises(SceneError) as e:
        load_scene(text)
    typo = new.split(" =")[0]
    problems = {k: (line, msg) for k, line, msg in e.value.problems}
    assert set(problems) == {f"rve.{typo}", f"rve.{missing}"}
    line, msg = problems[f"rve.{missing}"]
    assert msg.startswith(f"missing key {missing} ") and f"{typo} (line {line_of(text, typo)}) looks like a " \
                                                         f"misspelling" in msg


def test_binary_file_is_not_a_scene(tmp_path):
    import h5py

    junk = bytes(range(256)) * 4
    for name in ("scene.toml", "scene.dat"):
        (tmp_path / name).write_bytes(junk)
        with pytest.raises(SceneError, match=r"not a TOML scene: a binary file") as e:
            load_scene(str(tmp_path / name))
        assert str(e.value).startswith(str(tmp_path / name))
    with h5py.File(tmp_path / "result.h5", "w") as f:
        f.attrs["format"] = "fftmre-result"
    with pytest.raises(SceneError, match=r"is an HDF5 file \(an fftmre result\?\), not a TOML scene"):
        load_scene(str(tmp_path / "result.h5"))
    (tmp_path / "nul.toml").write_bytes(BASE.encode() + b"\0")
    with pytest.raises(SceneError, match="a NUL byte"):
        load_scene(tmp_path / "nul.toml")
    # a one-line string that names no file and is no TOML: said so, not a TOML syntax error
    with pytest.raises(SceneError, match="no scene file 'nosuch_scene'"):
        load_scene("nosuch_scene")


def test_sampled_sine_path_is_checked_too():
    # its end value 1.99 is fine, but the sine about F33 = 1 reaches 2 - 1.99 = 0.01 on the way
    text = sub("[0, 0, 0.9]]", "[0, 0, 1.99]]").replace(
        "increments = 1", "increments = 8\nwaveform = 'sine'\nperiod = 1.0")
    with pytest.raises(SceneError, match=r"step 1: F33 = 0.01 is a stretch outside") as e:
        load_scene(text)
    assert e.value.key == "steps[1].F"


def _materials_table(scene):
    return scene.materials_report().splitlines()


def test_missing_material_table_falls_back_with_a_warning():
    no_particle = sub("[materials.particle]\ncontrast = 10\n", "")
    s = load_scene(no_particle)
    m, p = fftmre.paper_materials()
    assert s.materials[1] == p and s.default_phases == [1]
    warned = [w for w in s.build_warnings if w.startswith("no [materials.particle]")]
    assert len(warned) == 1
    assert f"mu = {p.mu:.4g} Pa" in warned[0] and f"contrast {p.mu / m.mu:.4g} over the matrix" in warned[0]
    assert not any("[materials.matrix]" in w for w in s.build_warnings)
    assert any(r.endswith("(default)") and "particle" in r for r in _materials_table(s))
    # an explicit (even empty) table is the user's choice: no warning
    s = load_scene(sub("[materials.particle]\ncontrast = 10", "[materials.particle]"))
    assert s.materials[1] == p and s.default_phases == []
    assert not any("falls back" in w for w in s.build_warnings)
    # the API: a materials dict without the particle, and no materials at all
    rve = {"kind": "lattice", "lattice": "sc", "volume_fraction": 0.2, "n": 8}
    step = fftmre.Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, 0.9]], P=[[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]])
    s = Scene(rve=rve, materials={"matrix": m}, steps=[step]).validate()
    assert s.default_phases == [1] and sum("falls back" in w for w in s.build_warnings) == 1
    s = Scene(rve=rve, steps=[step]).validate()
    assert s.default_phases == [0, 1] and sum("falls back" in w for w in s.build_warnings) == 2
    assert s.with_(name="copy").default_phases == [0, 1]
    # a defaulted phase absent from the cell is not warned of
    s = Scene(rve=RVE.from_phase_map(np.zeros((4, 4, 4), np.int8)), materials={"matrix": m}, steps=[step]).validate()
    assert s.default_phases == [1] and not any("falls back" in w for w in s.build_warnings)


def test_materials_report_lists_moduli_contrast_and_kinds():
    s = load_scene(sub("[materials.particle]\ncontrast = 10", "[materials.particle]\ncontrast = 10\nkappa = 3e4"))
    rows = _materials_table(s)
    matrix = next(r for r in rows if r.lstrip().startswith("matrix"))
    particle = next(r for r in rows if r.lstrip().startswith("particle"))
    assert "mu = 1030 Pa, incompressible" in matrix and "viscous" not in matrix   # mu_v = 0 in BASE
    assert "mu = 1.03e+04 Pa, bulk kappa = 3e+04 Pa" in particle
    assert "magnetic chi = 30, saturation mu0_ms = 2.5 T (chi off for this run)" in particle
    assert rows[-4].strip() == "contrast (shear modulus over the matrix's): particle 10"
    assert rows[-3].split() == ["incompressible:", "matrix"]
    assert rows[-2].split() == ["viscous:", "none"]
    assert rows[-1].split() == ["magnetizable:", "particle"]
    assert s.materials_report() in s.summary()
    v = load_scene(BASE.replace("mu_v = 0.0", "mu_v = 1520.0"))
    assert "viscous branch mu_v = 1520 Pa, viscosity eta_v = 220 Pa s" in v.materials_report()


def test_more_materials_than_phases_is_an_error():
    m, p = fftmre.paper_materials()
    rve = {"kind": "lattice", "lattice": "sc", "volume_fraction": 0.2, "n": 8}
    step = fftmre.Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, 0.9]], P=[[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]])
    with pytest.raises(SceneError, match=r"materials: 3 materials for a phase map with ids \[0, 1\]: materials\[2:\] "
                                         r"match no phase"):
        Scene(rve=rve, materials=[m, p, p], steps=[step]).validate()
    assert len(Scene(rve=rve, materials=[m, p], steps=[step]).validate().materials) == 2

# ------------------------------------------------------------------------- material names


def test_material_errors_name_the_material():
    from fftmre import Material

    with pytest.raises(ValueError) as e:
        Material(mu=-5.0)
    assert str(e.value).startswith("Material(mu=-5 Pa): shear modulus mu must be > 0")
    with pytest.raises(ValueError) as e:
        Material(mu=1e3, mu_v=2e3, tau_v=0.0)
    assert str(e.value).startswith("Material(mu=1000 Pa, mu_v=2000 Pa): viscosity tau_v must be > 0")
    with pytest.raises(ValueError) as e:
        Material(mu=1e3, chi=-1.0, name="filler")
    assert str(e.value).startswith("Material filler: susceptibility chi")


def test_viscosity_is_eta_v_with_tau_v_as_its_former_name():
    from fftmre import Material

    m = Material(mu=1e3, mu_v=2e3, eta_v=300.0)
    assert m.eta_v == m.tau_v == 300.0
    assert m == Material(mu=1e3, mu_v=2e3, tau_v=300.0) == Material(1e3, 2e3, 300.0)
    assert hash(m) == hash(Material(mu=1e3, mu_v=2e3, tau_v=300.0))
    assert m.with_(eta_v=50.0).tau_v == 50.0 and m.with_(tau_v=60.0).eta_v == 60.0
    assert Material(mu=1e3).tau_v == 1.0                          # the former default
    for bad in (lambda: Material(mu=1e3, mu_v=2e3, eta_v=1.0, tau_v=2.0), lambda: m.with_(eta_v=1.0, tau_v=2.0)):
        with pytest.raises(ValueError, match="give the viscosity once, as eta_v"):
            bad()
    with pytest.raises(ValueError, match="viscosity eta_v must be > 0 Pa s"):
        Material(mu=1e3, mu_v=2e3, eta_v=-1.0)
    with pytest.raises(ValueError, match="viscosity eta_v must be > 0 Pa s"):
        m.with_(eta_v=0.0)
    # scene files: eta_v, or tau_v as before; both is an error naming the line
    new = load_scene(sub("mu_v = 0.0", "mu_v = 2000.0\neta_v = 300.0"))
    old = load_scene(sub("mu_v = 0.0", "mu_v = 2000.0\ntau_v = 300.0"))
    assert new.materials[0].tau_v == old.materials[0].tau_v == 300.0 and new.digest() == old.digest()
    text = sub("mu_v = 0.0", "mu_v = 2000.0\neta_v = 300.0\ntau_v = 300.0")
    with pytest.raises(SceneError) as e:
        load_scene(text)
    msg = str(e.value)
    assert f":{line_of(text, 'tau_v')}: materials.matrix.tau_v" in msg and "give the viscosity once" in msg
    for name in ("eta_v", "tau_v"):                               # a bad value: the key as written
        text = sub("mu_v = 0.0", f"mu_v = 2000.0\n{name} = -3.0")
        with pytest.raises(SceneError) as e:
            load_scene(text)
        assert f":{line_of(text, name)}: materials.matrix.{name}" in str(e.value)
    # written under its documented name, and read back the same
    assert "eta_v = 300.0" in new.to_toml() and "tau_v" not in new.to_toml()
    assert load_scene(new.to_toml()).digest() == new.digest()

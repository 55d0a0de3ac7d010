"""The fftmre command line: runs, exit codes, bad input before any solve, info/plot/calibrate, kill + resume."""
import importlib.util
import inspect
import json
import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

import fftmre
from fftmre import cli, output
from fftmre.scene import load_scene

TINY = """\
name = "tiny"
[rve]
kind = "lattice"
lattice = "sc"
volume_fraction = 0.2
n = 8
[materials.particle]
contrast = 10
[[steps]]
F = [["x", "x", "x"], [0, "x", "x"], [0, 0, 0.95]]
P = [[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]]
label = "ramp"
duration = 0.1
increments = 2
[[steps]]
F = [["x", "x", "x"], [0, "x", "x"], [0, 0, 0.95]]
P = [[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]]
label = "hold"
duration = 0.2
increments = 2
"""

ENV = {**os.environ, "FFTMRE_FFT_PLANNER": "estimate"}


def fftmre_cmd(*args, cwd, entry_point=False, prelude=None):
    """Run the CLI in a fresh process (the installed entry point, or python -c with a prelude)."""
    if entry_point:
        cmd = ["fftmre", *args]
    else:
        code = (prelude or "") + "\nimport sys\nfrom fftmre.cli import main\nsys.exit(main(sys.argv[1:]))"
        cmd = [sys.executable, "-c", code, *args]
    return subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, env=ENV, timeout=300)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The tiny scene solved through the Python API (the run the CLI results are compared with)."""
    d = tmp_path_factory.mktemp("ref")
    (d / "tiny.toml").write_text(TINY)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = load_scene(d / "tiny.toml").run(echo=None)
    return d, res


def assert_same_histories(path, res, rtol=0.0):
    h = output.read_history(path)
    for name in ("time", "F", "P", "P_mech"):
        a, b = h[name], np.asarray(getattr(res, name))
        if rtol:
            assert np.allclose(a, b, rtol=rtol, atol=rtol * np.abs(b).max()), name
        else:
            assert np.array_equal(a, b), name


def test_run_through_the_entry_point(reference):
    d, res = reference
    r = fftmre_cmd("run", "tiny.toml", "--out", "cli.h5", cwd=d, entry_point=True)
    assert r.returncode == 0, r.stderr
    assert "active physics" in r.stdout and "viscous    on in matrix" in r.stdout
    assert "increment" not in r.stderr          # no progress line when not on a terminal
    assert_same_histories(d / "cli.h5", res)
    h = output.read_history(d / "cli.h5")
    assert np.array_equal(h["newton_iterations"], res.newton_iterations)
    assert output.read_attrs(d / "cli.h5")["status"] == "completed"
    assert (d / "cli.xdmf").exists()
    # an existing result is not overwritten without --force
    assert cli.main(["run", str(d / "tiny.toml"), "--out", str(d / "cli.h5"), "-q"]) == cli.EXIT_BAD_INPUT


def test_bad_scene_exit_2_before_any_solve(tmp_path):
    text = TINY.replace("volume_fraction = 0.2", "volume_fraction = 1.2")
    (tmp_path / "bad.toml").write_text(text)
    line = text.splitlines().index("volume_fraction = 1.2") + 1
    r = fftmre_cmd("run", "bad.toml", "--out", "bad.h5", cwd=tmp_path)
    assert r.returncode == 2
    assert f"bad.toml:{line}: rve.volume_fraction" in r.stderr
    assert not (tmp_path / "bad.h5").exists()
    assert "scene:" not in r.stdout            # nothing was started


@pytest.mark.parametrize("edit,key", [
    (("increments = 2\n[[steps]]", "increments = 2\nincrement = 1\n[[steps]]"), "steps[1].increment"),
    (('[0, 0, 0.95]]\nP = [[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]]\nlabel = "hold"',
      '[0, 0, 0.95]]\nP = [[0, 0, 0], ["x", 0, 0], ["x", "x", 0]]\nlabel = "hold"'), "steps[2].F"),
    (("contrast = 10", "contrast = 10\nmu_v = -2"), "materials.particle.mu_v"),
    (('lattice = "sc"', 'lattice = "diamond"'), "rve.lattice"),
])
def test_validate_bad_files(tmp_path, capsys, edit, key):
    text = TINY.replace(*edit, 1)
    assert text != TINY
    f = tmp_path / "s.toml"
    f.write_text(text)
    assert cli.main(["validate", str(f)]) == cli.EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert f"{f}:" in err and f": {key}:" in err


def test_validate_examples_and_example_command(tmp_path, capsys):
    ex = sorted(str(p) for p in (fftmre.scene.Path(__file__).resolve().parents[1] / "examples").glob("*.toml"))
    assert ex and cli.main(["validate", "-q", *ex]) == 0
    assert cli.main(["example"]) == 0
    assert "cyclic_shear_1s" in capsys.readouterr().out
    assert cli.main(["example", "magnetostriction", "-o", str(tmp_path / "m.toml")]) == 0
    assert cli.main(["validate", str(tmp_path / "m.toml")]) == 0
    assert "magnetic   on" in capsys.readouterr().out
    assert cli.main(["example", "nonsense"]) == cli.EXIT_BAD_INPUT


def test_help_for_newcomers(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for word in ("run", "validate", "info", "plot", "calibrate", "exit codes", "fftmre example"):
        assert word in out
    for sub in ("run", "validate", "info", "plot", "calibrate", "example"):
        with pytest.raises(SystemExit) as e:
            cli.main([sub, "--help"])
        assert e.value.code == 0
    assert "--resume" in capsys.readouterr().out
    with pytest.raises(SystemExit) as e:
        cli.main(["run"])                     # missing argument: argparse's code 2, like bad input
    assert e.value.code == 2
    assert cli.main([]) == cli.EXIT_BAD_INPUT


def test_not_converged_exit_1_keeps_results(reference, capsys):
    d, _ = reference
    out = d / "fail.h5"
    code = cli.main(["run", str(d / "tiny.toml"), "--out", str(out), "-q", "--set", "solver.max_newton=1",
                     "--set", "solver.max_cutbacks=0"])
    assert code == cli.EXIT_NOT_CONVERGED
    assert "did not converge" in capsys.readouterr().err
    a = output.read_attrs(out)
    assert a["status"] == "failed" and "did not converge" in a["error"]
    assert len(output.read_history(out)["time"]) >= 1           # the initial state at least
    assert cli.main(["info", str(out)]) == 0


def test_info_and_plot(reference, capsys, tmp_path):
    d, res = reference
    out = d / "ip.h5"
    assert cli.main(["run", str(d / "tiny.toml"), "--out", str(out), "-q"]) == 0
    assert cli.main(["info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "status: completed" in text and "increments: 4 of 4" in text and "8x8x8" in text
    assert cli.main(["info", str(out), "--json"]) == 0
    meta = json.loads(capsys.readouterr().out)
    assert meta["scene_name"] == "tiny"
    assert cli.main(["plot", str(out), "--out-dir", str(tmp_path)]) == 0
    names = {p.name for p in tmp_path.iterdir()}
    assert {"ip_history.png", "ip_stress_stretch.png", "ip_slice.png"} <= names
    assert cli.main(["plot", str(out), str(out), "--out-dir", str(tmp_path)]) == 0
    assert (tmp_path / "compare_stress_stretch.png").exists()
    assert cli.main(["info", str(d / "missing.h5")]) == cli.EXIT_BAD_INPUT
    assert cli.main(["plot", str(out), "--component", "4"]) == cli.EXIT_BAD_INPUT


def test_calibrate_command(tmp_path, capsys):
    from fftmre.materialpoint import uniaxial_response

    mu, mu_v, tau_v = 1.03e3, 1.52e3, 0.22e3
    files = []
    for k, rate in enumerate((0.1, 1.0, 10.0)):
        t = np.linspace(0.0, 0.2 / rate, 41)
        lam = 1.0 - rate * t
        P = uniaxial_response(mu, mu_v, tau_v, t, lam)
        f = tmp_path / f"rate{k}.csv"
        np.savetxt(f, np.column_stack((t, lam, P)), delimiter=",", header="time,stretch,stress", comments="")
        files.append(str(f))
    assert cli.main(["calibrate", *files, "--model", "backward_euler", "--json",
                     "--plot", str(tmp_path / "fit.png")]) == 0
    fit = json.loads(capsys.readouterr().out.splitlines()[0])
    assert fit["mu"] == pytest.approx(mu, rel=1e-3) and fit["tau_v"] == pytest.approx(tau_v, rel=1e-3)
    assert (tmp_path / "fit.png").exists()
    (tmp_path / "bad.csv").write_text("time,stretch,stress\n0,1,0\n")
    assert cli.main(["calibrate", str(tmp_path / "bad.csv")]) == cli.EXIT_BAD_INPUT


KILLER = """
import os, signal
import fftmre.solver.stepping as stepping
_orig, _calls = stepping.newton_solve, [0]
def _killing(*a, **k):
    _calls[0] += 1
    if _calls[0] == {at}:  # in the middle of an increment: the process dies without any clean-up
        os.kill(os.getpid(), signal.SIGKILL)
    return _orig(*a, **k)
stepping.newton_solve = _killing
"""


@pytest.mark.skipif("restart" not in inspect.signature(fftmre.solve).parameters,
                    reason="fftmre.solve has no restart option yet")
def test_killed_run_resumes_to_the_same_result(reference):
    d, res = reference
    # killed during increment 4 (one Newton solve per increment, none cut back): 3 increments kept
    r = fftmre_cmd("run", "tiny.toml", "--out", "killed.h5", cwd=d, prelude=KILLER.format(at=4))
    assert r.returncode == -9, r.stderr
    a = output.read_attrs(d / "killed.h5")
    assert a["status"] == "running" and a["checkpoint_increment"] == 3
    assert len(output.read_history(d / "killed.h5")["time"]) == 4
    assert cli.main(["info", str(d / "killed.h5")]) == 0          # the killed file is readable
    r = fftmre_cmd("run", "tiny.toml", "--out", "killed.h5", "--resume", cwd=d)
    assert r.returncode == 0, r.stderr
    assert "resuming" in r.stdout
    assert output.read_attrs(d / "killed.h5")["status"] == "completed"
    assert_same_histories(d / "killed.h5", res, rtol=1e-8)
    h = output.read_history(d / "killed.h5")
    assert h["step"].tolist() == [0, 1, 1, 2, 2]
    # resuming a complete file does nothing; a changed scene is refused
    assert cli.main(["run", str(d / "tiny.toml"), "--out", str(d / "killed.h5"), "--resume", "-q"]) == 0
    assert cli.main(["run", str(d / "tiny.toml"), "--out", str(d / "killed.h5"), "--resume", "-q",
                     "--set", "steps[2].duration=0.3"]) == cli.EXIT_BAD_INPUT


@pytest.mark.skipif(importlib.util.find_spec("distributed") is None, reason="dask.distributed not installed")
def test_run_on_a_dask_scheduler(reference):
    from dask.distributed import LocalCluster

    d, res = reference
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=":0") as cluster:
        code = cli.main(["run", str(d / "tiny.toml"), "--out", str(d / "dask.h5"), "--scheduler",
                         cluster.scheduler_address])
    assert code == 0
    assert_same_histories(d / "dask.h5", res)


# ------------------------------------------------------------------- bad input: exit code 2, no traceback


def _bad(capsys, *argv):
    code = cli.main(list(argv))
    out, err = capsys.readouterr()
    assert code == cli.EXIT_BAD_INPUT, err
    assert "Traceback" not in err and "internal error" not in err
    return out, err


@pytest.mark.parametrize("old,new,typo,missing", [("volume_fraction = 0.2", "volum_fraction = 0.2", "volum_fraction",
                                                   "volume_fraction"),
                                                  ('lattice = "sc"', 'lattic = "sc"', "lattic", "lattice")])
def test_misspelt_rve_key_exit_2(tmp_path, capsys, old, new, typo, missing):
    f = tmp_path / "typo.toml"
    f.write_text(TINY.replace(old, new))
    for argv in (["validate", str(f)], ["run", str(f), "--out", str(tmp_path / "typo.h5")]):
        out, err = _bad(capsys, *argv)
        assert f"rve.{typo}: unknown key for kind = 'lattice' (did you mean {missing}?)" in err
        assert f"rve.{missing}: missing key {missing}" in err and "scene:" not in out


def test_binary_scene_exit_2(tmp_path, capsys):
    f = tmp_path / "scene.toml"
    f.write_bytes(bytes(range(256)) * 8)
    for argv in (["run", str(f), "--out", str(tmp_path / "x.h5")], ["validate", str(f)], ["info", str(f)]):
        _, err = _bad(capsys, *argv)
        assert f"{f}: not a TOML scene: a binary file" in err
    assert not (tmp_path / "x.h5").exists()
    # a binary file named like a result: info says it is none
    g = tmp_path / "junk.h5"
    g.write_bytes(bytes(range(256)) * 8)
    _, err = _bad(capsys, "info", str(g))
    assert "not a readable fftmre result" in err


def test_uncreatable_output_exit_2_before_solving(tmp_path, capsys, monkeypatch):
    import fftmre.solver

    def no_solve(*a, **k):
        raise AssertionError("solve must not be called")

    monkeypatch.setattr(fftmre.solver, "solve", no_solve)
    (tmp_path / "tiny.toml").write_text(TINY)
    targets = [tmp_path / "tiny.toml" / "out.h5"]          # a directory that is a file
    if Path("/proc/self").is_dir():
        targets.append(Path("/proc/fftmre_out.h5"))          # a virtual file system
    for out in targets:
        stdout, err = _bad(capsys, "run", str(tmp_path / "tiny.toml"), "--out", str(out))
        assert f"cannot create the output file {out}:" in err and "choose a writable path" in err
        assert "scene:" not in stdout
    # through the API the same error class, a ValueError
    with pytest.raises(output.OutputError, match="is not a directory"):
        load_scene(tmp_path / "tiny.toml").run(targets[0], echo=None)


def test_unreachable_target_exit_2_at_validation(tmp_path, capsys):
    for F33, msg in (("-0.5", "F33 = -0.5 <= 0 turns the cell inside out"), ("0", "F33 = 0 <= 0"),
                     ("0.01", "F33 = 0.01 is a stretch outside [0.05, 20]")):
        f = tmp_path / "far.toml"
        f.write_text(TINY.replace("[0, 0, 0.95]]", f"[0, 0, {F33}]]", 1))
        line = f.read_text().splitlines().index(f'F = [["x", "x", "x"], [0, "x", "x"], [0, 0, {F33}]]') + 1
        _, err = _bad(capsys, "validate", str(f))
        assert f"{f}:{line}: steps[1].F: step 1: {msg}" in err


def test_missing_particle_warns_at_validate_and_run(tmp_path, capsys, monkeypatch):
    import fftmre.solver

    f = tmp_path / "nop.toml"
    f.write_text(TINY.replace("[materials.particle]\ncontrast = 10\n", ""))
    assert cli.main(["validate", str(f)]) == 0
    out = capsys.readouterr().out
    warning = "warning: no [materials.particle]: phase 1 falls back to the paper's particle (mu = 8.178e+10 Pa"
    assert warning in out and "contrast 7.94e+07 over the matrix" in out
    assert "  materials:" in out and "contrast (shear modulus over the matrix's): particle 7.94e+07" in out

    def stop(*a, **k):
        raise NotImplementedError("stopped by the test")

    monkeypatch.setattr(fftmre.solver, "solve", stop)
    assert cli.main(["run", str(f), "--out", str(tmp_path / "nop.h5")]) == cli.EXIT_BAD_INPUT
    out, err = capsys.readouterr()
    assert warning in out and "cannot run this scene: stopped by the test" in err


def test_exit_codes_are_mapped_in_one_place(tmp_path, capsys, monkeypatch):
    """2 for input the user can mend (fftmre's own checks, a file the system refuses), 3 for a bug."""
    import fftmre.solver

    (tmp_path / "tiny.toml").write_text(TINY)
    argv = ["run", str(tmp_path / "tiny.toml"), "--out", str(tmp_path / "t.h5"), "--force", "-q"]

    def raising(exc):
        def f(*a, **k):
            if exc == "numpy":
                np.reshape(np.arange(3), (2, 2))     # a ValueError inside numpy: a bug of the caller's
            raise exc
        return f

    for exc, code in ((fftmre.LoadError("step 1: made up"), 2), (PermissionError(13, "Permission denied", "/x.h5"), 2),
                      (KeyError("oops"), 3), ("numpy", 3)):
        monkeypatch.setattr(fftmre.solver, "solve", raising(exc))
        assert cli.main(argv) == code, exc
        err = capsys.readouterr().err
        assert ("Traceback" in err and "internal error (exit code 3)" in err) == (code == 3)
    assert "/x.h5: Permission denied" in cli.bad_input_message(PermissionError(13, "Permission denied", "/x.h5"))
    with pytest.raises(ValueError) as e:      # raised by fftmre's own check: bad input
        fftmre.solve(np.zeros((4, 4, 4), np.int8), [fftmre.Material(mu=1.0)] * 3,
                     fftmre.Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, 0.9]],
                                 P=[[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]]))
    assert cli.bad_input_message(e.value) == f"fftmre: error: {e.value}"

# ------------------------------------------------------------------------------- newcomer friction


def test_first_run_says_the_kernels_compile(reference, capsys, monkeypatch):
    d, _ = reference
    # the reference solve in this process has compiled (and cached) the kernels every run calls
    assert cli._kernels_cached() is True
    assert cli.main(["run", str(d / "tiny.toml"), "--out", str(d / "warm.h5"), "--no-progress"]) == 0
    assert "compil" not in capsys.readouterr().out
    # not cached: the run's first line says where the wait comes from, and so does the progress line
    monkeypatch.setattr(cli, "_kernels_cached", lambda: False)
    assert cli.main(["run", str(d / "tiny.toml"), "--out", str(d / "cold.h5"), "--no-progress"]) == 0
    first = capsys.readouterr().out.splitlines()[0]
    assert first.startswith("note: first run: compiling the numba kernels") and "~30 s" in first
    assert cli.main(["run", str(d / "tiny.toml"), "--out", str(d / "cold.h5"), "--force", "--progress"]) == 0
    cap = capsys.readouterr()
    assert cap.err.startswith("\r[....................] increment 1/4  first run: compiling the numba kernels")
    assert "compil" not in cap.out                  # said once, on the line in view
    # when numba's cache cannot be inspected the cost is still announced
    monkeypatch.setattr(cli, "_kernels_cached", lambda: None)
    assert "compiles the numba kernels" in cli._compile_note()


def test_example_list_wraps_between_words(capsys):
    assert cli.main(["example"]) == 0
    lines = capsys.readouterr().out.splitlines()[1:]
    entries = {}
    for ln in lines:
        assert len(ln) <= 110, ln
        if ln.startswith("   "):
            entries[name].append(ln.strip())
        else:
            name, _, rest = ln.strip().partition(" ")
            entries[name] = [rest.strip()]
    for name, s in fftmre.scenes.all_scenes().items():
        # every word of the first line of the description, whole and in order
        assert " ".join(entries[name]).split() == s.description.splitlines()[0].split(), name


def _edited_copy(src, dst, **attrs):
    import shutil

    import h5py

    shutil.copy(src, dst)
    with h5py.File(dst, "a") as f:
        for k, v in attrs.items():
            f.attrs[k] = v
    return dst


def test_info_lists_what_the_run_computed(reference, capsys, tmp_path):
    d, _ = reference
    out = d / "what.h5"
    assert cli.main(["run", str(d / "tiny.toml"), "--out", str(out), "-q"]) == 0
    assert cli.main(["info", str(out)]) == 0
    text = capsys.readouterr().out
    # a field-free run: no magnetic histories (they hold zeros), although the file has them
    assert {"H", "B", "b", "h", "m"} <= set(output.read_history(out))
    assert "other histories" not in text and "magnetic  off" in text
    # complete: 4 of 4, and no checkpoint line (its last checkpoint is of increment 3)
    assert "increments: 4 of 4 written (complete)" in text
    assert output.read_attrs(out)["checkpoint_increment"] == 3 and "checkpoint" not in text
    # the same file as a magnetic run: its magnetic histories are listed
    physics = dict(output.read_attrs(out)["physics"], magnetic=True)
    mag = _edited_copy(out, tmp_path / "mag.h5", physics=json.dumps(physics))
    assert cli.main(["info", str(mag)]) == 0
    listed = next(ln for ln in capsys.readouterr().out.splitlines() if "other histories:" in ln)
    assert set(listed.split(":", 1)[1].replace(",", " ").split()) == {"H", "B", "b", "h", "m"}
    # stopped before its end: the checkpoint it can be continued from, and how
    stopped = _edited_copy(out, tmp_path / "stopped.h5", status="interrupted")
    assert cli.main(["info", str(stopped)]) == 0
    text = capsys.readouterr().out
    assert "(complete)" not in text
    assert f"checkpoint: after increment 3 of 4; continue with `fftmre run {d / 'tiny.toml'} --out {stopped} " \
           f"--resume`" in text

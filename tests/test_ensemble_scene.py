"""Scene files with an [ensemble] table: `fftmre run` writes one resumable ensemble file, `fftmre info`
prints its statistics, and `fftmre validate` refuses a bad table before anything is solved.

The scene is tiny (10^3 voxels, 3 spheres with gaps of more than a voxel, the paper's particle
modulus with an elastic matrix, one 1 % compression increment: well under a second a solve)."""
import json

import h5py
import numpy as np
import pytest

from fftmre import cli
from fftmre.ensemble import default_seeds

TINY = """\
name = "tiny_ensemble"
[rve]
kind = "random"
n = 10
particles = 3
volume_fraction = 0.1
min_gap = 0.6
[materials.matrix]
mu_v = 0.0
[materials.particle]
chi = 0.0
[[steps]]
F = [["x", "x", "x"], [0, "x", "x"], [0, 0, 0.99]]
P = [[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]]
duration = 1.0
increments = 1
[ensemble]
realisations = 2
base_seed = 7
workers = 1
"""


def _provenance(path):
    """seed -> (pid, wall time) of every stored realisation: what a recomputation would change."""
    with h5py.File(path, "r") as f:
        return {int(g.attrs["seed"]): (int(g.attrs["run_pid"]), float(g.attrs["run_wall_time"]))
                for g in f["realisations"].values()}


def test_run_writes_the_ensemble_and_a_rerun_resumes_without_recomputing(tmp_path, capsys):
    scene = tmp_path / "tiny.toml"
    scene.write_text(TINY)
    out = tmp_path / "tiny.h5"
    assert cli.main(["run", str(scene), "--out", str(out), "-q"]) == cli.EXIT_OK
    first = _provenance(out)
    assert sorted(first) == sorted(default_seeds(2, base_seed=7))       # the seeds come from [ensemble]
    with h5py.File(out, "r") as f:
        assert f.attrs["format"] == "fftmre-ensemble" and "[ensemble]" in f.attrs["scene"]
        groups = [f["realisations"][f"seed_{s}"] for s in default_seeds(2, base_seed=7)]
        assert all(g.attrs["status"] == "converged" for g in groups)
        # different packings: the rve seed is the realisation's
        assert not np.array_equal(groups[0]["centres"][()], groups[1]["centres"][()])
    capsys.readouterr()

    # the same command again: nothing is solved, the stored realisations are untouched
    assert cli.main(["run", str(scene), "--out", str(out)]) == cli.EXIT_OK
    assert "(0 run now, 2 found in the file)" in capsys.readouterr().out
    assert _provenance(out) == first

    # one more realisation: only it is solved
    assert cli.main(["run", str(scene), "--out", str(out), "-q", "--set", "ensemble.realisations=3"]) == 0
    grown = _provenance(out)
    assert {s: grown[s] for s in first} == first and len(grown) == 3

    # fftmre info: the statistics of what is stored, as numpy computes them
    with h5py.File(out, "r") as f:
        p33 = np.array([g["histories/P_mech"][-1, 2, 2] for g in f["realisations"].values()])
    assert cli.main(["info", str(out), "--json"]) == cli.EXIT_OK
    info = json.loads(capsys.readouterr().out)
    assert info["realisations"] == 3 and info["converged"] == 3
    row = {r["quantity"]: r for r in info["statistics"]}
    assert "F33" not in row and "P11" not in row                      # the load's own targets
    assert row["P33"]["mean"] == pytest.approx(np.mean(p33), rel=1e-12)
    assert row["P33"]["std"] == pytest.approx(np.std(p33, ddof=1), rel=1e-12)
    assert row["P33"]["cv"] == pytest.approx(np.std(p33, ddof=1) / abs(np.mean(p33)), rel=1e-12)
    lo, hi = row["P33"]["ci95"]
    assert lo < np.mean(p33) < hi and row["P33"]["mean"] < 0          # compression
    assert cli.main(["info", str(out)]) == cli.EXIT_OK
    text = capsys.readouterr().out
    assert "3 realisation(s) stored, 3 converged" in text and "95 % CI" in text and "P33" in text


BAD = [
    # (change of the tiny scene, key named, message fragment)
    (("realisations = 2", "realisations = 0"), "ensemble.realisations", "integer >= 1"),
    (("realisations = 2\nbase_seed = 7", "seeds = [3, 5, 3]"), "ensemble.seeds", "repeated: 3"),
    (("realisations = 2\nbase_seed = 7", "realisations = 3\nseeds = [1, 2]"), "ensemble.seeds",
     "2 seeds for realisations = 3"),
    (("base_seed = 7", "base_seed = 7\nseeds = [1, 2]"), "ensemble.base_seed", "not both"),
    (("base_seed = 7", "seeds = [1, -2]"), "ensemble.seeds", "[0, 2^63)"),
    (("workers = 1", 'workers = 1\nscheduler = "tcp://127.0.0.1:8786"'), "ensemble.workers", "one of workers"),
    (("workers = 1", "workers = 0"), "ensemble.workers", "integer >= 1"),
    (("realisations = 2", "realizations = 2"), "ensemble.realizations", "did you mean realisations"),
    (('kind = "random"\nn = 10\nparticles = 3\nvolume_fraction = 0.1\nmin_gap = 0.6',
      'kind = "lattice"\nlattice = "sc"\nn = 10\nvolume_fraction = 0.1'), "rve.kind", "random microstructure"),
    (("min_gap = 0.6", "min_gap = 0.6\nseed = 4"), "rve.seed", "its own seed"),
    (("workers = 1", "workers = 1\n[output]\nfields = [\"P\"]"), "output.fields", "histories"),
]


@pytest.mark.parametrize("change, key, fragment", BAD, ids=[b[1] + ":" + b[2] for b in BAD])
def test_a_bad_ensemble_table_is_refused_naming_the_key(tmp_path, capsys, change, key, fragment):
    old, new = change
    assert old in TINY
    scene = tmp_path / "bad.toml"
    scene.write_text(TINY.replace(old, new, 1))
    assert cli.main(["validate", str(scene)]) == cli.EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert f": {key}:" in err and fragment in err, err
    out = tmp_path / "never.h5"
    assert cli.main(["run", str(scene), "--out", str(out)]) == cli.EXIT_BAD_INPUT   # before any solve
    assert not out.exists()


def test_the_tiny_scene_itself_validates(tmp_path, capsys):
    scene = tmp_path / "tiny.toml"
    scene.write_text(TINY)
    assert cli.main(["validate", str(scene)]) == cli.EXIT_OK
    assert "ensemble: 2 realisations" in capsys.readouterr().out

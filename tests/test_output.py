"""HDF5 results written increment by increment, the XDMF sidecar, checkpoints, and the plots."""
import warnings
import xml.etree.ElementTree as ET

import h5py
import numpy as np
import pytest

import fftmre
from fftmre import output, plots
from fftmre.output import ResultWriter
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
[output]
every = 1
"""


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """One tiny viscoelastic run (2 increments) written to disk, shared by the tests of this module."""
    path = tmp_path_factory.mktemp("out") / "tiny.h5"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        scene = load_scene(TINY)
        res = scene.run(path, echo=None)
    return scene, res, path


def test_histories_equal_the_result(run):
    scene, res, path = run
    h = output.read_history(path)
    for name in res._HISTORY:
        assert np.array_equal(h[name], np.asarray(getattr(res, name))), name
    assert h["step"].tolist() == [0, 1, 1]
    back = output.read_result(path)
    assert np.array_equal(back.P, res.P) and back.converged


def test_metadata(run):
    scene, res, path = run
    a = output.read_attrs(path)
    assert a["format"] == output.FORMAT and a["status"] == "completed"
    assert a["fftmre_version"] == fftmre.__version__
    assert a["scene"] == TINY and a["scene_digest"] == scene.digest()
    assert a["physics"]["viscous"] and not a["physics"]["magnetic"]
    assert a["schedule"][0]["label"] == "ramp" and a["n_total"] == 2
    assert a["solver"]["total_newton_iterations"] == res.newton_iterations.sum()
    assert "discretization" in a["solver"]["info"]
    assert a["rve_shape"] == (8, 8, 8)


def test_snapshots_in_solver_layout(run):
    scene, res, path = run
    snaps = output.list_snapshots(path)
    assert [s[0] for s in snaps] == [1, 2]
    assert {"F", "P", "pressure", "J", "phase", "u"} <= set(snaps[-1][2])
    snap = output.read_snapshot(path)
    assert snap["F"].shape == (8, 8, 8, 3, 3) and snap["u"].shape == (8, 8, 8, 3)
    # the voxel mean of the local F is the average deformation gradient of the history
    assert np.allclose(snap["F"].mean(axis=(0, 1, 2)), res.F[-1], atol=1e-10)
    assert np.array_equal(snap["phase"], scene.build_rve().phase)
    # stored spatially reversed for ParaView: dataset [k, j, i] is voxel (i, j, k)
    with h5py.File(path, "r") as f:
        raw = f["fields/inc_000002/F"][()]
    assert raw.shape == (8, 8, 8, 9)
    assert np.array_equal(raw[1, 2, 3].reshape(3, 3), snap["F"][3, 2, 1])


def test_layout_round_trip():
    a = np.random.default_rng(0).normal(size=(3, 4, 5, 3, 3))
    b = output._to_xdmf_layout(a)
    assert b.shape == (5, 4, 3, 9)
    assert np.array_equal(output._from_xdmf_layout(b, "F"), a)
    s = np.arange(60.0).reshape(3, 4, 5)
    assert np.array_equal(output._from_xdmf_layout(output._to_xdmf_layout(s), "J"), s)


def test_xdmf_parses_and_references_existing_datasets(run):
    scene, res, path = run
    x = output.xdmf_path(path)
    root = ET.parse(x).getroot()
    assert root.tag == "Xdmf"
    grids = root.findall("./Domain/Grid/Grid")
    assert len(grids) == 2
    times = [float(g.find("Time").get("Value")) for g in grids]
    assert times == pytest.approx(res.time[1:].tolist())
    with h5py.File(path, "r") as f:
        for g in grids:
            topo = g.find("Topology")
            assert topo.get("TopologyType") == "3DCoRectMesh" and topo.get("Dimensions") == "9 9 9"
            assert g.find("Geometry").get("GeometryType") == "ORIGIN_DXDYDZ"
            names = set()
            for att in g.findall("Attribute"):
                assert att.get("Center") == "Cell"
                item = att.find("DataItem")
                file, ds = item.text.strip().split(":")
                assert file == path.name
                assert ds in f, ds
                dims = tuple(int(d) for d in item.get("Dimensions").split())
                assert f[ds].shape == dims
                comps = dims[3] if len(dims) == 4 else 1
                assert att.get("AttributeType") == {1: "Scalar", 3: "Vector", 9: "Tensor"}[comps]
                names.add(att.get("Name"))
            assert {"F", "P", "J", "u", "phase"} <= names


def test_checkpoint_slots_and_truncate(tmp_path, run):
    scene, res, _ = run
    path = tmp_path / "w.h5"
    phys = scene.active_physics()
    w = ResultWriter.create(path, scene, phys, scene.build_rve(), scene.schedule(phys), {})
    with pytest.raises(FileExistsError):
        ResultWriter.create(path, scene, phys, scene.build_rve(), scene.schedule(phys), {})
    assert output.read_checkpoint(path) is None
    for k in (1, 2, 3):
        w.checkpoint({"u": np.full((3, 4), float(k)), "increment": np.int64(k), "t": np.float64(0.1 * k)})
    ck = output.read_checkpoint(path)
    assert int(ck["increment"]) == 3 and np.all(ck["u"] == 3.0) and float(ck["t"]) == pytest.approx(0.3)
    with h5py.File(path, "r") as f:
        assert set(f["checkpoint"]) == {"slot0", "slot1"}          # two slots, reused in place
    # an interrupted checkpoint write leaves the previous one readable
    with h5py.File(path, "a") as f:
        f["checkpoint/slot0"].attrs["complete"] = False
        f["checkpoint"].attrs["latest"] = "slot0"
    assert int(output.read_checkpoint(path)["increment"]) == 2
    # rows from a restarted result (row 0 = the restart state) go after the checkpoint's row
    w.append(res)
    w.truncate(2)
    assert w.n_rows() == 2

    class Restarted:  # what solve(restart=checkpoint of increment 1) returns: rows 1, 2 of the run
        _HISTORY = res._HISTORY

    for name in res._HISTORY:
        setattr(Restarted, name, np.asarray(getattr(res, name))[1:])
    w.append(Restarted(), offset=1)
    h = output.read_history(path)
    assert np.array_equal(h["P"], res.P) and h["step"].tolist() == [0, 1, 1]


def test_histories_that_appear_later_are_padded(tmp_path, run):
    scene, res, _ = run
    path = tmp_path / "p.h5"
    phys = scene.active_physics()
    w = ResultWriter.create(path, scene, phys, scene.build_rve(), scene.schedule(phys), {})

    class R:
        _HISTORY = ("time", "m")
        time = [0.0, 1.0]
        m = [np.zeros(3), np.ones(3)]

    w.append(R())
    assert output.read_history(path)["m"].shape == (2, 3)


def test_plot_file_and_plot_functions(run, tmp_path):
    scene, res, path = run
    written = plots.plot_file(path, tmp_path)
    assert {p.name for p in written} == {"tiny_history.png", "tiny_stress_stretch.png", "tiny_slice.png"}
    assert all(p.stat().st_size > 1000 for p in written)
    t = np.linspace(0, 2, 41)
    fig = plots.ensemble_band(t, np.sin(t)[None] + np.random.default_rng(1).normal(0, 0.05, (5, t.size)),
                              xlabel="t", ylabel="P")
    plots.save(fig, tmp_path / "band.png")
    samples = np.sin(t)[None] + np.random.default_rng(1).normal(0, 0.05, (5, t.size))
    every = plots.ensemble_band(t, samples, every=True)
    faint = [ln for ln in every.axes[0].lines if ln.get_alpha() is not None and ln.get_alpha() < 1]
    assert len(faint) == 5 and np.array_equal(faint[2].get_ydata(), samples[2])  # each realisation behind
    np.testing.assert_allclose(every.axes[0].lines[-1].get_ydata(), samples.mean(axis=0))
    m = np.stack([np.zeros_like(t), np.zeros_like(t), 1 + 0.1 * np.sin(4 * t)], axis=1)
    plots.magnetization(t, m, steps=[{"t_start": 0, "t_end": 0.5, "label": "ramp"},
                                     {"t_start": 0.5, "t_end": 2, "label": "shear"}])
    plots.shear_loop(0.1 * np.sin(4 * t), 50 * np.sin(4 * t + 0.3))
    plots.slice_map(np.random.default_rng(2).normal(size=(4, 5, 6, 3)), component=2, axis=1)
    with pytest.raises(ValueError, match="component"):
        plots.slice_map(np.zeros((4, 4, 4, 3)))
    out = plots.compare_files([path, path], tmp_path / "cmp.png")
    assert out.exists()
    assert plots.main_component(res.F, res.P) == (2, 2)

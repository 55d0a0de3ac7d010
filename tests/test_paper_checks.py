"""The paper checks of examples/paper_checks.py at the CI size ("tiny": 6^3 voxels, 10^3 for the chain,
particle modulus capped at 100 x the matrix's, two ramp rates): the RVE magnetostriction of figure 8
(contraction along the field, viscous lag at the end of a fast ramp, one steady state for all rates),
the rate independence of the magnetic relaxation stress of figure 9, the shear stiffening (SC) and
softening (FCC) under 50 mT with the magnetization changes of figures 10-11, and the rotation of a
tilted chain toward the field of figure 12. About 40 s together."""
import importlib.util
import json
import os
import sys

import pytest

HERE = os.path.dirname(os.path.abspath(__file__))
EXAMPLE = os.path.join(os.path.dirname(HERE), "examples", "paper_checks.py")


@pytest.fixture(scope="module")
def paper_checks():
    spec = importlib.util.spec_from_file_location("paper_checks", EXAMPLE)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses resolve the module's annotations through sys.modules
    try:
        spec.loader.exec_module(mod)
        yield mod
    finally:
        sys.modules.pop(spec.name, None)


def test_selection_and_list(paper_checks, capsys):
    studies, ids = paper_checks._selection("fig8_steady,fig9")
    assert studies == ["fig8", "fig9"]
    assert ids == {"fig8_steady", "fig9_rate"}
    with pytest.raises(ValueError, match="unknown study or check 'fig99'"):
        paper_checks._selection("fig99")
    assert paper_checks.main(["--list"]) == 0
    assert "fig12_chain_rotates" in capsys.readouterr().out
    with pytest.raises(SystemExit) as exc:
        paper_checks.main(["--only", "nonsense", "--out", ""])
    assert exc.value.code == 2


def test_paper_checks_tiny(paper_checks, tmp_path):
    code = paper_checks.main(["--size", "tiny", "--only", "fig8,fig9,fig10,fig12", "--out", str(tmp_path)])
    with open(tmp_path / "checks.json") as fh:
        out = json.load(fh)
    status = {c["id"]: c["status"] for c in out["checks"]}
    assert status == {k: "PASS" for k in ("fig8_contraction", "fig8_ramp_end", "fig8_steady", "fig9_rate",
                                          "fig10_sc_stiffens", "fig10_fcc_softens", "fig11_sc_m_drops",
                                          "fig11_fcc_m_rises", "fig12_chain_rotates")}, \
        [(c["id"], c["measured"], c["detail"]) for c in out["checks"]]
    assert code == 0
    summary = out["records"]["fig8_summary"]
    # contraction along the field, and the fast ramp lags behind the slow one at the end of the ramp
    assert all(f < 1.0 for f in summary["F33_final"])
    assert abs(summary["F33_ramp_end"][0] - 1.0) < abs(summary["F33_ramp_end"][1] - 1.0)
    assert (tmp_path / "checks.md").read_text().startswith("# Paper checks (tiny)")


def test_chain_tilt_geometry(paper_checks):
    """The rotation measure of figure 12: the undeformed chain has its nominal tilt, a rigid rotation of the
    particle displacements toward x3 lowers it."""
    import warnings

    import numpy as np

    import fftmre
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the coarse voxelised fraction does not matter here
        rve = fftmre.particle_chain(12, 3, volume_fraction=0.03, tilt_deg=15.0)  # clear of the cell faces
    assert paper_checks.chain_tilt(rve) == pytest.approx(15.0, abs=1e-9)
    n = rve.shape[0]
    x = (np.indices(rve.shape).transpose(1, 2, 3, 0)) / n  # node positions of the fe grid (edge 1)
    w = np.radians(-1.0)  # rotate by -1 degree about x2 (from x1 toward x3)
    R = np.array([[np.cos(w), 0, np.sin(w)], [0, 1, 0], [-np.sin(w), 0, np.cos(w)]])
    u = (x - 0.5) @ (R - np.eye(3)).T
    # (the voxelised particles' mean positions differ from the exact centres by a fraction of a voxel)
    assert paper_checks.chain_tilt(rve, np.eye(3), u) == pytest.approx(14.0, abs=0.1)

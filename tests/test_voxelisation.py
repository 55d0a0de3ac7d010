"""The voxelisation a scene's sphere RVE gets: centre-sampled where every particle gap spans at
least RESOLVED_GAP_VOXELS voxels, partial-volume voxels (Reuss bins) below, decided from the
geometry alone and the same for every realisation of a random ensemble."""
import itertools
import warnings

import numpy as np
import pytest

import fftmre
from fftmre.microstructure import (AUTO_PARTIAL_VOLUME, RESOLVED_GAP_VOXELS, choose_voxelisation, closest_gap_voxels,
                                   partial_volume, random_spheres, voxelised)
from fftmre.errors import SceneError
from fftmre.scene import Scene, load_scene, random_realisation

MATRIX, PARTICLE = fftmre.paper_materials()[:2]
STEP = fftmre.Step(F=[["x", 0, 0], [0, "x", 0], [0, 0, 0.98]], P=[[0, "x", "x"], ["x", 0, "x"], ["x", "x", "x"]])


def _quiet(fn, *a, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return fn(*a, **kw)


def _brute_gap_voxels(rve):
    """Closest surface gap over every pair and periodic image (27 shifts), in voxels."""
    c, r, L = np.asarray(rve.centres), np.asarray(rve.radii), np.asarray(rve.size, float)
    best = np.inf
    for i, j in itertools.product(range(len(r)), repeat=2):
        for s in itertools.product((-1, 0, 1), repeat=3):
            if i == j and s == (0, 0, 0):
                continue
            d = np.linalg.norm(c[j] + np.array(s) * L - c[i]) - r[i] - r[j]
            best = min(best, d)
    return best / float(np.max(rve.voxel_size))


@pytest.mark.parametrize("rve", [
    pytest.param(lambda: fftmre.lattice("sc", 0.2, 16), id="sc16"),
    pytest.param(lambda: fftmre.lattice("bcc", 0.3, 12), id="bcc12"),
    pytest.param(lambda: random_spheres(12, 6, 0.15, min_gap=0.3, seed=4), id="random12"),
])
def test_the_closest_gap_is_the_smallest_over_all_pairs_and_images(rve):
    rve = _quiet(rve)
    assert closest_gap_voxels(rve) == pytest.approx(_brute_gap_voxels(rve), rel=1e-12, abs=1e-12)


def test_auto_keeps_centre_sampling_where_gaps_are_resolved_and_mixes_below():
    sc = fftmre.lattice("sc", 0.2, 16)          # gap L - 2r = 4.39 voxels
    assert closest_gap_voxels(sc) >= RESOLVED_GAP_VOXELS
    assert choose_voxelisation(sc, MATRIX, PARTICLE)[0] == "centre"
    coarse = _quiet(fftmre.lattice, "sc", 0.3, 8)  # 1.36 voxels
    mode, why = choose_voxelisation(coarse, MATRIX, PARTICLE)
    assert mode == "partial_volume" and "1.36" in why
    # a guaranteed bound below the drawn gap decides (an ensemble's min_gap * r)
    assert choose_voxelisation(sc, MATRIX, PARTICLE, gap_bound=0.5 / 16)[0] == "partial_volume"
    # asked for explicitly, either one is kept
    assert choose_voxelisation(coarse, MATRIX, PARTICLE, "centre")[0] == "centre"
    assert choose_voxelisation(sc, MATRIX, PARTICLE, "partial_volume")[0] == "partial_volume"


def test_phases_that_cannot_be_mixed_keep_centre_sampling_or_are_refused():
    coarse = _quiet(fftmre.lattice, "sc", 0.3, 8)
    soft = fftmre.Material(mu=1e3, kappa=1e5)   # compressible next to an incompressible particle
    mode, why = choose_voxelisation(coarse, soft, PARTICLE)
    assert mode == "centre" and "incompressible" in why
    with pytest.raises(ValueError, match="partial-volume voxels cannot be used here"):
        choose_voxelisation(coarse, soft, PARTICLE, "partial_volume")
    with pytest.raises(ValueError, match="no spheres"):
        choose_voxelisation(fftmre.laminate(0.3, 8), MATRIX, PARTICLE, "partial_volume")
    with pytest.raises(ValueError, match="unknown voxelisation"):
        choose_voxelisation(coarse, MATRIX, PARTICLE, "smooth")


def test_voxelised_is_the_partial_volume_map_of_the_chosen_rule():
    rve = _quiet(random_spheres, 12, 8, 0.2, min_gap=0.1, seed=2)
    out, pv = voxelised(rve, "partial_volume")
    ref = partial_volume(rve, **AUTO_PARTIAL_VOLUME)
    assert np.array_equal(out.phase, ref.rve.phase) and pv.rule == "reuss" and pv.bins == 4
    same, none = voxelised(rve, "centre")
    assert same is rve and none is None
    with pytest.raises(ValueError, match="decided"):
        voxelised(rve, "auto")


def _scene(**rve):
    spec = {"kind": "random", "volume_fraction": 0.2, "n": 12, "particles": 8, "min_gap": 0.1, "seed": 2}
    spec.update(rve)
    return _quiet(Scene(rve=spec, materials=[MATRIX, PARTICLE], steps=[STEP]).validate)


def test_a_scene_with_sub_voxel_gaps_solves_the_partial_volume_map_with_mixed_materials():
    scene = _scene()
    mode, why = scene.voxelisation
    assert mode == "partial_volume" and "voxel apart" in why
    phase = scene.build_rve().phase
    ref = partial_volume(_quiet(random_spheres, 12, 8, 0.2, min_gap=0.1, seed=2), **AUTO_PARTIAL_VOLUME)
    assert np.array_equal(phase, ref.rve.phase)
    mats = scene.solver_materials()
    assert len(mats) == int(phase.max()) + 1
    # the interface bins lie between matrix and particle (Reuss: close to the matrix)
    for k, m in enumerate(mats[2:]):
        f = ref.phase_fraction[2 + k]
        assert m.mu == pytest.approx(1.0 / ((1 - f) / MATRIX.mu + f / PARTICLE.mu))
        assert MATRIX.mu < m.mu < PARTICLE.mu and m.incompressible
    assert "voxels: partial-volume voxels" in scene.summary()
    # no warning of centre-sampled gaps under a voxel: those voxels are not what is solved
    assert not any("less than one voxel apart" in w for w in scene.build_warnings)


def test_a_scene_may_ask_for_centre_sampling_and_a_bad_voxelisation_is_named():
    scene = _scene(voxelisation="centre")
    assert scene.voxelisation[0] == "centre"
    assert set(np.unique(scene.build_rve().phase)) <= {0, 1} and len(scene.solver_materials()) == 2
    text = """
[rve]
kind = "random"
volume_fraction = 0.2
n = 12
voxelisation = "smooth"
[[steps]]
F = [["x", 0, 0], [0, "x", 0], [0, 0, 0.98]]
P = [[0, "x", "x"], ["x", 0, "x"], ["x", "x", "x"]]
duration = inf
increments = 1
"""
    with pytest.raises(SceneError, match=r"rve\.voxelisation.*unknown voxelisation 'smooth'"):
        load_scene(text)
    with pytest.raises(SceneError, match="unknown key"):
        load_scene(text.replace('kind = "random"', 'kind = "laminate"').replace('"smooth"', '"centre"'))


def test_every_realisation_of_an_ensemble_gets_the_voxelisation_its_min_gap_calls_for():
    spec = {"kind": "random", "volume_fraction": 0.1, "n": 16, "particles": 4, "min_gap": 0.2}
    scene = _quiet(Scene(rve=spec, materials=[MATRIX, PARTICLE], steps=[STEP],
                         ensemble={"realisations": 3, "base_seed": 5}).validate)
    # 0.2 r is under two voxels: partial volume for all, whatever a draw's own closest pair
    assert scene.voxelisation[0] == "partial_volume"
    gen = scene.realisation_generator()
    for seed in scene.ensemble_seeds:
        rve = _quiet(gen, seed=seed)
        direct = _quiet(random_realisation, 16, 4, 0.1, seed=seed, min_gap=0.2, voxelisation="partial_volume")
        plain = _quiet(random_spheres, 16, 4, 0.1, min_gap=0.2, seed=seed)
        assert np.array_equal(rve.phase, direct.phase)
        assert np.array_equal(rve.phase, partial_volume(plain, **AUTO_PARTIAL_VOLUME).rve.phase)
        assert rve.phase.max() == len(scene.solver_materials(every_bin=True)) - 1  # every bin is drawn


def test_the_represented_fraction_counts_bins_at_their_midpoint_and_plain_maps_by_voxels():
    from fftmre.microstructure import represented_fraction

    rve = _quiet(random_spheres, 16, 6, 0.15, min_gap=0.2, seed=3)
    assert represented_fraction(rve) == pytest.approx(np.count_nonzero(rve.phase) / rve.phase.size, rel=1e-15)
    pv = partial_volume(rve, **AUTO_PARTIAL_VOLUME)   # midpoint fractions: the same sum
    assert represented_fraction(pv.rve) == pytest.approx(pv.volume_fraction, rel=1e-12)

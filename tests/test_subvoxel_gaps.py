"""Rigid particles closer than a voxel (the paper's 0.1 r gaps on 32^3-64^3 grids): particles that
share a node are joined into one rigid body, and the matrix voxels whose J = 1 would lock the
bodies lose that constraint; the rigid space then still holds its exact Newton operator, converges
in a bounded number of Krylov iterations, and leaves the stress of a resolved draw where the full
system has it."""
import warnings

import numpy as np
import pytest

import fftmre
from fftmre import Material, Step

from _rigid import directional_derivative

MATRIX = fftmre.paper_materials()[0].with_(mu_v=0.0)
CONTRAST = 7.94e7
#: MINRES iterations per Newton step of a 2 % compression of the two constructed pairs at 8e7 with
#: the rigid space (measured 55 on the corner pair, 29 on the gap pair); the full system needs 146 and 346
KRYLOV_PER_NEWTON = 80


def _mats(contrast=CONTRAST):
    return [MATRIX, Material(mu=contrast * MATRIX.mu)]


def _uniaxial(F33=0.98):
    return Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, F33]], P=[[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]],
                increments=1)


def corner_pair(n=10):
    """Two 3-voxel cubes touching at one corner node (closer than a voxel along the diagonal)."""
    phase = np.zeros((n, n, n), np.int8)
    phase[2:5, 2:5, 2:5] = 1
    phase[5:8, 5:8, 5:8] = 1
    return phase


def gap_pair(n=10):
    """Two 3-voxel cubes one voxel apart face to face: no shared node, the 9 matrix voxels between
    them have all 8 nodes on the two cubes."""
    phase = np.zeros((n, n, n), np.int8)
    phase[2:5, 2:5, 2:5] = 1
    phase[6:9, 2:5, 2:5] = 1
    return phase


def _problem(phase, contrast=CONTRAST):
    from fftmre.cell import build_cell_problem
    return build_cell_problem(phase, np.ones(3), _mats(contrast), {"rigid_particles": True})


def test_rigid_clusters_join_at_shared_nodes():
    from fftmre.discretization.fe.clusters import RigidClusters
    mod = np.where(corner_pair() > 0, 1e8, 1.0)
    apart = RigidClusters(mod, np.ones(3))
    joined = RigidClusters(mod, np.ones(3), merge_shared=True)
    assert (len(apart), apart.shared_nodes, apart.merged_pairs, apart.merged) == (2, 1, 1, 0)
    assert (len(joined), joined.shared_nodes, joined.merged) == (1, 1, 1)
    assert joined.clusters[0][0].size == 2 * 64 - 1  # the corner node once
    # across the periodic faces: the same pair shifted by half a cell joins alike
    shifted = np.roll(mod, 5, axis=(0, 1, 2))
    wrapped = RigidClusters(shifted, np.ones(3), merge_shared=True)
    assert (len(wrapped), wrapped.percolating) == (1, 0)
    X = np.sort(np.abs(wrapped.clusters[0][1]).ravel())
    assert np.allclose(X, np.sort(np.abs(joined.clusters[0][1]).ravel()))
    # a diagonal chain of cubes touching its own image at a corner percolates once joined
    chain = np.zeros((6, 6, 6))
    chain[0:3, 0:3, 0:3] = chain[3:6, 3:6, 3:6] = 1e8
    chain[chain == 0] = 1.0
    assert RigidClusters(chain, np.ones(3), merge_shared=True).percolating == 1


@pytest.mark.parametrize("scene, counts", [
    (corner_pair, {"bodies": 1, "joined": 1, "joined_nodes": 1, "dropped_pressures": 0}),
    (gap_pair, {"bodies": 2, "joined": 0, "joined_nodes": 0, "dropped_pressures": 9}),
])
def test_touching_particles_get_the_rigid_space(scene, counts):
    """A 2 % compression at 8e7 converges on the rigid space (no fallback to the full system, whose
    Krylov count per Newton step the bound excludes), with the joins and drops counted."""
    res = fftmre.solve(scene(), _mats(), _uniaxial(), threads=1)
    assert res.info["rigid_particles"] is True
    assert res.info["rigid_bodies"] == counts
    per = res.krylov_iterations[1:].sum() / res.newton_iterations[1:].sum()
    assert per < KRYLOV_PER_NEWTON
    assert res.P[-1][2, 2] < 0


def test_newton_operator_is_the_derivative_with_joined_bodies_and_dropped_pressures():
    """At a compressed equilibrium of a joined pair with a third cube one voxel away (dropped
    pressures between them), Z^T A Z plus the geometric stiffness is the central difference of
    Z^T R along the finite update Newton takes (the joined clusters' rotations)."""
    from fftmre.solver.increment import NewtonOptions, newton_solve
    phase = corner_pair(12)
    phase[2:5, 2:5, [10, 11, 0]] = 1  # one voxel below the first cube, across the periodic face
    pb = _problem(phase, 1e3)
    bodies = pb.bodies
    assert bodies is not None and (bodies.n_bodies, bodies.joined) == (2, 1) and bodies.between.sum() == 9
    given = np.zeros((3, 3), bool)
    given[2, 2] = given[1, 0] = given[2, 0] = given[2, 1] = True
    pb.set_control(~given, np.zeros((3, 3)))
    F = np.eye(3)
    F[2, 2] = 0.95
    newton_solve(pb, F, NewtonOptions(tol=1e-11))
    xi = np.random.default_rng(5).standard_normal(bodies.size)
    fd, Ax = directional_derivative(pb, xi)
    assert np.abs(fd - Ax).max() < 1e-6 * np.abs(Ax).max()


def test_resolved_draw_keeps_the_full_system_stress():
    """Five spheres (c = 0.2) whose closest gaps are ~1.3 voxels at 16^3 (one shared node, 6
    crowded voxels): at contrast 1e4, 2 % compression, the rigid treatment's P33 is the full
    system's to 1e-3 (measured 3.5e-4, below the ~8 / contrast that dropping the particles' own
    strain costs on SC 20 %)."""
    from fftmre.microstructure.rve import RVE
    from fftmre.microstructure.voxelize import voxelize_spheres
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        base = fftmre.random_spheres(12, 5, 0.2, min_gap=0.37, seed=3)
    rve = RVE(phase=voxelize_spheres((16, 16, 16), np.ones(3), base.centres, base.radii), size=np.ones(3),
              centres=base.centres, radii=base.radii, info={})
    mats, step = _mats(1e4), _uniaxial()
    full = fftmre.solve(rve, mats, step, threads=1, rigid_particles=False)
    rigid = fftmre.solve(rve, mats, step, threads=1, rigid_particles=True)
    assert rigid.info["rigid_bodies"]["joined"] == 1 and rigid.info["rigid_bodies"]["dropped_pressures"] == 6
    assert abs(rigid.P[-1][2, 2] / full.P[-1][2, 2] - 1) < 1e-3


# The paper's kind of random RVE, 20 spheres at c = 0.2 drawn with a minimum surface gap of 0.186 r:
# on 16^3 (r = 2.15 voxels) the closest pair of this draw is 0.43 voxel apart, so the voxelised
# spheres touch along edges and at corners; with default options the particles become rigid bodies,
# joined where they share nodes, with the locked voxels' J = 1 dropped. A percolating join (a chain
# of contacts around the cell) still falls back to the full system; this draw has none.
RANDOM_N = 16


def _closest_gap_voxels(rve):
    c, r = np.asarray(rve.centres), np.asarray(rve.radii)
    d = c[:, None, :] - c[None, :, :]
    d -= np.round(d)  # minimum image in the unit cell
    dist = np.sqrt((d ** 2).sum(-1))
    np.fill_diagonal(dist, np.inf)
    return float((dist - (r[:, None] + r[None, :])).min()) * RANDOM_N


@pytest.fixture(scope="module")
def random_rve():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return fftmre.random_spheres(RANDOM_N, 20, 0.2, min_gap=0.186, seed=3)


def test_the_random_draw_has_sub_voxel_gaps(random_rve):
    assert 0.35 < _closest_gap_voxels(random_rve) < 0.5


RANDOM_STEP = Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, 0.98]], P=[[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]])


@pytest.fixture(scope="module")
def centre_sampled(random_rve):
    """The draw solved as voxelised by random_spheres (centre sampling), with solve's defaults."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return fftmre.solve(random_rve, [MATRIX, Material(mu=CONTRAST * MATRIX.mu)], RANDOM_STEP, threads=1)


def test_random_rve_with_sub_voxel_gaps_converges_at_8e7_with_defaults(centre_sampled):
    res = centre_sampled
    assert res.converged and res.info["rigid_particles"]
    bodies = res.info["rigid_bodies"]
    assert bodies["joined"] > 0 and bodies["dropped_pressures"] > 0  # the sub-voxel gaps were met
    assert res.residual[-1] <= 1e-8 * (1 + 1e-9) and res.max_J_error[-1] <= 1e-6 * (1 + 1e-9)  # defaults met
    P = res.P[-1]
    # the lateral faces are free, and the rigid filler stiffens the response well beyond the
    # homogeneous matrix's -mu (lam - lam^-2) (and beyond its dilute bound 1 + 2.5 c at c = 0.2)
    assert abs(P[0, 0]) < 1e-5 * MATRIX.mu and abs(P[1, 1]) < 1e-5 * MATRIX.mu
    matrix_only = MATRIX.mu * (0.98 - 0.98 ** -2)
    assert P[2, 2] / matrix_only > 1.5


def test_a_scene_of_the_draw_gets_partial_volume_voxels_and_converges_softer_than_the_welded_bodies(centre_sampled):
    """A scene's default voxelisation of sub-voxel gaps is partial volume (Reuss bins, no body
    welded to another across a gap): it converges at 8e7 with defaults and is softer than the
    centre-sampled map, whose joined bodies are stiff clusters the continuum does not have
    (bench/studies/SUBVOXEL_GAPS.md: 57 % too stiff at 32^3 against 2.4 % partial volume)."""
    from fftmre.scene import Scene

    scene = Scene(rve={"kind": "random", "volume_fraction": 0.2, "n": RANDOM_N, "particles": 20,
                       "min_gap": 0.186, "seed": 3},
                  materials=_mats(), steps=[RANDOM_STEP], solver={"threads": 1}).validate()
    assert scene.voxelisation[0] == "partial_volume"
    ids = np.unique(scene.build_rve().phase)
    assert ids.min() == 0 and ids.max() > 1
    res = scene.run(echo=None)
    assert res.converged
    assert res.residual[-1] <= 1e-8 * (1 + 1e-9) and res.max_J_error[-1] <= 1e-6 * (1 + 1e-9)
    P = res.P[-1]
    assert abs(P[0, 0]) < 1e-5 * MATRIX.mu and abs(P[1, 1]) < 1e-5 * MATRIX.mu
    matrix_only = MATRIX.mu * (0.98 - 0.98 ** -2)
    assert 1.5 < P[2, 2] / matrix_only < centre_sampled.P[-1][2, 2] / matrix_only


def test_the_pressures_the_bodies_drop_keep_the_stabilised_augmentation(monkeypatch):
    """A locked voxel whose pressure the rigid bodies drop has no J = 1 constraint left: its augmentation
    is its only volume stiffness, so the larger LOCKED_PENALTY (which conditions the locked voxels that
    keep their pressure, and does not change their answer) must not reach it, or it locks the bodies
    again and the stress depends on it (bench/studies/LOCKED_PENALTY.md)."""
    from fftmre import cell

    phase = gap_pair()
    pb = _problem(phase)
    dropped = pb.bodies.between
    assert dropped.sum() == 9  # the voxels between the cubes
    plain = pb.model.gamma[0]  # voxel (0, 0, 0): matrix far from the cubes
    assert np.allclose(pb.model.gamma[dropped], plain, rtol=1e-12)
    # a 2 % compression across the gap, the other faces stress free: the same answer at either penalty
    step = Step(F=[[0.98, "x", "x"], [0, "x", "x"], [0, 0, "x"]], P=[["x", 0, 0], ["x", 0, 0], ["x", "x", 0]],
                increments=1)
    P = {}
    for pen in (10.0, 1000.0):
        monkeypatch.setattr(cell, "LOCKED_PENALTY", pen)
        res = fftmre.solve(phase, _mats(), [step], tol=1e-10)
        assert res.info["rigid_particles"]
        P[pen] = res.P[-1][0, 0]
    assert P[10.0] == pytest.approx(P[1000.0], rel=1e-12)

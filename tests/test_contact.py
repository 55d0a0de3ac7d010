"""The affine contact estimate of near-rigid particles, and the solver's use of it."""
import warnings

import numpy as np
import pytest

import fftmre
from fftmre.microstructure.contact import (CONTACT_CONTRAST, ContactWarning, candidate_pairs, contact_ratio,
                                           estimated_F, first_contact)

MATRIX = fftmre.Material(mu=1.0e3)
RIGID = fftmre.Material(mu=8.0e7 * 1.0e3)


def uniaxial(F33, increments):
    return fftmre.loading.validate_steps([fftmre.Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, F33]],
                                                      P=[[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]],
                                                      increments=increments)])


def brute_ratio(centres, radii, size, F):
    """min over every pair and every image within two cells of |F d| / (r_i + r_j)."""
    L = np.asarray(size, float)
    best = np.inf
    for i in range(len(centres)):
        for j in range(len(centres)):
            for shift in np.ndindex(5, 5, 5):
                d = centres[j] - centres[i] + (np.array(shift) - 2) * L
                if np.linalg.norm(d) < 1e-12:
                    continue
                best = min(best, np.linalg.norm(F @ d) / (radii[i] + radii[j]))
    return best


def test_sc_lattice_meets_its_own_periodic_image_at_the_diameter():
    """One sphere per cell: along the loading axis the closest neighbour is the particle's own image
    one cell away, so contact comes at F33 = 2 r / a, exactly, and laterally they only move apart."""
    rve = fftmre.lattice("sc", 0.3, 8)
    two_r = 2.0 * rve.radii[0] / rve.size[2]
    steps = uniaxial(0.8, 4)  # F33 = 0.95, 0.90, 0.85, 0.80 at the ends of the increments; 2 r / a = 0.830
    k, ratio, F = first_contact(rve.centres, rve.radii, rve.size, steps, [MATRIX, RIGID])
    assert k == 4
    assert ratio == pytest.approx(0.8 / two_r, rel=1e-12)
    np.testing.assert_allclose(F, np.diag([0.8 ** -0.5, 0.8 ** -0.5, 0.8]), rtol=1e-12)
    # the increment that stops short of contact is not flagged
    assert first_contact(rve.centres, rve.radii, rve.size, uniaxial(0.85, 1), [MATRIX, RIGID]) is None


def test_no_estimate_without_rigid_particles_an_incompressible_matrix_or_spheres():
    rve = fftmre.lattice("sc", 0.3, 8)
    steps = uniaxial(0.7, 2)
    soft = fftmre.Material(mu=0.5 * CONTACT_CONTRAST * MATRIX.mu)
    assert first_contact(rve.centres, rve.radii, rve.size, steps, [MATRIX, soft]) is None
    compressible = fftmre.Material(mu=1.0e3, kappa=1.0e4)
    assert first_contact(rve.centres, rve.radii, rve.size, steps, [compressible, RIGID]) is None
    lam = fftmre.laminate(0.25, 8)
    assert first_contact(lam.centres, lam.radii, lam.size, steps, [MATRIX, RIGID]) is None


def test_candidate_pairs_find_the_brute_force_minimum():
    """Random polydisperse spheres, random isochoric deformations: the pruned pair list gives the
    same closest ratio as every pair and image, whenever that ratio is below the search reach."""
    rng = np.random.default_rng(3)
    size = np.array([1.0, 1.3, 0.8])
    for trial in range(6):
        centres = rng.random((7, 3)) * size
        radii = rng.uniform(0.03, 0.08, 7)
        A = np.eye(3) + 0.25 * rng.standard_normal((3, 3))
        F = A / np.cbrt(np.linalg.det(A)) if np.linalg.det(A) > 0 else np.eye(3)
        smin = np.linalg.svd(F, compute_uv=False).min()
        reach = 2.0 / smin
        d, s = candidate_pairs(centres, radii, size, reach)
        exact = brute_ratio(centres, radii, size, F)
        got = contact_ratio(d, s, F)
        if exact < 2.0:
            assert got == pytest.approx(exact, rel=1e-12), trial
        else:
            assert got >= 2.0 - 1e-12


def test_estimated_F_is_isochoric_with_the_prescribed_components():
    given = np.array([[False, False, False], [True, False, False], [True, True, True]])
    value = np.zeros((3, 3))
    value[2, 2] = 0.8
    value[2, 0] = 0.1
    F = estimated_F(given, value)
    assert np.linalg.det(F) == pytest.approx(1.0, rel=1e-12)
    assert F[2, 2] == 0.8 and F[2, 0] == 0.1 and F[0, 1] == 0.0 and F[0, 0] == F[1, 1]


def test_solve_warns_up_front_and_names_the_contact_when_it_stops_there():
    rve = fftmre.lattice("sc", 0.3, 8)
    steps = uniaxial(0.8, 1)
    with pytest.warns(ContactWarning, match="contact at increment 1"):
        with pytest.raises(fftmre.ConvergenceError) as err:
            fftmre.solve(rve, [MATRIX, RIGID], steps, max_newton=1, max_cutbacks=0, threads=1)
    msg = str(err.value)
    assert "near-rigid particles into contact at increment 1" in msg
    assert "end the load before increment 1" in msg
    assert err.value.result.n_increments == 0


def test_solve_records_no_contact_when_there_is_none():
    rve = fftmre.lattice("sc", 0.2, 12)
    with warnings.catch_warnings():
        warnings.simplefilter("error", ContactWarning)
        res = fftmre.solve(rve, [MATRIX, RIGID], uniaxial(0.97, 1), threads=1)
    assert res.info["contact_increment"] is None


def test_closest_gap_of_the_sc_lattice_is_the_cell_length_along_the_load_minus_the_diameter():
    from fftmre.microstructure.contact import closest_gap

    rve = fftmre.lattice("sc", 0.2, 8)
    F = np.diag([0.84 ** -0.5, 0.84 ** -0.5, 0.84])
    assert closest_gap(rve.centres, rve.radii, rve.size, F) == pytest.approx(0.84 - 2.0 * rve.radii[0], rel=1e-12)
    assert closest_gap(None, None, rve.size, F) is None


def test_a_failure_after_the_gap_closed_below_a_voxel_says_so(monkeypatch):
    """A solve that stops once the converged Fbar has left less than a voxel between two particles
    (here forced at increment 3, t = 2/3 s of F33 -> 0.92, 0.84, 0.76 at 8^3: 0.92 voxel left after increment 2,
    1.55 after increment 1) names that gap and its remedies rather than only smaller increments."""
    import fftmre.solver.stepping as stepping
    from fftmre.solver.errors import NewtonFailure

    real, calls, fail_at = stepping.newton_solve, [0], [3]

    def failing(*a, **k):
        calls[0] += 1
        # the increment's attempt from its predicted start (with max_cutbacks=0 the stop)
        if calls[0] == fail_at[0]:
            raise NewtonFailure("stagnation", "Newton stagnated (forced)", 1)
        return real(*a, **k)

    monkeypatch.setattr(stepping, "newton_solve", failing)
    rve = fftmre.lattice("sc", 0.2, 8)
    args = (rve, [MATRIX, fftmre.Material(mu=1.0e6)], uniaxial(0.76, 3))
    with pytest.raises(fftmre.ConvergenceError) as err:
        fftmre.solve(*args, max_cutbacks=0, threads=1)
    msg = str(err.value)
    gap = (0.84 - 2.0 * rve.radii[0]) / 0.125
    assert "(t = 0.666667 s) the closest particles" in msg and f"are {gap:.2f} voxel apart" in msg
    assert "end the load earlier or refine the grid. Try smaller increments" in msg
    assert err.value.result.n_increments == 2
    # 1.55 voxels left at the last converged state: no hint on that gap, but the failed attempt would
    # have closed it to 0.92 voxel (from 2.20 at rest), under the two voxels the grid resolves: the
    # stop's cause is the closing gap
    calls[0], fail_at[0] = 0, 2
    with pytest.raises(fftmre.ConvergenceError) as err:
        fftmre.solve(*args, max_cutbacks=0, threads=1)
    msg = str(err.value)
    assert "end the load earlier" not in msg and "; try smaller increments" in msg
    stop = err.value.result.info["stop"]
    assert stop["cause"] == "gap_closing"
    assert stop["gap"]["attempt"]["voxels"] == pytest.approx((0.84 - 2.0 * rve.radii[0]) / 0.125, rel=1e-6)


def test_a_failure_on_particles_closer_than_a_voxel_at_rest_blames_the_geometry(monkeypatch):
    """Two spheres 0.5 voxel apart from the start: the hint says the grid does not resolve the gap
    (a remedy in the geometry), not that the load is closing it."""
    import fftmre.solver.stepping as stepping
    from fftmre.solver.errors import NewtonFailure

    def failing(*a, **k):
        raise NewtonFailure("stagnation", "Newton stagnated (forced)", 1)

    monkeypatch.setattr(stepping, "newton_solve", failing)
    n, r = 16, 0.2
    centres = np.array([[0.5 - r - 0.25 / n, 0.5, 0.5], [0.5 + r + 0.25 / n, 0.5, 0.5]])
    from fftmre.microstructure.voxelize import voxelize_spheres

    rve = fftmre.RVE(voxelize_spheres((n, n, n), (1.0, 1.0, 1.0), centres, np.array([r, r])), centres=centres,
                     radii=np.array([r, r]))
    with pytest.raises(fftmre.ConvergenceError) as err:
        fftmre.solve(rve, [MATRIX, fftmre.Material(mu=1.0e6)], uniaxial(0.9, 1), max_cutbacks=0, threads=1)
    msg = str(err.value)
    assert "0.50 voxel apart at rest" in msg and "min_gap" in msg and "pulled into contact" not in msg

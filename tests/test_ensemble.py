"""Tests of the Monte-Carlo ensemble runner fftmre.ensemble.

Problems are tiny on purpose (8^3 voxels, 3 particles, contrast 10, Fourier discretization, one
3 % compression increment: ~0.1 s a solve); most of the time goes into starting worker processes.
"""
import contextlib
import functools
import math
import os
import warnings

import h5py
import numpy as np
import pytest
from scipy.stats import t as student_t

import fftmre
from fftmre.ensemble import (CONVERGED, CRASHED, FAILED, EnsembleResult, Realisation, default_seeds, ensemble,
                             statistics)

MATERIALS = [fftmre.Material(mu=1.0), fftmre.Material(mu=10.0)]
STEPS = [fftmre.Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, 0.97]], P=[[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]],
                     duration=1.0, increments=1)]
OPTIONS = dict(discretization="fourier", tol=1e-6)
GENERATOR = functools.partial(fftmre.random_spheres, 8, 3, 0.2)
K = 4

# provenance that legitimately differs between runs: timing, host, pid
def _is_provenance(name):
    return name.startswith("run_") or name.endswith("/wall_time")


def h5_contents(path):
    """Every attribute and dataset of an HDF5 file, except run provenance and wall times."""
    out = {}
    with h5py.File(path, "r") as f:
        for k, v in f.attrs.items():
            out[f"/@{k}"] = v

        def visit(name, obj):
            for k, v in obj.attrs.items():
                if not _is_provenance(k):
                    out[f"{name}@{k}"] = v
            if isinstance(obj, h5py.Dataset) and not _is_provenance(name):
                out[name] = obj[()]
        f.visititems(visit)
    return out


def assert_same_contents(a, b):
    ca, cb = h5_contents(a), h5_contents(b)
    assert sorted(ca) == sorted(cb)
    for k in ca:
        va, vb = ca[k], cb[k]
        if isinstance(va, np.ndarray) or isinstance(vb, np.ndarray):
            assert np.array_equal(va, vb, equal_nan=True), k  # bit for bit
        elif isinstance(va, float) and math.isnan(va):
            assert math.isnan(vb), k
        else:
            assert va == vb, k


def run(out=None, **kw):
    kw.setdefault("realisations", K)
    return ensemble(GENERATOR, MATERIALS, STEPS, out=out, solve_options=OPTIONS, **kw)


def flaky_generator(seed):
    """Seed 1: an exception in the generator; seed 2: the worker process dies."""
    if seed == 1:
        raise ValueError("no RVE for seed 1")
    if seed == 2:
        os._exit(3)
    return fftmre.random_spheres(8, 3, 0.2, seed=seed)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted local run of K realisations: (result, file)."""
    path = tmp_path_factory.mktemp("ensemble") / "reference.h5"
    return run(path), path


# ---- no solves ---------------------------------------------------------------------------------

def test_default_seeds_are_deterministic_distinct_and_extendable():
    s4 = default_seeds(4)
    assert s4 == default_seeds(4)
    assert default_seeds(7)[:4] == s4  # growing an ensemble keeps the first seeds: resumable
    assert len(set(default_seeds(100))) == 100
    assert all(0 <= s < 2 ** 63 for s in default_seeds(100))
    assert default_seeds(4, base_seed=1) != s4


def test_statistics_equal_numpy_and_student_t():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(5, 4, 3, 3))
    mean, std, ci = statistics(x)
    half = student_t.ppf(0.975, 4) * np.std(x, axis=0, ddof=1) / math.sqrt(5)
    np.testing.assert_array_equal(mean, np.mean(x, axis=0))
    np.testing.assert_array_equal(std, np.std(x, axis=0, ddof=1))
    np.testing.assert_allclose(ci, np.stack([mean - half, mean + half]), rtol=1e-15, atol=1e-15)
    # one realisation: no spread estimate
    mean1, std1, ci1 = statistics(x[:1])
    np.testing.assert_array_equal(mean1, x[0])
    assert np.all(np.isnan(std1)) and np.all(np.isnan(ci1))


def test_representative_is_closest_in_relative_rms_of_p33():
    base = np.linspace(0.0, -1.0, 4)
    recs = []
    for seed, scale in zip((10, 11, 12, 13), (1.3, 0.98, 0.7, 1.05)):
        P = np.zeros((4, 3, 3))
        P[:, 2, 2] = scale * base
        recs.append(Realisation(seed=seed, index=seed - 10, histories={"P": P}))
    recs.append(Realisation(seed=99, index=4, status=FAILED, reason="stagnation"))
    res = EnsembleResult(recs)
    mean = np.mean([1.3, 0.98, 0.7, 1.05]) * base
    expect = [math.sqrt(np.mean((s * base[1:] - mean[1:]) ** 2)) / math.sqrt(np.mean(mean[1:] ** 2))
              for s in (1.3, 0.98, 0.7, 1.05)]
    np.testing.assert_allclose(res.distance, expect)
    assert res.representative_seed == 11 and res.representative_index == 1
    assert res.histories["P"].shape == (4, 4, 3, 3)  # the failed one is not stacked
    assert res.failures == [(99, FAILED, "stagnation", "")]


def test_bad_arguments_are_refused_before_running(tmp_path):
    with pytest.raises(ValueError, match="distinct"):
        run(seeds=[1, 1], realisations=None)
    with pytest.raises(ValueError, match="threads_per_worker"):
        ensemble(GENERATOR, MATERIALS, STEPS, realisations=1, solve_options={"threads": 2})
    with pytest.raises(TypeError, match="executor"):
        run(executor=object())
    with pytest.raises(fftmre.LoadError, match="prescribed twice"):
        ensemble(GENERATOR, MATERIALS, [fftmre.Step(F=[[1, 0, 0], [0, 1, 0], [0, 0, 0.9]], P=[[0, 0, 0]] * 3)],
                 realisations=1, out=tmp_path / "never.h5")
    assert not (tmp_path / "never.h5").exists()
    with pytest.raises(TypeError, match="picklable"):
        ensemble(GENERATOR, MATERIALS, STEPS, realisations=1, solve_options={"on_increment": (x for x in [])})
    with pytest.raises(ValueError, match="checkpoint_every"):
        run(out=tmp_path / "never.h5", checkpoint_every=-1.0)
    with pytest.raises(ValueError, match="restart"):
        ensemble(GENERATOR, MATERIALS, STEPS, realisations=1, out=tmp_path / "never.h5",
                 solve_options={"restart": {}})
    assert not (tmp_path / "never.h5").exists()


# ---- local process pool ------------------------------------------------------------------------

def test_statistics_equal_numpy_on_the_stored_data(reference):
    res, path = reference
    assert res.status == [CONVERGED] * K
    assert list(res.seeds) == default_seeds(K)
    with h5py.File(path, "r") as f:
        groups = [f["realisations"][f"seed_{s}"] for s in default_seeds(K)]
        P = np.stack([g["histories/P"][()] for g in groups])
        F = np.stack([g["histories/F"][()] for g in groups])
        assert all(g.attrs["status"] == CONVERGED and g.attrs["complete"] for g in groups)
        vf = [g.attrs["volume_fraction"] for g in groups]
        centres = [g["centres"][()] for g in groups]
        names = set(groups[0]["histories"])
    # every numeric history of Result is stored, generically
    assert names == {n for n in fftmre.Result._HISTORY}
    assert P.shape == (K, 2, 3, 3)
    for name, stack in (("P", P), ("F", F)):
        np.testing.assert_array_equal(res.histories[name], stack)
        np.testing.assert_array_equal(res.mean[name], np.mean(stack, axis=0))
        np.testing.assert_array_equal(res.std[name], np.std(stack, axis=0, ddof=1))
        half = student_t.ppf(0.975, K - 1) * np.std(stack, axis=0, ddof=1) / math.sqrt(K)
        np.testing.assert_allclose(res.ci95[name][0], np.mean(stack, axis=0) - half, rtol=1e-14, atol=1e-15)
        np.testing.assert_allclose(res.ci95[name][1], np.mean(stack, axis=0) + half, rtol=1e-14, atol=1e-15)
    # representative: smallest RMS over increments of P33 - mean P33, relative to the mean's RMS
    p33 = P[:, 1:, 2, 2]
    d = np.sqrt(np.mean((p33 - p33.mean(axis=0)) ** 2, axis=1)) / np.sqrt(np.mean(p33.mean(axis=0) ** 2))
    assert res.representative_seed == default_seeds(K)[int(np.argmin(d))]
    np.testing.assert_allclose(res.distance, d, rtol=1e-12)
    assert res.cv() == pytest.approx(np.std(P[:, -1, 2, 2], ddof=1) / abs(np.mean(P[:, -1, 2, 2])))
    # geometry as the generator made it
    rve = GENERATOR(seed=default_seeds(K)[0])
    assert vf[0] == rve.volume_fraction and np.array_equal(centres[0], rve.centres)
    # the loader gives the same thing
    loaded = EnsembleResult.from_file(path)
    assert list(loaded.seeds) == list(res.seeds)
    for name in res.histories:
        np.testing.assert_array_equal(loaded.mean[name], res.mean[name])
    assert loaded.representative_seed == res.representative_seed


def test_resume_gives_the_same_file_as_an_uninterrupted_run(reference, tmp_path):
    _, ref_path = reference
    # grown in two runs: the second one only runs the two new seeds
    # (one process here: fewer start-ups, and the answer must not depend on the process count)
    grown = tmp_path / "grown.h5"
    run(grown, realisations=2, workers=1)
    ran = []
    res = run(grown, on_result=ran.append, workers=1)
    assert len(ran) == 2 and {r.seed for r in ran} == set(default_seeds(4)[2:])
    assert res.status == [CONVERGED] * K
    assert_same_contents(grown, ref_path)

    # the driver dies after the first realisation was written, and again in the middle of writing
    # a group (left without its "complete" mark)
    class Interrupt(Exception):
        pass

    def stop(rec):
        raise Interrupt

    broken = tmp_path / "broken.h5"
    with pytest.raises(Interrupt):
        run(broken, on_result=stop, workers=1)
    with h5py.File(broken, "a") as f:
        assert len(f["realisations"]) == 1
        half = f["realisations"].create_group(f"seed_{default_seeds(K)[3]}")
        half.attrs["seed"] = np.int64(default_seeds(K)[3])
    ran = []
    run(broken, on_result=ran.append, workers=1)
    assert len(ran) == K - 1
    assert_same_contents(broken, ref_path)


def test_a_different_ensemble_is_not_mixed_into_a_file(reference):
    _, path = reference
    with pytest.raises(ValueError, match="different materials"):
        ensemble(GENERATOR, [MATERIALS[0], fftmre.Material(mu=20.0)], STEPS, realisations=K, out=path,
                 solve_options=OPTIONS)


def test_failures_and_worker_death_are_recorded_and_the_others_finish(tmp_path):
    path = tmp_path / "flaky.h5"
    seeds = [0, 1, 2, 3]
    res = ensemble(flaky_generator, MATERIALS, STEPS, seeds=seeds, out=path, solve_options=OPTIONS)
    assert res.status == [CONVERGED, CRASHED, CRASHED, CONVERGED]
    by_seed = {r.seed: r for r in res.realisations}
    assert by_seed[1].reason == "ValueError" and "no RVE for seed 1" in by_seed[1].message
    assert by_seed[2].reason == "worker_died"
    assert list(res.converged_seeds) == [0, 3] and res.histories["P"].shape[0] == 2
    loaded = EnsembleResult.from_file(path)
    assert [(r.seed, r.status, r.reason) for r in loaded.realisations] == \
        [(r.seed, r.status, r.reason) for r in res.realisations]
    # a rerun keeps the recorded failures instead of retrying them
    ran = []
    ensemble(flaky_generator, MATERIALS, STEPS, seeds=seeds, out=path, solve_options=OPTIONS, on_result=ran.append)
    assert ran == []


def test_non_convergence_is_recorded_with_the_reason_and_retried_on_request(tmp_path):
    path = tmp_path / "stuck.h5"
    # one Newton step per attempt cannot reach 1e-12 (max_newton = 0 is refused before solving)
    opts = dict(OPTIONS, max_newton=1, tol=1e-12)
    res = ensemble(GENERATOR, MATERIALS, STEPS, realisations=2, out=path, solve_options=opts, workers=1)
    assert res.status == [FAILED, FAILED]
    assert {r.reason for r in res.realisations} == {"max_iterations"}
    assert res.representative is None and res.histories == {}
    # the converged part (the initial state) is kept
    assert res.realisations[0].histories["P"].shape == (1, 3, 3)
    ran = []
    ensemble(GENERATOR, MATERIALS, STEPS, realisations=2, out=path, solve_options=opts, retry_failed=True,
             on_result=ran.append, workers=1)
    assert len(ran) == 2


def test_a_realisation_over_its_wall_time_budget_is_recorded_and_the_others_finish(tmp_path):
    """solve_options max_wall_time: a slow realisation is recorded (reason wall_time), not waited for."""
    path = tmp_path / "budget.h5"
    res = ensemble(GENERATOR, MATERIALS, STEPS, realisations=2, out=path, workers=1,
                   solve_options=dict(OPTIONS, max_wall_time=1e-6))
    assert res.status == [FAILED, FAILED]
    assert {r.reason for r in res.realisations} == {"wall_time"}
    ok = ensemble(GENERATOR, MATERIALS, STEPS, realisations=2, out=tmp_path / "ok.h5", workers=1,
                  solve_options=dict(OPTIONS, max_wall_time=600.0))
    assert all(s != FAILED for s in ok.status)


# ---- Dask ----------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def dask_cluster():
    pytest.importorskip("distributed")
    import dask
    from distributed import Client, LocalCluster

    # a task whose worker dies is not retried (the crash test stays quick), and a worker holds only
    # the task it runs, so that no innocent task dies with it
    with dask.config.set({"distributed.scheduler.allowed-failures": 0,
                          "distributed.scheduler.worker-saturation": 1.0}):
        cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                               dashboard_address=None)
        client = Client(cluster)
        try:
            yield cluster, client
        finally:
            client.close()
            cluster.close()


def test_dask_is_bit_identical_to_the_local_pool(reference, dask_cluster, tmp_path):
    local, ref_path = reference
    cluster, client = dask_cluster
    on_client = run(tmp_path / "client.h5", executor=client)
    on_address = run(tmp_path / "address.h5", executor=cluster.scheduler_address)
    for res in (on_client, on_address):
        assert list(res.seeds) == list(local.seeds)
        for name in local.histories:
            if name != "wall_time":
                assert np.array_equal(res.histories[name], local.histories[name]), name
        assert res.representative_seed == local.representative_seed
    # it really ran on the cluster's worker processes
    worker_pids = set(client.run(os.getpid).values())
    assert {r.run["pid"] for r in on_client.realisations} <= worker_pids
    assert_same_contents(tmp_path / "client.h5", ref_path)
    assert_same_contents(tmp_path / "address.h5", ref_path)


def test_dask_records_failures_and_worker_death(dask_cluster, tmp_path):
    _, client = dask_cluster
    res = ensemble(flaky_generator, MATERIALS, STEPS, seeds=[0, 1, 2], out=tmp_path / "flaky.h5",
                   solve_options=OPTIONS, executor=client)
    assert res.status[1:] == [CRASHED, CRASHED]
    assert res.realisations[1].reason == "ValueError"
    # the worker death itself; a healthy task queued on the dying worker can be killed or cancelled
    # with it: it is then recorded as crashed with Dask's reason, never lost or left running
    died = ("KilledWorker", "FutureCancelledError", "CancelledError")
    assert res.realisations[2].reason in died
    assert res.status[0] == CONVERGED or res.realisations[0].reason in died


def test_one_family_of_file_formats_and_a_legacy_ensemble_file_resumes(reference, tmp_path):
    """Results and ensembles carry names of one family; a file written under the earlier ensemble
    name is read and resumed as today's (nothing recomputed, the same numbers)."""
    import importlib

    from fftmre import output
    ensemble_module = importlib.import_module("fftmre.ensemble")  # the module, not the function
    assert set(output.FORMATS.values()) == {output.FORMAT, ensemble_module.FORMAT}
    assert all(name.startswith("fftmre-") for name in output.FORMATS.values())
    ref, ref_path = reference
    old = tmp_path / "old.h5"
    old.write_bytes(ref_path.read_bytes())
    with h5py.File(old, "a") as f:
        f.attrs["format"] = "fftmre.ensemble"
    ran = []
    res = run(old, on_result=ran.append, workers=1)
    assert ran == [] and res.status == [CONVERGED] * K
    for name in res.histories:
        np.testing.assert_array_equal(res.mean[name], ref.mean[name])


# ---- the paper's contrast ------------------------------------------------------------------------

REAL_MATERIALS = [m.with_(mu_v=0.0, chi=0.0) for m in fftmre.paper_materials()]   # elastic matrix, no field
REAL_STEPS = [fftmre.Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, 0.99]], P=[[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]],
                          duration=1.0, increments=1)]
# 12^3, 4 spheres, gaps of 0.6 r (1.5 voxel): solvable at the real contrast in a fraction of a second
REAL_GENERATOR = functools.partial(fftmre.random_spheres, 12, 4, 0.15, min_gap=0.6)


def test_real_contrast_ensemble_is_bit_identical_on_the_pool_and_on_dask(dask_cluster, tmp_path):
    """The paper's particle modulus (contrast ~8e7), default discretization and options, so the
    rigid-particle path runs: the same seeds give the same stored bits on both executors."""
    assert REAL_MATERIALS[1].mu / REAL_MATERIALS[0].mu > 7e7
    _, client = dask_cluster
    seeds = default_seeds(3, base_seed=25)
    local = ensemble(REAL_GENERATOR, REAL_MATERIALS, REAL_STEPS, seeds=seeds, out=tmp_path / "pool.h5", workers=2)
    on_dask = ensemble(REAL_GENERATOR, REAL_MATERIALS, REAL_STEPS, seeds=seeds, out=tmp_path / "dask.h5",
                       executor=client)
    assert local.status == [CONVERGED] * 3 and on_dask.status == [CONVERGED] * 3
    p33 = local.histories["P_mech"][:, -1, 2, 2]
    assert np.all(p33 < 0) and len(set(p33.tolist())) == 3          # three different packings, compressed
    worker_pids = set(client.run(os.getpid).values())
    assert {r.run["pid"] for r in on_dask.realisations} <= worker_pids
    assert not {r.run["pid"] for r in local.realisations} & worker_pids
    assert_same_contents(tmp_path / "pool.h5", tmp_path / "dask.h5")


@pytest.mark.parametrize("cv", [0.0, 0.004, 0.01, 0.05, 0.12])
def test_realisations_for_a_one_percent_interval_is_the_smallest_count_that_reaches_it(cv):
    from fftmre.ensemble import realisations_for

    k = realisations_for(cv, rel_halfwidth=0.01)
    half = lambda n: student_t.ppf(0.975, n - 1) * cv / math.sqrt(n)  # noqa: E731
    assert k >= 2 and half(k) <= 0.01
    if k > 2:
        assert half(k - 1) > 0.01
    # more scatter or a tighter interval never needs fewer realisations
    assert realisations_for(2 * cv) >= k and realisations_for(cv, rel_halfwidth=0.005) >= k
    assert math.isnan(realisations_for(math.nan))


def test_a_partial_volume_realisation_counts_its_interface_bins_by_their_fraction():
    from fftmre.ensemble import _describe_rve
    from fftmre.microstructure import AUTO_PARTIAL_VOLUME, partial_volume

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rve = fftmre.random_spheres(16, 6, 0.15, min_gap=0.2, seed=3)
    pv = partial_volume(rve, **AUTO_PARTIAL_VOLUME)
    rec = Realisation(seed=3, index=0)
    _describe_rve(rec, pv.rve)
    assert rec.volume_fraction == pytest.approx(pv.volume_fraction, rel=1e-12)
    assert rec.volume_fraction == pytest.approx(0.15, rel=0.05)  # the continuum fraction, to the bin rounding
    assert np.count_nonzero(pv.rve.phase) / pv.rve.phase.size > rec.volume_fraction + 0.05


_KILL_SCRIPT = '''
import sys, time
import fftmre

def slow_spheres(seed):
    time.sleep(0.4)  # a realisation that takes a while, so that the kill lands mid-run
    return fftmre.random_spheres(8, 3, 0.2, seed=seed)

if __name__ == "__main__":
    steps = [fftmre.Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, 0.97]], P=[[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]],
                         duration=1.0, increments=1)]
    fftmre.ensemble(slow_spheres, [fftmre.Material(mu=1.0), fftmre.Material(mu=10.0)], steps, realisations=8,
                    out=sys.argv[1], workers=1, solve_options=dict(discretization="fourier", tol=1e-6))
'''


def test_a_driver_killed_with_sigkill_resumes_without_redoing_or_corrupting(tmp_path):
    """kill -9 of the driver (and its worker) mid-run: the file opens, the finished realisations are
    kept as they were (not recomputed), and the resumed file equals an uninterrupted run's."""
    import signal
    import subprocess
    import sys
    import time

    script = tmp_path / "slow_ensemble.py"
    script.write_text(_KILL_SCRIPT)
    env = dict(os.environ, NUMBA_NUM_THREADS="1", OMP_NUM_THREADS="1")
    cmd = lambda out: [sys.executable, str(script), str(out)]  # noqa: E731
    killed = tmp_path / "killed.h5"
    proc = subprocess.Popen(cmd(killed), env=env, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    def complete(path):
        try:
            with h5py.File(path, "r", locking=False) as f:
                return {n: int(g.attrs["run_pid"]) for n, g in f["realisations"].items()
                        if g.attrs.get("complete", False)}
        except (OSError, KeyError):
            return {}

    t0 = time.monotonic()
    while len(complete(killed)) < 2 and proc.poll() is None and time.monotonic() - t0 < 300:
        time.sleep(0.05)
    assert proc.poll() is None, "the ensemble finished before it could be killed"
    os.killpg(proc.pid, signal.SIGKILL)  # the driver and its worker, at once
    proc.wait()
    before = complete(killed)
    assert 2 <= len(before) < 8
    subprocess.run(cmd(killed), env=env, check=True, capture_output=True)
    after = complete(killed)
    assert len(after) == 8
    assert all(after[n] == pid for n, pid in before.items())  # kept, not recomputed
    fresh = tmp_path / "fresh.h5"
    subprocess.run(cmd(fresh), env=env, check=True, capture_output=True)
    assert_same_contents(killed, fresh)


# ---- checkpoints of running realisations --------------------------------------------------------

# five viscous increments: a realisation with a middle to interrupt, and a state (Fv) to carry over
LONG_MATERIALS = [fftmre.Material(mu=1.0, mu_v=1.0, eta_v=0.5), fftmre.Material(mu=10.0)]
LONG_STEPS = [fftmre.Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, 0.94]], P=[[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]],
                          duration=1.0, increments=5)]
LONG_SEEDS = default_seeds(2)


def _long_payload():
    from fftmre.ensemble import _serialise, _takes_seed_keyword

    return _serialise((GENERATOR, _takes_seed_keyword(GENERATOR), LONG_MATERIALS, LONG_STEPS,
                       dict(OPTIONS, planner="estimate")))


def _fingerprint_text():
    from fftmre.ensemble import _fingerprint

    return repr(sorted(_fingerprint(GENERATOR, LONG_MATERIALS, LONG_STEPS, dict(OPTIONS, planner="estimate")).items()))


def _same_histories(a, b):
    assert sorted(a.histories) == sorted(b.histories)
    for k in a.histories:
        if k != "wall_time":  # timing, not results
            assert np.array_equal(a.histories[k], b.histories[k]), k


def _interrupt_after(monkeypatch, increment):
    """Make the next solve stop (as a kill would) right after the on_increment of ``increment``."""
    import fftmre.solver

    solve = fftmre.solver.solve

    def interrupted(*args, **kw):
        inner = kw["on_increment"]

        def on_increment(result, k):
            inner(result, k)
            if k == increment:
                raise KeyboardInterrupt
        return solve(*args, **dict(kw, on_increment=on_increment))
    monkeypatch.setattr(fftmre.solver, "solve", interrupted)


@pytest.fixture(scope="module")
def uninterrupted():
    """The first long realisation solved in one go (no checkpoints)."""
    from fftmre.ensemble import _realise

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return _realise(_long_payload(), 0, LONG_SEEDS[0], 1)


def test_an_interrupted_realisation_continues_from_its_checkpoint_bit_for_bit(uninterrupted, tmp_path, monkeypatch):
    from fftmre.ensemble import _realise

    ck = (str(tmp_path / "ck"), 0.0, _fingerprint_text())
    seed = LONG_SEEDS[0]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with monkeypatch.context() as m:
            _interrupt_after(m, 3)
            with pytest.raises(KeyboardInterrupt):
                _realise(_long_payload(), 0, seed, 1, ck)
        path = tmp_path / "ck" / f"seed_{seed}.h5"
        with h5py.File(path, "r") as f:
            assert int(f.attrs["increment"]) == 3 and f["histories/time"].shape == (4,)
            assert any(k.startswith("Fv_") for k in f["restart"])  # the viscous state travels
        resumed = _realise(_long_payload(), 0, seed, 1, ck)
        assert resumed.converged and resumed.run["resumed_after_increment"] == 3
        _same_histories(resumed, uninterrupted)
        # the CPU time counts the checkpointed increments too
        with h5py.File(path, "r") as f:
            assert resumed.run["cpu_time"] > float(f.attrs["cpu_time"])

        # a checkpoint of another ensemble, or an unreadable one, is not used: the seed starts over
        other = (ck[0], 0.0, ck[2].replace("0.94", "0.95"))
        fresh = _realise(_long_payload(), 0, seed, 1, other)
        assert "resumed_after_increment" not in fresh.run
        _same_histories(fresh, uninterrupted)
        path.write_bytes(b"not an HDF5 file")
        fresh = _realise(_long_payload(), 0, seed, 1, ck)
        assert "resumed_after_increment" not in fresh.run


def test_the_pool_resumes_a_checkpointed_realisation_and_discards_its_checkpoint(uninterrupted, tmp_path,
                                                                                 monkeypatch, capsys):
    from fftmre import cli
    from fftmre.ensemble import _realise, checkpoint_directory, running_checkpoints

    def run_long(out, seeds=LONG_SEEDS, **kw):
        return ensemble(GENERATOR, LONG_MATERIALS, LONG_STEPS, seeds=seeds, out=out, solve_options=OPTIONS,
                        workers=1, **kw)

    # both files hold the second seed first; the first is added by a second run
    fresh, out = tmp_path / "fresh.h5", tmp_path / "resumed.h5"
    for path in (fresh, out):
        run_long(path, seeds=LONG_SEEDS[1:], checkpoint_every=0.0)
    run_long(fresh, checkpoint_every=None)
    assert not os.path.exists(checkpoint_directory(fresh))

    # in between, the first realisation of out was killed after increment 2
    ck_dir = checkpoint_directory(out)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with monkeypatch.context() as m:
            _interrupt_after(m, 2)
            with pytest.raises(KeyboardInterrupt):
                _realise(_long_payload(), 0, LONG_SEEDS[0], 1, (ck_dir, 0.0, _fingerprint_text()))
    assert os.listdir(ck_dir) == [f"seed_{LONG_SEEDS[0]}.h5"]
    assert [s_k[:2] for s_k in running_checkpoints(out)] == [(LONG_SEEDS[0], 2)]
    capsys.readouterr()
    assert cli.main(["info", str(out)]) == cli.EXIT_OK
    assert f"seed {LONG_SEEDS[0]}: running or interrupted, checkpoint after increment 2" in capsys.readouterr().out

    res = run_long(out, checkpoint_every=0.0)
    assert res.realisations[0].run["resumed_after_increment"] == 2
    assert "resumed_after_increment" not in res.realisations[1].run
    _same_histories(res.realisations[0], uninterrupted)
    assert_same_contents(out, fresh)
    assert not os.path.exists(ck_dir)  # every realisation is in the file: no checkpoint is left
    assert running_checkpoints(out) == []


_ORPHAN_SCRIPT = '''
import sys
import fftmre

if __name__ == "__main__":
    steps = [fftmre.Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, 0.9]], P=[[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]],
                         duration=1.0, increments=400)]
    import functools
    fftmre.ensemble(functools.partial(fftmre.random_spheres, 8, 3, 0.2), [fftmre.Material(mu=1.0), fftmre.Material(mu=10.0)], steps,
                    realisations=1, out=sys.argv[1], workers=1, checkpoint_every=0.0,
                    solve_options=dict(discretization="fourier", tol=1e-6))
'''


def test_a_worker_whose_driver_was_killed_stops_and_its_checkpoint_is_continued(tmp_path):
    """kill -9 of the driver alone: its pool worker notices at its next increment and exits (it would
    otherwise solve on for nobody); the checkpoint it left is what the rerun continues from."""
    import signal
    import subprocess
    import sys
    import time

    from fftmre.ensemble import running_checkpoints

    script = tmp_path / "orphan.py"
    script.write_text(_ORPHAN_SCRIPT)
    out = tmp_path / "orphan.h5"
    env = dict(os.environ, NUMBA_NUM_THREADS="1", OMP_NUM_THREADS="1")
    driver = subprocess.Popen([sys.executable, str(script), str(out)], env=env, start_new_session=True,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        t0 = time.monotonic()
        while not running_checkpoints(out) and driver.poll() is None and time.monotonic() - t0 < 300:
            time.sleep(0.05)
        assert driver.poll() is None and running_checkpoints(out), "no realisation was running"
        children = subprocess.run(["pgrep", "-P", str(driver.pid)], capture_output=True, text=True).stdout.split()
        assert children
        driver.send_signal(signal.SIGKILL)
        driver.wait()
        t0 = time.monotonic()
        alive = lambda pid: os.path.exists(f"/proc/{pid}") and "zombie" not in _proc_state(pid)  # noqa: E731
        while any(alive(pid) for pid in children) and time.monotonic() - t0 < 60:
            time.sleep(0.1)
        assert not any(alive(pid) for pid in children), "a worker outlived its driver"
    finally:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(driver.pid, signal.SIGKILL)
    (seed, k, _), = running_checkpoints(out)
    assert 0 < k < 400
    res = ensemble(GENERATOR, MATERIALS,
                   [fftmre.Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, 0.9]], P=[[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]],
                                duration=1.0, increments=400)],
                   realisations=1, out=out, workers=1, checkpoint_every=0.0, solve_options=OPTIONS)
    assert res.status == [CONVERGED] and res.realisations[0].run["resumed_after_increment"] >= k
    assert running_checkpoints(out) == []


def _proc_state(pid):
    try:
        with open(f"/proc/{pid}/status") as f:
            return next((line for line in f if line.startswith("State:")), "").lower()
    except OSError:
        return "gone"


def test_joined_histories_keep_the_checkpoint_where_the_continuation_recorded_nothing():
    from fftmre.ensemble import _joined

    before = {"P": np.arange(3.0), "t": np.arange(3.0)}
    out = _joined(before, {"P": np.array([2.0, 3.0]), "t": np.array([]), "new": np.array([7.0])})
    assert np.array_equal(out["P"], [0.0, 1.0, 2.0, 3.0])  # row k once
    assert np.array_equal(out["t"], before["t"])
    assert np.array_equal(out["new"], [7.0])
    assert _joined({}, {"P": np.array([1.0])})["P"][0] == 1.0

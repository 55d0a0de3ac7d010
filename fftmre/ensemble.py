"""Monte-Carlo ensembles of random RVEs: many realisations, one HDF5 file, statistics over them.

:func:`ensemble` draws ``realisations`` RVEs from a seeded generator, solves each one with
:func:`fftmre.solve` on worker processes (a local process pool, or a Dask distributed cluster),
writes every finished realisation to one HDF5 file at once and returns an :class:`EnsembleResult`
with the per-realisation histories and their statistics at every increment.

Design choices, in short:

- **Workers compute, the driver writes.** A worker generates its RVE from the seed (so only the
  seed travels), solves it and returns plain arrays; only the driver process touches the HDF5
  file, and it flushes after every realisation, so a killed run loses at most what was running.
- **Resume by seed.** A realisation is stored in group ``realisations/seed_<seed>``; rerunning
  with the same ``out`` skips every seed already stored. A group is marked complete as the last
  thing written, so one cut short by a crash of the driver is discarded and run again.
- **Long realisations resume mid-load.** A worker writes a checkpoint of its running solve
  (the restart data of :func:`fftmre.solve` and the histories so far) every ``checkpoint_every``
  seconds to ``<out>.checkpoints/seed_<seed>.h5``, replacing the previous one atomically; a
  rerun continues that realisation from it, bit for bit the uninterrupted path. The driver deletes
  the checkpoint once the realisation is in ``out``. Only the worker of a seed touches its file,
  and a worker whose driver is gone (killed) stops at its next increment.
- **Failures are data.** A solve that does not converge (:class:`fftmre.ConvergenceError`), any
  exception in the generator or the solver, and the death of a worker process are recorded with
  the seed and the reason, and the other realisations go on.
- **Bit-identical everywhere.** :func:`fftmre.solve` is deterministic at a fixed thread count, so
  every worker gets the same explicit ``threads``, one BLAS thread (what Dask's nanny sets too)
  and, unless told otherwise, the FFTW ``estimate`` planner, whose plans do not depend on timing.
  The same seeds then give the same bits on the local pool and on Dask.

File layout (all SI units, as in :class:`fftmre.Result`)::

    /                         attrs: format, format_version, fftmre_version, generator, materials,
                              steps, solve_options (text descriptions that must match to resume)
    /realisations/seed_<s>/   attrs: seed, index, status, reason, message, volume_fraction,
                              requested_volume_fraction, n_particles, complete,
                              run_* (host, pid, threads, wall time: provenance, not results)
        histories/<name>      every numeric per-increment history of Result (Result._HISTORY)
        centres (k, 3) m, radii (k,) m, size (3,) m
"""
from __future__ import annotations

import contextlib
import copy
import functools
import inspect
import logging
import math
import multiprocessing
import os
import pickle
import socket
import time
import traceback
from collections import deque
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np

from ._version import __version__
from .options import CONTROL_OPTIONS, validate_options
from .output import FORMATS, canonical_format

__all__ = ["ensemble", "EnsembleResult", "Realisation", "default_seeds", "statistics", "realisations_for",
           "checkpoint_directory", "running_checkpoints",
           "CONVERGED", "FAILED", "CRASHED"]

logger = logging.getLogger("fftmre")

#: status of a realisation whose solve reached the end of the load
CONVERGED = "converged"
#: the solve stopped with :class:`fftmre.ConvergenceError`; ``reason`` is its ``.reason``
FAILED = "failed"
#: an exception in the generator or solver, or the worker process died; ``reason`` names it
CRASHED = "crashed"

FORMAT = FORMATS["ensemble"]  # older files say "fftmre.ensemble" (output.LEGACY_FORMATS)
FORMAT_VERSION = 1

# solve() options that do not change the answer of a converged realisation, only how it is
# reached (fftmre.options): a file may be resumed with other values of these, e.g. a larger
# max_krylov to retry the realisations that stopped at their bound
_NON_PHYSICAL_OPTIONS = CONTROL_OPTIONS

# BLAS libraries thread 1-D dot products above ~1e4 entries, and a threaded sum rounds
# differently; one BLAS thread per worker (Dask's nanny sets the same) keeps results identical
_BLAS_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "VECLIB_MAXIMUM_THREADS",
             "NUMEXPR_NUM_THREADS")

_INT64_MIN, _INT64_MAX = -(2 ** 63), 2 ** 63 - 1

#: default wall seconds between checkpoints of a running realisation: a realisation shorter than
#: this writes none, a long one loses at most this much to an interruption
CHECKPOINT_EVERY = 300.0


def checkpoint_directory(out):
    """Where the workers of the ensemble written to ``out`` keep their running realisations'
    checkpoints: ``<out>.checkpoints/``."""
    return f"{os.fspath(out)}.checkpoints"


def running_checkpoints(out):
    """[(seed, increment, wall s spent)] of the checkpoints of realisations of ``out`` that are
    running or were interrupted (what a rerun continues from), by seed; [] if there are none."""
    import h5py

    found = []
    directory = checkpoint_directory(out)
    for name in sorted(os.listdir(directory)) if os.path.isdir(directory) else []:
        if not (name.startswith("seed_") and name.endswith(".h5")):
            continue
        try:
            with h5py.File(os.path.join(directory, name), "r", locking=False) as f:
                found.append((int(f.attrs["seed"]), int(f.attrs["increment"]), float(f.attrs["wall_time"])))
        except (OSError, KeyError):
            continue
    return sorted(found)


# ------------------------------------------------------------------------------------------------
# seeds
# ------------------------------------------------------------------------------------------------

def default_seeds(realisations, base_seed=0):
    """Deterministic integer seeds for ``realisations`` realisations.

    Seed ``i`` is the first 63 bits of ``np.random.SeedSequence(base_seed).spawn(...)[i]``:
    independent streams, the same for every call, and a prefix of the list for more realisations
    (so an ensemble can be extended and resumed).

    Returns
    -------
    list of int, each in ``[0, 2**63)``.
    """
    k = _check_count(realisations, "realisations")
    children = np.random.SeedSequence(int(base_seed)).spawn(k)
    return [int(c.generate_state(1, np.uint64)[0] >> np.uint64(1)) for c in children]


def _check_count(value, name):
    if isinstance(value, bool) or int(value) != value or int(value) < 1:
        raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    return int(value)


def _check_seeds(seeds, realisations):
    if seeds is None:
        return default_seeds(realisations if realisations is not None else 1)
    out = []
    for s in seeds:
        if isinstance(s, bool) or not isinstance(s, (int, np.integer)):
            raise ValueError(f"seeds must be integers (stored and matched in the HDF5 file), got {s!r}")
        s = int(s)
        if not _INT64_MIN <= s <= _INT64_MAX:
            raise ValueError(f"seed {s} does not fit in a 64-bit signed integer")
        out.append(s)
    if not out:
        raise ValueError("seeds is empty")
    if len(set(out)) != len(out):
        dup = sorted({s for s in out if out.count(s) > 1})
        raise ValueError(f"seeds must be distinct, repeated: {dup}")
    if realisations is not None and _check_count(realisations, "realisations") != len(out):
        raise ValueError(f"realisations={realisations} but {len(out)} seeds were given")
    return out


# ------------------------------------------------------------------------------------------------
# per-realisation record
# ------------------------------------------------------------------------------------------------

@dataclass
class Realisation:
    """One realisation of an ensemble, as stored in the HDF5 file.

    Attributes
    ----------
    seed : int                 seed passed to the generator
    index : int                position in the seeds list of the run that computed it
    status : str               "converged", "failed" (ConvergenceError) or "crashed"
    reason : str               failed: ConvergenceError.reason (a :class:`fftmre.Reason`); crashed: the
                               exception class, or "worker_died"
    message : str              error message or traceback ("" when converged)
    volume_fraction : float    voxelised fraction of non-matrix voxels achieved (NaN if no RVE)
    requested_volume_fraction : float   from the generator's RVE.info (NaN if unknown)
    centres : (k, 3) m, radii : (k,) m, size : (3,) m   particle geometry (empty if none)
    histories : dict name -> array, one row per increment plus the initial state; for a failed
                solve the converged increments only
    run : dict                 provenance: host, pid, threads, wall_time (s), fft backend, ...
    """

    seed: int
    index: int = -1
    status: str = CONVERGED
    reason: str = ""
    message: str = ""
    volume_fraction: float = math.nan
    requested_volume_fraction: float = math.nan
    centres: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    radii: np.ndarray = field(default_factory=lambda: np.zeros(0))
    size: np.ndarray = field(default_factory=lambda: np.full(3, math.nan))
    histories: dict = field(default_factory=dict)
    run: dict = field(default_factory=dict)

    @property
    def converged(self):
        return self.status == CONVERGED

    @property
    def n_particles(self):
        return int(len(self.radii))


def _numeric_histories(result):
    """Every numeric per-increment history of a Result, found through ``Result._HISTORY``.

    Generic on purpose: histories added to Result later (magnetic H, B, b, h, m) are stored
    without touching this module; entries that are not numeric arrays are skipped.
    """
    out = {}
    for name in getattr(type(result), "_HISTORY", ()):
        try:
            arr = np.asarray(getattr(result, name))
        except (AttributeError, ValueError, TypeError):
            continue
        if arr.ndim >= 1 and arr.dtype.kind in "biufc":
            out[name] = np.ascontiguousarray(arr)
    return out


def _realise(payload, index, seed, threads, checkpoint=None):
    """Worker side: generate the RVE of ``seed``, solve it, return a Realisation.

    Never raises for problems of the realisation itself: they become its status, so that a bad
    seed cannot take the others down. ``payload`` is the pickled (generator, materials, steps,
    solve_options), serialised once by the driver. ``checkpoint`` is None or (directory, seconds
    between checkpoints, fingerprint text): the solve continues from a checkpoint of this seed
    found there and writes one as it goes (:class:`_Checkpoints`).
    """
    from .solver import ConvergenceError, solve  # late: keeps this module importable without numba

    t0, c0 = time.perf_counter(), time.process_time()
    rec = Realisation(seed=int(seed), index=int(index))
    rec.run = {"host": socket.gethostname(), "pid": os.getpid(), "threads": int(threads),
               "blas_threads_env": os.environ.get("OPENBLAS_NUM_THREADS", "")}
    result, before, spent = None, {}, (0.0, 0.0)
    try:
        generator, seed_keyword, materials, steps, solve_options = pickle.loads(payload)
        rve = generator(seed=seed) if seed_keyword else generator(seed)
        _describe_rve(rec, rve)
        options = dict(solve_options)
        if checkpoint is not None:
            ck = _Checkpoints(*checkpoint)
            found = ck.load(seed, rve)
            if found is not None:
                options["restart"], before, spent = found
                rec.run["resumed_after_increment"] = int(np.asarray(options["restart"]["increment"]))
            options["on_increment"] = ck.writer(seed, rve, before, spent, t0, c0, options.get("on_increment"))
        options["on_increment"] = _stop_if_orphaned(options.get("on_increment"))
        result = solve(rve, materials, steps, threads=threads, **options)
        rec.status = CONVERGED
    except ConvergenceError as exc:
        rec.status, rec.reason, rec.message = FAILED, exc.reason or "convergence", str(exc)
        result = exc.result
    except Exception as exc:  # anything else the generator or solver raised
        rec.status, rec.reason = CRASHED, type(exc).__name__
        rec.message = "".join(traceback.format_exception(exc))
    if result is not None:
        rec.histories = _joined(before, _numeric_histories(result))
        info = getattr(result, "info", {}) or {}
        rec.run["fft_backend"] = str(info.get("fft_backend", ""))
        # set-up (grid, FFT plans, model) apart from the increments: throughput studies report
        # the one-off cost separately from the per-increment solve time
        for key in ("setup_time", "plan_time"):
            if key in info:
                rec.run[key] = float(info[key])
    # wall and CPU seconds of this worker process on this realisation (a worker runs one at a
    # time), plus those of the increments a checkpoint brought from earlier runs
    rec.run["wall_time"] = spent[0] + time.perf_counter() - t0
    rec.run["cpu_time"] = spent[1] + time.process_time() - c0
    return rec


def _stop_if_orphaned(chained):
    """An ``on_increment`` callback that ends this worker process once the process that started it
    is gone (a driver killed with SIGTERM or SIGKILL cannot stop its pool): nobody would record the
    realisation, and a rerun's worker may be continuing the same checkpoint. In the process that
    runs the ensemble itself (no multiprocessing parent) it is ``chained`` unchanged."""
    parent = multiprocessing.parent_process()
    if parent is None:
        return chained

    def on_increment(result, k):
        if not parent.is_alive():
            logger.warning("fftmre.ensemble: the driver of this worker (pid %s) is gone; stopping after "
                           "increment %d", parent.pid, k)
            os._exit(1)
        if chained is not None:
            chained(result, k)

    return on_increment


def _joined(before, after):
    """The histories of a realisation continued from a checkpoint: the checkpoint's rows 0..k and
    the continuation's rows after its first (which is increment k again)."""
    if not before:
        return after
    out = {}
    for name, rows in after.items():
        old = before.get(name)
        if old is None or not len(old):
            out[name] = rows
        elif not len(rows):  # a continuation that recorded nothing keeps what the checkpoint holds
            out[name] = old
        else:
            out[name] = np.ascontiguousarray(np.concatenate([old, rows[1:]]))
    return out


class _Checkpoints:
    """Checkpoints of running realisations, one HDF5 file per seed in ``directory``.

    A file holds ``/restart`` (:meth:`fftmre.Result.checkpoint`), ``/histories`` (rows 0..k of
    the realisation) and attributes: the ensemble's fingerprint, the seed, a digest of the phase
    map, k, and the wall and CPU seconds spent up to k. It is written to a temporary name and
    renamed over the previous one, so a worker killed while writing leaves the last good one.
    """

    FORMAT = "fftmre.realisation-checkpoint"

    def __init__(self, directory, every, fingerprint):
        self.directory, self.every, self.fingerprint = str(directory), float(every), str(fingerprint)

    def path(self, seed):
        return os.path.join(self.directory, f"{_group_name(seed)}.h5")

    @staticmethod
    def _digest(rve):
        import hashlib

        phase = np.ascontiguousarray(getattr(rve, "phase", rve))
        return hashlib.sha1(phase.tobytes() + str(phase.shape).encode()).hexdigest()

    def load(self, seed, rve):
        """(restart dict, histories, (wall s, CPU s) spent) of a matching checkpoint, else None."""
        import h5py

        path = self.path(seed)
        if not os.path.exists(path):
            return None
        try:
            with h5py.File(path, "r", locking=False) as f:
                a = f.attrs
                if (a.get("format") != self.FORMAT or a.get("fingerprint") != self.fingerprint
                        or int(a.get("seed", -1)) != int(seed) or a.get("phase_digest") != self._digest(rve)):
                    logger.warning("fftmre.ensemble: %s is a checkpoint of another realisation or ensemble; "
                                   "seed %d starts from the beginning", path, seed)
                    return None
                restart = {k: d[()] for k, d in f["restart"].items()}
                histories = {k: d[()] for k, d in f["histories"].items()}
                spent = (float(a["wall_time"]), float(a["cpu_time"]))
        except (OSError, KeyError) as exc:
            logger.warning("fftmre.ensemble: cannot read the checkpoint %s (%s); seed %d starts from the "
                           "beginning", path, exc, seed)
            return None
        logger.info("fftmre.ensemble: seed %d continues after increment %d from %s", seed,
                    int(np.asarray(restart["increment"])), path)
        return restart, histories, spent

    def writer(self, seed, rve, before, spent, t0, c0, chained=None):
        """An ``on_increment`` callback of :func:`fftmre.solve` that checkpoints every ``every`` s."""
        last = [time.perf_counter()]
        digest = self._digest(rve)

        def on_increment(result, k):
            if chained is not None:
                chained(result, k)
            now = time.perf_counter()
            if now - last[0] < self.every:
                return
            state = result.checkpoint()
            if int(np.asarray(state["increment"])) >= int(np.asarray(state["n_total"])):
                return  # the last increment: the realisation is about to be returned whole
            self.save(seed, state, _joined(before, _numeric_histories(result)), digest,
                      spent[0] + now - t0, spent[1] + time.process_time() - c0)
            last[0] = time.perf_counter()

        return on_increment

    def save(self, seed, state, histories, digest, wall, cpu):
        import h5py

        path = self.path(seed)
        tmp = f"{path}.{os.getpid()}.tmp"
        try:
            os.makedirs(self.directory, exist_ok=True)
            with h5py.File(tmp, "w") as f:
                f.attrs.update(format=self.FORMAT, fingerprint=self.fingerprint, seed=np.int64(seed),
                               phase_digest=digest, increment=np.int64(np.asarray(state["increment"])),
                               wall_time=float(wall), cpu_time=float(cpu), fftmre_version=__version__)
                r = f.create_group("restart")
                for key, value in state.items():
                    arr = np.asarray(value)
                    if arr.dtype != object:
                        r.create_dataset(key, data=arr)
                h = f.create_group("histories")
                for key, value in histories.items():
                    h.create_dataset(key, data=value)
            os.replace(tmp, path)
        except OSError as exc:  # e.g. a worker without the driver's file system: run on, unprotected
            logger.warning("fftmre.ensemble: cannot write the checkpoint %s (%s); seed %d runs on without one",
                           path, exc, seed)
            with contextlib.suppress(OSError):
                os.remove(tmp)

    def discard(self, seed):
        with contextlib.suppress(OSError):
            os.remove(self.path(seed))


def _describe_rve(rec, rve):
    from .microstructure.partial_volume import represented_fraction

    info = getattr(rve, "info", {}) or {}
    # interface bins of a partial-volume map count with their fraction, not as whole particles
    rec.volume_fraction = represented_fraction(rve)
    rec.requested_volume_fraction = float(info.get("requested_volume_fraction", math.nan))
    rec.centres = np.asarray(getattr(rve, "centres", np.zeros((0, 3))), dtype=float).reshape(-1, 3)
    rec.radii = np.asarray(getattr(rve, "radii", np.zeros(0)), dtype=float).reshape(-1)
    rec.size = np.asarray(getattr(rve, "size", (math.nan,) * 3), dtype=float).reshape(3)


def _crash_record(index, seed, reason, message):
    return Realisation(seed=int(seed), index=int(index), status=CRASHED, reason=reason, message=message,
                       run={"host": socket.gethostname(), "pid": os.getpid()})


# ------------------------------------------------------------------------------------------------
# statistics
# ------------------------------------------------------------------------------------------------

def statistics(stack, confidence=0.95):
    """Mean, sample standard deviation and confidence interval of the mean over axis 0.

    Parameters
    ----------
    stack : (K, ...) array, one entry per realisation
    confidence : two-sided level of the interval (0.95: the 95 % interval)

    Returns
    -------
    mean, std, ci : arrays of shape ``stack.shape[1:]`` (``ci``: ``(2,) + shape``, low and high).
    ``std`` uses ddof=1; the interval is ``mean -+ t_{(1+confidence)/2, K-1} std / sqrt(K)``
    (Student t: K is small for expensive realisations). With K = 1 std and ci are NaN.
    """
    from scipy.stats import t as student_t

    x = np.asarray(stack, dtype=float)
    k = x.shape[0]
    if k == 0:
        nan = np.full(x.shape[1:], math.nan)
        return nan, nan.copy(), np.stack([nan, nan])
    mean = x.mean(axis=0)
    if k < 2:
        std = np.full(x.shape[1:], math.nan)
        half = std
    else:
        std = x.std(axis=0, ddof=1)
        half = student_t.ppf(0.5 + 0.5 * confidence, k - 1) * std / math.sqrt(k)
    return mean, std, np.stack([mean - half, mean + half])


def realisations_for(cv, rel_halfwidth=0.01, confidence=0.95, max_realisations=10 ** 7):
    """Realisations needed for a confidence interval of the mean within +- ``rel_halfwidth`` of it.

    The smallest K >= 2 with ``t_{(1+confidence)/2, K-1} cv / sqrt(K) <= rel_halfwidth``, for a
    coefficient of variation ``cv`` (std over |mean|) of one realisation, as estimated from an
    ensemble (the interval of :func:`statistics`). NaN for a NaN cv; 2 for cv = 0.
    """
    from scipy.stats import t as student_t

    cv = abs(float(cv))
    if math.isnan(cv):
        return math.nan
    if rel_halfwidth <= 0:
        raise ValueError(f"rel_halfwidth must be > 0, got {rel_halfwidth}")
    q = 0.5 + 0.5 * confidence

    def ok(k):
        return student_t.ppf(q, k - 1) * cv / math.sqrt(k) <= rel_halfwidth

    # the normal-quantile estimate is a lower bound (t > z); search up from it, then bisect
    z = student_t.ppf(q, 10 ** 9)
    lo = max(2, int((z * cv / rel_halfwidth) ** 2))
    if ok(lo):
        while lo > 2 and ok(lo - 1):
            lo -= 1
        return lo
    hi = lo * 2
    while not ok(hi):
        hi *= 2
        if hi > max_realisations:
            return math.inf
    while hi - lo > 1:
        mid = (lo + hi) // 2
        lo, hi = (lo, mid) if ok(mid) else (mid, hi)
    return hi


def _parse_quantity(quantity):
    if isinstance(quantity, str):
        return quantity, ()
    name, idx = quantity
    if isinstance(idx, (int, np.integer)):
        idx = (int(idx),)
    return str(name), tuple(int(i) for i in idx)


def _closest_to_mean(stack, mean):
    """Relative RMS distance of each realisation's history from the mean history.

    ``d_i = sqrt(mean_t (x_i(t) - m(t))^2) / sqrt(mean_t m(t)^2)`` over increments 1..n (row 0 is
    the shared initial state); absolute RMS if the mean history is identically zero.
    """
    x = np.asarray(stack, dtype=float).reshape(stack.shape[0], stack.shape[1], -1)
    m = np.asarray(mean, dtype=float).reshape(1, stack.shape[1], -1)
    rows = slice(1, None) if x.shape[1] > 1 else slice(None)
    num = np.sqrt(np.mean((x[:, rows] - m[:, rows]) ** 2, axis=(1, 2)))
    den = math.sqrt(float(np.mean(m[:, rows] ** 2)))
    return num / den if den > 0 else num


@dataclass
class EnsembleResult:
    """Histories of every realisation and statistics over the converged ones.

    Attributes
    ----------
    realisations : list of Realisation, in the order of the seeds (all statuses)
    seeds : (K,) int64, status : list of str (K,), volume_fraction : (K,) achieved fractions
    converged : (K,) bool mask
    histories : dict name -> (Kc, n+1, ...) histories stacked over the Kc converged realisations
                (names as in :class:`fftmre.Result`: time s, F, P Pa, P_mech Pa, iterations, ...)
    mean, std : dict name -> (n+1, ...) mean and sample standard deviation (ddof=1) per increment
    ci95 : dict name -> (2, n+1, ...) low and high ends of the 95 % confidence interval of the mean
           (Student t with Kc-1 degrees of freedom)
    representative_quantity : (name, index), e.g. ("P", (2, 2)): the history used to pick
    representative_index : index into ``realisations`` of the converged realisation closest to the
                           mean, ``representative_seed`` its seed, -1 if none converged
    distance : (Kc,) relative RMS distance of each converged history from the mean (see
               :func:`_closest_to_mean`: RMS over increments 1..n of x_i - mean, over RMS of mean)
    path : HDF5 file the ensemble was written to (or None)
    """

    realisations: list
    representative_quantity: tuple = ("P", (2, 2))
    path: str | None = None
    histories: dict = field(default_factory=dict, init=False)
    mean: dict = field(default_factory=dict, init=False)
    std: dict = field(default_factory=dict, init=False)
    ci95: dict = field(default_factory=dict, init=False)
    distance: np.ndarray = field(default=None, init=False)
    representative_index: int = field(default=-1, init=False)
    representative_seed: int | None = field(default=None, init=False)

    def __post_init__(self):
        self.representative_quantity = _parse_quantity(self.representative_quantity)
        good = [r for r in self.realisations if r.converged]
        if good:
            # only histories every converged realisation has, of one length: the same load
            names = [n for n in good[0].histories if all(n in r.histories for r in good)]
            for n in names:
                shapes = {r.histories[n].shape for r in good}
                if len(shapes) != 1:
                    raise ValueError(f"history {n!r} has different shapes across realisations: {shapes}; "
                                     "were they solved under different loads?")
                self.histories[n] = np.stack([r.histories[n] for r in good])
                self.mean[n], self.std[n], self.ci95[n] = statistics(self.histories[n])
        name, idx = self.representative_quantity
        if good and name in self.histories:
            stack = self.histories[name][(slice(None), slice(None)) + idx]
            self.distance = _closest_to_mean(stack, self.mean[name][(slice(None),) + idx])
            best = int(np.argmin(self.distance))
            self.representative_seed = good[best].seed
            self.representative_index = next(i for i, r in enumerate(self.realisations) if r is good[best])
        else:
            self.distance = np.zeros(0)

    # ---- views -------------------------------------------------------------------------------

    @property
    def seeds(self):
        return np.array([r.seed for r in self.realisations], dtype=np.int64)

    @property
    def status(self):
        return [r.status for r in self.realisations]

    @property
    def converged(self):
        return np.array([r.converged for r in self.realisations], dtype=bool)

    @property
    def converged_seeds(self):
        return self.seeds[self.converged]

    @property
    def volume_fraction(self):
        return np.array([r.volume_fraction for r in self.realisations])

    @property
    def failures(self):
        """(seed, status, reason, message) of every realisation that did not converge."""
        return [(r.seed, r.status, r.reason, r.message) for r in self.realisations if not r.converged]

    @property
    def representative(self):
        """The Realisation closest to the mean (None if none converged)."""
        return self.realisations[self.representative_index] if self.representative_index >= 0 else None

    def cv(self, name="P", index=(2, 2), increment=-1):
        """Coefficient of variation std / |mean| over realisations of one history entry (-)."""
        idx = (increment,) + tuple(index)
        return float(self.std[name][idx] / abs(self.mean[name][idx]))

    def __len__(self):
        return len(self.realisations)

    def __repr__(self):
        k = len(self.realisations)
        kc = int(self.converged.sum())
        return (f"<fftmre.EnsembleResult {k} realisations, {kc} converged, representative seed "
                f"{self.representative_seed}>")

    # ---- file ---------------------------------------------------------------------------------

    @classmethod
    def from_file(cls, path, representative=("P", (2, 2))):
        """Load every complete realisation stored in an ensemble HDF5 file (ordered by index, seed).
        Works during a run too (the driver flushes after every realisation): no file lock is taken."""
        import h5py

        with h5py.File(path, "r", locking=False) as f:
            _check_format(f, path)
            recs = [_read_group(g) for g in f["realisations"].values() if g.attrs.get("complete", False)]
        recs.sort(key=lambda r: (r.index, r.seed))
        return cls(recs, representative_quantity=representative, path=str(path))


# ------------------------------------------------------------------------------------------------
# HDF5 (driver only)
# ------------------------------------------------------------------------------------------------

def _group_name(seed):
    return f"seed_{int(seed)}"


def _describe_callable(fn):
    """A description of the generator that is stable across processes (no memory addresses)."""
    if isinstance(fn, functools.partial):
        args = ", ".join([repr(a) for a in fn.args] + [f"{k}={v!r}" for k, v in sorted(fn.keywords.items())])
        return f"partial({_describe_callable(fn.func)}, {args})"
    mod = getattr(fn, "__module__", None) or type(fn).__module__
    name = getattr(fn, "__qualname__", None) or type(fn).__qualname__
    return f"{mod}.{name}"


def _fingerprint(generator, materials, steps, solve_options):
    """Text descriptions of what determines the results; a file is only resumed if they match."""
    physical = {k: v for k, v in solve_options.items() if k not in _NON_PHYSICAL_OPTIONS}
    return {
        "generator": _describe_callable(generator),
        "materials": repr(list(materials)),
        "steps": repr(list(steps) if isinstance(steps, (list, tuple)) else [steps]),
        "solve_options": repr(dict(sorted(physical.items()))),
    }


def _same_physical_options(stored, requested):
    """Whether two stored solve_options texts agree on the options that change the answer: a file
    written while the fingerprint still held tolerances and iteration bounds is the same ensemble."""
    import ast

    try:
        a, b = ast.literal_eval(str(stored)), ast.literal_eval(str(requested))
    except (ValueError, SyntaxError):
        return False
    if not (isinstance(a, dict) and isinstance(b, dict)):
        return False
    physical = lambda d: {k: v for k, v in d.items() if k not in _NON_PHYSICAL_OPTIONS}  # noqa: E731
    return physical(a) == physical(b)


def _check_format(f, path):
    if canonical_format(f.attrs.get("format")) != FORMAT:
        raise ValueError(f"{path} is not an fftmre ensemble file (no format attribute {FORMAT!r})")
    if int(f.attrs.get("format_version", 0)) > FORMAT_VERSION:
        raise ValueError(f"{path} has format version {f.attrs['format_version']}, newer than this fftmre "
                         f"reads ({FORMAT_VERSION})")


def _open_store(path, fingerprint):
    """Open (or create) the ensemble file; check it belongs to the same ensemble; return seeds done.

    Groups without the ``complete`` mark (the driver died while writing them) are deleted.
    """
    import h5py

    f = h5py.File(path, "a")
    try:
        if "realisations" not in f:
            if len(f.keys()) or canonical_format(f.attrs.get("format")) not in (None, FORMAT):
                raise ValueError(f"{path} exists and is not an fftmre ensemble file; choose another out")
            f.attrs["format"] = FORMAT
            f.attrs["format_version"] = FORMAT_VERSION
            f.attrs["fftmre_version"] = __version__
            for k, v in fingerprint.items():
                f.attrs[k] = v
            f.create_group("realisations")
        else:
            _check_format(f, path)
            for k, v in fingerprint.items():
                old = f.attrs.get(k)
                if old != v and not (k == "solve_options" and _same_physical_options(old, v)):
                    raise ValueError(
                        f"{path} holds an ensemble with a different {k}:\n  stored:    {old}\n  requested: {v}\n"
                        "resuming would mix two ensembles; use another out file")
        grp = f["realisations"]
        for name in [n for n, g in grp.items() if not g.attrs.get("complete", False)]:
            del grp[name]
        f.flush()
        return f
    except BaseException:
        f.close()
        raise


def _write_group(f, rec):
    grp = f["realisations"]
    name = _group_name(rec.seed)
    if name in grp:
        del grp[name]
    g = grp.create_group(name)
    g.attrs["seed"] = np.int64(rec.seed)
    g.attrs["index"] = np.int64(rec.index)
    g.attrs["status"] = rec.status
    g.attrs["reason"] = str(rec.reason)
    g.attrs["message"] = rec.message
    g.attrs["volume_fraction"] = float(rec.volume_fraction)
    g.attrs["requested_volume_fraction"] = float(rec.requested_volume_fraction)
    g.attrs["n_particles"] = np.int64(rec.n_particles)
    for k, v in rec.run.items():
        g.attrs[f"run_{k}"] = "" if v is None else v
    g.create_dataset("centres", data=np.asarray(rec.centres, dtype=float).reshape(-1, 3))
    g.create_dataset("radii", data=np.asarray(rec.radii, dtype=float).reshape(-1))
    g.create_dataset("size", data=np.asarray(rec.size, dtype=float).reshape(3))
    h = g.create_group("histories")
    for k, v in rec.histories.items():
        h.create_dataset(k, data=v)
    # written last: a group without it was cut short and is redone on resume
    g.attrs["complete"] = True
    f.flush()


def _as_reason(text):
    """A stored reason as the :class:`fftmre.Reason` it names; an exception class name as it is."""
    from .solver.errors import Reason  # late: keeps this module importable without numba

    return Reason(text) if text in {r.value for r in Reason} else text


def _read_group(g):
    run = {k[4:]: (v.item() if isinstance(v, np.generic) else v) for k, v in g.attrs.items() if k.startswith("run_")}
    return Realisation(
        seed=int(g.attrs["seed"]), index=int(g.attrs["index"]), status=str(g.attrs["status"]),
        reason=_as_reason(str(g.attrs["reason"])), message=str(g.attrs["message"]),
        volume_fraction=float(g.attrs["volume_fraction"]),
        requested_volume_fraction=float(g.attrs["requested_volume_fraction"]),
        centres=g["centres"][()], radii=g["radii"][()], size=g["size"][()],
        histories={k: d[()] for k, d in g["histories"].items()}, run=run)


# ------------------------------------------------------------------------------------------------
# executors
# ------------------------------------------------------------------------------------------------

def _takes_seed_keyword(generator):
    """Whether to call ``generator(seed=s)`` rather than ``generator(s)``.

    By keyword whenever the callable has a parameter named ``seed``: a partial of
    :func:`fftmre.random_spheres` binds n, particles and volume fraction positionally, and a
    positional seed would land on ``min_gap``.
    """
    if not callable(generator):
        raise TypeError(f"generator must be callable as generator(seed) -> RVE, got {generator!r}")
    try:
        params = inspect.signature(generator).parameters
    except (TypeError, ValueError):  # builtins without a signature: positional
        return False
    p = params.get("seed")
    return p is not None and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)


def _serialise(obj):
    """Pickle the payload once; cloudpickle (when installed) also takes lambdas and notebook functions."""
    try:
        import cloudpickle
        dumps = cloudpickle.dumps
    except ImportError:  # plain pickle: module-level functions and partials of them
        dumps = functools.partial(pickle.dumps, protocol=pickle.HIGHEST_PROTOCOL)
    try:
        return dumps(obj)
    except Exception as exc:
        raise TypeError(f"the generator, materials, steps and solve_options must be picklable to reach the "
                        f"worker processes ({exc}); define the generator at module level or use "
                        "functools.partial") from exc


@contextmanager
def _child_environment(variables):
    """Set environment variables that spawned worker processes inherit; restore them afterwards."""
    saved = {k: os.environ.get(k) for k in variables}
    os.environ.update(variables)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _run_local(tasks, payload, threads, workers, emit, checkpoint=None):
    """Run ``tasks`` [(index, seed)] on a local process pool, calling ``emit(record)`` for each.

    At most ``workers`` tasks are in flight, so a dying process takes only those with it. If the
    pool breaks with one task in flight, that task is recorded as crashed; with several, they are
    rerun one at a time (in a fresh pool) until the culprit is the only one running.
    """
    # spawn, not fork: the driver may run threads (numba, FFTW, h5py, dask) that a fork would copy
    # in an undefined state, and fresh processes read the BLAS thread count from the environment
    ctx = multiprocessing.get_context("spawn")
    pending = deque(tasks)
    suspects = deque()
    env = {k: "1" for k in _BLAS_ENV}
    with _child_environment(env):
        while pending or suspects:
            pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx)
            inflight = {}
            victims = []
            broken = False

            def submit(queue):
                task = queue.popleft()
                try:
                    inflight[pool.submit(_realise, payload, task[0], task[1], threads, checkpoint)] = task
                    return True
                except BrokenProcessPool:  # a worker died since the last wait: the task never started
                    queue.appendleft(task)
                    return False

            try:
                while (pending or suspects or inflight) and not (victims or broken):
                    if suspects:
                        if not inflight:
                            broken = not submit(suspects)
                    else:
                        while pending and len(inflight) < workers and not broken:
                            broken = not submit(pending)
                    if inflight:
                        done, _ = wait(list(inflight), return_when=FIRST_COMPLETED)
                        for fut in done:
                            _collect(fut, inflight.pop(fut), victims, emit)
                if victims or broken:
                    # the pool is broken: every task still in flight fails with it
                    wait(list(inflight))
                    for fut, task in inflight.items():
                        _collect(fut, task, victims, emit)
                    inflight.clear()
            except BaseException:
                # the driver is stopping (Ctrl-C, an error in on_result): do not wait minutes for solves
                # nobody will record; these are our own child processes
                for proc in list((getattr(pool, "_processes", None) or {}).values()):
                    proc.terminate()
                raise
            finally:
                pool.shutdown(wait=True, cancel_futures=True)
            if len(victims) == 1:
                index, seed = victims[0]
                emit(_crash_record(index, seed, "worker_died",
                                   "the worker process died while solving this realisation, the only one "
                                   "running in the pool (killed, out of memory, or a crash in compiled "
                                   "code); BrokenProcessPool"))
            elif victims:
                logger.warning("fftmre.ensemble: a worker process died with %d realisations in flight; rerunning "
                               "them one at a time to find the one that kills it", len(victims))
                suspects.extend(sorted(victims))


def _collect(fut, task, victims, emit):
    try:
        rec = fut.result()
    except BrokenProcessPool:
        victims.append(task)
    except Exception as exc:  # e.g. the record could not be sent back
        emit(_crash_record(task[0], task[1], type(exc).__name__, "".join(traceback.format_exception(exc))))
    else:
        emit(rec)


def _is_dask_client(obj):
    return type(obj).__name__ == "Client" and type(obj).__module__.startswith("distributed")


def _run_dask(tasks, payload, threads, executor, emit, checkpoint=None):
    """Run ``tasks`` on a Dask cluster (a Client or a scheduler address), emitting as they finish.

    Dask retries a task whose worker died on another worker and raises ``KilledWorker`` after
    ``distributed.scheduler.allowed-failures`` deaths; that and any other error on the result
    become a crashed record. Start workers with one task slot each (``--nthreads 1``) and give
    ``threads_per_worker`` the cores of a worker, or the FFT threads oversubscribe the machine.
    """
    try:
        from distributed import Client, as_completed
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError("running an ensemble on Dask needs the cluster extra: pip install 'fftmre[cluster]' "
                          "(dask[distributed])") from exc
    own = not _is_dask_client(executor)
    address = getattr(executor, "scheduler_address", executor)  # a LocalCluster or similar: its address
    client = Client(address) if own else executor
    try:
        payload_future = client.scatter(payload, broadcast=True)
        futures = {}
        for index, seed in tasks:
            fut = client.submit(_realise, payload_future, index, seed, threads, checkpoint, pure=False,
                                key=f"fftmre-ensemble-{seed}-{os.getpid()}-{time.time_ns()}")
            futures[fut] = (index, seed)
        for fut in as_completed(list(futures)):
            index, seed = futures.pop(fut)
            try:
                rec = fut.result()
            except Exception as exc:  # KilledWorker, a lost connection, ...
                rec = _crash_record(index, seed, type(exc).__name__, "".join(traceback.format_exception(exc)))
            emit(rec)
            fut.release()
    finally:
        if futures:  # stopped early: do not leave orphan solves on a shared cluster
            client.cancel(list(futures))
        if own:
            client.close()


# ------------------------------------------------------------------------------------------------
# the runner
# ------------------------------------------------------------------------------------------------

def ensemble(generator, materials, steps, realisations=None, seeds=None, executor=None, out=None,
             solve_options=None, threads_per_worker=None, *, workers=None, retry_failed=False,
             representative=("P", (2, 2)), on_result=None, checkpoint_every=CHECKPOINT_EVERY):
    """Solve many random realisations of an RVE and return statistics over them.

    Parameters
    ----------
    generator : callable(seed) -> RVE (or phase map)
        Draws one realisation, e.g. ``functools.partial(fftmre.random_spheres, 32, 20, 0.2)``
        (n voxels per axis, particles, volume fraction); every random choice must come from
        ``seed``. Called as ``generator(seed=s)`` if it has a parameter named ``seed``, else
        ``generator(s)``. It runs on the workers, so it must be picklable (a module-level function or a
        partial of one; with cloudpickle installed, lambdas too).
    materials, steps :
        As for :func:`fftmre.solve` (Pa, s).
    realisations : int, optional
        Number of realisations K (default: ``len(seeds)``, or 1).
    seeds : sequence of int, optional
        One seed per realisation, distinct; default :func:`default_seeds` (K), which for more
        realisations extends the list for fewer, so an ensemble can be grown on the same file.
    executor : None, dask.distributed.Client, cluster or str
        None: a local pool of ``workers`` processes, started with "spawn" (a script must guard
        its top level with ``if __name__ == "__main__":``). A Client, a cluster object with a
        ``scheduler_address`` (e.g. ``LocalCluster``), or a scheduler address such as
        ``"tcp://HOST:PORT"`` (then a Client is opened and closed here): run on Dask, which
        needs ``pip install 'fftmre[cluster]'`` and fftmre installed on the workers.
    out : path, optional
        HDF5 file written by this (driver) process, one group per realisation as it finishes,
        flushed each time. Seeds already stored are skipped (resume); a file holding another
        ensemble (generator, materials, steps, physical solve options) is refused. HDF5 locks
        the file while it is open: read it during a run with ``h5py.File(out, "r", locking=False)``.
    solve_options : dict, optional
        Keyword arguments of :func:`fftmre.solve` (``tol``, ``discretization``, ...). ``threads``
        is set by ``threads_per_worker``; ``planner`` defaults to "estimate" so that FFT plans, and
        so the round-off, are the same on every worker.
    threads_per_worker : int, optional
        FFT and kernel threads of each solve (default 1, on both paths); passed as
        ``solve(threads=...)``. Results are bit-identical between runs with the same value.
        On Dask give each worker process one task slot (``--nthreads 1``) and its cores here.
    workers : int, optional
        Local processes (default: cores // threads_per_worker, at most the number of tasks);
        ignored on Dask.
    retry_failed : bool
        Also rerun stored realisations that failed or crashed (default: keep them as recorded).
    representative : (name, index)
        History and component used to pick the realisation closest to the mean; default
        ``("P", (2, 2))``: the P33 history (Pa).
    on_result : callable(Realisation), optional
        Called by the driver after each realisation has been written (progress reports).
    checkpoint_every : float or None
        Wall seconds between checkpoints of a running realisation (default 300; 0: after every
        increment; None: none), written by its worker to ``<out>.checkpoints/seed_<seed>.h5``
        (the workers must see the driver's file system). A rerun continues an interrupted
        realisation from its checkpoint, bit for bit the uninterrupted result; its ``run``
        provenance then adds ``resumed_after_increment``, and wall and CPU times include the
        checkpointed part. Ignored without ``out``.

    Returns
    -------
    EnsembleResult over the requested seeds, in their order, with the ones found in ``out``.
    Statistics are over the converged realisations; the others are listed in ``.failures``.
    """
    from .grid import default_threads
    from .loading import validate_steps

    if realisations is not None and seeds is None:
        _check_count(realisations, "realisations")
    seeds = _check_seeds(seeds, realisations)
    threads = 1 if threads_per_worker is None else _check_count(threads_per_worker, "threads_per_worker")
    opts = dict(solve_options or {})
    for bad, why in (("threads", "use threads_per_worker"), ("fields", "local fields are not stored"),
                     ("restart", "each realisation restarts from its own checkpoint (checkpoint_every)")):
        if bad in opts:
            raise ValueError(f"solve_options may not contain {bad!r}: {why}")
    opts.setdefault("planner", "estimate")
    steps_list = list(steps) if isinstance(steps, (list, tuple)) else [steps]
    # a malformed load would fail identically in every worker: refuse it here (on copies, as
    # validation fills parsed fields in the Step objects)
    validate_steps(copy.deepcopy(steps_list))
    fingerprint = _fingerprint(generator, materials, steps_list, opts)
    payload = _serialise((generator, _takes_seed_keyword(generator), list(materials), steps_list, opts))
    # a bad option would fail identically in every worker: refuse it here, as solve would
    validate_options(**opts)
    dask_path = executor is not None
    if dask_path and not (isinstance(executor, str) or _is_dask_client(executor)
                          or isinstance(getattr(executor, "scheduler_address", None), str)):
        raise TypeError(f"executor must be None, a dask.distributed.Client, a cluster with a scheduler_address "
                        f"or a scheduler address string, got {type(executor).__name__}")

    if checkpoint_every is not None and not (isinstance(checkpoint_every, (int, float))
                                             and math.isfinite(checkpoint_every) and checkpoint_every >= 0):
        raise ValueError(f"checkpoint_every must be None or seconds >= 0, got {checkpoint_every!r}")
    checkpoints = None
    if out is not None and checkpoint_every is not None:
        checkpoints = _Checkpoints(checkpoint_directory(out), checkpoint_every, repr(sorted(fingerprint.items())))
    records = {}
    wanted = set(seeds)
    store = _open_store(out, fingerprint) if out is not None else None
    try:
        if store is not None:
            for g in store["realisations"].values():
                s = int(g.attrs["seed"])
                if s in wanted:
                    rec = _read_group(g)
                    if rec.converged or not retry_failed:
                        records[s] = rec
        tasks = [(i, s) for i, s in enumerate(seeds) if s not in records]
        if records:
            logger.info("fftmre.ensemble: %d of %d realisations found in %s, %d to run", len(records),
                        len(seeds), out, len(tasks))

        def emit(rec):
            if store is not None:
                _write_group(store, rec)
            if checkpoints is not None:  # the realisation is in out now: its checkpoint has served
                checkpoints.discard(rec.seed)
            records[rec.seed] = rec
            if rec.converged:
                logger.info("fftmre.ensemble: seed %d converged (%.1f s)", rec.seed, rec.run.get("wall_time", 0.0))
            else:
                logger.warning("fftmre.ensemble: seed %d %s: %s", rec.seed, rec.status, rec.reason)
            if on_result is not None:
                on_result(rec)

        ck = None if checkpoints is None else (checkpoints.directory, checkpoints.every, checkpoints.fingerprint)
        if tasks:
            if dask_path:
                _run_dask(tasks, payload, threads, executor, emit, ck)
            else:
                n_proc = workers if workers is not None else max(1, default_threads() // threads)
                n_proc = min(_check_count(n_proc, "workers"), len(tasks))
                _run_local(tasks, payload, threads, n_proc, emit, ck)
    finally:
        if store is not None:
            store.close()
    if checkpoints is not None:
        with contextlib.suppress(OSError):  # only when empty: other seeds' checkpoints stay
            os.rmdir(checkpoints.directory)
    return EnsembleResult([records[s] for s in seeds], representative_quantity=representative,
                          path=None if out is None else str(out))

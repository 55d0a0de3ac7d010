"""Periodic voxel grid and its planned real-to-complex FFTs.

A :class:`Grid` owns the FFT plans of one grid shape. Plans are made once per
number of field components (scalar, vector, tensor) and reused for every
transform; with pyFFTW the planner's wisdom is kept in a cache file so the
(expensive) FFTW_MEASURE planning is paid once per machine and grid.
Without pyFFTW, scipy.fft is used with the same interface.
"""
from __future__ import annotations

import os
import pickle
import threading
import time
import warnings

import numpy as np

try:  # pragma: no cover - exercised by whichever backend is installed
    import pyfftw

    HAVE_PYFFTW = True
except Exception:  # pragma: no cover
    pyfftw = None
    HAVE_PYFFTW = False

import scipy.fft

_WISDOM_LOCK = threading.Lock()
_PLANNERS = {
    "estimate": "FFTW_ESTIMATE",
    "measure": "FFTW_MEASURE",
    "patient": "FFTW_PATIENT",
}


def default_threads() -> int:
    """Number of cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


# Below this many voxels one thread is faster: a parallel region and threaded FFTW lose more to
# synchronisation than they gain (SC 20 %, MINRES iteration, 2 threads over 1: 0.97 (fe) and 0.79
# (fourier) at 32^3, 1.59 and 1.23 at 48^3, 1.68 and 1.14 at 64^3; bench/CORE.md section 4)
PARALLEL_MIN_VOXELS = 48 ** 3


def default_thread_count(n_voxels, available=None) -> int:
    """Threads a solve on ``n_voxels`` uses by default: every core available (``available``, else this
    process's cores) from PARALLEL_MIN_VOXELS on, one below."""
    cores = default_threads() if available is None else int(available)
    return cores if n_voxels >= PARALLEL_MIN_VOXELS else 1


def _wisdom_path() -> str:
    base = os.environ.get("FFTMRE_CACHE", os.path.join(os.path.expanduser("~"), ".cache", "fftmre"))
    return os.path.join(base, "fftw_wisdom.pickle")


def _load_wisdom() -> None:
    path = _wisdom_path()
    if not HAVE_PYFFTW or not os.path.exists(path):
        return
    try:
        with open(path, "rb") as fh:
            pyfftw.import_wisdom(pickle.load(fh))
    except Exception:  # a corrupt cache only costs planning time
        pass


def _save_wisdom() -> None:
    if not HAVE_PYFFTW:
        return
    path = _wisdom_path()
    try:
        os.makedirs(os.path.dirname(path), exist_ok=True)
        tmp = path + f".{os.getpid()}.tmp"
        with open(tmp, "wb") as fh:
            pickle.dump(pyfftw.export_wisdom(), fh)
        os.replace(tmp, path)
    except OSError:  # read-only home: planning is simply repeated next time
        pass


if HAVE_PYFFTW:
    _load_wisdom()


class Grid:
    """A periodic voxel grid of ``shape`` voxels over a cell of physical ``size`` (m).

    Parameters
    ----------
    shape : 3 ints
        Voxels along each axis.
    size : 3 floats
        Edge lengths of the periodic cell (m).
    threads : int, optional
        FFT threads; default all cores of this process for grids of PARALLEL_MIN_VOXELS (48^3) and more, else 1.
    backend : "auto" | "pyfftw" | "scipy"
        FFT library; "auto" uses pyFFTW when importable.
    planner : "estimate" | "measure" | "patient"
        FFTW planner effort (ignored by scipy). Wisdom is cached across runs.
    """

    def __init__(self, shape, size=(1.0, 1.0, 1.0), threads=None, backend="auto", planner=None):
        self.shape = tuple(int(s) for s in shape)
        if len(self.shape) != 3 or min(self.shape) < 2:
            raise ValueError(f"grid shape must be 3 integers >= 2, got {shape}")
        if np.isscalar(size):
            size = (float(size),) * 3
        self.size = tuple(float(s) for s in size)
        if len(self.size) != 3 or min(self.size) <= 0:
            raise ValueError(f"cell size must be 3 positive lengths, got {size}")
        n_vox = int(np.prod(self.shape))
        self.threads = int(threads) if threads else default_thread_count(n_vox)
        if backend == "auto":
            backend = "pyfftw" if HAVE_PYFFTW else "scipy"
        if backend == "pyfftw" and not HAVE_PYFFTW:
            warnings.warn("pyFFTW is not importable; using scipy.fft")
            backend = "scipy"
        if backend not in ("pyfftw", "scipy"):
            raise ValueError(f"unknown FFT backend {backend!r}: use 'auto', 'pyfftw' or 'scipy'")
        self.backend = backend
        planner = planner or os.environ.get("FFTMRE_FFT_PLANNER", "measure")
        if planner not in _PLANNERS:
            raise ValueError(f"unknown planner {planner!r}: use one of {sorted(_PLANNERS)}")
        self.planner = planner
        self.cshape = self.shape[:2] + (self.shape[2] // 2 + 1,)
        self.n_voxels = int(np.prod(self.shape))
        self.voxel_size = tuple(L / n for L, n in zip(self.size, self.shape))
        self.plan_time = 0.0  # seconds spent planning, reported by benchmarks
        self.fft_count = 0
        self._plans = {}

    # -- frequencies -------------------------------------------------------
    def index_frequencies(self):
        """Angular index frequencies k_d = 2 pi m_d / n_d (rad per voxel), broadcastable.

        The last axis holds only the non-negative half (real-to-complex layout).
        Also returns boolean masks of the Nyquist planes of even axes.
        """
        ks, nyq = [], []
        for d, n in enumerate(self.shape):
            m = np.fft.rfftfreq(n) * n if d == 2 else np.fft.fftfreq(n) * n
            k = 2.0 * np.pi * m / n
            sh = [1, 1, 1]
            sh[d] = k.size
            ks.append(k.reshape(sh))
            nyq.append((np.abs(m) == n / 2).reshape(sh) if n % 2 == 0 else np.zeros(sh, bool))
        return ks, nyq

    # -- buffers -----------------------------------------------------------
    def empty_real(self, ncomp=None):
        shape = self.shape if ncomp is None else (ncomp,) + self.shape
        if self.backend == "pyfftw":
            return pyfftw.empty_aligned(shape, dtype=np.float64)
        return np.empty(shape, dtype=np.float64)

    def empty_complex(self, ncomp=None):
        shape = self.cshape if ncomp is None else (ncomp,) + self.cshape
        if self.backend == "pyfftw":
            return pyfftw.empty_aligned(shape, dtype=np.complex128)
        return np.empty(shape, dtype=np.complex128)

    def _plan(self, ncomp):
        plan = self._plans.get(ncomp)
        if plan is None:
            t0 = time.perf_counter()
            a = self.empty_real(ncomp)
            b = self.empty_complex(ncomp)
            axes = (-3, -2, -1)
            effort = _PLANNERS[self.planner]
            with _WISDOM_LOCK:
                # the forward transform keeps its input; the multi-d inverse always destroys its own
                fwd = pyfftw.FFTW(a, b, axes=axes, direction="FFTW_FORWARD", flags=(effort,),
                                  threads=self.threads)
                bwd = pyfftw.FFTW(b, a, axes=axes, direction="FFTW_BACKWARD",
                                  flags=(effort, "FFTW_DESTROY_INPUT"), threads=self.threads)
                _save_wisdom()
            plan = (fwd, bwd)
            self._plans[ncomp] = plan
            self.plan_time += time.perf_counter() - t0
        return plan

    def prepare(self, *ncomps):
        """Make the plans for the given component counts now (to time them apart)."""
        if self.backend == "pyfftw":
            for c in ncomps:
                self._plan(c)

    # -- transforms --------------------------------------------------------
    def rfft(self, x, out=None):
        """Forward transform over the last three axes; ``x`` is (c, n1, n2, n3) or (n1, n2, n3)."""
        scalar = x.ndim == 3
        c = 1 if scalar else x.shape[0]
        self.fft_count += c
        if self.backend == "scipy":
            res = scipy.fft.rfftn(x, axes=(-3, -2, -1), workers=self.threads)
            if out is None:
                return res
            out[...] = res
            return out
        fwd, _ = self._plan(c)
        xin = x.reshape((1,) + self.shape) if scalar else x
        if out is None:
            out = self.empty_complex(None if scalar else c)
        oo = out.reshape((1,) + self.cshape) if scalar else out
        fwd(xin, oo)
        return out

    def irfft(self, xh, out=None):
        """Inverse transform (normalised). The input is destroyed (FFTW multi-d c2r)."""
        scalar = xh.ndim == 3
        c = 1 if scalar else xh.shape[0]
        self.fft_count += c
        if self.backend == "scipy":
            res = scipy.fft.irfftn(xh, s=self.shape, axes=(-3, -2, -1), workers=self.threads)
            if out is None:
                return res
            out[...] = res
            return out
        _, bwd = self._plan(c)
        xin = xh.reshape((1,) + self.cshape) if scalar else xh
        if out is None:
            out = self.empty_real(None if scalar else c)
        oo = out.reshape((1,) + self.shape) if scalar else out
        bwd(xin, oo)
        return out

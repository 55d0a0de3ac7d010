import os
import sys

from hypothesis import settings

# small grids: FFTW_ESTIMATE plans are instant and exact enough for tests
os.environ.setdefault("FFTMRE_FFT_PLANNER", "estimate")

# the test and benchmark registry (bench.cases) lives outside the installed package: the repository
# root must be importable however pytest is started (python -m pytest adds it, a bare pytest does not)
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

# One Hypothesis profile for every test, so that a red run is a reproducible run: examples derived
# from each test alone (derandomize), no example database (a database replays what an earlier run on
# this machine found, which a fresh clone does not have), and the failing example's blob printed
# (paste it into @reproduce_failure to replay it). No deadline: the machines running the suite are
# shared and the first call of a kernel compiles it.
settings.register_profile("fftmre", derandomize=True, database=None, print_blob=True, deadline=None)
settings.load_profile("fftmre")


def _no_local_constants():
    """Hypothesis (6.131 and later) mixes into its draws the literal constants of every non-test module
    of this checkout that is imported at the time (fftmre.cli, fftmre.plots, bench.*, ...). Which of
    them are imported depends on which test files are collected and which tests ran before, so a
    derandomized test drew different examples in `pytest tests/test_cli.py tests/test_kernel_properties.py`
    than alone. An empty pool makes what a test draws a function of the test only. The pool is an
    internal of Hypothesis: when it is not where this looks, nothing is changed (the strategies draw
    from physical ranges either way, so the tests hold whatever is drawn)."""
    try:
        from hypothesis.internal.conjecture import providers
    except ImportError:
        return
    if not (callable(getattr(providers, "_get_local_constants", None)) and hasattr(providers, "Constants")):
        return
    empty = providers.Constants()
    providers._get_local_constants = lambda: empty
    cache = getattr(getattr(providers, "CONSTANTS_CACHE", None), "cache", None)
    if cache is not None:
        cache.clear()


_no_local_constants()

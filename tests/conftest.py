import os
import sys

# small grids: FFTW_ESTIMATE plans are instant and exact enough for tests
os.environ.setdefault("FFTMRE_FFT_PLANNER", "estimate")

# the test and benchmark registry (bench.cases) lives outside the installed package: the repository
# root must be importable however pytest is started (python -m pytest adds it, a bare pytest does not)
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import os

# small grids: FFTW_ESTIMATE plans are instant and exact enough for tests
os.environ.setdefault("FFTMRE_FFT_PLANNER", "estimate")

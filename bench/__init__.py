"""Benchmarks of fftmre (``python -m bench core [--quick]``); see bench/CORE.md."""

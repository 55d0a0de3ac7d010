"""FFT back ends agree and plans are reused."""
import numpy as np
import pytest

from fftmre.grid import HAVE_PYFFTW, Grid


@pytest.mark.skipif(not HAVE_PYFFTW, reason="pyFFTW not installed")
def test_backends_agree_and_plans_are_reused():
    rng = np.random.default_rng(0)
    x = rng.standard_normal((3, 6, 8, 10))
    a = Grid((6, 8, 10), backend="pyfftw", planner="estimate")
    b = Grid((6, 8, 10), backend="scipy")
    xa, xb = a.empty_real(3), b.empty_real(3)
    xa[...] = x
    xb[...] = x
    ha, hb = a.rfft(xa), b.rfft(xb)
    assert np.allclose(ha, hb, atol=1e-12)
    assert np.allclose(ha, np.fft.rfftn(x, axes=(1, 2, 3)))
    assert np.array_equal(xa, x)  # the forward transform keeps its input
    back = a.irfft(ha.copy())
    assert np.allclose(back, x, atol=1e-12)
    plans = dict(a._plans)
    a.rfft(xa)
    assert a._plans == plans and set(plans) == {3}


def test_bad_grid():
    with pytest.raises(ValueError, match="shape"):
        Grid((4, 4))
    with pytest.raises(ValueError, match="size"):
        Grid((4, 4, 4), size=(1, -1, 1))
    with pytest.raises(ValueError, match="backend"):
        Grid((4, 4, 4), backend="cuda")

"""Every ready-made example scene runs: its first increment on a small grid, in CI."""
from pathlib import Path

import numpy as np
import pytest

import fftmre

EXAMPLES = sorted(p for p in (Path(__file__).parent.parent / "examples").glob("*.toml")
                  if not p.stem.endswith("_full"))


class FirstIncrementDone(Exception):
    pass


@pytest.mark.parametrize("path", EXAMPLES, ids=lambda p: p.stem)
def test_example_scene_first_increment(path):
    n = 8 if path.stem.startswith("chain") else 6  # a chain of 3 spheres needs 8 voxels to resolve them
    # a random ensemble at the paper's contrast keeps its own grid: a coarser one closes its particle
    # gaps below a voxel, which rigid particles cannot be solved across (its first realisation runs)
    ensemble = "[ensemble]" in path.read_text()
    scene = fftmre.load_scene(path, overrides={} if ensemble else {"rve.n": n})
    seen = {}

    def stop(result, k, n_total):
        seen["P"] = np.array(result.P[-1])
        seen["F"] = np.array(result.F[-1])
        raise FirstIncrementDone

    with pytest.raises(FirstIncrementDone):
        scene.run(echo=None, progress=stop, max_cutbacks=3)
    assert np.all(np.isfinite(seen["P"])) and np.all(np.isfinite(seen["F"]))
    assert np.linalg.det(seen["F"]) > 0

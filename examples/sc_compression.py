"""Uniaxial compression of a simple-cubic MRE RVE (the reference study's eq. 34, elastic part).

A simple-cubic lattice of iron particles (20 % volume fraction) in the soft
silicone matrix is compressed by 20 % along e3 with stress-free lateral faces.
The default run uses a small grid and caps the particle stiffness at 1e3 times
the matrix's so that it finishes in about a minute on two cores; ``--full`` uses
the paper's particle modulus (contrast 8e7) on a finer grid.

    python examples/sc_compression.py [--n 16] [--contrast 1e3] [--full]
"""
import argparse
import time


import fftmre


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=12, help="voxels per edge (default 12)")
    ap.add_argument("--contrast", type=float, default=1e3, help="particle / matrix shear modulus (default 1e3)")
    ap.add_argument("--increments", type=int, default=4)
    ap.add_argument("--discretization", default="fe", choices=["fe", "fourier"])
    ap.add_argument("--full", action="store_true", help="paper contrast (8e7) on a 32^3 grid")
    args = ap.parse_args(argv)
    matrix, particle = fftmre.paper_materials()
    matrix = matrix.with_(mu_v=0.0)  # elastic response; viscosity is a later feature of the example
    n, contrast = (32, particle.mu / matrix.mu) if args.full else (args.n, args.contrast)
    particle = particle.with_(mu=contrast * matrix.mu)
    rve = fftmre.lattice("sc", 0.2, n)
    steps = [fftmre.Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, 0.8]],
                         P=[[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]], duration=1.0, increments=args.increments)]
    print(f"SC lattice, {n}^3 voxels, particle volume fraction {rve.volume_fraction:.3f} (voxelised), "
          f"stiffness contrast {contrast:.3g}")
    t0 = time.perf_counter()
    res = fftmre.solve(rve, [matrix, particle], steps, discretization=args.discretization, verbose=1)
    print(f"done in {time.perf_counter() - t0:.1f} s")
    print(" F33      P33 (Pa)   Newton  Krylov")
    for F, P, nn, nk in zip(res.F, res.P, res.newton_iterations, res.krylov_iterations):
        print(f"{F[2, 2]:.4f}  {P[2, 2]:9.2f}  {nn:6d}  {nk:6d}")
    lam = res.F[-1][2, 2]
    print(f"matrix alone would carry {matrix.mu * (lam - lam ** -2):.1f} Pa; the particles stiffen it "
          f"{res.P[-1][2, 2] / (matrix.mu * (lam - lam ** -2)):.2f} times")
    return res


if __name__ == "__main__":
    main()

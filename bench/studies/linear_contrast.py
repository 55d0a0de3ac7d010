"""Krylov iterations of one linear Newton solve at F = I versus stiffness contrast.

SC lattice at 20 %, 1 % compression jump (uniaxial mixed control), rtol 1e-8 in the
preconditioner norm, 'fe' discretization. Compares the incompressible saddle point
(MINRES, "mixed"), the augmented-Lagrangian penalty (CG, "penalty") and compressible
matrices (CG) at nu = 0.49 and 0.3, each with the reference medium matched to the matrix.

    python -m bench.studies.linear_contrast [--n 16] [--penalty 50] [--contrasts 1e1 1e2 1e3 1e4 1e6]
                                    [--pressure-block diagonal spectral] [--mixed-only]
"""
import argparse

import numpy as np

import fftmre
from fftmre import Material
from fftmre.discretization import make_discretization
from fftmre.grid import Grid
from fftmre.materials.model import MechanicsModel
from fftmre.preconditioner import MechanicalPreconditioner
from fftmre.solver.increment import CellProblem
from fftmre.solver.krylov import cg, minres


def iterations(rve, disc, mats, mixed, beta, pressure_block="diagonal"):
    model = MechanicsModel(mats, rve.phase, disc.nq, disc.weights, 1.0, penalty=beta)
    inc = model.inc_vox.size > 0
    lam0 = -2.0 / 3.0 if inc else mats[0].kappa - 2.0 / 3.0
    pre = MechanicalPreconditioner(disc, 1.0, model.ref_modulus * model.incompressible_mask,
                                   lam0=lam0, gamma0=beta if inc else 0.0, pressure_block=pressure_block)
    pb = CellProblem(disc, model, pre, mixed=mixed)
    pb.set_control(np.array([[1, 1, 1], [0, 1, 1], [0, 0, 0]], bool), np.zeros((3, 3)))
    pb.evaluate(pb.u, pb.p, np.eye(3))
    jump = np.zeros((3, 3))
    jump[2, 2] = -0.01
    b = -pb.apply(np.zeros(pb.size), dFbar_given=jump)
    _, info = (minres if pb.has_p else cg)(pb.apply, b, pb.apply_preconditioner, rtol=1e-8, maxiter=5000)
    return info.iterations, info.converged


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=16)
    ap.add_argument("--penalty", type=float, default=50.0)
    ap.add_argument("--contrasts", type=float, nargs="+", default=[1e1, 1e2, 1e3, 1e4, 1e6])
    ap.add_argument("--pressure-block", nargs="+", default=["diagonal"], choices=["diagonal", "spectral"])
    ap.add_argument("--mixed-only", action="store_true", help="only the saddle-point (MINRES) case")
    args = ap.parse_args(argv)
    rve = fftmre.lattice("sc", 0.2, args.n)
    disc = make_discretization("fe", Grid((args.n,) * 3, planner="estimate"))
    cases = [("incompressible, mixed (MINRES)", lambda c: [Material(mu=1.0), Material(mu=c)], True),
             ("incompressible, penalty (CG)", lambda c: [Material(mu=1.0), Material(mu=c)], False),
             ("compressible nu=0.49 (CG)", lambda c: [Material(mu=1.0, kappa=50.0), Material(mu=c, kappa=50.0 * c)], False),
             ("compressible nu=0.3 (CG)", lambda c: [Material(mu=1.0, kappa=2.17), Material(mu=c, kappa=2.17 * c)], False)]
    print("| case | " + " | ".join(f"{c:.0e}" for c in args.contrasts) + " |")
    print("|---|" + "---|" * len(args.contrasts))
    if args.mixed_only:
        cases = cases[:1]
    for label, mats, mixed in cases:
        # the pressure block only exists in the saddle point: the CG cases run once
        for pblock in args.pressure_block if mixed else args.pressure_block[:1]:
            row = []
            for c in args.contrasts:
                it, ok = iterations(rve, disc, mats(c), mixed, args.penalty, pblock)
                row.append(f"{it}" + ("" if ok else " (not converged)"))
            name = f"{label}, {pblock} pressure block" if mixed else label
            print(f"| {name} | " + " | ".join(row) + " |", flush=True)


if __name__ == "__main__":
    main()

"""Entry point.

    python -m bench --quick        # the accuracy-versus-time suite, small sizes, then bench/REPORT.md
    python -m bench                # the same, full mode, within a one-hour budget on 2 cores
    python -m bench core [--quick] [--parts ...]
    python -m bench NAME [--quick] [--help]

The suite runs ``bench.goose``, ``bench.timing`` and ``bench.accuracy`` (every part of each) and
then ``bench.report``. It has a wall-clock budget (``--budget`` seconds): each benchmark gets a share
of what is left, a case still running when its share is spent is stopped (recorded as killed at the
budget) and a part not yet started is skipped, keeping the result of an earlier run; the report lists
what this run did (bench/results/suite.json).
"""
import argparse
import importlib
import os
import sys
import time

from . import core

# (benchmark, share of the remaining budget): goose is short, then the timing split and ratios, then
# the accuracy sweeps, which take what is left
SUITE = (("goose", 0.08), ("timing", 0.45), ("accuracy", 1.0))
BUDGET = {"quick": 2400.0, "full": 3480.0}

# benchmarks with their own command line, run as ``python -m bench NAME [options]``: the suite's modules and
# (``studies.``) the one-question studies of bench/studies/, each also ``python -m bench.studies.NAME``
EXTRA = {"magnetic": "magnetic", "ensemble": "ensemble_study", "linear_contrast": "studies.linear_contrast",
         "physics_switch": "studies.physics_switch", "coupling": "studies.coupling", "accuracy": "accuracy", "goose": "goose",
         "timing": "timing", "report": "report", "hard_cases": "hard_cases", "magnetostriction": "studies.magnetostriction",
         "viscous_study": "studies.viscous_study", "partial_volume": "partial_volume",
         "deformed_krylov": "studies.deformed_krylov", "spectrum": "studies.spectrum"}


def run_suite(argv):
    ap = argparse.ArgumentParser(prog="python -m bench", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="small sizes (about half an hour on 2 cores)")
    ap.add_argument("--budget", type=float, default=None,
                    help=f"wall-clock budget in s (default {BUDGET['quick']:.0f} quick, {BUDGET['full']:.0f} full)")
    args = ap.parse_args(argv)
    mode = "quick" if args.quick else "full"
    budget = BUDGET[mode] if args.budget is None else args.budget
    if not budget > 0:
        ap.error(f"--budget must be a positive number of seconds, got {budget}")
    from .accuracy import DEADLINE_ENV, SUITE_LOG
    t0 = time.time()
    data = core.load_json(SUITE_LOG)
    data[mode] = {"mode": mode, "started": time.strftime("%Y-%m-%d %H:%M:%S"), "budget": budget, "parts": []}
    core.store_json(data, SUITE_LOG)
    for i, (name, share) in enumerate(SUITE):
        left = t0 + budget - time.time()
        os.environ[DEADLINE_ENV] = str(time.time() + max(0.0, left) * share)
        print(f"== {name} ({mode}; {max(0.0, left) * share:.0f} s of the {budget:.0f} s budget)", flush=True)
        importlib.import_module(f"bench.{EXTRA[name]}").main(["--quick"] if args.quick else [])
    os.environ.pop(DEADLINE_ENV, None)
    data = core.load_json(SUITE_LOG)
    data[mode]["elapsed"] = time.time() - t0
    core.store_json(data, SUITE_LOG)
    from . import report
    return report.main(["--mode", mode])


def main(argv=None):
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0].startswith("--"):
        return run_suite(argv)
    if argv[0] in ("-h", "--help"):
        print("usage: python -m bench [--quick] [--budget S]   (the accuracy-versus-time suite and its report)\n"
              "       python -m bench core [--quick] [--parts iteration,compile,contrast,memory] "
              "[--sizes 32,64] [--report-only]\n       python -m bench NAME [--quick] [--help]   (NAME: " + ", ".join(EXTRA) + ")")
        return 0
    if argv[0] == "core":
        return core.main(argv[1:])
    if argv[0] == "_worker":
        return core.worker_main(argv[1:])
    if argv[0] in EXTRA:
        return importlib.import_module(f"bench.{EXTRA[argv[0]]}").main(argv[1:])
    print(f"unknown benchmark {argv[0]!r}; available: core, {', '.join(EXTRA)}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())

"""Entry point: ``python -m bench core [--quick] [--parts ...]``."""
import sys

from . import core

# benchmarks with their own command line, run as ``python -m bench NAME [options]``
EXTRA = {"magnetic": "magnetic", "ensemble": "ensemble_study", "linear_contrast": "linear_contrast",
         "physics_switch": "physics_switch", "coupling": "coupling", "accuracy": "accuracy", "goose": "goose",
         "timing": "timing", "report": "report", "hard_cases": "hard_cases", "magnetostriction": "magnetostriction",
         "viscous_study": "viscous_study", "partial_volume": "partial_volume",
         "deformed_krylov": "deformed_krylov"}


def main(argv=None):
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: python -m bench core [--quick] [--parts iteration,compile,contrast,memory] "
              "[--sizes 32,64] [--report-only]\n       python -m bench NAME [--quick] [--help]   (NAME: " + ", ".join(EXTRA) + ")")
        return 0
    if argv[0] == "core":
        return core.main(argv[1:])
    if argv[0] == "_worker":
        return core.worker_main(argv[1:])
    if argv[0] in EXTRA:
        import importlib
        return importlib.import_module(f"bench.{EXTRA[argv[0]]}").main(argv[1:])
    print(f"unknown benchmark {argv[0]!r}; available: core, {', '.join(EXTRA)}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())

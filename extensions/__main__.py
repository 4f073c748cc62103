"""python -m extensions NAME [options]: a study (studies.py); python -m extensions bench [NAME ...]: speed figures."""
import argparse
import sys

import run_all        # first: it pins one BLAS thread before NumPy is imported, as every study and bench assume
import envs
from extensions import bench, studies


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["bench"]:
        return bench.main(argv[1:])
    parser = argparse.ArgumentParser(prog="python -m extensions", description=studies.__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("name", choices=list(studies.STUDIES), help="the study (or 'bench')")
    parser.add_argument("--quick", action="store_true", help="tiny: a smoke run")
    parser.add_argument("--physics", choices=envs.PHYSICS, default=envs.DEFAULT_PHYSICS, help="the world")
    parser.add_argument("--out", help="results folder (default: results/PHYSICS/studies/NAME)")
    parser.add_argument("--workers", type=run_all.positive_int, help="worker processes (default: all cores)")
    parser.add_argument("--fresh", action="store_true", help="delete the study's folder first")
    parser.add_argument("--aggregate", action="store_true", help="only write the report from --out's result files")
    a = parser.parse_args(argv)
    return studies.run_study(a.name, a.quick, a.physics, a.out, a.workers, a.fresh, a.aggregate)


if __name__ == "__main__":
    sys.exit(main())

"""python -m extensions NAME [--quick] [--physics mpe2] [--out DIR] [--workers N] [--fresh] [--aggregate]:
a study;
python -m extensions bench [envs|smawm|baselines|ppo|mpc]: the speed figures."""
import argparse
import sys

import envs
import run_all
from extensions import bench, studies


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["bench"]:
        return bench.main(argv[1:])
    parser = argparse.ArgumentParser(prog="python -m extensions", description=studies.__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("name", choices=list(studies.STUDIES), help="the study (or 'bench')")
    parser.add_argument("--quick", action="store_true", help="tiny: a smoke run")
    parser.add_argument("--physics", choices=envs.PHYSICS, default=envs.DEFAULT_PHYSICS,
                        help="the world (default: paper)")
    parser.add_argument("--out", default=None, help="results folder (default: results/PHYSICS/studies/NAME)")
    parser.add_argument("--workers", type=run_all.positive_int, default=None,
                        help="worker processes (default: all cores)")
    parser.add_argument("--fresh", action="store_true", help="delete the study's folder first")
    parser.add_argument("--aggregate", action="store_true",
                        help="only write the report from the result files in --out (gathered from shards)")
    a = parser.parse_args(argv)
    if a.aggregate:
        out = a.out or studies.study_folder(run_all.default_out(a.physics), a.name)
        print(studies.aggregate_study(a.name, out))
        return 0
    return studies.run_study(a.name, a.quick, a.physics, a.out, a.workers, a.fresh)


if __name__ == "__main__":
    sys.exit(main())

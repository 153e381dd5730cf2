"""Compile time per exported program: a cold plan (nothing cached, `JAXPLAN_CACHE=off`) in a fresh
process per source tree, the first call of each `exported.Exported` program timed (trace, lower,
XLA compile and the call itself; JAX's compile events counted apart). Trees are run one after the
other, in the order given, `--rounds` times alternated: give the baseline tree (e.g. a worktree of
an older commit) beside this one to compare them in one run.

    python benchmarks/compile_programs.py [--trees . /tmp/old] [--task task2] [--solver ipm] [--rounds 1]
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from jaxplan.report import machine  # noqa: E402

CHILD = r"""
import json, sys, time, collections
sys.path.insert(0, sys.argv[1])
from jaxplan import exported as E
from jaxplan._config import compile_seconds
import jax
rec = collections.defaultdict(list)
call = E.Exported.__call__
def timed(self, *args):
    n0 = len(self._calls)
    t0, c0 = time.perf_counter(), compile_seconds()
    out = call(self, *args)
    if len(self._calls) > n0:  # a new program: its first call
        jax.block_until_ready(out)
        rec[self.name].append((time.perf_counter() - t0, compile_seconds() - c0))
    return out
E.Exported.__call__ = timed
from jaxplan.tasks import TaskPlanner
t0 = time.perf_counter()
TaskPlanner(sys.argv[2], solver=sys.argv[3]).plan()
print(json.dumps({"plan": time.perf_counter() - t0, "compile": compile_seconds(), "programs": rec}))
"""


def run_tree(tree: Path, task: str, solver: str) -> dict:
    env = dict(os.environ, JAXPLAN_CACHE="off", JAX_COMPILATION_CACHE_DIR="")
    out = subprocess.run([sys.executable, "-c", CHILD, str(tree), task, solver], env=env, cwd=tree,
                         capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trees", nargs="+", default=["."], help="source trees (each with a jaxplan/ package)")
    ap.add_argument("--task", default="task2")
    ap.add_argument("--solver", default="ipm", choices=["ipm", "ipopt"])
    ap.add_argument("--rounds", type=int, default=1)
    args = ap.parse_args(argv)
    trees = [Path(t).resolve() for t in args.trees]
    for t in trees:
        if not (t / "jaxplan" / "__init__.py").is_file():
            ap.error(f"--trees: {t} has no jaxplan/ package")
    runs = {t: [] for t in trees}
    for _ in range(args.rounds):
        for t in trees:
            runs[t].append(run_tree(t, args.task, args.solver))
    print(f"machine: {machine()}")
    print(f"{args.task}, solver {args.solver}, nothing cached; seconds of each program's first call "
          f"(medians over {args.rounds} round(s), summed over the program's layouts)")
    names = sorted({n for rs in runs.values() for r in rs for n in r["programs"]},
                   key=lambda n: -max(sum(a for a, _ in r["programs"].get(n, [])) for rs in runs.values() for r in rs))
    head = f"{'program':22}" + "".join(f"{t.name[:18]:>20}" for t in trees)
    print(head)

    def med(t, f):
        return statistics.median(f(r) for r in runs[t])

    for n in names:
        cells = []
        for t in trees:
            count = med(t, lambda r: len(r["programs"].get(n, [])))
            cells.append(f"{med(t, lambda r: sum(a for a, _ in r['programs'].get(n, []))):12.1f} ({count:g})")
        print(f"{n:22}" + "".join(f"{c:>20}" for c in cells))
    print(f"{'plan as a whole':22}" + "".join(f"{med(t, lambda r: r['plan']):20.1f}" for t in trees))
    print(f"{'XLA compile events':22}" + "".join(f"{med(t, lambda r: r['compile']):20.1f}" for t in trees))


if __name__ == "__main__":
    main()

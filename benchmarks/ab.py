"""Two versions of jaxplan timed in one run: `benchmarks/run.py` of each source tree, alternated.

Each round runs the old tree's and the new tree's own `benchmarks/run.py` in fresh processes
(PYTHONPATH and working directory set to the tree), one after the other; the table gives per
problem the median over rounds of each version's median warm solve time, and the ratio new/old.
For a refactor that must not be slower: check out the old commit in a worktree, e.g.

    git worktree add /tmp/old <commit>
    python benchmarks/ab.py /tmp/old . [--rounds 3] [--repeats 5] [--solver ipopt ipm] [--tasks task2]
"""

import argparse
import os
import statistics
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from jaxplan.report import machine  # noqa: E402


def run_tree(tree: Path, repeats: int, extra=()) -> dict:
    """{(solver, task, problem): (median ms, iterations, objective)} from one run of the tree's run.py
    (its rows: solver, task, problem, N, M, rows, status, iter, median ms, ..., objective)."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    out = subprocess.run([sys.executable, "benchmarks/run.py", "--repeats", str(repeats), *extra], cwd=tree, env=env,
                         capture_output=True, text=True, check=True).stdout
    rows = {}
    for line in out.splitlines():
        f = line.split()
        if len(f) >= 14 and f[0] in ("ipopt", "ipm") and f[1] in ("task1", "task2") and f[2].startswith("P"):
            rows[(f[0], f[1], f[2])] = (float(f[8]), int(f[7]), float(f[13]))
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("old", type=Path)
    ap.add_argument("new", type=Path)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--solver", nargs="+", default=["ipopt"], choices=["ipopt", "ipm"])
    ap.add_argument("--tasks", nargs="+", default=["task1", "task2"])
    args = ap.parse_args()
    old, new = args.old.resolve(), args.new.resolve()
    extra = ["--solver", *args.solver, "--tasks", *args.tasks]
    runs = {"old": [], "new": []}
    for _ in range(args.rounds):
        runs["old"].append(run_tree(old, args.repeats, extra))
        runs["new"].append(run_tree(new, args.repeats, extra))
    print(f"machine: {machine()}; {args.rounds} rounds × {args.repeats} repeats; old {old}, new {new}")
    print(f"{'solver':<6} {'task':<6} {'problem':<7} {'old ms':>8} {'new ms':>8} {'new/old':>8} {'iter old/new':>13} "
          f"{'same objective':>15}")
    tot = {"old": 0.0, "new": 0.0}
    for key in runs["old"][0]:
        med = {v: statistics.median(r[key][0] for r in runs[v]) for v in runs}
        tot["old"] += med["old"]
        tot["new"] += med["new"]
        (_, it_o, f_o), (_, it_n, f_n) = runs["old"][0][key], runs["new"][0][key]
        print(f"{key[0]:<6} {key[1]:<6} {key[2]:<7} {med['old']:>8.1f} {med['new']:>8.1f} "
              f"{med['new'] / med['old']:>8.2f} "
              f"{f'{it_o}/{it_n}':>13} {str(f_o == f_n):>15}")
    print(f"all problems: old {tot['old']:.1f} ms, new {tot['new']:.1f} ms, new/old {tot['new'] / tot['old']:.3f}")


if __name__ == "__main__":
    main()

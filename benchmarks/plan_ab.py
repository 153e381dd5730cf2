"""All solves of a task's plan, two versions of jaxplan alternated in one process (warm, medians).

The old source tree's `jaxplan/` is copied as the package `jaxplan_old` (beside links to its robot
and scene data), both versions plan the task once (compiling or loading their programs), then
each round replays every posed problem of the plan through `strategies.solve` (IK starts,
known optimum, least-distance steps, the solver, screening: the planner's way), the old version's
round then the new one's. Alternating in one process keeps a machine whose speed drifts from
favouring one side. Prints the machine, per version the median (min–max) of the rounds' totals,
and per problem and sample set (P1b.0 is P1b's first set) the median of its solve times.

    git worktree add /tmp/old <commit>
    python benchmarks/plan_ab.py /tmp/old [--task task2] [--solver ipm] [--rounds 10]
"""

import argparse
import importlib
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from jaxplan.report import machine  # noqa: E402


def load_old(tree: Path, into: Path):
    """The old tree's jaxplan as the package `jaxplan_old` (its data found beside it, as in a tree)."""
    shutil.copytree(tree / "jaxplan", into / "jaxplan_old", ignore=shutil.ignore_patterns("__pycache__"))
    (into / "robot").symlink_to(tree / "robot")
    (into / "experiments").mkdir()
    (into / "experiments" / "scenes").symlink_to(tree / "experiments" / "scenes")
    sys.path.insert(0, str(into))
    return importlib.import_module("jaxplan_old")


def replayer(pkg, task: str, solver: str):
    """(round(): seconds of all solves, per(): {problem.set: ms}) of one version's plan of `task`."""
    tasks = importlib.import_module(pkg.__name__ + ".tasks")
    strategies = importlib.import_module(pkg.__name__ + ".strategies")
    planner = tasks.TaskPlanner(task, solver=solver)
    planner.plan()
    posed = list(planner.posed)

    def per():
        out, seen = {}, {}
        for p in posed:
            k = seen[p.name] = seen.get(p.name, -1) + 1
            t0 = time.perf_counter()
            strategies.solve(planner.policy, planner.solver, p)
            out[f"{p.name}.{k}"] = 1e3 * (time.perf_counter() - t0)
        return out

    return per


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("old", type=Path, help="the old source tree (with jaxplan/, robot/, experiments/scenes/)")
    ap.add_argument("--task", default="task2", choices=["task1", "task2"])
    ap.add_argument("--solver", default="ipm", choices=["ipm", "ipopt"])
    ap.add_argument("--rounds", type=int, default=10)
    args = ap.parse_args(argv)
    old = args.old.resolve()
    if not (old / "jaxplan" / "__init__.py").is_file():
        ap.error(f"old: {old} has no jaxplan/ package")
    if args.rounds < 1:
        ap.error(f"--rounds {args.rounds}: expected >= 1")
    import jaxplan

    with tempfile.TemporaryDirectory() as tmp:
        versions = {"old": replayer(load_old(old, Path(tmp)), args.task, args.solver),
                    "new": replayer(jaxplan, args.task, args.solver)}
        for per in versions.values():  # one warm-up round each
            per()
        totals = {k: [] for k in versions}
        times = {k: {} for k in versions}
        for _ in range(args.rounds):
            for k, per in versions.items():
                out = per()
                totals[k].append(sum(out.values()))
                for name, ms in out.items():
                    times[k].setdefault(name, []).append(ms)
    print(f"machine: {machine()}")
    print(f"{args.task} on {args.solver}, every posed problem through strategies.solve; old = {old}, "
          f"new = {ROOT}; {args.rounds} rounds alternated in one process (ms)")
    for k, v in totals.items():
        print(f"{k}: all solves median {statistics.median(v):.1f} ({min(v):.1f}–{max(v):.1f})")
    print(f"{'problem':<10}{'old':>9}{'new':>9}{'new/old':>9}")
    for name in dict.fromkeys([*times["old"], *times["new"]]):  # a problem one version does not pose: "-"
        a, b = (statistics.median(times[k][name]) if name in times[k] else None for k in ("old", "new"))
        cells = [f"{v:>9.2f}" if v is not None else f"{'-':>9}" for v in (a, b)]
        print(f"{name:<10}{cells[0]}{cells[1]}{b / a if a and b else float('nan'):>9.2f}")


if __name__ == "__main__":
    main()

"""Where a batched sweep's time goes: the JAX backend's stages on the throughput benchmark's cases.

Runs `--cases` of `benchmarks/throughput.py`'s perturbed cases (Task 2's movement 1, columns and
targets ±30 mm) through `sweeps.JaxBackend` in one chunk, `--repeats` times in one process after a
first run that compiles or loads the programs, and times each strategy's calls (`strategies`'
IK starts, hand KKT starts, least-distance steps and solver calls, the solver calls per program
layout by their row count m), the verification and the rows. Prints the machine, per stage the
median over the repeats of its seconds per run (compile seconds apart, which a warm run has none
of), its calls and lanes, and the IPM's lane-iterations per layout; the baseline is the chunk's
whole wall time in the same runs (the rest: posing, the planners' own work). With `--ipopt-cases K`
the IPOPT backend's rate on the first K cases in the same run. `--keep-going` and
`--no-infeasible-options` measure the way before sessions 40 and 41 (every problem of a failed case
planned; a P#b lane without a least-distance start not begun in restoration); `--alternate K` then
runs the chunk K more times each with the defaults and with `--against`'s change, alternated in the
same process (the first of them compiles the change's programs and is not counted), and prints the
median wall time of each (the machine's speed drifts between processes by more than such a
change). `--against infeasible_options=off` (the default): both solvers without their
infeasible_options; `--against FIELD=VALUE`: the planner's IpmConfig (IpmSolver.config_default) with
that field replaced, e.g. `resto_exact_hessian=False`.

    python benchmarks/sweep_stages.py [--cases 64] [--repeats 2] [--ipopt-cases 0] [--keep-going]
                                      [--no-infeasible-options] [--alternate 0] [--against SPEC]
"""

import argparse
import ast
import collections
import dataclasses
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from throughput import perturbed_cases  # noqa: E402

from jaxplan import strategies as S  # noqa: E402
from jaxplan import sweeps as W  # noqa: E402
from jaxplan import verify as V  # noqa: E402
from jaxplan._config import compile_seconds  # noqa: E402
from jaxplan.cli import screen_arg  # noqa: E402
from jaxplan.report import machine  # noqa: E402
from jaxplan.scene import load_scene  # noqa: E402


class Stages:
    """Seconds, compile seconds, calls, lanes and iterations per stage of the current run."""

    def __init__(self):
        self.runs = []
        self.new_run()

    def new_run(self):
        self.now = collections.defaultdict(lambda: [0.0, 0.0, 0, 0, 0])
        self.runs.append(self.now)

    def wrap(self, module, name, label):
        """module.name timed; label(args, output) -> (stage, lanes, iterations)."""
        fn = getattr(module, name)

        def timed(*args, **kwargs):
            t0, c0 = time.perf_counter(), compile_seconds()
            out = fn(*args, **kwargs)
            stage, lanes, iterations = label(args, out)
            e = self.now[stage]
            e[0] += time.perf_counter() - t0
            e[1] += compile_seconds() - c0
            e[2] += 1
            e[3] += lanes
            e[4] += iterations
            return out

        setattr(module, name, timed)


def _solver_stage(args, out):
    jobs = args[1]
    ms = sorted({int(p.layout.m) for p, *_ in jobs})
    return "solver m=" + ",".join(map(str, ms)), len(jobs), sum(int(sol.iterations) for sol, _ in out)


def instrument() -> Stages:
    st = Stages()
    st.wrap(S, "solve_jobs", _solver_stage)
    st.wrap(S, "least_distance_start_many", lambda a, o: ("least-distance steps", len(a[0]), 0))
    st.wrap(S, "ik_start_many", lambda a, o: ("IK starts", len(a[0]), 0))
    st.wrap(S, "hand_start_many", lambda a, o: ("hand KKT starts", len(a[1]), 0))
    st.wrap(S, "known_optimum", lambda a, o: ("known optimum tests", 1, 0))
    st.wrap(V, "verify_plan", lambda a, o: ("verification", 1, 0))
    st.wrap(W, "plan_row", lambda a, o: ("rows", 1, 0))
    return st


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--ipopt-cases", type=int, default=0, help="cases the IPOPT backend runs (0: none)")
    ap.add_argument("--screen", type=screen_arg, default="auto",
                    help="row screening of both backends: auto (each solver's own), a threshold, 0 (none)")
    ap.add_argument("--keep-going", action="store_true",
                    help="plan every problem of a case after one fails (stop_at_failure=False on both backends)")
    ap.add_argument("--no-infeasible-options", action="store_true",
                    help="both solvers without their infeasible_options (no start in restoration)")
    ap.add_argument("--alternate", type=int, default=0,
                    help="then K runs each with the defaults and with --against's change, alternated (medians)")
    ap.add_argument("--against", default="infeasible_options=off",
                    help="what --alternate compares with the defaults: infeasible_options=off, or FIELD=VALUE of "
                         "the planner's IpmConfig (e.g. resto_exact_hessian=False)")
    args = ap.parse_args(argv)
    from jaxplan.ipm import IpmConfig, IpmSolver
    from jaxplan.ipopt import IpoptSolver

    if args.no_infeasible_options:
        IpmSolver.infeasible_options = IpoptSolver.infeasible_options = {}
    defaults = IpmSolver.infeasible_options, IpoptSolver.infeasible_options, IpmSolver.config_default
    name, _, value = args.against.partition("=")
    if args.against == "infeasible_options=off":
        changed = ({}, {}, IpmSolver.config_default)
    elif name in {f.name for f in dataclasses.fields(IpmConfig)}:
        try:
            value = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            ap.error(f"--against {args.against}: expected a Python literal after '=' (True, 1e-3, 256, None)")
        try:
            changed = defaults[:2] + (dataclasses.replace(IpmSolver.config_default, **{name: value}),)
        except (ValueError, TypeError) as err:
            ap.error(f"--against {args.against}: {err}")
    else:
        ap.error(f"--against {args.against!r}: expected infeasible_options=off or FIELD=VALUE of an IpmConfig field")
    if args.cases < 1 or args.repeats < 1 or args.ipopt_cases < 0 or args.alternate < 0:
        ap.error(f"--cases {args.cases}, --repeats {args.repeats}, --ipopt-cases {args.ipopt_cases}, "
                 f"--alternate {args.alternate}: expected cases and repeats >= 1, ipopt-cases and alternate >= 0")
    scene = load_scene("task2")
    target = W.Target(scene, movements=1)
    cases = list(enumerate(perturbed_cases(scene, args.cases)))
    print(f"machine: {machine()}")
    print(f"{args.cases} cases of benchmarks/throughput.py (Task 2 movement 1), JAX backend, one chunk; "
          f"first run compiles or loads, then {args.repeats} warm runs (medians); "
          f"stop_at_failure={not args.keep_going}; infeasible_options {'off' if args.no_infeasible_options else 'on'}")

    def chunk():
        """The rows of one run of the whole chunk on the JAX backend, its wall and compile seconds."""
        t0, c0 = time.perf_counter(), compile_seconds()
        rows = dict(W.JaxBackend(chunk=args.cases, screen=args.screen,
                                 stop_at_failure=not args.keep_going).run(target, cases))
        return rows, (time.perf_counter() - t0, compile_seconds() - c0)

    st = instrument()
    walls, solved = [], []
    for r in range(args.repeats + 1):
        st.new_run()
        rows, run_wall = chunk()
        walls.append(run_wall)
        solved.append(sum(row["status"] == "solved" for row in rows.values()))
        print(f"run {r}: wall {walls[-1][0]:.1f} s, compile {walls[-1][1]:.1f} s, {solved[-1]} solved", flush=True)
    warm = st.runs[2:]  # runs[0] is the empty one before the first run
    wall = statistics.median(w - c for w, c in walls[1:])
    stages = sorted({k for run in warm for k in run}, key=lambda k: -statistics.median(run[k][0] for run in warm))
    print(f"\n{'stage':<28} {'s per run':>9} {'share':>6} {'calls':>6} {'lanes':>6} {'lane-its':>9}")
    total = 0.0
    for k in stages:
        t = statistics.median(run[k][0] - run[k][1] for run in warm)
        total += t
        calls, lanes, its = warm[-1][k][2:]
        print(f"{k:<28} {t:>9.2f} {t / wall:>6.1%} {calls:>6} {lanes:>6} {its if its else '':>9}")
    print(f"{'the rest':<28} {wall - total:>9.2f} {(wall - total) / wall:>6.1%}")
    print(f"{'the whole chunk (baseline)':<28} {wall:>9.2f} {1:>6.0%}   {args.cases / wall:.3f} cases/s")
    if args.ipopt_cases:
        k = min(args.ipopt_cases, args.cases)
        ipopt = W.IpoptBackend(screen=args.screen, stop_at_failure=not args.keep_going)
        dict(ipopt.run(target, cases[:1]))  # compile IPOPT's evaluators
        t0, c0 = time.perf_counter(), compile_seconds()
        dict(ipopt.run(target, cases[:k]))
        print(f"IPOPT backend, the first {k} cases one after another: "
              f"{k / (time.perf_counter() - t0 - compile_seconds() + c0):.3f} cases/s without compilation")
    if args.alternate:
        ways = {"defaults": defaults, args.against: changed}
        alt = {k: [] for k in ways}

        def run(way):
            IpmSolver.infeasible_options, IpoptSolver.infeasible_options, IpmSolver.config_default = ways[way]
            rows, (wall, compiled) = chunk()
            return wall - compiled, compiled, sum(row["status"] == "solved" for row in rows.values())

        print(f"{args.against}, first run (compiles or loads its programs, not counted): "
              f"{run(args.against)[1]:.1f} s of compilation", flush=True)
        for _ in range(args.alternate):
            for way in alt:
                t, _, solved = run(way)
                alt[way].append(t)
                print(f"{way}: {t:.1f} s, {solved} solved", flush=True)
        base, other = (statistics.median(v) for v in alt.values())
        print(f"alternated, medians of {args.alternate}: defaults {base:.2f} s, {args.against} {other:.2f} s per run "
              f"({args.cases / base:.3f} and {args.cases / other:.3f} cases/s)")


if __name__ == "__main__":
    main()

"""Perturbation benchmark: whole plans of Task 1 and Task 2 with their columns and hand targets moved.

Each case moves each hand's column together with its grasp target as one rigid body: a rotation
about the vertical through the column's centre, uniform in ±10°, then a translation uniform in
±30 mm along each world axis (seeded by the case index: the same cases on every run). Success =
every problem solved within tolerance and the plan verified (model checks at 10·N_t samples, true
boxes, hand poses). Rows are appended to OUT/<task>.csv as cases finish (flushed and fsynced); a
rerun resumes. The summary table gives, per task: the success rate, the failure classes (the first
failing problem and its status, or the failing check), the median time per case, the machine.

    python benchmarks/perturb.py [--tasks task1 task2] [--cases 200] [--out benchmarks/perturb]
                                 [--retries 0] [--summary]
    python benchmarks/perturb.py --rerun-failed --retries 3   # the failed cases again, with retries

A failed P#a is also checked for reachability: when the least residual of 240 IK starts within
the joint limits exceeds what its hand rows allow, the failure is "unreachable within the joint
limits" (the perturbed goal itself is infeasible; no solver can meet it).
"""

import argparse
import dataclasses
import collections
import csv
import math
import os
import re
import sys
import time
from pathlib import Path

import numpy as onp

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import jaxplan  # noqa: E402
from jaxplan.report import machine  # noqa: E402
from jaxplan.scene import rigid_move  # noqa: E402
from jaxplan.tasks import TaskPlanner  # noqa: E402
from jaxplan.verify import verify_plan  # noqa: E402

SHIFT_MM, YAW_DEG = 30.0, 10.0
FIELDS = ["case", "task", "success", "failure", "failures", "min_true_distance_mm", "retried",
          "time_s", "moves"]


def case_scene(scene, task_index: int, case: int):
    """The scene of a case and its moves [(object, dx, dy, dz, yaw deg)] per hand."""
    rng = onp.random.default_rng([task_index, case])
    moves = []
    for h in scene.hands:
        d = rng.uniform(-SHIFT_MM, SHIFT_MM, 3)
        yaw = rng.uniform(-YAW_DEG, YAW_DEG)
        scene = rigid_move(scene, [h.object, h.grasp_target], d, math.radians(yaw))
        moves.append((h.object, *d.round(3), round(yaw, 3)))
    return scene, moves


def classify(plan) -> str:
    """The first reason a plan is not a success: a problem (name, status or violated family), or
    the kind of verification check that failed."""
    for r in plan.problems:
        if r.status not in (0, 1):
            return f"{r.name} status {r.status}"
        if r.violated:
            return f"{r.name} tolerance {','.join(sorted(r.violated))}"
    kinds = []
    for f in plan.verification["failures"]:
        if "inside the box" in f:
            kinds.append("true box")
        elif "hand" in f:
            kinds.append("hand pose")
        elif "violated" in f:
            kinds.append("model " + re.sub(r".*: (\w+) violated.*", r"\1", f))
        else:
            kinds.append("other")
    return kinds[0] if kinds else ""


IK_SEED_SETS = 30  # the reachability check: 30 multi-start IK runs, 8 starts each


def least_hand_residuals(program, x0, seed_sets: int = IK_SEED_SETS):
    """(2,) the least scaled IK residual r² per arm (right, left) of a P#a's hand rows over
    `seed_sets` multi-start IK runs within the joint limits: residuals e/√β and axis errors /√δ, so
    that any posture satisfying both hand rows has r² ≤ 2 (clearances ignored)."""
    import jax.numpy as jnp

    from jaxplan import ik
    from jaxplan.robot import arm_slice

    d = program.data
    qref = onp.stack([onp.asarray(d.q_ref)[arm_slice(s)] for s in (0, 1)])
    scales = dict(pos_scale=jnp.sqrt(d.beta)[:, None], ori_scale=jnp.sqrt(d.delta)[:, None])
    best = onp.full(2, onp.inf)
    for seed in range(1, seed_sets + 1):
        _, r = ik.multi_start_ik_jit(d.robot, jnp.asarray(onp.reshape(x0, (2, 7))), jnp.asarray(qref),
                                     d.goal_pos, d.goal_x, d.goal_z, d.d_ho,
                                     jnp.reshape(program.lower, (2, 7)), jnp.reshape(program.upper, (2, 7)),
                                     seed=seed, steps=200, **scales)
        best = onp.minimum(best, onp.asarray(r))
    return best ** 2


def unreachable(planner, name) -> str:
    """For a failed P#a: "" if its hand goals look reachable within the joint limits, else which
    arm's is not: when the least r² of `least_hand_residuals` (IK_SEED_SETS multi-start runs, 240
    starts) exceeds 2, no posture was found that satisfies them (clearances ignored)."""
    b = [x for x in planner.posed if x.name == name][-1]
    best = least_hand_residuals(b.program, b.x0)
    arms = [f"{side} arm, least r² {r:.3g}" for side, r in zip(("right", "left"), best) if r > 2.0]
    return f"{name} unreachable within the joint limits ({'; '.join(arms)})" if arms else ""


def run_case(robot, scene, task_index, case, retries):
    scene, moves = case_scene(scene, task_index, case)
    t0 = time.perf_counter()
    row = {"case": case, "task": scene.name, "moves": repr(moves), "retried": 0}
    try:
        planner = TaskPlanner(scene, robot, retries=retries)
        plan = planner.plan()
        plan = dataclasses.replace(plan, verification=verify_plan(robot, plan))
        ok = plan.all_solved and plan.verification["passed"]
        failure = "" if ok else classify(plan)
        first = next((r for r in plan.problems if not r.success), None)
        if first is not None and first.kind == "P#a":
            failure = unreachable(planner, first.name) or failure
        row.update(success=int(ok), failure=failure,
                   failures=" | ".join(plan.verification["failures"])[:500],
                   min_true_distance_mm=min(s["true_min_distance_mm"] for s in plan.verification["stages"]),
                   retried=sum("retries" in (r.fallback or {}) for r in plan.problems))
    except Exception as err:  # an unreachable goal, say: a failed case, never a crash of the benchmark
        row.update(success=0, failure=f"error {type(err).__name__}", failures=str(err)[:500],
                   min_true_distance_mm="")
    row["time_s"] = round(time.perf_counter() - t0, 3)
    return row


def done_cases(path: Path) -> set:
    if not path.exists():
        return set()
    with open(path, newline="") as f:
        return {int(r["case"]) for r in csv.DictReader(f) if r.get("time_s")}


def rerun_failed(robot, out: Path, task: str, retries: int):
    """Plan the failed cases of OUT/<task>.csv again with `retries` (and the reachability check)
    into OUT/<task>-retries<K>.csv."""
    with open(out / f"{task}.csv", newline="") as f:
        failed = [int(r["case"]) for r in csv.DictReader(f) if not int(r["success"])]
    path = out / f"{task}-retries{retries}.csv"
    done = done_cases(path)
    scene = jaxplan.load_scene(task)
    with open(path, "a", newline="") as f:
        w = csv.DictWriter(f, FIELDS)
        if not done:
            w.writeheader()
        for case in failed:
            if case in done:
                continue
            row = run_case(robot, scene, int(task[-1]), case, retries)
            w.writerow(row)
            f.flush()
            os.fsync(f.fileno())
            print(f"{task} case {case} (retries {retries}): {'ok' if row['success'] else row['failure']} "
                  f"({row['time_s']} s)", flush=True)


def failure_class(text: str) -> str:
    """A failure without its numbers (the least r² of each arm), for counting classes."""
    return re.sub(r", least r² [^;)]*", "", text).replace("; ", ", ")


def summary(out: Path, tasks) -> str:
    lines = [f"machine: {machine()}",
             f"moves: each column with its grasp target, uniform ±{SHIFT_MM:g} mm per axis and "
             f"±{YAW_DEG:g}° about the vertical",
             "task   cases  success  rate %  median s/case  failure classes"]
    for task in tasks:
        path = out / f"{task}.csv"
        if not path.exists():
            continue
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
        n = len(rows)
        ok = sum(int(r["success"]) for r in rows)
        classes = collections.Counter(failure_class(r["failure"]) for r in rows if not int(r["success"]))
        med = float(onp.median([float(r["time_s"]) for r in rows])) if rows else float("nan")
        cls = ", ".join(f"{k} ×{v}" for k, v in classes.most_common()) or "-"
        lines.append(f"{task:<6} {n:>5}  {ok:>7}  {100.0 * ok / max(n, 1):>6.1f}  {med:>13.2f}  {cls}")
        rescued = sum(int(r["success"]) and int(r["retried"]) > 0 for r in rows)
        if rescued:  # a retry runs only after a failure: without retries these cases fail
            lines.append(f"  of which {rescued} needed a retry: without retries {ok - rescued} "
                         f"({100.0 * (ok - rescued) / max(n, 1):.1f} %)")
        unreach = sum(v for c, v in classes.items() if "unreachable" in c)
        if unreach:
            lines.append(f"  {unreach} failed cases have a goal unreachable within the joint limits; among the "
                         f"other {n - unreach}: {100.0 * ok / max(n - unreach, 1):.1f} % solved and verified")
        for retry in sorted(out.glob(f"{task}-retries*.csv")):
            with open(retry, newline="") as f:
                again = list(csv.DictReader(f))
            k = retry.stem.split("retries")[1]
            fixed = sum(int(r["success"]) for r in again)
            classes = collections.Counter(failure_class(r["failure"]) for r in again if not int(r["success"]))
            unreach = sum(v for c, v in classes.items() if "unreachable" in c)
            med = float(onp.median([float(r["time_s"]) for r in again])) if again else float("nan")
            cls = ", ".join(f"{c} ×{v}" for c, v in classes.most_common()) or "-"
            lines.append(f"  the {len(again)} failed cases again with retries={k} (and the reachability check): "
                         f"{fixed} solved, rate {100.0 * (ok + fixed) / max(n, 1):.1f} %; among the cases whose "
                         f"goals are reachable {100.0 * (ok + fixed) / max(n - unreach, 1):.1f} % "
                         f"({n - unreach} cases); median {med:.2f} s/case; left: {cls}")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tasks", nargs="+", default=["task1", "task2"])
    ap.add_argument("--cases", type=int, default=200)
    ap.add_argument("--first", type=int, default=0, help="first case index")
    ap.add_argument("--out", default="benchmarks/perturb")
    ap.add_argument("--retries", type=int, default=0,
                    help="TaskPlanner(retries=K): a failed P#a is solved again from K more IK seed sets")
    ap.add_argument("--summary", action="store_true", help="print the table of what is on disk, run nothing")
    ap.add_argument("--rerun-failed", action="store_true",
                    help="plan the failed cases of OUT/<task>.csv again with --retries into OUT/<task>-retries<K>.csv")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.rerun_failed:
        robot = jaxplan.load_robot("aros")
        for task in args.tasks:
            rerun_failed(robot, out, task, args.retries)
    elif not args.summary:
        robot = jaxplan.load_robot("aros")
        for task in args.tasks:
            scene = jaxplan.load_scene(task)
            ti = int(task[-1]) if task[-1].isdigit() else 0
            path = out / f"{task}.csv"
            done = done_cases(path)
            new = not path.exists()
            with open(path, "a", newline="") as f:
                w = csv.DictWriter(f, FIELDS)
                if new:
                    w.writeheader()
                for case in range(args.first, args.first + args.cases):
                    if case in done:
                        continue
                    row = run_case(robot, scene, ti, case, args.retries)
                    w.writerow(row)
                    f.flush()
                    os.fsync(f.fileno())
                    print(f"{task} case {case}: {'ok' if row['success'] else row['failure']} "
                          f"({row['time_s']} s)", flush=True)
    print(summary(out, args.tasks))


if __name__ == "__main__":
    main()

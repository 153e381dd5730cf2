"""The `jaxplan` command line: forward kinematics, scene export, planning, metrics, sweeps."""

import argparse
import json
import sys
import time
import zipfile
from pathlib import Path

import numpy as onp

from ._config import compile_seconds, compiled_programs

START = time.perf_counter()  # when this module was loaded (jaxplan and jax are imported by then)


def _fk(args) -> int:
    import jaxplan
    from jaxplan.kinematics import posture_points
    from jaxplan.robot import SIDES, check_posture

    robot = jaxplan.load_robot(args.robot)
    if args.q:
        if len(args.q) != 22:
            print(f"jaxplan fk: expected 22 joint angles in rad (got {len(args.q)})", file=sys.stderr)
            return 2
        q = check_posture(args.q, name="posture")
    else:
        q = onp.asarray(robot.q_home)
    out = {}
    for side, pts in zip(SIDES, posture_points(robot, q)):
        R = onp.asarray(pts.R_hand)
        out[side] = {
            **{k: onp.asarray(getattr(pts, k)).tolist() for k in ("shoulder", "elbow", "wrist", "hand")},
            "axes": {a: R[:, i].tolist() for i, a in enumerate("xyz")},
        }
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    what = "home posture" if not args.q else "given posture"
    print(f"Forward kinematics of {robot.name} at the {what} (positions mm, world frame)")
    for side, d in out.items():
        print(f"  {side} arm")
        for k in ("shoulder", "elbow", "wrist", "hand"):
            print(f"    {k:<9}" + "".join(f"{v:10.1f}" for v in d[k]))
        for a, v in d["axes"].items():
            print(f"    {a}_H      " + "".join(f"{c:10.3f}" for c in v))
    return 0


def _scene(args) -> int:
    import jaxplan
    from jaxplan.kinematics import posture_spheres
    from jaxplan.meshes import export_glb, scene_to_trimesh

    robot = jaxplan.load_robot(args.robot)
    scene = jaxplan.load_scene(args.scene)
    spheres = onp.asarray(posture_spheres(robot, robot.q_home))
    path = export_glb(scene_to_trimesh(scene, spheres), args.out)
    print(f"wrote {path} ({scene.name}: {len(scene.objects)} objects, robot at home, "
          f"{spheres.shape[0] * spheres.shape[1]} spheres)")
    return 0


def _parse_set(items):
    out = {}
    for item in items or []:
        if "=" not in item:
            raise ValueError(f"--set {item!r}: expected name=value")
        k, v = item.split("=", 1)
        try:
            out[k] = int(v)
        except ValueError:
            try:
                out[k] = float(v)
            except ValueError:
                raise ValueError(f"--set {item!r}: expected a number after '='") from None
    return out


def check_output_dir(path) -> Path:
    """Create the output directory and check that a file can be written there, before any work."""
    out = Path(path)
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".jaxplan-write-test"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as err:
        raise ValueError(f"--out {out}: cannot write there ({err.strerror or err})") from None
    return out


def _plan(args) -> int:
    import jaxplan
    from jaxplan.report import paper_table, save_plan, verification_summary
    from jaxplan.tasks import plan_task

    if args.out:
        check_output_dir(args.out)
    robot = jaxplan.load_robot(args.robot)
    scene = jaxplan.load_scene(args.task)
    plan = plan_task(scene, robot, overrides=_parse_set(args.set), preset=args.preset,
                     bounce=args.bounce, collision=args.collision, refine=not args.no_refine,
                     screen=args.screen, start=args.start, known_optimum=not args.no_known_optimum,
                     least_distance=not args.no_least_distance, hand_start=not args.no_hand_start,
                     solver=args.solver)
    print(paper_table(plan))
    print()
    print(verification_summary(plan.verification))
    t_out, c_out = time.perf_counter(), compile_seconds()
    if args.out:
        paths = save_plan(plan, robot, scene, args.out)
        print("\nwrote " + ", ".join(str(p) for p in paths.values()))
    t_out, c_out = time.perf_counter() - t_out, compile_seconds() - c_out
    print("\n" + time_breakdown(plan, t_out, c_out) + f"; since jaxplan was imported "
          f"{time.perf_counter() - START:.1f} ({compiled_programs()} programs compiled or loaded); "
          f"compilation cache: {_cache_text()}")
    return 0 if plan.all_solved and plan.verification["passed"] else 1


def time_breakdown(plan, t_out: float, c_out: float) -> str:
    """Where a plan's time went, seconds: JAX compilation (tracing, lowering, XLA or a cache load, in
    every phase), the solvers, the rest of planning (set-up, strategies, refinement checks),
    verification and output, each without its compilation."""
    tm = plan.times
    c_plan, c_ver = tm.get("planning_compile", 0.0), tm.get("verification_compile", 0.0)
    solve_s = sum(r.solve_time for r in plan.problems)
    other = tm.get("planning", 0.0) - c_plan - solve_s
    return (f"time [s]: compile {c_plan + c_ver + c_out:.1f}, solve {solve_s:.1f}, other planning {other:.1f}, "
            f"verification {tm.get('verification', 0.0) - c_ver:.1f}, output {t_out - c_out:.1f}")


def _metrics(args) -> int:
    import jaxplan
    from jaxplan.plan_metrics import metrics_text, trajectory_metrics

    d = Path(args.dir)
    res, traj = d / "results.json", d / "trajectory.npz"
    for f in (res, traj):
        if not f.exists():
            raise ValueError(f"{d}: no {f.name}; expected the output directory of `jaxplan plan --out DIR`")
    try:
        results = json.loads(res.read_text())
    except (ValueError, UnicodeDecodeError) as err:
        raise ValueError(f"{res}: not a results file of `jaxplan plan` ({err})") from None
    if not isinstance(results, dict) or "stages" not in results:
        raise ValueError(f"{res}: no 'stages' list (written by an older jaxplan?); plan it again")
    try:
        with onp.load(traj) as npz:
            z = {k: npz[k] for k in ("t", "theta")}
    except (ValueError, OSError, EOFError, KeyError, zipfile.BadZipFile) as err:
        raise ValueError(f"{traj}: not a readable trajectory of `jaxplan plan` ({err})") from None
    robot = jaxplan.load_robot(args.robot)
    m = trajectory_metrics(robot, z["t"], z["theta"], results["stages"], args.scope)
    if args.json:
        print(json.dumps(m, indent=1))
        return 0
    print(f"Human-likeness metrics of {results['task']} ({d}), scope {args.scope!r}; "
          f"units s, mm, mm/s, rad")
    print(metrics_text(m), end="")
    return 0


def _sweep(args) -> int:
    from jaxplan.sweeps import load_config, sweep

    cfg = load_config(args.config)
    out = args.out or cfg.get("out")
    if out is None:
        raise ValueError("sweep: give --out DIR (or out = \"DIR\" in the config)")
    try:
        res = sweep(cfg["target"], grid=cfg.get("grid"), cases=cfg.get("cases"), out=out,
                    scope=cfg.get("scope", "plan"), progress=not args.no_progress,
                    restart=args.restart, max_cases=args.max_cases, cluster=args.cluster,
                    **cfg.get("options", {}))
    except KeyboardInterrupt:
        print("jaxplan sweep: interrupted; run it again to resume", file=sys.stderr)
        return 130
    df = res.frame
    counts = df["status"].value_counts().to_dict() if len(df) else {}
    print(f"{len(df)} of {res.cases} cases in {res.path} (ran {res.ran} now, {res.skipped} were done): "
          + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())))
    print(f"table: {res.csv} and {res.parquet}/")
    return 0


def _cache_text() -> str:
    from jaxplan import _config

    return str(_config.CACHE) if _config.CACHE is not None else "off"


def _cache(args) -> int:
    from jaxplan import _config

    root, here = _config.cache_root(), _config.CACHE
    if root is None:
        print("compilation cache: off (JAXPLAN_CACHE=off or --no-cache)")
        return 0
    dirs = sorted(p for p in root.glob("jax-*") if p.is_dir()) if root.is_dir() else []

    def size(d):
        files = [f for f in d.rglob("*") if f.is_file()]
        return len(files), sum(f.stat().st_size for f in files)

    print(f"compilation cache: {root}")
    for d in dirs:
        n, b = size(d)
        mark = " (this jax)" if here is not None and d == here else ""
        print(f"  {d.name}{mark}: {n} files, {b / 2**20:.1f} MiB")
    if not dirs:
        print("  empty")
    if args.clear:
        import shutil

        gone = [d for d in dirs if args.all or (here is not None and d == here)]
        for d in gone:
            shutil.rmtree(d)
        print("cleared " + (", ".join(d.name for d in gone) if gone else "nothing"))
    return 0


def screen_arg(text: str):
    """--screen: "auto", or a number (0: None, every row carried)."""
    if text == "auto":
        return text
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected 'auto' or a number (0: none)") from None
    return None if value == 0 else value


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="jaxplan", description=__doc__)
    parser.add_argument("--no-cache", action="store_true",
                        help="no persistent compilation cache (also JAXPLAN_CACHE=off)")
    parser.add_argument("--cache-dir", help="the persistent compilation cache's directory (also JAXPLAN_CACHE=DIR)")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("fk", help="forward kinematics at home or at a given posture")
    p.add_argument("q", nargs="*", type=float, help="22 joint angles (rad), DECISIONS.md order")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--robot", default="aros")
    p.set_defaults(func=_fk)
    p = sub.add_parser("scene", help="export a scene with the robot at home as GLB")
    p.add_argument("scene", help="task1, task2 or a scene file")
    p.add_argument("--out", required=True, help="output .glb file")
    p.add_argument("--robot", default="aros")
    p.set_defaults(func=_scene)
    p = sub.add_parser("plan", help="plan a task with IPOPT, verify it, write the results")
    p.add_argument("task", help="task1, task2 or a scene file")
    p.add_argument("--out", help="output directory (results.json, trajectory.npz, plots, motion.glb)")
    p.add_argument("--set", action="append", metavar="NAME=VALUE",
                   help="override a parameter for every movement (zeta_obs=5) or one (m2.N_t=15)")
    p.add_argument("--preset", default="default", choices=["default", "hump"], help="IPOPT options")
    p.add_argument("--solver", default="ipopt", choices=["ipopt", "ipm"],
                   help="IPOPT (default) or the pure-JAX interior-point method (experimental, see README)")
    p.add_argument("--bounce", default="paper", choices=["paper", "hump"])
    p.add_argument("--collision", default="box", choices=["box", "inscribed", "enclosing"],
                   help="boxes by their exact distance (default) or by the paper's inscribed ellipsoids "
                        "(reproduces its tables; leaves box corners uncovered) or enclosing ones")
    p.add_argument("--no-refine", action="store_true", help="no adaptive refinement of P#b samples")
    p.add_argument("--screen", type=screen_arg, default="auto",
                   help="row screening threshold (scaled row value); 0 disables; auto (default): the "
                        "solver's own (10 on IPOPT, none on the IPM)")
    p.add_argument("--start", default="ik", choices=["ik", "previous"],
                   help="P#a initial guess: hand-pose IK (default) or the previous posture (as HUMP)")
    p.add_argument("--no-known-optimum", action="store_true",
                   help="solve every P#b with IPOPT, even when θ_b = θ_0 satisfies every row")
    p.add_argument("--no-least-distance", action="store_true",
                   help="start P#b's IPOPT from θ_0 (as HUMP), not from least-distance QP steps")
    p.add_argument("--no-hand-start", action="store_true",
                   help="start P#a's solver from the IK point, not from the KKT point of its hand rows alone")
    p.add_argument("--robot", default="aros")
    p.set_defaults(func=_plan)
    p = sub.add_parser("metrics", help="human-likeness metrics of a saved plan (jaxplan plan --out DIR)")
    p.add_argument("dir", help="a directory written by jaxplan plan --out")
    p.add_argument("--scope", default="plan", choices=["plan", "movement", "task"],
                   help="segments: each movement's P#b trajectory, whole movements, or the task")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--robot", default="aros")
    p.set_defaults(func=_metrics)
    p = sub.add_parser("sweep", help="run a parameter sweep from a TOML config (resumes if interrupted)")
    p.add_argument("config", help="sweep config: target, [grid] or [[cases]], [options]")
    p.add_argument("--out", help="output directory (results.csv, results.parquet/, sweep.json)")
    p.add_argument("--restart", action="store_true", help="discard the finished cases in --out")
    p.add_argument("--max-cases", type=int, help="run at most this many new cases, then stop")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--cluster", metavar="ADDRESS|local[:N]", nargs="?", const="local",
                   help="run the cases on Dask workers: a scheduler's address, or local[:N] worker processes "
                        "(--cluster alone: local, one worker per core)")
    p.set_defaults(func=_sweep)
    p = sub.add_parser("cache", help="the persistent compilation cache: where, how big; --clear empties it")
    p.add_argument("--clear", action="store_true", help="remove this jax version's entries")
    p.add_argument("--all", action="store_true", help="with --clear: every version's entries")
    p.set_defaults(func=_cache)
    args = parser.parse_args(argv)
    if args.no_cache or args.cache_dir:
        import os

        from jaxplan import _config

        os.environ["JAXPLAN_CACHE"] = "off" if args.no_cache else args.cache_dir
        _config.CACHE = _config.enable_cache()  # nothing is compiled yet: JAX reads the setting later
    try:
        return args.func(args)
    except KeyboardInterrupt:
        print(f"jaxplan {args.command}: interrupted", file=sys.stderr)
        return 130
    except (ValueError, KeyError) as err:
        print(f"jaxplan {args.command}: {err}", file=sys.stderr)
        return 2
    except OSError as err:  # a file or directory the command could not read or write
        where = f"{err.filename}: " if err.filename else ""
        print(f"jaxplan {args.command}: {where}{err.strerror or err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

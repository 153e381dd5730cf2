"""Outputs of a plan: the paper-style table, the verification summary, and the files of `plan --out`.

Files: results.json (every problem's result, the parameters, the verification report),
trajectory.npz (t [s], theta [rad], theta_dot [rad/s], theta_ddot [rad/s²]; 22 joints), joint_angles.png,
hand_speed.png (both hands' speed profiles, mm/s), motion.glb (the scene and the robot's spheres at
key frames of the motion).
"""

import json
import platform
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as onp

from . import kinematics as K
from .exported import Exported
from .nlp import padded
from .plan_metrics import stage_table
from .paper import PAPER


def machine() -> str:
    """A short description of this machine (CPU model, cores, Python, JAX)."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import os

    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, jax {jax.__version__}"


def paper_table(plan) -> str:
    """One column per problem: N, N_t (+ refinement samples), M, Obj, CPU, ours beside the paper's."""
    paper = PAPER.get(plan.task, {})
    names = [r.name for r in plan.problems]
    width = 20
    lines = ["".ljust(10) + "".join(n.rjust(width) for n in names)]

    def row(label, ours, theirs):
        cells = []
        for r in plan.problems:
            p = paper.get(r.name)
            a = ours(r)
            b = theirs(p) if p else "?"
            cells.append(f"{a} | {b}".rjust(width))
        lines.append(label.ljust(10) + "".join(cells))

    row("N", lambda r: str(r.N), lambda p: str(p[0]))
    row("N_t", lambda r: "-" if r.N_t is None else (f"{r.N_t}+{r.added_samples}" if r.added_samples
                                                     else str(r.N_t)),
        lambda p: "-" if p[1] is None else str(p[1]))
    row("M", lambda r: str(r.M), lambda p: str(p[2]))
    row("Obj", lambda r: f"{r.objective:.4g}", lambda p: f"{p[3]:.4g}")
    row("CPU [s]", lambda r: f"{r.solve_time:.3f}", lambda p: f"{p[4]:.2f}")
    row("status", lambda r: str(r.status), lambda p: "0")
    row("iter", lambda r: str(r.iterations), lambda p: "?")
    head = (f"{plan.task}: ours | paper (CPU: our IPOPT solve wall time, compile time apart; "
            f"paper: i7-4770, IPOPT 3.11, AMPL)")
    return head + "\n" + "\n".join(lines)


def verification_summary(report: dict) -> str:
    """Worst value of every check per stage, and a loud verdict."""
    out = []
    for st in report["stages"]:
        model = ", ".join(f"{k} {v:.3g}" for k, v in sorted(st["model"].items()))
        tw = st["true_worst"]
        out.append(f"  movement {st['movement']} {st['stage']:<8} ({st['samples']} samples): {model}; "
                   f"true distance {st['true_min_distance_mm']:.2f} mm ({tw['arm']} arm, {tw['box']}, "
                   f"t = {tw['t']:.3f} s)")
    verdict = "PASSED" if report["passed"] else "FAILED"
    lines = [f"Verification at {report['factor']}x N_t: {verdict}"] + out
    if report["failures"]:
        lines.append("  !!! " + "\n  !!! ".join(report["failures"]))
    return "\n".join(lines)


def hand_speeds(robot, theta, theta_dot):
    """Hand (palm) speed of both arms, (K, 2) mm/s, from θ and θ̇ (K, 22) by J(θ)·θ̇."""
    def speed(q, dq):
        f = lambda x: jnp.stack([p.hand for p in K.posture_points(robot, x)])  # noqa: E731
        _, v = jax.jvp(f, (q,), (dq,))
        return jnp.linalg.norm(v, axis=-1)

    return onp.asarray(jax.jit(jax.vmap(speed))(jnp.asarray(theta), jnp.asarray(theta_dot)))


def _to_json(obj):
    if isinstance(obj, dict):
        return {str(k): _to_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_to_json(v) for v in obj]
    if isinstance(obj, onp.ndarray):
        return obj.tolist()
    if isinstance(obj, (onp.floating, onp.integer)):
        return obj.item()
    return obj


def _frame_spheres_fn(robot, Q, arms):
    """The robot's spheres (B, 2, k, 4) at postures Q (B, 22) with a stage's arms data."""
    from .problems import posture_geometry

    return jax.vmap(lambda q: posture_geometry(robot, q, arms)[0])(Q)


_frame_spheres = Exported("report-frame-spheres", _frame_spheres_fn)


def save_plan(plan, robot, scene, out_dir, dt: float = 0.01) -> dict:
    """Write results.json, trajectory.npz, the plots and motion.glb into out_dir; returns the paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .meshes import export_glb, scene_to_trimesh

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t, th, dth, ddth = plan.sample(dt)
    paths = {}
    paths["trajectory"] = out / "trajectory.npz"
    onp.savez(paths["trajectory"], t=t, theta=th, theta_dot=dth, theta_ddot=ddth)
    results = {
        "task": plan.task, "machine": machine(), "params": plan.params,
        "problems": [r.to_dict() for r in plan.problems], "paper": PAPER.get(plan.task, {}),
        "refinement_samples": plan.refinements, "verification": plan.verification,
        "duration_s": plan.duration, "stages": stage_table(plan),
    }
    paths["results"] = out / "results.json"
    paths["results"].write_text(json.dumps(_to_json(results), indent=1))

    fig, axes = plt.subplots(2, 1, figsize=(10, 7), sharex=True)
    for side, ax in enumerate(axes):
        for j in range(11):
            ax.plot(t, onp.rad2deg(th[:, 11 * side + j]), label=f"{j + 1}")
        ax.set_ylabel(f"{('right', 'left')[side]} joints [deg]")
        ax.legend(ncol=11, fontsize=7, loc="upper right")
    axes[-1].set_xlabel("t [s]")
    for st in plan.stages:
        for ax in axes:
            ax.axvline(st.t0, color="0.8", lw=0.8)
    fig.tight_layout()
    paths["joint_angles"] = out / "joint_angles.png"
    fig.savefig(paths["joint_angles"], dpi=100)
    plt.close(fig)

    v = hand_speeds(robot, th, dth)
    fig, ax = plt.subplots(figsize=(10, 4))
    ax.plot(t, v[:, 0], label="right hand")
    ax.plot(t, v[:, 1], label="left hand")
    for st in plan.stages:
        ax.axvline(st.t0, color="0.8", lw=0.8)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("hand speed [mm/s]")
    ax.legend()
    fig.tight_layout()
    paths["hand_speed"] = out / "hand_speed.png"
    fig.savefig(paths["hand_speed"], dpi=100)
    plt.close(fig)

    # robot spheres at key frames (every 0.25 s) of the motion, with the scene at its start: each
    # stage's frames in one compiled call (padded to a power of two)
    keys = onp.arange(0, len(t), max(1, int(round(0.25 / dt))))
    stage_of = [max(i for i, s in enumerate(plan.stages) if s.t0 <= t[k] + 1e-12) for k in keys]
    spheres = {}
    for i in sorted(set(stage_of)):
        ks = [k for k, s in zip(keys, stage_of) if s == i]
        Q = th[padded(ks)]
        for k, S in zip(ks, onp.asarray(_frame_spheres(robot, jnp.asarray(Q), plan.stages[i].check.arms))):
            spheres[k] = S
    tm = scene_to_trimesh(scene, [spheres[k][side] for k in keys for side in (0, 1)])
    paths["motion"] = export_glb(tm, out / "motion.glb")
    return paths

"""Human-likeness metrics of planned movements: the hands' paths of a plan, cut into segments.

A segment is a labelled time window of a task: the P#b trajectory of a movement (scope "plan"), a
whole movement with its retreat/approach pieces ("movement"), or the whole task ("task"). Metrics
per hand are `metrics.movement_metrics`; bimanual synchrony is `metrics.synchrony_metrics` with the
right hand as reference (a positive lag means the left hand is later). Units: s, mm, mm/s, rad.
"""

import jax
import jax.numpy as jnp
import numpy as onp

from . import metrics as M
from .kinematics import points_batched
from .robot import SIDES

SCOPES = ("plan", "movement", "task")
HAND_METRICS = ("duration", "peak_speed", "mean_speed", "time_to_peak_ratio", "path_length",
                "path_length_ratio", "linearity_index", "normalized_jerk", "dimensionless_jerk",
                "log_dimensionless_jerk", "sparc", "movement_units")  # keys of movement_metrics
SYNC_METRICS = ("onset_asynchrony", "offset_asynchrony", "peak_speed_lag", "cross_correlation_lag",
                "cross_correlation_peak", "mean_abs_relative_phase", "max_abs_relative_phase")


def segments(stages, scope: str = "plan") -> list:
    """[(label, t_start, t_end)] of a plan's stages (objects with movement, name, t0, T) [s]."""
    if scope not in SCOPES:
        raise ValueError(f"scope = {scope!r}: expected one of {SCOPES}")
    rows = [(int(s["movement"]), s["name"], float(s["t0"]), float(s["T"])) for s in stages]
    if scope == "task":
        return [("task", rows[0][2], rows[-1][2] + rows[-1][3])]
    out = {}
    for m, name, t0, T in rows:
        if scope == "plan" and name != "plan":
            continue
        a, b = out.get(m, (t0, t0 + T))
        out[m] = (min(a, t0), max(b, t0 + T))
    return [(f"m{m}", a, b) for m, (a, b) in sorted(out.items())]


def stage_table(plan) -> list:
    """The stages of a Plan as plain dicts (movement, name, t0 [s], T [s]), as saved in results.json."""
    return [{"movement": s.movement, "name": s.name, "t0": float(s.t0), "T": float(s.boundary.T)}
            for s in plan.stages]


@jax.jit
def _hands(robot, theta):
    right, left = points_batched(robot, theta)
    return jnp.stack([right.hand, left.hand], axis=1)


def hand_positions(robot, theta) -> onp.ndarray:
    """Hand (palm) positions (K, 2, 3) mm of (right, left) at postures θ (K, 22) rad."""
    return onp.asarray(_hands(robot, jnp.asarray(theta)))


@jax.jit
def _both_hands(ts, Ps):
    """movement_metrics of each hand and their synchrony, in one compiled call."""
    speeds = [M.speed_from_positions(ts, Ps[:, k]) for k in (0, 1)]
    return ([M.movement_metrics(ts, Ps[:, k]) for k in (0, 1)],
            M.synchrony_metrics(ts, speeds[0], speeds[1]))


def segment_metrics(t, P, t0: float, t1: float) -> dict:
    """Metrics of both hands on [t0, t1]: {"right": {...}, "left": {...}, "sync": {...}}.

    t (K,) s strictly increasing, P (K, 2, 3) mm hand positions; samples with t0 ≤ t ≤ t1 are used
    (at least 8 are needed: the derivatives use 5-point stencils).
    """
    t = onp.asarray(t)
    sel = (t >= t0 - 1e-9) & (t <= t1 + 1e-9)
    if sel.sum() < 8:
        raise ValueError(f"segment [{t0}, {t1}] s: {int(sel.sum())} samples, expected >= 8")
    ts, Ps = jnp.asarray(t[sel]), jnp.asarray(onp.asarray(P)[sel])
    hands, sync = _both_hands(ts, Ps)
    out = {side: {n: float(v) for n, v in h.items()} for side, h in zip(SIDES, hands)}
    out["sync"] = {n: float(v) for n, v in sync.items()}
    return out


def trajectory_metrics(robot, t, theta, stages, scope: str = "plan") -> dict:
    """{segment label: segment_metrics} of a sampled task (t (K,) s, θ (K, 22) rad, stage dicts)."""
    P = hand_positions(robot, theta)
    return {label: segment_metrics(t, P, a, b) for label, a, b in segments(stages, scope)}


def plan_metrics(robot, plan, scope: str = "plan", dt: float = 0.005) -> dict:
    """Metrics of a Plan, its trajectory sampled with step ≤ dt s (see trajectory_metrics)."""
    t, th, _, _ = plan.sample(dt)
    return trajectory_metrics(robot, t, th, stage_table(plan), scope)


def flatten(metrics: dict) -> dict:
    """{"m1.right.sparc": value, ...}: one flat row of a trajectory_metrics dict."""
    return {f"{seg}.{who}.{name}": v for seg, d in metrics.items() for who, row in d.items()
            for name, v in row.items()}


def metrics_text(metrics: dict) -> str:
    """The metric table of a trajectory_metrics dict: one block per segment, a column per hand."""
    lines = []
    for seg, d in metrics.items():
        lines.append(f"{seg}: {'':<27}{'right':>12}{'left':>12}")
        for name in HAND_METRICS:
            lines.append(f"  {name:<33}{d['right'][name]:12.4g}{d['left'][name]:12.4g}")
        lines.append("  synchrony (left relative to right)")
        for name in SYNC_METRICS:
            lines.append(f"  {name:<33}{d['sync'][name]:12.4g}")
    return "\n".join(lines) + "\n"

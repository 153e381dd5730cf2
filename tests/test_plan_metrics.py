"""Metrics of movements of the trajectory model (eq. 1), through the robot's kinematics."""

import jax.numpy as jnp
import numpy as onp
import pytest

from jaxplan.plan_metrics import segment_metrics, segments, trajectory_metrics
from jaxplan.trajectory import evaluate, static_boundary

STAGES = [{"movement": 1, "name": "plan", "t0": 0.0, "T": 1.0},
          {"movement": 1, "name": "approach", "t0": 1.0, "T": 0.5},
          {"movement": 2, "name": "retreat", "t0": 1.5, "T": 0.5},
          {"movement": 2, "name": "plan", "t0": 2.0, "T": 1.0}]


def test_segments_by_scope():
    assert segments(STAGES, "plan") == [("m1", 0.0, 1.0), ("m2", 2.0, 3.0)]
    assert segments(STAGES, "movement") == [("m1", 0.0, 1.5), ("m2", 1.5, 3.0)]
    assert segments(STAGES, "task") == [("task", 0.0, 3.0)]
    with pytest.raises(ValueError, match="scope"):
        segments(STAGES, "hand")


def _movement(robot, bounce_size):
    q0 = onp.asarray(robot.q_home)
    qf = q0.copy()
    qf[[0, 1, 3]] += [-0.6, 0.4, 0.5]
    qf[[11, 12, 14]] += [-0.6, 0.4, 0.5]
    qb = q0.copy()
    qb[[1, 3, 12, 14]] += bounce_size
    bd = static_boundary(jnp.asarray(q0), jnp.asarray(qf), jnp.asarray(qb), 1.0, 0.5)
    t = onp.linspace(0.0, 1.0, 401)
    return t, onp.asarray(evaluate(bd, t, "paper")[0])


def test_bounce_movement_is_less_smooth_than_minimum_jerk(robot):
    """θ_b = θ_0 gives eq. (1) without its bounce term: minimum jerk in joint space."""
    stage = [{"movement": 1, "name": "plan", "t0": 0.0, "T": 1.0}]
    mj = trajectory_metrics(robot, *_movement(robot, 0.0), stage)["m1"]
    bn = trajectory_metrics(robot, *_movement(robot, 0.8), stage)["m1"]
    for side in ("right", "left"):
        assert bn[side]["log_dimensionless_jerk"] < mj[side]["log_dimensionless_jerk"] - 0.3
        assert bn[side]["sparc"] < mj[side]["sparc"]
        assert bn[side]["path_length_ratio"] > mj[side]["path_length_ratio"]
        assert 0.3 < mj[side]["time_to_peak_ratio"] < 0.7
    assert set(mj["sync"]) >= {"onset_asynchrony", "peak_speed_lag", "cross_correlation_lag"}


def test_too_short_segment_is_an_error():
    t = onp.linspace(0.0, 1.0, 20)
    with pytest.raises(ValueError, match="expected >= 8"):
        segment_metrics(t, onp.zeros((20, 2, 3)), 0.0, 0.2)

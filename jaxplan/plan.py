"""What a planned task is: its problems' results, its trajectory stages, its parameters.

These are the records that verification, reports, metrics and sweeps read (no solver, no planner);
frozen: a verified plan is a new record (`dataclasses.replace(plan, verification=...)`).
Units: mm, rad, s.
"""

import dataclasses
import math

import numpy as onp

from .solution import STATUS_OK
from .trajectory import Boundary, evaluate


@dataclasses.dataclass(frozen=True)
class ProblemResult:
    """One solved P#a or P#b. Times in s; slacks per family (units of the family, see problems)."""

    name: str
    kind: str
    N: int
    N_t: int | None
    added_samples: int
    M: int
    objective: float
    status: int
    message: str
    iterations: int
    solve_time: float
    compile_time: float
    max_violation: float
    min_slack: dict
    eval_time: float
    x: onp.ndarray
    hand_errors: dict | None = None
    rows_passed: int = 0
    """Rows IPOPT carried after screening (M counts the model's rows)."""
    solves: int = 1
    fallback: dict | None = None
    """Set when the first IPOPT solve failed: P#a the reach-then-solve fallback and any retries
    (`retries`), P#b the retries with other IPOPT options."""
    start: dict | None = None
    """How the initial guess was found (P#a: the hand-pose IK start; its time is in solve_time)."""
    violated: dict = dataclasses.field(default_factory=dict)
    """Families whose rows break problems.ROW_TOLERANCE at the returned x, with the violation."""

    @property
    def success(self) -> bool:
        """IPOPT reported success (status 0 or 1) and every row and bound holds within tolerance."""
        return self.status in STATUS_OK and not self.violated

    def to_dict(self) -> dict:
        out = {k: v for k, v in dataclasses.asdict(self).items() if k != "x"}
        out["x"] = onp.asarray(self.x).tolist()
        return out


@dataclasses.dataclass(frozen=True)
class Stage:
    """A piece of the trajectory: eq. (1) over [t0, t0 + T] with its collision context."""

    movement: int
    name: str
    t0: float
    boundary: Boundary
    bounce: str
    check: "CheckContext"
    N_t: int


@dataclasses.dataclass(frozen=True)
class CheckContext:
    """What the verification checks along a stage (the model's families and the true boxes)."""

    arms: object
    """problems.ArmsData of the stage."""
    eps_obs: float
    eps_tar: float
    psi: float
    arm_arm: bool
    own_schedule: str | None  # "approach", "retreat" or None
    zeta_own: float
    boxes: tuple  # Box objects in the world during the stage
    exempt: tuple  # ((side, box name, first sphere index), ...): spheres from that index on are not
    # checked against that true box (intended contact: fingers on the grasped object, a carried
    # column going into its hole)
    carried_names: tuple  # names of carried objects (not in `boxes`)


@dataclasses.dataclass(frozen=True)
class Plan:
    """A planned task: problems in solving order, trajectory stages, parameters, verification."""

    task: str
    problems: list
    stages: list
    params: dict
    verification: dict | None = None
    refinements: dict = dataclasses.field(default_factory=dict)
    times: dict = dataclasses.field(default_factory=dict)
    """Wall times of plan_task, s: "planning" (problems posed, compiled, solved, refined) and
    "verification"."""

    @property
    def duration(self) -> float:
        last = self.stages[-1]
        return last.t0 + float(last.boundary.T)

    def sample(self, dt: float = 0.01):
        """t (K,), θ, θ̇, θ̈ (K, 22) of the whole task on a grid of step ≤ dt s (stage ends included)."""
        ts, pos, vel, acc = [], [], [], []
        for i, st in enumerate(self.stages):
            T = float(st.boundary.T)
            n = max(2, int(math.ceil(T / dt)) + 1)
            t = onp.linspace(0.0, T, n)
            if i > 0:
                t = t[1:]
            p, v, a = (onp.asarray(z) for z in evaluate(st.boundary, t, st.bounce))
            ts.append(st.t0 + t), pos.append(p), vel.append(v), acc.append(a)
        return onp.concatenate(ts), onp.concatenate(pos), onp.concatenate(vel), onp.concatenate(acc)

    def result(self, name: str) -> ProblemResult:
        for r in self.problems:
            if r.name == name:
                return r
        raise KeyError(name)

    @property
    def all_solved(self) -> bool:
        return all(r.success for r in self.problems)

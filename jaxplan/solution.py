"""What every solver returns: a `Solution` pytree, host-side `SolveStats`, one status table.

Multipliers follow one convention for every solver: L = f − λᵀg − z_lᵀ(x − lower) − z_uᵀ(upper − x),
with λ, z_l, z_u ≥ 0 (zero on rows and bounds that are inactive or not carried).
"""

import dataclasses

import jax.numpy as jnp
import numpy as onp

from ._pytree import pytree_dataclass

STATUS = {
    0: "optimal", 1: "acceptable", 2: "infeasible", 3: "stalled (search direction too small)",
    4: "diverging", 5: "stopped by the user", 6: "feasible point found", -1: "iteration limit",
    -2: "restoration failed", -3: "error in step computation", -4: "time limit",
    -10: "not enough degrees of freedom", -11: "invalid problem", -12: "invalid option",
    -13: "non-finite value", -100: "unrecoverable exception", -101: "exception", -102: "out of memory",
    -199: "internal error", -1000: "not solved",
}
"""Status codes shared by every solver (IPOPT's ApplicationReturnStatus values, the batched solver
maps its outcomes onto them): 0 and 1 are successes."""
STATUS_OK = (0, 1)
NOT_SOLVED = -1000  # no solver ran (a dry run)


def status_name(code: int) -> str:
    return STATUS.get(int(code), f"unknown status {int(code)}")


@pytree_dataclass
class Solution:
    """A solver's answer for one program (a batch adds a leading axis to every leaf)."""

    x: jnp.ndarray
    """(n,)"""
    f: jnp.ndarray
    """objective at x"""
    g: jnp.ndarray
    """(m,) every row at x (masked ones too)"""
    mult_g: jnp.ndarray
    """(m,) λ ≥ 0"""
    mult_lower: jnp.ndarray
    """(n,)"""
    mult_upper: jnp.ndarray
    """(n,)"""
    status: jnp.ndarray
    """int, a key of STATUS"""
    iterations: jnp.ndarray
    max_violation: jnp.ndarray
    """max(0, −g_i over the masked rows, lower − x, x − upper)"""

    @property
    def success(self) -> bool:
        return int(self.status) in STATUS_OK


def max_violation(x, g, row_mask, lower, upper) -> float:
    """max(0, −g_i (rows of row_mask), lower − x, x − upper), host side."""
    gm = onp.asarray(g)[onp.asarray(row_mask, bool)]
    x = onp.asarray(x)
    return max(0.0, float(-gm.min()) if gm.size else 0.0, float(onp.max(onp.asarray(lower) - x)),
               float(onp.max(x - onp.asarray(upper))))


@dataclasses.dataclass(frozen=True)
class SolveStats:
    """Host-side record of how a solution was reached. Times in seconds."""

    message: str = ""
    solve_time: float = 0.0
    """Wall time of the solve (compilation excluded, reported apart)."""
    eval_time: float = 0.0
    """Part of solve_time spent evaluating the program."""
    compile_time: float = 0.0
    rows_passed: int = 0
    """Rows the solver carried in its last solve (after screening)."""
    solves: int = 1
    """Solver runs (several under row screening or retries)."""
    ldp_steps: int = 0
    """Least-distance QP steps taken before the solver."""
    elastic_steps: int = 0
    """Elastic QP steps taken before those (`least_distance.elastic_step`: the first linearization
    was inconsistent)."""
    elastic_failed: bool = False
    """An elastic QP's active set outgrew its capacity (`least_distance.ELASTIC_SLOTS`): the steps
    stopped there without a start."""
    elastic_stalled: bool = False
    """The elastic steps stalled (`least_distance.STALL_WINDOW`): they stopped there without a start."""
    options: dict = dataclasses.field(default_factory=dict)
    """Solver options of the last run."""

    def plus(self, *others: "SolveStats", extra_time: float = 0.0, extra_compile: float = 0.0) -> "SolveStats":
        """The stats of several runs ending with the last of `others` (self when none): times,
        solves and steps summed; message, rows and options of the last."""
        runs = (self, *others)
        last = runs[-1]
        return dataclasses.replace(
            last, solve_time=sum(r.solve_time for r in runs) + extra_time,
            eval_time=sum(r.eval_time for r in runs),
            compile_time=sum(r.compile_time for r in runs) + extra_compile,
            solves=sum(r.solves for r in runs), ldp_steps=sum(r.ldp_steps for r in runs),
            elastic_steps=sum(r.elastic_steps for r in runs), elastic_failed=any(r.elastic_failed for r in runs),
            elastic_stalled=any(r.elastic_stalled for r in runs))

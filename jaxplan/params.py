"""Movement parameters (the paper's Table 1 and our additions), their validation, problem names,
and the validation of planner options.

Names: N_t, beta, delta, zeta_tar, zeta_obs, gamma, psi, lambda, T, t_b, T_approach (units in
scene.PARAM_RANGES). Each option's choices are checked where they are defined (ipopt.check_preset,
trajectory.check_bounce, geometry.check_collision, strategies.check_start).
"""

import math

from .geometry import check_collision
from .ipopt import check_preset
from .scene import Scene, validate_movement_params
from .strategies import check_start
from .trajectory import check_bounce


SOLVERS = ("ipopt", "ipm")
"""`ipopt`: IPOPT through cyipopt (host callbacks, sparse); `ipm`: the pure-JAX interior-point method
(jaxplan.ipm: one compiled loop per problem layout)."""


def check_solver(solver: str) -> str:
    """`solver` if it is one of SOLVERS, else a ValueError naming it."""
    if solver not in SOLVERS:
        raise ValueError(f"solver: expected one of {list(SOLVERS)}, got {solver!r}")
    return solver


def movement_params(scene: Scene, overrides: dict | None = None) -> list:
    """Per-movement parameter dicts from the scene, with overrides applied.

    overrides: {"zeta_obs": 5.0} applies to every movement; {"m2.N_t": 15} to movement 2 only.
    Names: N_t, beta, delta, zeta_tar, zeta_obs, gamma, psi, lambda, T, t_b, T_approach.
    psi (mm), the arm-arm clearance ψ(t_i) along the trajectory, defaults to gamma (the final
    posture's arm-arm clearance γ).
    """
    out = []
    for i, mv in enumerate(scene.movements):
        p = dict(mv.params)
        p["T_approach"] = 0.5
        p["psi"] = None
        out.append(p)
    for key, value in (overrides or {}).items():
        target = range(len(out))
        name = key
        if "." in key:
            head, name = key.split(".", 1)
            if not (head.startswith("m") and head[1:].isdigit() and 1 <= int(head[1:]) <= len(out)):
                raise ValueError(f"parameter {key!r}: expected a movement prefix m1..m{len(out)}")
            target = [int(head[1:]) - 1]
        if name not in out[0]:
            raise ValueError(f"parameter {key!r}: unknown; expected one of {sorted(out[0])}")
        for i in target:
            out[i][name] = value
    for i, p in enumerate(out):
        if p["psi"] is None:
            p["psi"] = p["gamma"]
        validate_params(p, f"movement {i + 1}")
    return out


def final_name(movement: int, k: int) -> str:
    """The paper's name of the k-th P#a (0-based) of a movement (0-based): P1a1, P2a3, ..."""
    return f"P{movement + 1}a{k + 1}"


def bounce_name(movement: int) -> str:
    """The paper's name of a movement's (0-based) P#b: P1b, P2b, ..."""
    return f"P{movement + 1}b"


def problem_names(scene: Scene, movements: int | None = None) -> list:
    """The problems of the first `movements` movements (all when None), in solving order."""
    return [name for i, mv in enumerate(scene.movements[:movements])
            for name in [final_name(i, k) for k in range(len(mv.finals))] + [bounce_name(i)]]


def validate_params(p: dict, where: str):
    """Reject invalid parameter values (scene.PARAM_RANGES) with a message naming the field, the
    value and the rule."""
    try:
        validate_movement_params(p)
    except ValueError as err:
        raise ValueError(f"{where}: parameter {err}") from None


def check_options(**opts):
    """Refuse a planner option outside its choices or range, naming it, before any work: preset,
    bounce, collision, start (choices), screen ("auto", None or a finite threshold > 0), the flags (True or
    False) and max_refinements, fine_factor, retries (integers)."""
    choices = {"preset": check_preset, "bounce": check_bounce, "start": check_start,
               "collision": check_collision, "solver": check_solver}
    for name, value in opts.items():
        if name in choices:
            choices[name](value)
        elif name == "screen":
            if value is not None and not (isinstance(value, str) and value == "auto") and (
                    isinstance(value, bool) or not isinstance(value, (int, float))
                    or not math.isfinite(value) or value <= 0):
                raise ValueError(f"screen = {value!r}: expected a finite threshold > 0, None (0 on the "
                                 "command line) to carry every row, or 'auto' (the solver's own: 10 on IPOPT, "
                                 "none on the IPM)")
        elif name in ("max_refinements", "fine_factor", "retries"):
            low = 2 if name == "fine_factor" else 0
            if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= 100:
                raise ValueError(f"{name} = {value!r}: expected an integer in [{low}, 100]")
        elif not isinstance(value, bool):
            raise ValueError(f"{name} = {value!r}: expected True or False")

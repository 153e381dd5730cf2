"""Differentiable movements: the trajectory, the hands' paths and their human-likeness metrics as
functions of a movement's parameters, by the chain rule through the solutions of its problems.

A movement's problems form a chain (tasks.TaskPlanner): P#a(k) has the posture of P#a(k−1) as its
reference θ_ref; the P#b trajectory starts at the movement's start (or its leading post_* posture)
and ends at its pre_* posture; eq. (1) then depends on T and t_b directly. `differentiable` plans the
task once at the nominal parameters, then replays the movement's chain as a pure function of the
parameters: each problem re-posed (`problems.repose`) and re-solved from its nominal solution as a
primal–dual start (`sensitivity.differentiable`: the implicit function theorem at each solution).
jax.jacfwd, jacrev and grad apply through the whole movement, also inside a user's own loss. At the
nominal parameters the chain needs no re-solve: `jacobian()` and `sensitivities` differentiate at
the planner's solutions (`sensitivity.at_solution`), one pure JAX program that vmaps over cases.

The derivative is that of the nominal branch: the same local minima, the same row screening,
refinement samples and active sets (an active-set change within a step is a non-smooth point, see
`sensitivity`). The outputs are those of the movement's plan stage (the P#b trajectory, scope "plan"
of plan_metrics), sampled at `samples` uniform times over [0, T].
"""

import dataclasses
import functools

import jax
import jax.numpy as jnp

from . import metrics as M
from . import nlp
from . import problems as P
from . import sensitivity
from .ipopt import IpoptSolver
from .kinematics import points_batched
from .params import bounce_name, final_name
from .tasks import TaskPlanner, stage_roles
from .trajectory import evaluate

PARAMETERS = ("beta", "delta", "zeta_obs", "zeta_tar", "gamma", "psi", "lambda", "T", "t_b")
"""Movement parameters that can be differentiated (params.movement_params names and units)."""
FINAL_PARAMETERS = ("beta", "delta", "zeta_obs", "zeta_tar", "gamma", "lambda")
BOUNCE_PARAMETERS = ("T", "t_b", "zeta_obs", "zeta_tar", "psi", "lambda")
SOLVER_OPTIONS = {"tol": 1e-10}
"""IPOPT options of the re-solves (tighter than the planner's 1e-8, so that finite differences of
re-solves resolve the derivatives they are compared with)."""


@dataclasses.dataclass(frozen=True)
class _Link:
    """One problem of the chain: its nominal program and solution, and where its postures come from."""

    name: str
    stage: str | None
    program: object
    solution: object
    """Its nominal Solution."""
    ref: str | None = None
    """P#a: the stage whose posture is θ_ref (None: the nominal, fixed)."""
    start: str | None = None
    """P#b: the stage whose posture is θ_0 (None: the nominal, fixed)."""
    end: str | None = None
    """P#b: the stage whose posture is θ_f (None: the nominal, fixed)."""


def _repose(program, values):
    return P.repose(program, **values)


class DifferentiableMovement:
    """The plan stage of one movement as a differentiable function of `params` (see the module
    docstring). Call it with a dict {name: value} (scalars, units of params.movement_params): it
    returns a dict of outputs (`outputs`); `nominal` holds the planned values."""

    def __init__(self, planner: TaskPlanner, movement: int, params, samples: int, solved: dict, overrides=None):
        mi = movement - 1
        self.planner, self.movement, self.params, self.samples = planner, movement, tuple(params), samples
        self.solved, self.overrides = solved, overrides
        p = planner.params[mi]
        self.nominal = {k: float(p[k]) for k in self.params}
        overrides = overrides or {}
        self.psi_follows_gamma = "gamma" in self.params and "psi" not in self.params and not (
            "psi" in overrides or f"m{movement}.psi" in overrides)
        """ψ defaults to γ (params.movement_params): then d/dγ moves ψ of the P#b too."""
        posed = {ps.name: ps for ps in planner.posed}  # the last posing of a refined P#b is the solved one
        finals = list(planner.scene.movements[mi].finals)
        lead, pre, _ = stage_roles(finals)
        links, prev = [], None
        for k, stage in enumerate(finals):
            name = final_name(mi, k)
            links.append(_Link(name, stage, posed[name].program, solved[name], ref=prev))
            prev = stage
        name = bounce_name(mi)
        links.append(_Link(name, None, posed[name].program, solved[name], start=lead, end=pre))
        self.links = tuple(links)
        self.signature = (movement, self.params, self.psi_follows_gamma, samples,
                          tuple((k.name, k.stage, k.ref, k.start, k.end) for k in self.links))
        """What fixes the structure of the chain (hashable): movements of one signature and one
        layout per problem differentiate together (`sensitivities`)."""
        self._resolves = None

    @property
    def resolves(self) -> tuple:
        """Per problem of the chain: x*(values) re-solved by IPOPT (tol 1e-10) from its nominal
        solution as a primal–dual start (sensitivity.differentiable); built on first use."""
        if self._resolves is None:
            pl = self.planner
            own = pl.solver.options if isinstance(pl.solver, IpoptSolver) else {}
            solver = IpoptSolver(pl.preset, {**(own or {}), **SOLVER_OPTIONS})
            self._resolves = tuple(
                sensitivity.differentiable(functools.partial(_repose, k.program), solver, k.solution)
                for k in self.links)
        return self._resolves

    def _values(self, link: _Link, theta: dict, postures: dict) -> dict:
        if link.stage is not None:  # P#a
            vals = {k: theta[k] for k in self.params if k in FINAL_PARAMETERS}
            if link.ref is not None:
                vals["q_ref"] = postures[link.ref]
            return vals
        vals = {k: theta[k] for k in self.params if k in BOUNCE_PARAMETERS}
        if self.psi_follows_gamma:
            vals["psi"] = theta["gamma"]
        if link.start is not None:
            vals["theta_0"] = postures[link.start]
        if link.end is not None:
            vals["theta_f"] = postures[link.end]
        return vals

    def for_movement(self, movement: int, params=None) -> "DifferentiableMovement":
        """Another movement (1..the planned ones) of the same nominal plan, differentiable in
        `params` (default these)."""
        if isinstance(movement, bool) or not isinstance(movement, int) or not 1 <= movement <= self.planner.movements:
            raise ValueError(f"movement = {movement!r}: expected an integer in 1..{self.planner.movements}")
        return DifferentiableMovement(self.planner, movement, params or self.params, self.samples, self.solved,
                                      self.overrides)

    def _theta(self, theta) -> dict:
        unknown = sorted(set(theta or {}) - set(self.params))
        if unknown:
            raise ValueError(f"parameters {unknown}: not differentiated here; expected some of {list(self.params)}")
        return {k: jnp.asarray((theta or {}).get(k, v), jnp.float64) for k, v in self.nominal.items()}

    def __call__(self, theta: dict | None = None) -> dict:
        """The movement's plan stage at parameters theta ({name: value}; missing names: nominal):
        t (K,) s, theta (K, 22) rad, hands (K, 2, 3) mm (right, left), theta_b (22,) rad, the
        per-hand metrics.movement_metrics "right" and "left", and "sync" (metrics.synchrony_metrics,
        left relative to right), and the solutions x of every problem of the chain, each re-solved
        at theta. jax.grad, jacfwd and jacrev of a user's function of it apply; not under jax.jit
        (the chain's solves are host callbacks, run one at a time: XLA's CPU runtime can deadlock
        when independent callbacks that run compiled code themselves execute concurrently)."""
        programs = [k.program for k in self.links]
        return self._chain(self._theta(theta), programs, self.planner.robot,
                           lambda i, vals: self.resolves[i](vals))

    def _chain(self, theta: dict, programs, robot, solve) -> dict:
        """The outputs of the chain at theta, with solve(i, values) -> x of problem i."""
        postures, xs = {}, {}
        for i, link in enumerate(self.links[:-1]):
            x = solve(i, self._values(link, theta, postures))
            xs[link.name] = x
            postures[link.stage] = P.final_posture(x, programs[i].data)
        b = self.links[-1]
        vals = self._values(b, theta, postures)
        x_b = solve(len(self.links) - 1, vals)
        xs[b.name] = x_b
        d = P.repose(programs[-1], **vals).data
        return {**_stage_outputs(robot, P.bounce_boundary(d, x_b), d.bounce, self.samples), "x": xs}

    def linearizations(self) -> tuple:
        """sensitivity.Linearization of every nominal solution of the chain (warns DegenerateWarning)."""
        return tuple(sensitivity.linearization(k.program, k.solution) for k in self.links)

    def at_nominal(self, theta: dict, programs, robot, lins) -> dict:
        """The outputs at the nominal solutions (`lins`), differentiable in theta by the implicit
        function theorem with no solve: pure JAX (jit and vmap over movements of one signature
        and layouts apply); valid at the nominal theta only."""
        return self._chain(theta, programs, robot,
                           lambda i, vals: sensitivity.at_solution(_repose, vals, programs[i], lins[i]))

    def jacobian(self, theta: dict | None = None, outputs=None):
        """(values, Jacobians) at theta: `outputs(values) -> pytree` selects what is differentiated
        (default: the metrics "right", "left" and "sync"); Jacobians by jax.jacfwd, a pytree of the
        outputs' structure whose leaves are {parameter: d output / d parameter}. theta None (the
        nominal parameters): at the planner's solutions, no re-solve (`sensitivities`); else
        through re-solves at theta."""
        select = outputs or _metrics
        if theta is None:
            return sensitivities([self], select)[0]
        f = lambda th: select(self(th))  # noqa: E731
        theta = self._theta(theta)
        return f(theta), jax.jacfwd(f)(theta)


_JACOBIANS: dict = {}


def _lanes_jacobian(mv: DifferentiableMovement, select):
    """jit(vmap(jacfwd)) of `select` of a signature's outputs at the nominal solutions, over lanes."""
    key = (mv.signature, select)
    if key not in _JACOBIANS:
        def one(lane, robot):
            theta, programs, lins = lane
            f = lambda th: (lambda v: (v, v))(select(mv.at_nominal(th, programs, robot, lins)))  # noqa: E731
            jac, values = jax.jacfwd(f, has_aux=True)(theta)
            return values, jac

        if len(_JACOBIANS) >= 64:  # a user's `outputs` made anew per call: keep the cache bounded
            _JACOBIANS.pop(next(iter(_JACOBIANS)))
        _JACOBIANS[key] = jax.jit(jax.vmap(one, in_axes=(0, None)))
    return _JACOBIANS[key]


def sensitivities(movements, outputs=None, linearizations=None) -> list:
    """[(values, Jacobians)] of DifferentiableMovement.jacobian at the nominal parameters of many
    movements (e.g. the cases of a sweep), without re-solves: movements of one signature and one
    layout per problem go through one jax.vmap (lanes padded to nlp.lanes_bucket). `linearizations`:
    each movement's `linearizations()` if already computed (default: computed here, which warns
    DegenerateWarning per degenerate solution); raises SolveFailed if a nominal solve failed."""
    select = outputs or _metrics
    movements = list(movements)
    lins = [mv.linearizations() for mv in movements] if linearizations is None else list(linearizations)
    out = [None] * len(movements)
    groups = {}
    for i, (mv, lin) in enumerate(zip(movements, lins)):
        programs = tuple(k.program for k in mv.links)
        groups.setdefault((mv.signature, nlp.shape_key(programs)), []).append((i, (mv._theta(None), programs, lin)))
    for members in groups.values():
        mv = movements[members[0][0]]
        lanes = [lane for _, lane in members]
        for (i, _), result in zip(members, nlp.map_lanes(_lanes_jacobian(mv, select), lanes, mv.planner.robot)[0]):
            out[i] = result
    return out


@functools.partial(jax.jit, static_argnames=("bounce", "samples"))
def _stage_outputs(robot, bd, bounce: str, samples: int) -> dict:
    """The outputs of a plan stage of eq. (1) sampled at `samples` uniform times over [0, T]."""
    t = jnp.linspace(0.0, 1.0, samples) * bd.T
    Q = evaluate(bd, t, bounce)[0]
    right, left = points_batched(robot, Q)
    hands = jnp.stack([right.hand, left.hand], axis=1)
    speeds = [M.speed_from_positions(t, hands[:, k]) for k in (0, 1)]
    return {"t": t, "theta": Q, "hands": hands, "theta_b": bd.theta_b,
            "right": M.movement_metrics(t, hands[:, 0]), "left": M.movement_metrics(t, hands[:, 1]),
            "sync": M.synchrony_metrics(t, speeds[0], speeds[1])}


def _metrics(out: dict) -> dict:
    return {k: out[k] for k in ("right", "left", "sync")}


def differentiable(target, params=("t_b", "T"), movement: int = 1, overrides=None, samples: int = 201,
                   **planner_options) -> DifferentiableMovement:
    """Plan `target` (a task name or Scene) up to `movement` (1-based) at the nominal parameters and
    return that movement's plan stage as a DifferentiableMovement of `params` (names of PARAMETERS).
    planner_options: those of tasks.TaskPlanner (IPOPT only: the re-solves are IPOPT's)."""
    params = tuple(params)
    bad = [k for k in params if k not in PARAMETERS]
    if bad or not params:
        raise ValueError(f"params = {list(params)}: expected names among {list(PARAMETERS)}")
    if isinstance(samples, bool) or not isinstance(samples, int) or samples < 8:
        raise ValueError(f"samples = {samples!r}: expected an integer >= 8 (5-point derivative stencils)")
    planner = TaskPlanner(target, overrides=overrides, movements=None, **planner_options)
    if isinstance(movement, bool) or not isinstance(movement, int) or not 1 <= movement <= len(planner.params):
        raise ValueError(f"movement = {movement!r}: expected an integer in 1..{len(planner.params)}")
    planner.movements = movement  # plan up to this movement
    if planner.solver.__class__ is not IpoptSolver:
        raise ValueError("differentiable: solver must be 'ipopt' (the re-solves use IPOPT)")
    solved = {}
    plan = planner.plan(solved)
    failed = [r.name for r in plan.problems if not r.success]
    if failed:
        raise sensitivity.SolveFailed(f"the nominal plan failed in {failed}: nothing to differentiate")
    return DifferentiableMovement(planner, movement, params, samples, solved, overrides)

"""The hand-pose IK start of P#a and the known-optimum shortcut of P#b."""

import jax
import jax.numpy as jnp
import numpy as onp

from jaxplan import ik, ipopt, strategies
from jaxplan import kinematics as K
from jaxplan.nlp import Group, program
from jaxplan.robot import arm_slice, load_robot


_HAND_KKT = jax.jit(ik.hand_kkt)


def hand_kkt(*args, steps=ik.KKT_STEPS, rounds=ik.KKT_WEIGHTED_ROUNDS):
    """ik.hand_kkt, compiled once for this file: steps and rounds always passed (traced) and the
    arrays float64, so every call has the same argument types (its three callers had compiled a
    program each)."""
    args = [a if i == 0 else jnp.asarray(a, jnp.float64) for i, a in enumerate(args)]
    return [onp.asarray(a) for a in _HAND_KKT(*args, steps=int(steps), rounds=int(rounds))]


def _arm_bounds(robot):
    lo = onp.stack([onp.asarray(robot.q_min)[arm_slice(s)] for s in (0, 1)])
    hi = onp.stack([onp.asarray(robot.q_max)[arm_slice(s)] for s in (0, 1)])
    return lo, hi


def test_ik_reaches_poses_of_random_postures():
    """Goals taken from random postures (both arms) are reached from home; FK checks it apart."""
    robot = load_robot("aros")
    lo, hi = _arm_bounds(robot)
    rng = onp.random.default_rng(3)
    home = onp.asarray(robot.q_home)
    q_home = onp.stack([home[arm_slice(s)] for s in (0, 1)])
    d_ho = jnp.asarray([60.0, 45.0])
    for _ in range(3):
        q_goal = onp.clip(q_home + rng.uniform(-0.5, 0.5, (2, 7)), lo + 0.1, hi - 0.1)
        pts = K.both_arm_points(robot, jnp.asarray(q_goal))
        z = onp.asarray(pts.R_hand[:, :, 2])
        goal = onp.asarray(pts.hand) + onp.asarray(d_ho)[:, None] * z
        gx = onp.asarray(pts.R_hand[:, :, 0])
        q, res = ik.multi_start_ik_jit(robot, jnp.asarray(q_home), jnp.asarray(q_home), jnp.asarray(goal),
                                       jnp.asarray(gx), jnp.asarray(z), d_ho, jnp.asarray(lo), jnp.asarray(hi))
        q = onp.asarray(q)
        assert onp.all(onp.asarray(res) < 1e-3)
        assert onp.all(q >= lo) and onp.all(q <= hi)
        full = home.copy()
        full[arm_slice(0)], full[arm_slice(1)] = q[0], q[1]
        for side, p in enumerate(K.posture_points(robot, full)):
            R = onp.asarray(p.R_hand)
            assert onp.linalg.norm(onp.asarray(p.hand) + float(d_ho[side]) * R[:, 2] - goal[side]) < 0.01
            assert onp.linalg.norm(R[:, 0] - gx[side]) < 1e-3 and onp.linalg.norm(R[:, 2] - z[side]) < 1e-3


def test_ik_weights_per_joint_minimize_their_least_squares():
    """hand_pose_ik with a weight per joint (2, 7) ends where ‖r‖² + Σ w (θ − θ_ref)² is stationary
    (its gradient, by jax.grad, vanishes on the joints inside their bounds), and the constant array
    gives the scalar weight's point."""
    robot = load_robot("aros")
    lo, hi = _arm_bounds(robot)
    rng = onp.random.default_rng(5)
    home = onp.asarray(robot.q_home)
    q_ref = onp.stack([home[arm_slice(s)] for s in (0, 1)])
    pts = K.both_arm_points(robot, jnp.asarray(onp.clip(q_ref + rng.uniform(-0.4, 0.4, (2, 7)), lo + 0.1, hi - 0.1)))
    d_ho = jnp.asarray([50.0, 50.0])
    goal = (pts.hand + d_ho[:, None] * pts.R_hand[:, :, 2], pts.R_hand[:, :, 0], pts.R_hand[:, :, 2])
    w = rng.uniform(0.05, 0.5, (2, 7))
    run = jax.jit(ik.hand_pose_ik, static_argnames=("steps",))
    q, _ = run(robot, jnp.asarray(q_ref), jnp.asarray(q_ref), *goal, d_ho, jnp.asarray(lo), jnp.asarray(hi),
               steps=80, weight=w, final_weight=w)

    def cost(q):
        r = ik.hand_residuals(robot, q, *goal, d_ho)
        return jnp.sum(r * r) + jnp.sum(w * (q - q_ref) ** 2)

    grad, q = onp.asarray(jax.grad(cost)(q)), onp.asarray(q)
    inside = (q > lo + 1e-9) & (q < hi - 1e-9)
    assert inside.sum() >= 10 and onp.abs(grad[inside]).max() < 1e-7, grad
    assert onp.abs(q - q_ref).max() > 0.05  # a compromise: neither θ_ref nor the goal
    a = run(robot, jnp.asarray(q_ref), jnp.asarray(q_ref), *goal, d_ho, jnp.asarray(lo), jnp.asarray(hi),
            weight=0.01, final_weight=1e-5)[0]
    b = run(robot, jnp.asarray(q_ref), jnp.asarray(q_ref), *goal, d_ho, jnp.asarray(lo), jnp.asarray(hi),
            weight=onp.full((2, 7), 0.01), final_weight=onp.full((2, 7), 1e-5))[0]
    onp.testing.assert_allclose(onp.asarray(b), onp.asarray(a), rtol=0, atol=1e-12)


def test_ik_stays_near_the_reference_when_the_goal_is_at_it():
    """A goal already met at θ_ref: the IK returns θ_ref (the pull towards θ_ref picks it)."""
    robot = load_robot("aros")
    lo, hi = _arm_bounds(robot)
    home = onp.asarray(robot.q_home)
    q_ref = onp.stack([home[arm_slice(s)] for s in (0, 1)]) + 0.05
    pts = K.both_arm_points(robot, jnp.asarray(q_ref))
    d_ho = jnp.asarray([50.0, 50.0])
    goal = pts.hand + d_ho[:, None] * pts.R_hand[:, :, 2]
    q, res = ik.hand_pose_ik_jit(robot, jnp.asarray(q_ref - 0.2), jnp.asarray(q_ref), goal,
                                 pts.R_hand[:, :, 0], pts.R_hand[:, :, 2], d_ho, jnp.asarray(lo), jnp.asarray(hi))
    assert onp.all(onp.asarray(res) < 1e-3)
    assert onp.abs(onp.asarray(q) - q_ref).max() < 0.02


def _toy(lower, lo=-5.0, hi=5.0):
    """min (x − 1)² s.t. x − lower >= 0 (one variable), posed with its distance objective."""
    def fn(x, data):
        return jnp.sum((x - 1.0) ** 2), (x - lower,)

    return program(1, [Group((0,), fn, ("c",))], jnp.zeros(0), [lo], [hi], distance=([1.0], [1.0]))


def test_known_optimum_only_when_feasible():
    sol, stats = strategies.known_optimum(_toy(0.0), onp.array([1.0]))
    assert sol.status == 0 and sol.iterations == 0 and sol.f == 0.0
    assert stats.message == strategies.KNOWN_OPTIMUM
    # the row x >= 2 is violated at the unconstrained minimum: no shortcut; IPOPT finds x = 2
    p = _toy(2.0)
    assert strategies.known_optimum(p, onp.array([1.0])) is None
    sol, _ = ipopt.IpoptSolver().solve(p, onp.array([1.0]))
    assert sol.status == 0 and abs(sol.x[0] - 2.0) < 1e-6
    assert abs(sol.mult_g[0] - 2.0) < 1e-6  # 2(x − 1) = λ, λ ≥ 0
    # outside the bounds: no shortcut
    assert strategies.known_optimum(_toy(0.0, lo=2.0), onp.array([1.0])) is None


def test_scaled_residuals_and_ik_with_scales():
    """hand_residuals with pos_scale s and ori_scale o (per arm) are the position part divided by s
    and the axis parts by o; the scaled IK still reaches a reachable goal (residual ≈ 0)."""
    robot = load_robot("aros")
    lo, hi = _arm_bounds(robot)
    home = onp.asarray(robot.q_home)
    q = jnp.asarray(onp.stack([home[arm_slice(s)] for s in (0, 1)]))
    pts = K.both_arm_points(robot, q)
    goal_x, goal_z = pts.R_hand[:, :, 0] + 0.01, pts.R_hand[:, :, 2] - 0.02
    goal_p, d_ho = pts.hand + 3.0, jnp.asarray([60.0, 45.0])
    plain = onp.asarray(ik.hand_residuals(robot, q, goal_p, goal_x, goal_z, d_ho, 1.0, 1.0))
    s, o = jnp.asarray([[2.0], [4.0]]), jnp.asarray([[0.1], [0.5]])
    scaled = onp.asarray(ik.hand_residuals(robot, q, goal_p, goal_x, goal_z, d_ho, s, o))
    assert onp.allclose(scaled[:, :3], plain[:, :3] / onp.asarray(s))
    assert onp.allclose(scaled[:, 3:], plain[:, 3:] / onp.asarray(o))
    q_goal = jnp.asarray(onp.clip(onp.asarray(q) + 0.2, lo + 0.1, hi - 0.1))
    g = K.both_arm_points(robot, q_goal)
    _, r = ik.multi_start_ik_jit(robot, q, q, g.hand + d_ho[:, None] * g.R_hand[:, :, 2], g.R_hand[:, :, 0],
                                 g.R_hand[:, :, 2], d_ho, jnp.asarray(lo), jnp.asarray(hi), steps=120,
                                 pos_scale=jnp.ones((2, 1)), ori_scale=jnp.full((2, 1), 0.00316))
    assert onp.all(onp.asarray(r) < 1e-3), r


def test_hand_kkt_is_the_kkt_point_of_p_a_with_its_hand_rows_alone():
    """problems.hand_program carries P#a's hand rows by P#a's formulas (Task 2's P1a1, posed by a dry
    plan); ik.hand_kkt from near IPOPT's solution of it converges to that solution and its
    multipliers, and reports no convergence where it takes no Newton step from the IK point."""

    from jaxplan import nlp, problems
    from jaxplan.tasks import TaskPlanner

    planner = TaskPlanner("task2", movements=1, dry=True)
    planner.plan()
    posed = next(p for p in planner.posed if p.name == "P1a1")
    p = posed.program
    h = problems.hand_program(p)
    rng = onp.random.default_rng(0)
    for x in (onp.asarray(posed.x0), onp.clip(onp.asarray(posed.x0) + rng.normal(0, 0.3, 14), p.lower, p.upper)):
        f, g = nlp.values(p, x)
        fh, gh = nlp.values(h, x)
        assert float(fh) == float(f) and onp.array_equal(onp.asarray(gh), onp.asarray(g)[:4])
    assert onp.array_equal(onp.asarray(h.row_scale), onp.asarray(p.row_scale)[:4])
    x_ik, info = strategies.ik_start(p, posed.x0)
    assert info["converged"]
    sol, _ = ipopt.IpoptSolver().solve(h, x_ik, warm=ipopt.WARM_START)
    assert sol.status == 0
    d = p.data
    robot, _, qref, gp, gx, gz, dho, lo, hi = strategies._ik_args(p, x_ik)
    lam = onp.reshape(onp.asarray(d.lam), (2, 7))

    def kkt(x, steps=ik.KKT_STEPS, rounds=ik.KKT_WEIGHTED_ROUNDS):
        return hand_kkt(robot, onp.reshape(x, (2, 7)), qref, lam, gp, gx, gz, dho, d.beta, d.delta, lo, hi,
                        steps=steps, rounds=rounds)

    q, z, zl, zu, ok = kkt(onp.clip(sol.x + rng.normal(0, 1e-3, 14), p.lower, p.upper))
    assert ok.all()
    # IPOPT's rows and bounds are relaxed by 1e-8 (scaled; the position row's scale is 1e-4): 1e-6 rad apart
    onp.testing.assert_allclose(q.ravel(), sol.x, atol=1e-5)
    onp.testing.assert_allclose(onp.concatenate([z[:, 0], z[:, 1]]), sol.mult_g, rtol=1e-3)
    onp.testing.assert_allclose(zl.ravel(), sol.mult_lower, atol=1e-3 * max(1.0, sol.mult_lower.max()))
    assert not kkt(x_ik, steps=0)[4].any()
    # from the (multi-start) IK point itself the first-order start's Newton steps stall 0.2–0.3 rad
    # from the KKT point (rounds=0: Newton again from the IK point); the weighted least squares reach it
    assert not kkt(x_ik, rounds=0)[4].all()
    q, z, zl, zu, ok = kkt(x_ik)
    assert ok.all()
    onp.testing.assert_allclose(q.ravel(), sol.x, atol=1e-5)
    onp.testing.assert_allclose(onp.concatenate([z[:, 0], z[:, 1]]), sol.mult_g, rtol=1e-3)


def test_multi_start_runs_per_arm_after_the_first_ik_and_equals_every_start_solved():
    """`strategies.ik_start`: the first IK of both arms; an arm that converged keeps its point, an
    arm that did not takes the multi-start of that arm alone, without the starts its first IK solved
    (θ_ref where the start is θ_ref): per arm the point of `ik.multi_start_ik` with every start
    solved again. Task 2's P1a1 from θ_ref (its right arm's first IK does not converge, its left
    arm's does) and from starts away from θ_ref (the whole multi-start where an arm fails)."""
    from jaxplan.tasks import TaskPlanner

    planner = TaskPlanner("task2", movements=1, dry=True)
    planner.plan()
    posed = next(p for p in planner.posed if p.name == "P1a1")
    p = posed.program
    rng = onp.random.default_rng(3)
    x0s = [posed.x0] + [onp.clip(posed.x0 + rng.normal(0.0, s, 14), p.lower, p.upper) for s in (0.05, 0.5, 0.5)]
    drawn = set()
    for k, x0 in enumerate(x0s):
        args = strategies._ik_args(p, x0)
        assert onp.array_equal(args[1], args[2]) == (x0 is posed.x0)
        x_ik, info = strategies.ik_start(p, x0)
        assert info["converged"] or k >= 2  # θ_ref and the small perturbation reach their goals
        q1, r1 = (onp.asarray(v) for v in ik.hand_pose_ik_jit(*args))
        qm, rm = (onp.asarray(v) for v in ik.multi_start_ik_jit(*args))
        fails = [s for s in (0, 1) if not r1[s] < ik.CONVERGED]
        assert info.get("multi_start_arms", []) == fails
        assert info["starts"] == (2 + ik.MULTI_START_RANDOM if fails else 1)
        for s in (0, 1):
            q_ref, r_ref = (qm[s], rm[s]) if s in fails else (q1[s], r1[s])
            onp.testing.assert_allclose(x_ik.reshape(2, 7)[s], q_ref, rtol=0, atol=1e-10)
            onp.testing.assert_allclose(info["residuals"][s], r_ref, rtol=1e-6, atol=1e-12)
        drawn.add((x0 is posed.x0, tuple(fails)))
    assert (True, (0,)) in drawn  # θ_ref start, one arm's multi-start
    assert any(not same and fails for same, fails in drawn)  # a start away from θ_ref with a multi-start


def test_a_lane_that_fails_from_its_hand_start_is_solved_from_its_ik_point():
    """strategies.solve_final_many: where the solve from the hand rows' KKT start fails, the lane is
    solved again from its IK point (as without the start), its first status recorded."""
    import dataclasses

    from jaxplan.tasks import TaskPlanner

    planner = TaskPlanner("task2", movements=1, dry=True)
    planner.plan()
    posed = next(p for p in planner.posed if p.name == "P1a1")
    solver = ipopt.IpoptSolver()

    class FailsFromPrimalDual:
        exact_hessian, warm_options, retry_options = solver.exact_hessian, solver.warm_options, solver.retry_options

        def solve(self, program, x0, start=None, warm=None):
            sol, stats = solver.solve(program, x0, start=start, warm=warm)
            return (dataclasses.replace(sol, status=-1) if start is not None else sol), stats

    policy = strategies.SolvePolicy(screen=10.0)
    out = strategies.solve(policy, FailsFromPrimalDual(), posed)
    ref = strategies.solve(dataclasses.replace(policy, hand_start=False), solver, posed)
    hs = out.start["hand_start"]
    assert hs["method"] in ("kkt", "hand_program") and hs["solve_status"] == -1
    assert out.solution.status == 0 and out.fallback is None
    assert abs(out.solution.f - ref.solution.f) <= 1e-8 * abs(ref.solution.f)


def test_ik_and_hand_kkt_hold_joints_at_their_bounds():
    """Task 2's P1a2 (posed after P1a1 is solved): its optimum has a joint of each arm at a bound. The IK
    from x0 (a joint that the Gauss–Newton step takes out of the box stops at its bound while the
    others are solved again) reaches the hand goals in one start, and ik.hand_kkt from that point (a
    joint at its bound held there until the held system is solved) converges to IPOPT's solution of
    the hand rows alone, bound multipliers included; an unclipped step had stalled at a residual of
    1.02, and a Newton step that let the bound go at once stopped 0.02 rad from the solution."""

    from jaxplan import problems
    from jaxplan.tasks import TaskPlanner

    planner = TaskPlanner("task2", movements=1)
    steps = planner.steps()
    first = next(steps)
    posed = steps.send(strategies.solve(planner.policy, planner.solver, first))
    assert (first.name, posed.name) == ("P1a1", "P1a2")
    p = posed.program
    x_ik, info = strategies.ik_start(p, posed.x0)
    assert info["converged"] and info["starts"] == 1
    assert onp.all(x_ik >= onp.asarray(p.lower)) and onp.all(x_ik <= onp.asarray(p.upper))
    sol, _ = ipopt.IpoptSolver().solve(problems.hand_program(p), x_ik, warm=ipopt.WARM_START)
    assert sol.status == 0
    at_bound = (sol.mult_lower > 1e-3) | (sol.mult_upper > 1e-3)
    assert at_bound[:7].any() and at_bound[7:].any()
    assert onp.abs(x_ik - sol.x).max() > 1e-2  # the IK point is not the solution already
    d = p.data
    robot, q, qref, gp, gx, gz, dho, lo, hi = strategies._ik_args(p, x_ik)
    q, z, zl, zu, ok = hand_kkt(robot, q, qref, onp.reshape(onp.asarray(d.lam), (2, 7)), gp, gx, gz, dho, d.beta,
                                d.delta, lo, hi)
    assert ok.all()
    onp.testing.assert_allclose(q.ravel(), sol.x, atol=1e-5)
    onp.testing.assert_allclose(onp.concatenate([z[:, 0], z[:, 1]]), sol.mult_g, rtol=1e-3)
    onp.testing.assert_allclose(zl.ravel(), sol.mult_lower, atol=1e-3 * max(1.0, sol.mult_lower.max()))
    onp.testing.assert_allclose(zu.ravel(), sol.mult_upper, atol=1e-3 * max(1.0, sol.mult_upper.max()))


def test_hand_kkt_second_round_reaches_a_kkt_point_with_a_joint_at_its_bound():
    """A perturbed Task 2 P1a1 (benchmarks/throughput.py's case 0: columns and targets moved by up to
    30 mm) whose hand-row KKT point holds a joint of the right arm at its bound: one round of the
    weighted least squares leaves Newton 0.75 rad away on that arm, the second (multipliers
    updated) reaches IPOPT's solution of the hand rows alone."""

    from jaxplan import problems
    from jaxplan.scene import load_scene, with_offsets
    from jaxplan.tasks import TaskPlanner

    scene = load_scene("task2")
    rng = onp.random.default_rng([2, 0])
    offsets = {}
    for h in scene.hands:
        d = onp.round(rng.uniform(-30.0, 30.0, 3), 3)
        offsets.update({h.object: list(d), h.grasp_target: list(d)})
    planner = TaskPlanner(with_offsets(scene, offsets), movements=1, dry=True)
    planner.plan()
    posed = next(p for p in planner.posed if p.name == "P1a1")
    p = posed.program
    x_ik, info = strategies.ik_start(p, posed.x0)
    assert info["converged"]
    sol, _ = ipopt.IpoptSolver().solve(problems.hand_program(p), x_ik, warm=ipopt.WARM_START)
    assert sol.status == 0 and (sol.mult_lower[:7] > 1e-3).any() | (sol.mult_upper[:7] > 1e-3).any()
    d = p.data
    robot, q, qref, gp, gx, gz, dho, lo, hi = strategies._ik_args(p, x_ik)
    args = (robot, q, qref, onp.reshape(onp.asarray(d.lam), (2, 7)), gp, gx, gz, dho, d.beta, d.delta, lo, hi)
    assert not bool(hand_kkt(*args, rounds=1)[4][0])
    q, z, zl, zu, ok = hand_kkt(*args, rounds=2)
    assert ok.all()
    onp.testing.assert_allclose(q.ravel(), sol.x, atol=1e-5)
    onp.testing.assert_allclose(onp.concatenate([z[:, 0], z[:, 1]]), sol.mult_g, rtol=1e-3)


def _box_newton_reference(A, rhs, q, lo, hi, held):
    """`ik._box_newton` as its docstring says it, in numpy: solve with the held joints fixed; the
    joints the step takes out of the box stop at their bounds and the rest is solved again, at most
    BOUND_ROUNDS times."""
    n = q.shape[0]
    fx, target = held.copy(), onp.zeros(n)

    def solve():
        rows = onp.concatenate([fx, onp.zeros(A.shape[0] - n, bool)])
        M = onp.where(rows[:, None], onp.eye(A.shape[0]), A)
        return onp.linalg.solve(M, onp.where(rows, onp.concatenate([target, onp.zeros(A.shape[0] - n)]), rhs))

    du, rounds = solve(), 0
    for _ in range(ik.BOUND_ROUNDS):
        qn = q + du[:n]
        below, above = ~fx & (qn < lo), ~fx & (qn > hi)
        if not (below | above).any():
            break
        target = onp.where(below, lo - q, onp.where(above, hi - q, target))
        fx = fx | below | above
        du, rounds = solve(), rounds + 1
    return du, fx, rounds


def test_box_newton_stops_joints_at_their_bounds_and_solves_the_rest_again():
    """`ik._box_newton` on random systems (SPD 7 × 7 and KKT-like 9 × 9) whose Newton step leaves
    the box: the same step and stopped joints as the reference loop; the free rows' equations hold,
    a stopped joint lands on its bound, a held one does not move."""
    rng = onp.random.default_rng(5)
    run = jax.jit(ik._box_newton)
    stopped, rounds = 0, []
    for trial in range(200):
        k = 7 if trial % 2 == 0 else 9
        B = rng.normal(size=(k, k))
        A = B @ B.T + 0.1 * onp.eye(k) if k == 7 else B + B.T
        rhs = rng.normal(size=k) * 3.0
        q = rng.uniform(-1.0, 1.0, 7)
        lo, hi = q - rng.uniform(0.01, 0.5, 7), q + rng.uniform(0.01, 0.5, 7)
        held = rng.uniform(size=7) < 0.2
        du, fx = (onp.asarray(v) for v in run(A, rhs, q, lo, hi, held))
        du_ref, fx_ref, r = _box_newton_reference(A, rhs, q, lo, hi, held)
        rounds.append(r)
        assert onp.array_equal(fx, fx_ref)
        assert onp.abs(du - du_ref).max() <= 1e-9 * max(1.0, onp.abs(du_ref).max())
        free = onp.concatenate([~fx, onp.ones(k - 7, bool)])
        assert onp.abs((A @ du - rhs)[free]).max(initial=0.0) <= 1e-8 * max(1.0, onp.abs(rhs).max() + onp.abs(A).max())
        assert onp.all(onp.abs(du[:7][held]) <= 1e-12)
        moved = fx & ~held
        on_bound = onp.isclose(q + du[:7], lo, atol=1e-12) | onp.isclose(q + du[:7], hi, atol=1e-12)
        assert onp.all(on_bound[moved])
        stopped += int(moved.any())
    assert stopped >= 10 and rounds.count(ik.BOUND_ROUNDS) >= 2  # the bound rounds exercised, to their limit

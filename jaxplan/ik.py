"""Hand-pose inverse kinematics of both arms: a start for the final-posture problems P#a.

Damped least squares (Levenberg–Marquardt) per arm on the P#a hand residuals, pulled towards the
reference posture and kept inside the joint bounds:
    min_θ  ‖e(θ)/s‖² + ‖x_H − x_t‖² + ‖z_H − z_t‖² + w·‖θ − θ_ref‖²,   lo ≤ θ ≤ hi,
with e = Hand + dHO·z_H − p_goal (mm) and s = `POSITION_SCALE` mm. Clearances are ignored here:
IPOPT restores them. Pure JAX (fixed number of steps, no host callbacks), so it jits and vmaps.
Units: mm, rad.
"""

import functools

import jax
import jax.numpy as jnp

from . import kinematics as K

POSITION_SCALE = 10.0  # mm: a 1 mm position error weighs like a 0.1 axis error
MULTI_START_RANDOM = 6  # random starts of `multi_start_ik` (besides the given start and θ_ref)
BOUND_ROUNDS = 3  # re-solves of a `hand_pose_ik` step with the joints it took out of the box at their bounds
CONVERGED = 1e-3  # residual norm (`hand_residuals` units) below which an IK solution counts as converged


def _arm_residuals(robot, s, q_arm, goal_pos, goal_x, goal_z, d_ho, pos_scale, ori_scale):
    """(9,) residuals [e/s, (x_H − x_t)/o, (z_H − z_t)/o] of arm s (may be traced) at q_arm (7,);
    goal_* (3,), d_ho scalar mm, scales scalars or (1,)."""
    e, ex, ez = K.hand_pose_error(K.arm_points(robot, s, q_arm), goal_pos, goal_x, goal_z, d_ho)
    return jnp.concatenate([e / pos_scale, ex / ori_scale, ez / ori_scale])


def _per_arm(v, q_arms):
    """v as one row per arm of q_arms (2, 7): a scalar or (1,) as (2, 1), (2, k) as it is."""
    v = jnp.asarray(v, q_arms.dtype)
    return jnp.broadcast_to(v, (q_arms.shape[0],) + (v.shape[1:] if v.ndim == 2 else (1,)))


def hand_residuals(robot, q_arms, goal_pos, goal_x, goal_z, d_ho, pos_scale=POSITION_SCALE, ori_scale=1.0):
    """(2, 9) residuals [e/s, (x_H − x_t)/o, (z_H − z_t)/o] of both hands; q_arms (2, 7) rad;
    s = pos_scale mm, o = ori_scale (scalars or (2, 1))."""
    q_arms = jnp.asarray(q_arms)
    return jax.vmap(functools.partial(_arm_residuals, robot))(
        jnp.arange(q_arms.shape[0]), q_arms, goal_pos, goal_x, goal_z, d_ho, _per_arm(pos_scale, q_arms),
        _per_arm(ori_scale, q_arms))


def _box_newton(A, rhs, q, lo, hi, held):
    """A Newton step du of A du = rhs whose first len(q) unknowns are joints q in [lo, hi]: a joint
    in `held` stays where it is, one that the step takes out of the box stops at its bound while the
    other unknowns are solved again (BOUND_ROUNDS times). Returns (du, the joints held or stopped)."""
    n, k = q.shape[0], A.shape[0]
    eye, pad = jnp.eye(k, dtype=A.dtype), jnp.zeros(k - n, bool)

    def solve(fx, target):  # joints in fx move by target (to a bound), the rest by Newton
        rows = jnp.concatenate([fx, pad])
        return jnp.linalg.solve(jnp.where(rows[:, None], eye, A),
                                jnp.where(rows, jnp.concatenate([target, jnp.zeros(k - n, A.dtype)]), rhs))

    def bound_round(cr):  # solve; the joints it takes out of the box stop at their bounds for the next solve
        fx, target, r, _, _ = cr
        du = solve(fx, target)
        qn = q + du[:n]
        below, above = ~fx & (qn < lo), ~fx & (qn > hi)
        out = (below | above) & (r < BOUND_ROUNDS)  # after BOUND_ROUNDS re-solves the last solve stands
        return (fx | out, jnp.where(out & below, lo - q, jnp.where(out & above, hi - q, target)), r + 1,
                jnp.any(out), du)

    fx, _, _, _, du = jax.lax.while_loop(lambda c: c[3], bound_round,
                                         (held, jnp.zeros_like(q), 0, jnp.asarray(True), jnp.zeros_like(rhs)))
    return du, fx


def arm_pose_ik(robot, side, q_start, q_ref, goal_pos, goal_x, goal_z, d_ho, lo, hi, steps: int = 60,
                weight=1e-3, final_weight=1e-7, pos_scale=POSITION_SCALE, ori_scale=1.0):
    """Arm `side`'s posture (7,) that puts its hand on its goal, near q_ref: `hand_pose_ik` of one
    arm (side may be traced). q_start, q_ref, lo, hi (7,) rad; goal_pos (3,) mm; goal_x, goal_z (3,);
    d_ho mm; weight, final_weight scalars or (7,); pos_scale, ori_scale scalars or (1,).
    Returns (θ (7,), residual norm)."""
    def res(q):
        return _arm_residuals(robot, side, q, goal_pos, goal_x, goal_z, d_ho, pos_scale, ori_scale)

    def cost(r, q, w):
        return jnp.sum(r * r) + jnp.sum(w * (q - q_ref) ** 2)

    eye = jnp.eye(q_start.shape[0], dtype=q_start.dtype)
    weights = [jnp.broadcast_to(jnp.asarray(v, q_start.dtype), q_start.shape) for v in (weight, final_weight)]

    def step(i, carry):
        q, damp, r = carry  # r = res(q), carried from the step that chose q
        w = jnp.where(i < steps // 2, *weights)
        J = jax.jacfwd(res)(q)  # (9, 7)
        A = J.T @ J + (w[:, None] + damp) * eye
        b = J.T @ r + w * (q - q_ref)
        fixed = ((q <= lo) & (b > 0)) | ((q >= hi) & (b < 0))
        dq, _ = _box_newton(A, -b, q, lo, hi, fixed)
        q_new = jnp.clip(q + dq, lo, hi)
        r_new = res(q_new)
        better = cost(r_new, q_new, w) < cost(r, q, w)
        q, r = jnp.where(better, q_new, q), jnp.where(better, r_new, r)
        damp = jnp.clip(jnp.where(better, damp * 0.3, damp * 10.0), 1e-9, 1e6)
        return q, damp, r

    q0 = jnp.clip(q_start, lo, hi)
    q, _, r = jax.lax.fori_loop(0, steps, step, (q0, jnp.asarray(1e-2, q_start.dtype), res(q0)))
    return q, jnp.linalg.norm(r)


def hand_pose_ik(robot, q_start, q_ref, goal_pos, goal_x, goal_z, d_ho, lo, hi, steps: int = 60,
                 weight=1e-3, final_weight=1e-7, pos_scale=POSITION_SCALE, ori_scale=1.0):
    """Both arms' postures (2, 7) that put each hand on its goal, near q_ref (`arm_pose_ik` per arm).

    q_start, q_ref, lo, hi: (2, 7) rad; goal_pos (2, 3) mm; goal_x, goal_z (2, 3); d_ho (2,) mm.
    The weight w of Σ w (θ − θ_ref)² is `weight` for the first half of the steps and `final_weight`
    after (the hand error then shrinks to what the bounds allow); scalars or per joint, (2, 7).
    pos_scale, ori_scale: the residuals' scales (hand_residuals; scalars or (2, 1)). Each step is a
    damped Gauss–Newton step on the joints that are free: a joint at a bound that the gradient
    pushes out stays there, and one that the step takes out of the box stops at its bound while the
    others are solved again (`_box_newton`); a step that only clipped the Newton step at the box
    stalled at a bound (Task 2's P1a2 from the home posture: a residual of 1.02 after 60 steps, 0.03
    rad from P#a's optimum). Returns (θ (2, 7), residual norms (2,)).
    """
    per_arm = [_per_arm(v, q_start) for v in (weight, final_weight, pos_scale, ori_scale)]
    return jax.vmap(lambda s, q0, qr, gp, gx, gz, dh, l, h, w, wf, ps, os_: arm_pose_ik(
        robot, s, q0, qr, gp, gx, gz, dh, l, h, steps, w, wf, ps, os_))(
        jnp.arange(q_start.shape[0]), q_start, q_ref, goal_pos, goal_x, goal_z, d_ho, lo, hi, *per_arm)


def random_unit(num_random: int, seed: int = 0, dtype=jnp.float64):
    """The multi-start's uniform draws u (num_random, 2, 7) in [0, 1) for `seed`: its random starts
    are lo + (hi − lo)·u."""
    return jax.random.uniform(jax.random.PRNGKey(seed), (num_random, 2, 7), dtype)


def arm_seeds(u, is_ref, q_ref, lo, hi):
    """One arm's multi-start seeds (k, 7): q_ref where is_ref (k,), else lo + (hi − lo)·u (u (k, 7))."""
    return jnp.where(is_ref[:, None], q_ref, lo + (hi - lo) * u)


def arm_multi_start(robot, side, seeds, q_ref, goal_pos, goal_x, goal_z, d_ho, lo, hi, steps: int = 60,
                    weight=1e-3, tol=CONVERGED, pos_scale=POSITION_SCALE, ori_scale=1.0, first=None):
    """`arm_pose_ik` of arm `side` from each of seeds (k, 7) (batched): the solution with a residual
    below `tol` nearest θ_ref, else the one with the least residual (ties: the earlier one). first:
    (θ (7,), residual) of a start solved already, the first candidate. Returns (θ (7,), residual norm)."""
    Q, R = jax.vmap(lambda q0: arm_pose_ik(robot, side, q0, q_ref, goal_pos, goal_x, goal_z, d_ho, lo, hi,
                                           steps, weight, pos_scale=pos_scale, ori_scale=ori_scale))(seeds)
    if first is not None:
        Q, R = jnp.concatenate([first[0][None], Q]), jnp.concatenate([jnp.reshape(first[1], (1,)), R])
    score = jnp.where(R < tol, jnp.sum((Q - q_ref) ** 2, axis=1), 1e6 + R)
    best = jnp.argmin(score)
    return Q[best], R[best]


def multi_start_ik(robot, q_start, q_ref, goal_pos, goal_x, goal_z, d_ho, lo, hi,
                   num_random: int = MULTI_START_RANDOM,
                   steps: int = 60, weight=1e-3, tol=CONVERGED, seed=0, pos_scale=POSITION_SCALE,
                   ori_scale=1.0):
    """`hand_pose_ik` from q_start, q_ref and `num_random` uniform draws in [lo, hi] (`random_unit`);
    per arm the solution with a residual below `tol` nearest θ_ref, else the one with the least
    residual (`arm_multi_start`). Returns (θ (2, 7), residual norms (2,))."""
    u = jnp.moveaxis(random_unit(num_random, seed, q_start.dtype), 1, 0)  # (2, num_random, 7)
    per_arm = [_per_arm(v, q_start) for v in (weight, pos_scale, ori_scale)]

    def arm(s, uk, q0, qr, gp, gx, gz, dh, l, h, w, ps, os_):
        seeds = jnp.concatenate([q0[None], qr[None], l + (h - l) * uk])
        return arm_multi_start(robot, s, seeds, qr, gp, gx, gz, dh, l, h, steps, w, tol, ps, os_)
    return jax.vmap(arm)(jnp.arange(q_start.shape[0]), u, q_start, q_ref, goal_pos, goal_x, goal_z, d_ho, lo, hi,
                         *per_arm)


hand_pose_ik_jit = jax.jit(hand_pose_ik, static_argnames=("steps",))
multi_start_ik_jit = jax.jit(multi_start_ik, static_argnames=("num_random", "steps"))


KKT_STEPS = 12  # Newton steps of `hand_kkt`
KKT_TOL = 1e-9  # max |KKT residual| of `hand_kkt` below which its point counts as converged
KKT_BACKTRACKS = 5  # step lengths 1, 1/2, …, 1/16 tried per Newton step (then it stops: far from a KKT point)
KKT_WEIGHTED_STEPS = 20
KKT_WEIGHTED_ROUNDS = 2
"""`hand_kkt`'s second start: KKT_WEIGHTED_ROUNDS rounds of KKT_WEIGHTED_STEPS damped least-squares
steps (`hand_pose_ik`) on Σ λ (θ − θ_ref)²/z_o + ‖e‖² z_p/z_o + ‖o‖², whose minimizer is stationary
for P#a's hand-row Lagrangian at the multipliers z, z updated by (c/b)^½ between rounds (c the
rows' ‖e‖², ‖o‖² there, b = β, δ). Task 2's P1a1: Newton from the first-order start stalls 0.3 rad
from the KKT point, from one round it converges; 5 of the first 32 perturbed P1a1 of
benchmarks/throughput.py with a converged IK needed the second round (a joint at its bound)."""


def _arm_predicted(resid, q0, q_ref, lam, beta, delta, lo, hi):
    """The predicted KKT point (q (7,), z (2,)) of `_arm_kkt` from q0: ν of ∇f = J_rᵀν at q0 (r = 0
    there), then z_p = ‖ν_e‖/(2√β), z_o = ‖ν_o‖/(2√δ) and the point where r = −√β ν_e/‖ν_e‖,
    −√δ ν_o/‖ν_o‖ (to first order); resid(q) the hand residuals (6,) [e, o]."""
    q = jnp.clip(q0, lo, hi)
    r = resid(q)
    Jr = jax.jacfwd(resid)(q)
    nu = jnp.linalg.lstsq(Jr.T, 2.0 * lam * (q - q_ref))[0]
    ne, no = jnp.linalg.norm(nu[:3]), jnp.linalg.norm(nu[3:])
    sb, sd = jnp.sqrt(beta), jnp.sqrt(delta)
    z = jnp.stack([ne / (2.0 * sb), no / (2.0 * sd)])
    r_hat = jnp.concatenate([-sb * nu[:3] / jnp.maximum(ne, 1e-300), -sd * nu[3:] / jnp.maximum(no, 1e-300)])
    return jnp.clip(q + jnp.linalg.lstsq(Jr, r_hat - r)[0], lo, hi), z


def _arm_resid(robot, side: int, goal_pos, goal_x, goal_z, d_ho):
    """q (7,) -> arm `side`'s hand residuals (6,) [e (mm), x_H − x_t, z_H − z_t]; goal_* (3,), d_ho scalar."""
    return lambda q: _arm_residuals(robot, side, q, goal_pos, goal_x, goal_z, d_ho, 1.0, 1.0)


def _arm_kkt(robot, side: int, q, z, q_ref, lam, goal_pos, goal_x, goal_z, d_ho, beta, delta, lo, hi, steps):
    """`hand_kkt`'s Newton steps for one arm from (q, z) (`_arm_predicted`'s point): q, q_ref, lam, lo,
    hi (7,); z (2,); goal_* (3,); d_ho, beta, delta scalars."""
    resid = _arm_resid(robot, side, goal_pos, goal_x, goal_z, d_ho)

    def c(q):  # ‖e‖² − β, ‖o‖² − δ: P#a's hand rows, negated
        r = resid(q)
        return jnp.stack([r[:3] @ r[:3] - beta, r[3:] @ r[3:] - delta])

    def lagr(q, z):
        return jnp.sum(lam * (q - q_ref) ** 2) + z @ c(q)

    def held_at(gL, cq, q, held):
        """(F with the joints in `held` at their bounds, held joints whose multiplier ∇_q L has the
        wrong sign: lower bound ∇L < 0, upper ∇L > 0) from ∇_q L = gL and c = cq at q."""
        wrong = held & (((q <= lo) & (gL < 0)) | ((q >= hi) & (gL > 0)))
        return jnp.concatenate([jnp.where(held, 0.0, gL), cq]), wrong

    def step(carry):
        """A Newton step from q while `running`; otherwise the last pass: ∇c and ∇²L at the final q
        (the ones the steps use, one traced copy) kept for the second-order check."""
        q, z, held, i, moved, F, wrong, gL, cq, _, _, _ = carry
        go = (i < steps) & moved & ((jnp.max(jnp.abs(F)) > 0.1 * KKT_TOL) | jnp.any(wrong))
        G, H = jax.jacfwd(c)(q), jax.hessian(lagr)(q, z)
        A0 = jnp.block([[H, G.T], [G, jnp.zeros((2, 2), q.dtype)]])
        du, fx = _box_newton(A0, -jnp.concatenate([gL, cq]), q, lo, hi, held)
        n0 = jnp.linalg.norm(held_at(gL, cq, q, fx)[0])
        trial = lambda a: (jnp.clip(q + a * du[:7], lo, hi), z + a * du[7:])  # noqa: E731

        def at(a):  # the trial's ∇_q L, c and whether its ‖F‖ decreased enough
            qt, zt = trial(a)
            gt, ct = jax.grad(lagr)(qt, zt), c(qt)
            return gt, ct, jnp.linalg.norm(held_at(gt, ct, qt, fx)[0]) < (1.0 - 1e-4 * a) * n0

        def halve(c_):  # step lengths 1, 1/2, … while the trial's ‖F‖ has not decreased enough (one traced copy)
            a, k = 0.5 * c_[0], c_[1] + 1
            return (a, k) + at(a)

        two = jnp.asarray(2.0, q.dtype)
        a, k, gt, ct, _ = jax.lax.while_loop(lambda c_: (c_[1] < KKT_BACKTRACKS) & ~c_[4], halve,
                                             (two, -1, jnp.zeros_like(gL), jnp.zeros_like(cq), ~go))
        q2, z2 = trial(a)
        good = go & (k < KKT_BACKTRACKS)
        q2, z2 = jnp.where(good, q2, q), jnp.where(good, z2, z)
        gL2, cq2 = jnp.where(good, gt, gL), jnp.where(good, ct, cq)
        held2 = jnp.where(good, fx & ((q2 <= lo) | (q2 >= hi)), held)
        F2, wrong2 = held_at(gL2, cq2, q2, held2)
        # solved with these joints held: let go of those whose bound pulls (then step again)
        let_go = wrong2 & (jnp.max(jnp.abs(F2)) <= 0.1 * KKT_TOL)
        F2 = jnp.where(jnp.concatenate([let_go, jnp.zeros(2, bool)]), jnp.concatenate([gL2, F2[7:]]), F2)
        stepped = (q2, z2, held2 & ~let_go, i + 1, good, F2, wrong2 & ~let_go, gL2, cq2)
        last = (q, z, held, i, moved, F, wrong, gL, cq)
        return tuple(jnp.where(go, u, v) for u, v in zip(stepped, last)) + (G, H, ~go)

    # every joint at a bound is held there first; one whose multiplier has the wrong sign at the
    # solution of the held system is let go (an active-set Newton method on the bounds)
    held = (q <= lo) | (q >= hi)
    gL0, c0 = jax.grad(lagr)(q, z), c(q)
    start = ((q, z, held, 0, jnp.asarray(True)) + held_at(gL0, c0, q, held) + (gL0, c0)
             + (jnp.zeros((2, 7), q.dtype), jnp.zeros((7, 7), q.dtype), jnp.asarray(False)))
    q, z, _, _, _, _, _, gL, cq, G, H, _ = jax.lax.while_loop(lambda c_: ~c_[11], step, start)
    # the KKT residual F (∇L on the free joints, c); fixed: the joints at a bound that ∇L pushes out
    fixed = ((q <= lo) & (gL > 0)) | ((q >= hi) & (gL < 0))
    F = held_at(gL, cq, q, fixed)[0]
    # second-order sufficiency: ∇²L positive definite on the free joints' null space of ∇c
    free = (~fixed).astype(q.dtype)
    G = G * free
    H = H * free[:, None] * free[None, :] + jnp.diag(1.0 - free)
    # left singular vectors (7, 7) of [∇c; fixed joints]ᵀ: those past its rank span its null space
    u, sv, _ = jnp.linalg.svd(jnp.concatenate([G, jnp.diag(1.0 - free)]).T)
    rank = jnp.sum(sv > 1e-10 * jnp.maximum(sv[0], 1e-300))
    null = u * (jnp.arange(7) >= rank)[None, :]
    reduced = null.T @ H @ null + jnp.diag((jnp.arange(7) < rank).astype(q.dtype))
    sosc = jnp.all(jnp.linalg.eigvalsh(0.5 * (reduced + reduced.T)) > 0)
    ok = jnp.all(jnp.isfinite(F)) & (jnp.max(jnp.abs(F)) <= KKT_TOL) & jnp.all(z >= 0) & sosc
    return q, z, jnp.where(fixed & (gL > 0), gL, 0.0), jnp.where(fixed & (gL < 0), -gL, 0.0), ok


def hand_kkt(robot, q, q_ref, lam, goal_pos, goal_x, goal_z, d_ho, beta, delta, lo, hi, steps=KKT_STEPS,
             rounds=KKT_WEIGHTED_ROUNDS):
    """The KKT point of P#a with its hand rows alone (β − ‖e‖² ≥ 0, δ − ‖x_H − x_t‖² − ‖z_H − z_t‖² ≥ 0
    per arm, both taken active) and the joint bounds, near an IK point q: a primal–dual start for P#a,
    whose other rows are inactive at its optimum where the hand has room.

    At the IK point (e ≈ 0) the hand rows' gradients vanish; the multipliers ν of ∇f = J_rᵀν (the
    rows r = 0 as equations) give z_p = ‖ν_e‖/(2√β), z_o = ‖ν_o‖/(2√δ) and the point on the rows'
    boundary to first order; then `steps` Newton steps on the KKT system (∇f + Σ z ∇c = 0, c = 0;
    joints at a bound that ∇L pushes out stay there), each backtracked on ‖F‖, until |F| ≤ KKT_TOL/10
    or a step finds no decrease. Where an arm's Newton steps end without a KKT point, they run again
    from the minimizer of Σ λ (θ − θ_ref)²/z_o + ‖e‖² z_p/z_o + ‖o‖² at the predicted multipliers
    (stationary where the Lagrangian is: far from q the first-order point misses, Newton backtracks
    to a halt): `rounds` rounds (KKT_WEIGHTED_ROUNDS; 0: Newton again from q). steps and rounds may be
    traced (one compiled program for every count); the arms' Newton steps are one vmapped copy, run
    once or twice.
    q, q_ref, lam, lo, hi (2, 7) rad (lam: P#a's λ); goal_* (2, 3); d_ho (2,) mm; beta (2,) mm²; delta (2,).
    Returns (q (2, 7), z (2, 2) the rows' multipliers [position, orientation], z_l, z_u (2, 7) the
    bounds', ok (2,): |KKT residual| ≤ KKT_TOL, z ≥ 0 and ∇²L positive definite on the null space).
    """
    sides = jnp.arange(q.shape[0])
    per_arm = (q_ref, lam, goal_pos, goal_x, goal_z, d_ho, beta, delta, lo, hi)

    def newton(q0):  # both arms' predicted points and Newton steps, one compiled copy (vmapped over the arms)
        def arm(s, q_s, qr, lm, gp, gx, gz, dh, b, d, l, h):
            q_p, z_p = _arm_predicted(_arm_resid(robot, s, gp, gx, gz, dh), q_s, qr, lm, b, d, l, h)
            return _arm_kkt(robot, s, q_p, z_p, qr, lm, gp, gx, gz, dh, b, d, l, h, steps), z_p
        return jax.vmap(arm)(sides, q0, *per_arm)

    def weighted(z):  # the weighted least squares at round 0's predicted multipliers z: the second round's start
        bounds = jnp.stack([beta, delta], axis=1)

        def grow(q_w, z):  # a row left beyond its bound weighs more: z ← z (c/b)^½
            r = hand_residuals(robot, q_w, goal_pos, goal_x, goal_z, d_ho, 1.0, 1.0)
            c = jnp.stack([jnp.sum(r[:, :3] ** 2, axis=1), jnp.sum(r[:, 3:] ** 2, axis=1)], axis=1)
            return z * jnp.sqrt(jnp.clip(c / bounds, 0.1, 10.0))

        def one(k, qz):  # a round; after the first, z grown first
            q_w, z = qz
            z = jax.lax.cond(k > 0, grow, lambda _, z_: z_, q_w, z)
            zp, zo = (jnp.maximum(z[:, i:i + 1], 1e-12) for i in (0, 1))
            q_w, _ = hand_pose_ik(robot, q_w, q_ref, goal_pos, goal_x, goal_z, d_ho, lo, hi, KKT_WEIGHTED_STEPS,
                                  lam / zo, lam / zo, jnp.sqrt(zo / zp), 1.0)
            return q_w, z

        return jax.lax.fori_loop(0, rounds, one, (q, z))[0]

    def round_(carry):  # Newton from q_in; an arm without a KKT point in round 0 takes round 1's
        q_in, out, k, _ = carry
        res, z_p = newton(q_in)
        keep = (k > 0) & out[4]
        out = tuple(jnp.where(keep.reshape((-1,) + (1,) * (a.ndim - 1)), a, b) for a, b in zip(out, res))
        again = (k == 0) & ~jnp.all(res[4])
        return jax.lax.cond(again, weighted, lambda _: q_in, z_p), out, k + 1, again

    zeros = jnp.zeros_like(q)
    none = (zeros, jnp.zeros((q.shape[0], 2), q.dtype), zeros, zeros, jnp.zeros(q.shape[0], bool))
    return jax.lax.while_loop(lambda c: c[3], round_, (q, none, 0, jnp.asarray(True)))[1]

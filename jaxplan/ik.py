"""Hand-pose inverse kinematics of both arms: a start for the final-posture problems P#a.

Damped least squares (Levenberg–Marquardt) per arm on the P#a hand residuals, pulled towards the
reference posture and kept inside the joint bounds:
    min_θ  ‖e(θ)/s‖² + ‖x_H − x_t‖² + ‖z_H − z_t‖² + w·‖θ − θ_ref‖²,   lo ≤ θ ≤ hi,
with e = Hand + dHO·z_H − p_goal (mm) and s = `POSITION_SCALE` mm. Clearances are ignored here:
IPOPT restores them. Pure JAX (fixed number of steps, no host callbacks), so it jits and vmaps.
Units: mm, rad.
"""

import jax
import jax.numpy as jnp

from . import kinematics as K

POSITION_SCALE = 10.0  # mm: a 1 mm position error weighs like a 0.1 axis error
MULTI_START_RANDOM = 6  # random starts of `multi_start_ik` (besides the given start and θ_ref)
CONVERGED = 1e-3  # residual norm (`hand_residuals` units) below which an IK solution counts as converged


def hand_residuals(robot, q_arms, goal_pos, goal_x, goal_z, d_ho, pos_scale=POSITION_SCALE, ori_scale=1.0):
    """(2, 9) residuals [e/s, (x_H − x_t)/o, (z_H − z_t)/o] of both hands; q_arms (2, 7) rad;
    s = pos_scale mm, o = ori_scale (scalars or (2, 1))."""
    e, ex, ez = K.hand_pose_error(K.both_arm_points(robot, q_arms), goal_pos, goal_x, goal_z, d_ho)
    return jnp.concatenate([e / pos_scale, ex / ori_scale, ez / ori_scale], axis=1)


def hand_pose_ik(robot, q_start, q_ref, goal_pos, goal_x, goal_z, d_ho, lo, hi, steps: int = 60,
                 weight=1e-3, final_weight=1e-7, pos_scale=POSITION_SCALE, ori_scale=1.0):
    """Both arms' postures (2, 7) that put each hand on its goal, near q_ref.

    q_start, q_ref, lo, hi: (2, 7) rad; goal_pos (2, 3) mm; goal_x, goal_z (2, 3); d_ho (2,) mm.
    The weight w on ‖θ − θ_ref‖² is `weight` for the first half of the steps and `final_weight` after
    (the hand error then shrinks to what the bounds allow). pos_scale, ori_scale: the residuals'
    scales (hand_residuals). Returns (θ (2, 7), residual norms (2,)).
    """
    def res(q):
        return hand_residuals(robot, q, goal_pos, goal_x, goal_z, d_ho, pos_scale, ori_scale)

    def cost(r, q, w):
        return jnp.sum(r * r, axis=1) + w * jnp.sum((q - q_ref) ** 2, axis=1)

    eye = jnp.eye(q_start.shape[1], dtype=q_start.dtype)
    sides = jnp.arange(q_start.shape[0])

    def step(i, carry):
        q, damp = carry
        w = jnp.where(i < steps // 2, weight, final_weight)
        r = res(q)
        J = jax.jacfwd(res)(q)[sides, :, sides, :]  # (2, 9, 7): each hand on its own arm
        A = jnp.einsum("sri,srj->sij", J, J) + (w + damp)[:, None, None] * eye
        b = jnp.einsum("sri,sr->si", J, r) + w * (q - q_ref)
        q_new = jnp.clip(q - jnp.linalg.solve(A, b[..., None])[..., 0], lo, hi)
        better = cost(res(q_new), q_new, w) < cost(r, q, w)
        q = jnp.where(better[:, None], q_new, q)
        damp = jnp.clip(jnp.where(better, damp * 0.3, damp * 10.0), 1e-9, 1e6)
        return q, damp

    q0 = jnp.clip(q_start, lo, hi)
    q, _ = jax.lax.fori_loop(0, steps, step, (q0, jnp.full(q_start.shape[0], 1e-2, q_start.dtype)))
    return q, jnp.linalg.norm(res(q), axis=1)


def multi_start_ik(robot, q_start, q_ref, goal_pos, goal_x, goal_z, d_ho, lo, hi,
                   num_random: int = MULTI_START_RANDOM,
                   steps: int = 60, weight=1e-3, tol=CONVERGED, seed=0, pos_scale=POSITION_SCALE,
                   ori_scale=1.0):
    """`hand_pose_ik` from q_start, q_ref and `num_random` uniform draws in [lo, hi] (batched); per arm
    the solution with a residual below `tol` nearest θ_ref, else the one with the least residual.
    Returns (θ (2, 7), residual norms (2,))."""
    u = jax.random.uniform(jax.random.PRNGKey(seed), (num_random,) + q_start.shape, q_start.dtype)
    seeds = jnp.concatenate([q_start[None], q_ref[None], lo + (hi - lo) * u])
    solve = lambda q0: hand_pose_ik(robot, q0, q_ref, goal_pos, goal_x, goal_z, d_ho, lo, hi,  # noqa: E731
                                    steps, weight, pos_scale=pos_scale, ori_scale=ori_scale)
    Q, R = jax.vmap(solve)(seeds)  # (S, 2, 7), (S, 2)
    dist = jnp.sum((Q - q_ref) ** 2, axis=2)
    score = jnp.where(R < tol, dist, 1e6 + R)
    best = jnp.argmin(score, axis=0)  # (2,)
    sides = jnp.arange(q_start.shape[0])
    return Q[best, sides], R[best, sides]


hand_pose_ik_jit = jax.jit(hand_pose_ik, static_argnames=("steps",))
multi_start_ik_jit = jax.jit(multi_start_ik, static_argnames=("num_random", "steps"))

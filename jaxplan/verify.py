"""Independent verification of a plan, separate from the solver.

Each stage is re-sampled at >= 10·N_t times and checked: joint limits; every clearance family of the
model (obstacles, other target, own target with its schedule, body, arm-arm) with the margins the
problems used; the true distance, with trimesh, between every sphere and every real box mesh in the
world; the continuity of the chained stages; the final hand pose errors of every P#a against its β
and δ; and that every problem was solved with its rows within problems.ROW_TOLERANCE.
"""


import jax
import numpy as onp

from . import geometry as G
from . import problems as P
from .solution import STATUS_OK
from .exported import Exported
from .nlp import padded
from .trajectory import evaluate



def fine_taus(N_t: int, factor: int = 10):
    """Normalised times of a fine check: factor·N_t steps over [0, 1]."""
    return onp.linspace(0.0, 1.0, factor * int(N_t) + 1)


def _model_rows_fn(robot, Q, ad, eps_obs, eps_tar, psi, eps_own):
    def at(q, eo, et, ps, ew):
        (obs, tar, body, aa), S = P.posture_rows(robot, q, ad, eo, et, ps, True)
        own = P.own_target_rows(S, ad, ew).ravel()
        return {"obstacles": obs, "other_target": tar, "body": body, "arm_arm": aa, "own_target": own}, S

    return jax.vmap(at)(Q, eps_obs, eps_tar, psi, eps_own)


_model_rows = Exported("verify-model-rows", _model_rows_fn)


def stage_postures(bd, bounce, taus):
    """θ at normalised times taus, (N, 22)."""
    return onp.asarray(evaluate(bd, onp.asarray(taus) * float(bd.T), bounce)[0])


def model_families(robot, bd, bounce, ctx, taus, N_t):
    """Per-family worst row at each τ, {name: (N,)}, and the spheres (N, 2, n, 4)."""
    Q = stage_postures(bd, bounce, taus)
    n = len(taus)
    own = ctx.own_schedule is not None and ctx.arms.own_target_on
    eps_own = P.own_margin(taus, N_t, ctx.zeta_own, ctx.own_schedule) if own else onp.zeros(n)
    rows, S = _model_rows(robot, Q, ctx.arms, onp.full(n, ctx.eps_obs), onp.full(n, ctx.eps_tar),
                          onp.full(n, ctx.psi), onp.asarray(eps_own, float))
    out = {}
    for name, v in rows.items():
        v = onp.asarray(v)
        if name == "other_target" and not ctx.arms.other_target_on:
            continue
        if name == "arm_arm" and not ctx.arm_arm:
            continue
        if name == "own_target" and not own:
            continue
        out[name] = v.min(axis=1) if v.shape[1] else onp.full(n, onp.inf)
    lim = P.joint_limit_slack(robot, Q)
    out["joint_limits"] = lim.min(axis=1)
    return out, onp.asarray(S), Q


def model_check(robot, bd, bounce, ctx, taus, N_t):
    """(worst value per family, τ of the worst sample of every run of failing samples)."""
    fam, _, _ = model_families(robot, bd, bounce, ctx, taus, N_t)
    worst = {k: float(v.min()) for k, v in fam.items()}
    where = []
    for name, v in fam.items():
        bad = v < -P.row_tolerance(name, ctx.arms.exact_boxes)
        i = 0
        while i < len(v):
            if bad[i]:
                j = i
                while j < len(v) and bad[j]:
                    j += 1
                k = i + int(onp.argmin(v[i:j]))
                if 0 < k < len(v) - 1:  # the ends are fixed by the P#a problems
                    where.append(float(taus[k]))
                i = j
            else:
                i += 1
    return worst, where


DISTANCE_METHODS = ("trimesh", "jax")
"""How `true_distances` measures the real boxes: trimesh's mesh distance (independent of the
problems' code) or `geometry.sphere_box_clearance` in JAX (exact, batched, one compiled call)."""


def _box_clearances_fn(spheres, boxes):
    """(B, k) sphere_box_clearance of spheres (k, 4) and stacked boxes (B,), mm."""
    return jax.vmap(lambda b: jax.vmap(lambda s: G.sphere_box_clearance(s, b))(spheres))(boxes)


_box_clearances = Exported("verify-box-clearances", _box_clearances_fn)


def box_clearances(spheres, boxes) -> onp.ndarray:
    """True distances (mm, negative inside) from the spheres (k, 4) to scene boxes (a sequence of
    `scene.Box`), in JAX: (len(boxes), k)."""
    b = G.make_boxes(onp.stack([x.position for x in boxes]), onp.stack([x.rotation for x in boxes]),
                     onp.stack([x.size for x in boxes]))
    s = onp.asarray(spheres, float).reshape(-1, 4)
    k = len(s)  # padded to a power of two: one program serves many sample counts
    s = s[padded(onp.arange(k))]
    return onp.asarray(_box_clearances(s, b))[:, :k]


def true_distances(S, ctx, method: str = "trimesh"):
    """Worst true sphere-to-box distance per arm and box, {(side, box): (mm, τ index)}; S (N, 2, n, 4);
    method one of DISTANCE_METHODS."""
    if method not in DISTANCE_METHODS:
        raise ValueError(f"distances = {method!r}: expected one of {list(DISTANCE_METHODS)}")
    from .meshes import sphere_box_distance  # trimesh: only for the independent check

    out = {}
    N, _, n, _ = S.shape
    every = {side: box_clearances(S[:, side], ctx.boxes) for side in (0, 1)} if method == "jax" and ctx.boxes \
        else None
    for side in (0, 1):
        for bi, box in enumerate(ctx.boxes):
            first = n
            for s, name, k in ctx.exempt:
                if s == side and name == box.name:
                    first = min(first, k)
            sph = S[:, side, :n]
            keep = onp.arange(n) < first if first < n else onp.ones(n, bool)
            if every is not None:
                d = every[side][bi].reshape(N, n)[:, keep]
            else:
                d = sphere_box_distance(sph[:, keep].reshape(-1, 4), box).reshape(N, int(keep.sum()))
            i = int(onp.argmin(d.min(axis=1)))
            out[(side, box.name)] = (float(d.min()), i)
    return out


def verify_plan(robot, plan, factor: int = 10, distances: str = "trimesh") -> dict:
    """Check every stage of a plan; returns a JSON-ready report with `passed` and its failures.
    distances: how the true sphere–box distances are measured (DISTANCE_METHODS)."""
    if distances not in DISTANCE_METHODS:
        raise ValueError(f"distances = {distances!r}: expected one of {list(DISTANCE_METHODS)}")
    stages, failures = [], []
    for st in plan.stages:
        taus = fine_taus(st.N_t, factor)
        fam, S, Q = model_families(robot, st.boundary, st.bounce, st.check, taus, st.N_t)
        worst = {k: float(v.min()) for k, v in fam.items()}
        true = true_distances(S, st.check, distances)
        worst_true = min(true.items(), key=lambda kv: kv[1][0])
        entry = {
            "movement": st.movement, "stage": st.name, "t0": st.t0, "T": float(st.boundary.T),
            "samples": len(taus), "model": worst,
            "true_min_distance_mm": worst_true[1][0],
            "true_worst": {"arm": ("right", "left")[worst_true[0][0]], "box": worst_true[0][1],
                           "t": st.t0 + float(taus[worst_true[1][1]]) * float(st.boundary.T)},
            "exempt": [[("right", "left")[s], n, k] for s, n, k in st.check.exempt],
        }
        for name, v in worst.items():
            if v < -P.row_tolerance(name, st.check.arms.exact_boxes):
                failures.append(f"movement {st.movement} {st.name}: {name} violated by {-v:.3g}")
        for (side, box), (dist, i) in true.items():
            if dist < 0:
                t = st.t0 + float(taus[i]) * float(st.boundary.T)
                failures.append(f"movement {st.movement} {st.name}: {('right', 'left')[side]} arm sphere "
                                f"{-dist:.2f} mm inside the box {box} at t = {t:.3f} s")
        stages.append(entry)
    # chaining: positions and velocities match at the stage junctions
    jumps = []
    for a, b in zip(plan.stages[:-1], plan.stages[1:]):
        pa, va, aa = (onp.asarray(z)[0] for z in evaluate(a.boundary, onp.array([float(a.boundary.T)]), a.bounce))
        pb, vb, ab = (onp.asarray(z)[0] for z in evaluate(b.boundary, onp.array([0.0]), b.bounce))
        jumps.append({"t": b.t0, "position": float(onp.abs(pa - pb).max()),
                      "velocity": float(onp.abs(va - vb).max()),
                      "acceleration": float(onp.abs(aa - ab).max())})
        if (abs(a.t0 + float(a.boundary.T) - b.t0) > 1e-9 or jumps[-1]["position"] > 1e-9
                or jumps[-1]["velocity"] > 1e-9):
            failures.append(f"stages at t = {b.t0:.3f} s do not chain (position or velocity jump)")
    hand = {r.name: r.hand_errors for r in plan.problems if r.hand_errors}
    for name, errs in hand.items():
        for side, e in errs.items():
            if e["position_mm"] ** 2 > e["beta_mm2"] + P.ROW_TOLERANCE["hand_position"]:
                failures.append(f"{name}: {side} hand {e['position_mm']:.3g} mm from its goal, beyond "
                                f"sqrt(beta) = {e['beta_mm2'] ** 0.5:.3g} mm")
            if e["orientation"] > e["delta"] + P.ROW_TOLERANCE["hand_orientation"]:
                failures.append(f"{name}: {side} hand orientation error {e['orientation']:.3g} beyond "
                                f"delta = {e['delta']:.3g}")
    for r in plan.problems:
        if r.status not in STATUS_OK:
            failures.append(f"{r.name}: IPOPT status {r.status} ({r.message})")
        for fam, v in r.violated.items():
            failures.append(f"{r.name}: {fam} violated by {v:.3g} at the returned solution")
    return {"passed": not failures, "failures": failures, "stages": stages, "junctions": jumps,
            "hand_errors": hand, "factor": factor, "distances": distances}

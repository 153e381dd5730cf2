"""Collision geometry: scene boxes (exact distances or ellipsoids) and the clearance functions.

Pure JAX. Units: mm, rad. Each clearance is >= 0 when the constraint holds (reference §2.2–§2.5).
"""

import math

import jax
import jax.numpy as jnp
import numpy as onp

from ._jvp import variable_rule
from ._pytree import array_module, canonical, pytree_dataclass

COLLISION_MODELS = ("box", "inscribed", "enclosing")
"""How a box enters the model: `box` its exact distance (the default: no leaks), `inscribed` the
reference's ellipsoid of semi-axes = half sizes (reproduces the paper, leaves corners uncovered),
`enclosing` sqrt(3) times the inflated semi-axes (contains the inflated box)."""
ELLIPSOID_SIZES = {"inscribed": 1.0, "enclosing": math.sqrt(3.0)}
"""Scale of the ellipsoid semi-axes of the two ellipsoid models."""


def check_collision(model: str) -> str:
    """`model` if it is one of COLLISION_MODELS, else a ValueError naming it."""
    if model not in COLLISION_MODELS:
        raise ValueError(f"collision: expected one of {list(COLLISION_MODELS)}, got {model!r}")
    return model


def rpy_matrix(rpy):
    """Rotation R = Rz(roll)·Ry(pitch)·Rx(yaw) of the reference's RPY convention (§2.2), (..., 3, 3).

    rpy (..., 3) rad = (roll about z, pitch about y, yaw about x).
    """
    xp = array_module(rpy)  # numpy for host data (a scene's boxes and targets: no device op per call)
    rpy = xp.asarray(rpy, dtype=float)
    r, p, y = rpy[..., 0], rpy[..., 1], rpy[..., 2]
    cr, sr, cp, sp, cy, sy = xp.cos(r), xp.sin(r), xp.cos(p), xp.sin(p), xp.cos(y), xp.sin(y)
    return xp.stack(
        [
            xp.stack([cr * cp, cr * sp * sy - sr * cy, cr * sp * cy + sr * sy], -1),
            xp.stack([sr * cp, sr * sp * sy + cr * cy, sr * sp * cy - cr * sy], -1),
            xp.stack([-sp, cp * sy, cp * cy], -1),
        ],
        -2,
    )


def rpy_from_matrix(R):
    """(roll, pitch, yaw) rad of a rotation (3, 3) in the convention of `rpy_matrix` (host side;
    pitch in [−π/2, π/2])."""
    R = onp.asarray(R, dtype=float)
    pitch = math.asin(max(-1.0, min(1.0, -R[2, 0])))
    return onp.array([math.atan2(R[1, 0], R[0, 0]), pitch, math.atan2(R[2, 1], R[2, 2])])


@pytree_dataclass
class Boxes:
    """Oriented boxes, batched along leading axes: centre (..., 3) mm, rotation (..., 3, 3) (axes as
    columns), half sizes (..., 3) mm, and the ellipsoid scale (...,) that the ellipsoid models use."""

    center: jnp.ndarray
    rotation: jnp.ndarray
    half_size: jnp.ndarray
    scale: jnp.ndarray


def make_boxes(center, rotation, size, model: str = "box") -> Boxes:
    """Boxes (centres mm, rotations, full sizes mm) for a collision model (COLLISION_MODELS)."""
    check_collision(model)
    xp = array_module(center, rotation, size)  # built on the host where concrete, then one transfer
    center = xp.asarray(center, xp.float64)
    return canonical(Boxes(
        center=center,
        rotation=xp.asarray(rotation, xp.float64),
        half_size=0.5 * xp.asarray(size, xp.float64),
        scale=xp.full(center.shape[:-1], ELLIPSOID_SIZES.get(model, 1.0)),
    ))


def mm(A, B):
    """Matrix product of small matrices as a sum of outer-product terms, term by term: elementwise
    operations that XLA fuses on CPU (a `dot` per 4x4 product is a separate kernel call, the main
    cost of small-kernel FK, and a reduction over the short axis runs slower than the terms)."""
    out = A[..., :, 0, None] * B[..., None, 0, :]
    for k in range(1, A.shape[-1]):
        out = out + A[..., :, k, None] * B[..., None, k, :]
    return out


def mv(A, v):
    """Matrix-vector product A·v, term by term (see `mm`)."""
    out = A[..., 0] * v[..., 0, None]
    for k in range(1, A.shape[-1]):
        out = out + A[..., k] * v[..., k, None]
    return out


def _local(point, box: Boxes):
    """Rᵀ(p − c): a point (3,) in the box frame, mm."""
    return mv(box.rotation.T, point - box.center)


def sphere_ellipsoid_clearance(sphere, box: Boxes, eps=0.0):
    """Σ_k [ R_{:,k}ᵀ(p − c) / (s·(a_k + r + ε_k)) ]² − 1 ≥ 0 outside (reference §2.2).

    sphere (4,) = centre (mm), radius (mm); box unbatched, a_k its half sizes; eps scalar or (3,) mm,
    the clearance margin added to every semi-axis (zeta_obs, zeta_tar or epsilon(t_i)). s = 1 is the
    reference's inscribed ellipsoid; s = sqrt(3) encloses the box inflated by r + ε.
    """
    denom = box.scale * (box.half_size + sphere[3] + eps)
    return jnp.sum((_local(sphere[:3], box) / denom) ** 2) - 1.0


def _signed_distance_of_gaps(q):
    """‖max(q, 0)‖ + min(max_k q_k, 0) of the gaps q = |l| − a (3,), the norm's derivative 0 where q ≤ 0."""
    out2 = jnp.sum(jnp.maximum(q, 0.0) ** 2)
    outside = out2 > 0.0
    out = jnp.where(outside, jnp.sqrt(jnp.where(outside, out2, 1.0)), 0.0)
    return out + jnp.minimum(jnp.max(q), 0.0)


def _box_signed_distance(point, box: Boxes):
    return _signed_distance_of_gaps(jnp.abs(_local(point, box)) - box.half_size)


def _gap_gradient(point, box: Boxes):
    """∂sd/∂l (3,) at the point's local coordinates l, and l: JAX's derivative of the gap formula."""
    l = _local(point, box)
    sign = jnp.where(l < 0.0, -1.0, 1.0)  # d|l|/dl as JAX's own (+1 at 0: the face of the +axis)
    return sign * jax.grad(_signed_distance_of_gaps)(jnp.abs(l) - box.half_size), l


def _box_distance_gradient(point, box: Boxes):
    """∇sd (3,) = R ∂sd/∂l."""
    return mv(box.rotation, _gap_gradient(point, box)[0])


def _box_gradient_tangent(grad, point, t, box: Boxes):
    """∇²sd · t: outside, R (diag(q > 0) − u uᵀ) Rᵀ t / ‖max(q, 0)‖ with u = ∂sd/∂l (the nearest
    point's unit vector in the box frame); inside, 0 (sd is linear in each face's region)."""
    u, l = _gap_gradient(point, box)
    q = jnp.abs(l) - box.half_size
    out2 = jnp.sum(jnp.maximum(q, 0.0) ** 2)
    outside = out2 > 0.0
    inv = jnp.where(outside, 1.0 / jnp.sqrt(jnp.where(outside, out2, 1.0)), 0.0)
    tl = mv(box.rotation.T, t)  # Rᵀ t
    hl = inv * (jnp.where(q > 0.0, tl, 0.0) - u * jnp.dot(u, tl))
    return mv(box.rotation, hl)


box_distance_gradient = variable_rule(_box_distance_gradient, _box_gradient_tangent)


def _box_distance_tangent(d, point, t, box: Boxes):
    """∇sd · t."""
    return jnp.dot(box_distance_gradient(point, box), t)


box_signed_distance = variable_rule(_box_signed_distance, _box_distance_tangent)
"""box_signed_distance(point, box): signed distance (mm) from a point (3,) to a box: ‖max(q, 0)‖ +
min(max_k q_k, 0), q = |l| − a, l = Rᵀ(p − c); differentiated in the point by its gradient rule (the
derivatives of the formula itself, fewer operations per tangent).

Outside it is the exact Euclidean distance, C¹ (its gradient is the unit vector from the nearest point
of the box), with a second derivative that jumps where the nearest point moves from a face to an edge
or a corner. Inside it is minus the depth to the nearest face (gradient: that face's outward normal;
where two faces are equally near, the average of their normals, JAX's choice for ties of max). The
norm's derivative is taken as 0 where q ≤ 0 (never NaN)."""


def sphere_box_clearance(sphere, box: Boxes, eps=0.0):
    """sd(p) − r − ε ≥ 0 when the sphere (4,) keeps a clearance ε (mm) from the box: mm.

    The true distance from the sphere's surface to the box minus ε (box_signed_distance); eps scalar.
    """
    return box_signed_distance(sphere[:3], box) - sphere[3] - eps


def sphere_solid_clearance(sphere, box: Boxes, eps, exact: bool):
    """The clearance row of a sphere and a box: the exact distance (`exact`, mm,
    sphere_box_clearance) or the box's ellipsoid (dimensionless, sphere_ellipsoid_clearance)."""
    if exact:
        return sphere_box_clearance(sphere, box, eps)
    return sphere_ellipsoid_clearance(sphere, box, eps)


def sphere_sphere_clearance(a, b, gamma=0.0):
    """‖p_a − p_b‖² − (r_a + r_b + γ)² ≥ 0 when apart (reference §2.5); spheres (4,), γ mm."""
    d = a[:3] - b[:3]
    return jnp.dot(d, d) - (a[3] + b[3] + gamma) ** 2


def torso_clearance(point, radius, torso_center, torso_size):
    """(x/(a + r))² + (y/(b + r))² − 1 ≥ 0 outside the torso's elliptic cylinder (reference §2.4).

    point (3,) mm, radius mm; a, b = torso_size[:2]/2 about torso_center's x, y; infinite along z.
    """
    a = 0.5 * torso_size[:2] + radius
    d = point[:2] - torso_center[:2]
    return jnp.sum((d / a) ** 2) - 1.0

"""Collision geometry: scene boxes as ellipsoids, and the clearance functions of the model.

Pure JAX. Units: mm, rad. Each clearance is >= 0 when the constraint holds (reference §2.2–§2.5).
"""

import math

import jax.numpy as jnp

from ._pytree import pytree_dataclass

ELLIPSOID_SIZES = {"inscribed": 1.0, "enclosing": math.sqrt(3.0)}
"""Scale of the ellipsoid semi-axes: `inscribed` = half box sizes (the reference), `enclosing` =
sqrt(3) times the half sizes, so that the (sphere-inflated) ellipsoid contains the (inflated) box."""


def rpy_matrix(rpy):
    """Rotation R = Rz(roll)·Ry(pitch)·Rx(yaw) of the reference's RPY convention (§2.2), (..., 3, 3).

    rpy (..., 3) rad = (roll about z, pitch about y, yaw about x).
    """
    rpy = jnp.asarray(rpy)
    r, p, y = rpy[..., 0], rpy[..., 1], rpy[..., 2]
    cr, sr, cp, sp, cy, sy = jnp.cos(r), jnp.sin(r), jnp.cos(p), jnp.sin(p), jnp.cos(y), jnp.sin(y)
    return jnp.stack(
        [
            jnp.stack([cr * cp, cr * sp * sy - sr * cy, cr * sp * cy + sr * sy], -1),
            jnp.stack([sr * cp, sr * sp * sy + cr * cy, sr * sp * cy - cr * sy], -1),
            jnp.stack([-sp, cp * sy, cp * cy], -1),
        ],
        -2,
    )


@pytree_dataclass
class Ellipsoid:
    """Ellipsoids, batched along leading axes: centre (..., 3) mm, rotation (..., 3, 3) (axes as
    columns), semi-axes (..., 3) mm (the box half sizes), scale (...,) of the semi-axes."""

    center: jnp.ndarray
    rotation: jnp.ndarray
    semi_axes: jnp.ndarray
    scale: jnp.ndarray


def box_ellipsoid(center, rotation, size, kind: str = "inscribed") -> Ellipsoid:
    """The ellipsoid of a box (centre mm, rotation, full sizes mm) of the given kind (ELLIPSOID_SIZES)."""
    if kind not in ELLIPSOID_SIZES:
        raise ValueError(f"ellipsoid: expected one of {sorted(ELLIPSOID_SIZES)}, got {kind!r}")
    center = jnp.asarray(center)
    return Ellipsoid(
        center=center,
        rotation=jnp.asarray(rotation),
        semi_axes=0.5 * jnp.asarray(size),
        scale=jnp.full(center.shape[:-1], ELLIPSOID_SIZES[kind]),
    )


def sphere_ellipsoid_clearance(sphere, ellipsoid: Ellipsoid, eps=0.0):
    """Σ_k [ R_{:,k}ᵀ(p − c) / (s·(a_k + r + ε_k)) ]² − 1 ≥ 0 outside (reference §2.2).

    sphere (4,) = centre (mm), radius (mm); ellipsoid unbatched; eps scalar or (3,) mm, the
    clearance margin added to every semi-axis (zeta_obs, zeta_tar or epsilon(t_i)). s = 1 is the
    reference's inscribed ellipsoid; s = sqrt(3) encloses the box inflated by r + ε.
    """
    local = jnp.sum(ellipsoid.rotation * (sphere[:3] - ellipsoid.center)[:, None], axis=0)  # Rᵀ(p − c)
    denom = ellipsoid.scale * (ellipsoid.semi_axes + sphere[3] + eps)
    return jnp.sum((local / denom) ** 2) - 1.0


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

"""Real geometry with trimesh: box meshes of scene objects, true distances, and GLB export.

Host side (numpy); never used inside traced code. Units: mm.
"""

from pathlib import Path

import numpy as onp
import trimesh

COLORS = {
    "Table": (170, 140, 100, 255), "Base": (90, 90, 90, 255), "BlueColumn": (40, 80, 220, 255),
    "GreenColumn": (40, 170, 60, 255), "RedColumn": (210, 40, 40, 255),
    "MagentaColumn": (200, 40, 200, 255),
}
ARM_COLORS = ((240, 160, 40, 120), (40, 200, 220, 120))


def box_mesh(box) -> trimesh.Trimesh:
    """The box of a scene object (`scene.Box`) as a mesh in world coordinates."""
    T = onp.eye(4)
    T[:3, :3], T[:3, 3] = box.rotation, box.position
    return trimesh.creation.box(extents=box.size, transform=T)


def sphere_box_distance(spheres, box) -> onp.ndarray:
    """True distance from each sphere's surface to the box mesh, (n,) mm; negative = penetration.

    spheres (n, 4) = centre, radius. Uses trimesh's signed distance (positive inside the mesh).
    """
    spheres = onp.asarray(spheres, dtype=onp.float64).reshape(-1, 4)
    sd = trimesh.proximity.signed_distance(box_mesh(box), spheres[:, :3])
    return -sd - spheres[:, 3]


def scene_to_trimesh(scene, spheres=None, sphere_colors=None) -> trimesh.Scene:
    """A trimesh scene with every object's box and, optionally, spheres: an array (..., n, 4) or a
    list of (n_i, 4) groups (e.g. each arm at each key frame), coloured by group."""
    out = trimesh.Scene()
    for box in scene.objects:
        mesh = box_mesh(box)
        mesh.visual.face_colors = COLORS.get(box.name, (200, 200, 120, 255))
        out.add_geometry(mesh, node_name=box.name, geom_name=box.name)
    if spheres is not None:
        if isinstance(spheres, (list, tuple)):
            groups = [onp.asarray(g, dtype=onp.float64) for g in spheres]
        else:
            spheres = onp.asarray(spheres, dtype=onp.float64)
            groups = spheres.reshape(-1, *spheres.shape[-2:]) if spheres.ndim > 2 else spheres[None]
        for g, group in enumerate(groups):
            color = (sphere_colors or ARM_COLORS)[g % len(sphere_colors or ARM_COLORS)]
            for i, (x, y, z, r) in enumerate(group):
                ball = trimesh.creation.icosphere(subdivisions=2, radius=max(float(r), 1.0))
                ball.apply_translation((x, y, z))
                ball.visual.face_colors = color
                out.add_geometry(ball, node_name=f"sphere_{g}_{i}", geom_name=f"sphere_{g}_{i}")
    return out


def export_glb(tm_scene: trimesh.Scene, path) -> Path:
    """Write a trimesh scene as binary glTF (GLB); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(tm_scene.export(file_type="glb"))
    return path

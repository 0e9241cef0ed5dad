"""Point-to-mesh distances from Open3D's ray-casting scene: an implementation independent
of the project's own geometry, for tests."""

from __future__ import annotations

import numpy as np


def point_to_mesh(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Each point's unsigned distance to the triangle mesh ``(vertices, faces)``."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.t.geometry.TriangleMesh.from_legacy(
            o3d.geometry.TriangleMesh(
                o3d.utility.Vector3dVector(np.asarray(vertices, dtype=np.float64)),
                o3d.utility.Vector3iVector(np.asarray(faces, dtype=np.int32)),
            )
        )
    )
    query = o3d.core.Tensor(np.asarray(points, dtype=np.float32))  # type: ignore[call-overload]
    out: np.ndarray = scene.compute_distance(query).numpy()
    return out

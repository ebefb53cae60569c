"""Old location of the geometry kernel :mod:`dig_models.geometry.mesh_queries`; re-exports its names."""
from dig_models.geometry.mesh_queries import *  # noqa: F401,F403
from dig_models.geometry.mesh_queries import (ClosestPoints, MeshQuery, face_areas,  # noqa: F401
                                              interpenetration_ratio, vertex_normals)

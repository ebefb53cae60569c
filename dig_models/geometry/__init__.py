"""Geometry on triangle meshes: closest points, signed distances, normals, areas."""

"""The fit as glTF binaries: ``fit.glb`` (body and garments in the camera frame, with the
camera) and ``canonical.glb`` (the garments in canonical body space), written with trimesh.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from dig_models.files import atomic_write

# 180° about x: OpenCV's camera axes (x right, y down, z forward) to glTF's (x right, y up, z
# towards the viewer)
OPENCV_TO_GLTF = np.diag([1.0, -1.0, -1.0, 1.0])
ROOT = "camera_frame"


def _numpy(a) -> np.ndarray:
    return a.detach().cpu().numpy() if hasattr(a, "detach") else np.asarray(a)


def _mesh(vertices, faces, name: str, rgb):
    """A trimesh mesh, vertex order kept, with one PBR material of colour ``rgb`` (0..255)."""
    import trimesh
    from trimesh.visual.material import PBRMaterial

    material = PBRMaterial(name=name, baseColorFactor=[*(int(v) for v in rgb), 255], metallicFactor=0.0,
                           roughnessFactor=0.8, doubleSided=True)
    return trimesh.Trimesh(_numpy(vertices).astype(np.float32), _numpy(faces).astype(np.int64), process=False,
                           visual=trimesh.visual.TextureVisuals(material=material))


def gltf_camera(fy: float, width: int, height: int, znear: float = 0.01) -> dict:
    """A glTF perspective camera of an image ``width`` × ``height`` with vertical focal length
    ``fy`` pixels: yfov = 2·atan(height / (2·fy)), aspectRatio = width / height. glTF has no
    principal point: the field of view matches, an off-centre principal point is not kept."""
    return {"name": "camera", "type": "perspective",
            "perspective": {"yfov": 2.0 * math.atan(height / (2.0 * fy)), "aspectRatio": width / height,
                            "znear": znear}}


def scene_glb(meshes: dict, colours: dict, camera: dict | None = None,
              root_transform: np.ndarray | None = None) -> bytes:
    """GLB bytes of ``meshes`` (name -> (vertices, faces)): one node, one mesh and one material
    per name, coloured ``colours[name]`` (RGB 0..255), all children of one root node with
    ``root_transform`` (4×4; None: identity); ``camera`` (:func:`gltf_camera`) becomes a node
    at the origin with the identity transform (a glTF camera looks along its −z, y up)."""
    import trimesh

    scene = trimesh.Scene(base_frame="world")
    scene.graph.update(frame_to=ROOT, frame_from="world",
                       matrix=np.eye(4) if root_transform is None else root_transform)
    for name, (v, f) in meshes.items():
        scene.add_geometry(_mesh(v, f, name, colours[name]), node_name=name, geom_name=name, parent_node_name=ROOT)

    def add_camera(tree: dict) -> None:
        if camera is None:
            return
        tree["cameras"] = [camera]
        tree["nodes"].append({"name": "camera", "camera": 0})
        tree["scenes"][0]["nodes"].append(len(tree["nodes"]) - 1)

    return trimesh.exchange.gltf.export_glb(scene, include_normals=True, tree_postprocessor=add_camera)


def write_fit_glb(path: str | Path, meshes: dict, colours: dict, camera) -> None:
    """``fit.glb``, atomically: ``meshes`` (name -> (vertices, faces), camera frame with OpenCV
    axes, metres) under a root node turned 180° about x (to glTF's y up, z towards the viewer),
    and ``camera`` (:class:`fitting.camera.Camera`, the fitted one; :func:`gltf_camera`) at the
    origin, so a viewer looking through it sees the photo's view (up to the principal point)."""
    atomic_write(path, scene_glb(meshes, colours, gltf_camera(camera.fy, camera.width, camera.height),
                                 OPENCV_TO_GLTF))


def write_canonical_glb(path: str | Path, meshes: dict, colours: dict) -> None:
    """``canonical.glb``, atomically: ``meshes`` in canonical body space (metres, y up, facing
    +z: already glTF's axes, so no root rotation), no camera."""
    atomic_write(path, scene_glb(meshes, colours))

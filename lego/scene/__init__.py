"""Scene input: cameras, the Gaussian field and its PLY files, and the scene loaders."""

from lego.scene.cameras import Cameras, look_at, opengl_c2w_to_viewmat
from lego.scene.gaussians import Gaussians
from lego.scene.ply import read_ply, write_ply
from lego.scene.record import PointCloud, SceneRecord

__all__ = [
    "Cameras", "look_at", "opengl_c2w_to_viewmat", "Gaussians", "read_ply", "write_ply", "PointCloud",
    "SceneRecord",
]

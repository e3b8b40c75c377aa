"""Scene input: cameras, the Gaussian field and its PLY files, and the scene loaders."""

from lego.scene.cameras import Cameras, look_at, opengl_c2w_to_viewmat
from lego.scene.gaussians import Gaussians
from lego.scene.loaders import detect_format, find_gaussians, load_scene
from lego.scene.ply import read_ply, read_points_ply, write_ply
from lego.scene.record import PointCloud, SceneRecord
from lego.scene.summary import summarize_gaussians, summarize_scene
from lego.scene.undistort import UndistortedSceneRecord

__all__ = [
    "Cameras", "look_at", "opengl_c2w_to_viewmat", "Gaussians", "read_ply", "write_ply", "read_points_ply",
    "PointCloud", "SceneRecord", "UndistortedSceneRecord", "load_scene", "detect_format", "find_gaussians",
    "summarize_scene", "summarize_gaussians",
]

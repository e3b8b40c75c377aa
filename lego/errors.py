"""The one exception family of the trainer.

Every failure a user can cause (a bad path, a malformed file, a missing model, a wrong option) is a
`LegoError` subclass whose message says what was wrong, where, and what to do. The CLI turns any
`LegoError` into ``Error: ...`` on stderr and exit code 2; anything else is a bug and keeps its
traceback.

Add a subclass here (one per kind of failure) rather than raising `LegoError` itself.
"""

from __future__ import annotations

__all__ = [
    "LegoError",
    "SceneError",
    "ImageError",
    "PlyError",
    "MaskError",
    "ModelError",
    "ConfigError",
    "RunDirError",
    "DependencyError",
]


class LegoError(Exception):
    """Base of every user-facing trainer error."""


class SceneError(LegoError):
    """A scene directory or camera file is missing, malformed, or inconsistent."""


class ImageError(SceneError):
    """Images listed by a scene are missing or unreadable."""


class PlyError(LegoError):
    """A Gaussian PLY file is truncated, malformed, lacks properties, or holds NaN."""


class MaskError(LegoError):
    """Masks are malformed or do not match the views they belong to."""


class ModelError(LegoError):
    """A model directory (ONNX encoder, SAM) is missing files or has the wrong inputs/outputs."""


class ConfigError(LegoError):
    """An option or parameter has an invalid value."""


class RunDirError(LegoError):
    """A run directory is unreadable or was produced by an incompatible run."""


class DependencyError(LegoError):
    """An optional dependency (gsplat, open_clip, CUDA) is needed for what was asked but absent."""

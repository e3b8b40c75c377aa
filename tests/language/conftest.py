"""Fixtures of the language tests: one tiny CLIP model directory per session."""

from __future__ import annotations

import pytest

from fixtures.tiny_clip import make_tiny_clip


@pytest.fixture(scope="session")
def tiny_clip_dir(tmp_path_factory):
    return make_tiny_clip(tmp_path_factory.mktemp("models") / "tiny-clip")

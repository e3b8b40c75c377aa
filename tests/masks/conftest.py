"""Fixtures of the mask tests: tiny SAM ONNX directories and the tiny SAM ONNX model folders."""

from __future__ import annotations

from pathlib import Path

import pytest

from fixtures.tiny_sam import make_model_dir


@pytest.fixture(scope="session")
def sam_dir(tmp_path_factory) -> Path:
    """The default tiny SAM: discs of radius 3 / 5 / 8 (subpart / part / whole), IoU 0.90 / 0.93 / 0.96."""
    return make_model_dir(tmp_path_factory.mktemp("models") / "tiny-sam")


@pytest.fixture(scope="session")
def make_sam_dir(tmp_path_factory):
    """Build a tiny SAM directory with other decoder settings (see fixtures.tiny_sam.build_decoder)."""

    def make(**decoder_kwargs) -> Path:
        return make_model_dir(tmp_path_factory.mktemp("models") / "tiny-sam-variant", **decoder_kwargs)

    return make

"""Fixtures of the batch tests: the small ClearPose-layout dataset of tests/builders.py."""

from pathlib import Path

import pytest
from builders import make_clearpose


@pytest.fixture(scope="module")
def clearpose(tmp_path_factory) -> Path:
    """The two-scene ClearPose-layout root (5 frames), written once per module."""
    return make_clearpose(tmp_path_factory.mktemp("data") / "clearpose")

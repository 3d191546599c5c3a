"""Fixtures of the SDK tests."""

import pytest

from transnet_infer import Estimator


@pytest.fixture(scope="session")
def est() -> Estimator:
    """One Estimator on the bundled models (CPU, onnxruntime), shared: it keeps no state between calls."""
    return Estimator()

import numpy as np
import pytest


@pytest.fixture
def noise_texture() -> np.ndarray:
    return np.random.default_rng(1).uniform(0.0, 1.0, (24, 24, 3))

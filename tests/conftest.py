import numpy as np
import pytest

from vlarmor.demos import collect


@pytest.fixture
def noise_texture() -> np.ndarray:
    return np.random.default_rng(1).uniform(0.0, 1.0, (24, 24, 3))


@pytest.fixture(scope="session")
def demos(tmp_path_factory) -> str:
    """One expert demonstration per goal task (read only: shared by every test file)."""
    path = tmp_path_factory.mktemp("demos") / "goal.hdf5"
    collect("goal", 1, path, noise=0.1)
    return str(path)

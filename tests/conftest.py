"""Shared fixtures: an isolated Minari storage, and the good/bad-actions task."""

import sys

import gymnasium
import numpy as np
import pytest
import torch as th

from tests.good_bad import GoodBadEnv, make_good_bad_dataset


@pytest.fixture(scope="session", autouse=True)
def single_threaded_torch():
    """The test networks are tiny: thread hand-offs cost more than they save, and pytest -n 2 fills both cores."""
    threads = th.get_num_threads()
    th.set_num_threads(1)
    yield
    th.set_num_threads(threads)


@pytest.fixture(scope="session", autouse=True)
def isolated_minari_storage(tmp_path_factory: pytest.TempPathFactory):
    """Every test reads and writes Minari datasets in a fresh folder, never in ~/.minari."""
    mp = pytest.MonkeyPatch()
    mp.setenv("MINARI_DATASETS_PATH", str(tmp_path_factory.mktemp("minari")))
    yield
    mp.undo()


@pytest.fixture(autouse=True)
def restore_gymnasium_time_limit():
    """
    Importing rl_zoo3 (the zoo tests, the dataset builder) replaces gymnasium's TimeLimit process-wide by its
    PatchedTimeLimit, which adds ``info["TimeLimit.truncated"]``; put gymnasium's own back after every test so
    what a test sees does not depend on which tests ran before it.
    """
    yield
    gym_patches = sys.modules.get("rl_zoo3.gym_patches")
    if gym_patches is not None:
        original = gym_patches.PatchedTimeLimit.__bases__[0]
        gymnasium.wrappers.TimeLimit = original
        gymnasium.wrappers.common.TimeLimit = original
        gymnasium.envs.registration.TimeLimit = original


@pytest.fixture
def good_bad_env() -> GoodBadEnv:
    return GoodBadEnv()


@pytest.fixture(scope="session")
def good_bad_dataset() -> dict[str, np.ndarray]:
    return make_good_bad_dataset()

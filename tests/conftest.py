"""Shared fixtures."""

from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path

import pytest
import torch

# Under pytest-xdist each worker owns one core, so torch runs one thread per worker, and so do
# the processes the tests start: two workers with two threads each oversubscribe the two cores,
# which slows every op far more than the second thread gains. Scripts run in-process call
# torch.set_num_threads(args.threads); under xdist that call is capped at one thread.
if os.environ.get("PYTEST_XDIST_WORKER"):
    os.environ["OMP_NUM_THREADS"] = "1"
    _set_num_threads = torch.set_num_threads
    torch.set_num_threads = lambda threads: _set_num_threads(1)  # noqa: ARG005
    torch.set_num_threads(1)

ROOT = Path(__file__).resolve().parents[1]


def load_module(folder: str, name: str):
    """The flat script ``<folder>/<name>.py`` imported as a module (for module fixtures too)."""
    spec = importlib.util.spec_from_file_location(name, ROOT / folder / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses resolve their module's annotations through it
    spec.loader.exec_module(module)
    return module


@pytest.fixture
def one_thread():
    """torch at one thread for the test, the caller's count restored after it."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture
def load_script():
    """``load_script("examples", "mppi_pendulum")``: a flat script imported as a module."""
    return load_module


@pytest.fixture
def random_store():
    """``random_store(n, t, obs_dim, action_dim)``: an in-memory store of ``n`` episodes of
    ``t`` steps of seeded Gaussian noise, for tests that need data but no env."""
    from tensordict import TensorDict

    from tdm_mbrl.data import EpisodeStore

    def make(n: int, t: int, obs_dim: int, action_dim: int) -> EpisodeStore:
        g = torch.Generator().manual_seed(0)
        obs = torch.randn(n, t + 1, obs_dim, generator=g)
        steps = TensorDict(
            {
                "observation": obs[:, :-1],
                "action": torch.randn(n, t, action_dim, generator=g),
                ("next", "observation"): obs[:, 1:],
                "episode": torch.arange(n)[:, None].expand(n, t),
            },
            batch_size=[n, t],
        ).reshape(-1)
        store = EpisodeStore.in_memory(obs_dim=obs_dim, action_dim=action_dim)
        store.extend(steps)
        return store

    return make

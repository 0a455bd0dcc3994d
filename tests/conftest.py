"""Shared fixtures: real robosuite environments and real LeRobot datasets, made once."""

from __future__ import annotations

import os

import pytest
import torch

os.environ.setdefault("HF_HUB_OFFLINE", "1")
torch.set_num_threads(1)


@pytest.fixture(scope="session")
def lift_env():
    from robot_io.tasks import make_env

    env = make_env("lift")
    yield env
    env.close()


@pytest.fixture(scope="session")
def lift_demos(tmp_path_factory):
    """A 4-episode scripted lift dataset written through LeRobotDataset."""
    from demos.dataset import record_demos

    root = tmp_path_factory.mktemp("demos") / "lift"
    record_demos("lift", 4, root, noise=0.05, seed=0)
    return root


@pytest.fixture()
def router():
    """A zenoh router session on a free loopback port: ``(endpoint, session)``."""
    from robot_io.link import free_port, open_router

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = open_router(endpoint)
    yield endpoint, session
    session.close()


@pytest.fixture()
def link(router):
    """A factory of client sessions connected to :func:`router`, all closed afterwards."""
    from robot_io.link import open_session

    endpoint, _ = router
    sessions = []

    def session():
        s = open_session(endpoint)
        sessions.append(s)
        return s

    yield session
    for s in sessions:
        s.close()

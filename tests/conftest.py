"""Test-session environment (ROS 2 discovery stays on this machine, in a domain of its own, one per pytest-xdist
worker, so that the two workers' nodes never meet) and the vec_env fixture."""

import os
import random

import pytest

from deploy.config import FASTDDS_PROFILE

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
_domain = int(os.environ.setdefault("ROS_DOMAIN_ID", str(random.randint(1, 90))))
if _worker := os.environ.get("PYTEST_XDIST_WORKER"):  # "gw0", "gw1", ... under pytest -n: a domain per worker
    os.environ["ROS_DOMAIN_ID"] = str((_domain + 1 + int(_worker[2:])) % 102)
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("FASTRTPS_DEFAULT_PROFILES_FILE", str(FASTDDS_PROFILE))


@pytest.fixture
def vec_env():
    """A factory of sim vec envs, vec_env(num_workers=1, **EnvConfig fields) -> make_vec_env's env, that closes
    every env it made when the test ends, passed or failed."""
    # Imported here: only the tests that simulate load pybullet.
    from sim import EnvConfig, make_vec_env

    made = []

    def make(num_workers: int = 1, **config):
        made.append(make_vec_env(EnvConfig(**config), num_workers=num_workers))
        return made[-1]

    yield make
    for env in made:
        env.close()

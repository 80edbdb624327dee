"""Shared pytest configuration: slow tests are opt-in (``--runslow``)."""
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
REALDATA = REPO_ROOT.parent / "shared" / "realdata"


@pytest.fixture
def one_thread():
    """One torch thread for the test (two shared cores: more threads oversubscribe them, 10x slower).
    Test modules that train networks opt in with ``pytestmark = pytest.mark.usefixtures("one_thread")``."""
    import torch
    n_threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n_threads)


def pytest_addoption(parser):
    parser.addoption("--runslow", action="store_true", default=False, help="run tests marked slow")


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: long-running test, skipped unless --runslow")


def pytest_collection_modifyitems(config, items):
    if config.getoption("--runslow"):
        return
    skip = pytest.mark.skip(reason="slow: run with --runslow")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)


def realdata(name: str) -> Path:
    """Path of a folder under ../shared/realdata, or skip the test when it is absent."""
    path = REALDATA / name
    if not path.is_dir():
        pytest.skip(f"real KITTI frames not available ({path})")
    return path

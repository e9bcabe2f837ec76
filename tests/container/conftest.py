"""The container tests: collected only with ``--container IMAGE`` (see the README's section on the service image).

Without the option this directory contributes nothing to a test run (the ordinary suite has no
podman to rely on); with it, a missing podman or image fails the tests, never skips them.
"""
from __future__ import annotations

import pytest

import iik_podman


def pytest_ignore_collect(collection_path, config):
    if not config.getoption("container") and collection_path.name.startswith("test_"):
        return True
    return None


@pytest.fixture(scope="session")
def image(request) -> str:
    """The image under test, usable here (else every container test fails, with the reason)."""
    name = request.config.getoption("container")
    if not name:  # only when a test file here is named explicitly without the option
        pytest.skip("the container tests need --container IMAGE (e.g. --container localhost/iik:test)")
    problem = iik_podman.problem(name)
    if problem:
        pytest.fail(f"--container {name}: {problem}", pytrace=False)
    return name

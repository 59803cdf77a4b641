"""The tests' shared fixtures: the tiny fleet assets, built once from :mod:`tests.fleet`.

A test asks for ``assets`` (a folder of real files) instead of importing another test
module; a module with its own ``assets`` fixture (``tests/test_probe.py``) overrides it.
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import pytest

from rl_service.app.fleet.supervisord import FleetError, down
from tests.fleet import KEY, make_assets


@pytest.fixture(scope="session")
def assets(tmp_path_factory) -> Path:
    """The tiny fleet's files of :func:`tests.fleet.make_assets` (read-only: shared)."""
    return make_assets(tmp_path_factory.mktemp("fleet"))


@pytest.fixture
def short_dir():
    """A short folder: supervisord's unix socket path is limited to 107 bytes."""
    d = Path(tempfile.mkdtemp(prefix="nr", dir="/tmp"))
    yield d
    for run in d.glob("*"):
        if (run / "supervisor.sock").exists():
            try:
                down(run, timeout_s=30)
            except (FleetError, FileNotFoundError):
                pass
    shutil.rmtree(d, ignore_errors=True)


@pytest.fixture
def key_env(monkeypatch):
    monkeypatch.setenv("NAVRL_FLEET_KEY", KEY)

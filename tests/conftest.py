"""The tests' shared fixtures: the tiny fleet assets, built once from :mod:`tests.fleet`.

``short_chaos`` is the report of the one short chaos run (with the soak's samples) that the
chaos and soak tests share.

``tiny`` and ``one_step`` are the SFT tests' tiny config, data and tokenizer and a
one-step checkpoint (:mod:`tests.sft_tiny`), built once per module that asks for them.

A test asks for ``assets`` (a folder of real files) instead of importing another test
module; a module with its own ``assets`` fixture (``tests/test_probe.py``) overrides it.
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import pytest

from rl_service.app.fleet.supervisord import FleetError, down
from tests.fleet import KEY, SHORT_CHAOS, make_assets
from tests.sft_tiny import one_step_checkpoint, tiny_assets


@pytest.fixture(scope="session")
def assets(tmp_path_factory) -> Path:
    """The tiny fleet's files of :func:`tests.fleet.make_assets` (read-only: shared)."""
    return make_assets(tmp_path_factory.mktemp("fleet"))


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """The tiny config, expert data, RVQ tokenizer and checkpoint folder, built once per module."""
    return tiny_assets(tmp_path_factory)


@pytest.fixture(scope="module")
def one_step(tiny, tmp_path_factory):
    """A checkpoint after one SFT step on the tiny data (its sidecar records tok's hash)."""
    return one_step_checkpoint(tiny, tmp_path_factory)


@pytest.fixture(scope="session")
def short_chaos(tmp_path_factory) -> dict:
    """One short ``navrl bench chaos`` run with the soak's samples (:data:`SHORT_CHAOS`).

    ``tests/test_chaos.py`` and ``tests/test_soak.py`` check its report: one fleet start-up
    for both benches' short checks.
    """
    from rl_service.app.bench import chaos

    return chaos.run(root=tmp_path_factory.mktemp("chaos"), **SHORT_CHAOS)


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

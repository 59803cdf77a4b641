"""The tests' shared fixtures: the tiny fleet assets, built once from :mod:`tests.fleet`.

A test asks for ``assets`` (a folder of real files) instead of importing another test
module; a module with its own ``assets`` fixture (``tests/test_probe.py``) overrides it.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.fleet import make_assets


@pytest.fixture(scope="session")
def assets(tmp_path_factory) -> Path:
    """The tiny fleet's files of :func:`tests.fleet.make_assets` (read-only: shared)."""
    return make_assets(tmp_path_factory.mktemp("fleet"))

"""torch only where a model runs: the modules that must import without torch or transformers.

A simulator worker (``sim_worker.worker`` and the CLI module ``navrl sim-worker`` runs),
config loading, checkpoint metadata, the network layer and ``navrl up``'s preflight never
load torch (DESIGN.md sections 2 and 9). Each check runs in a fresh interpreter, since
this test process has torch loaded already.
"""

import json
import pkgutil
import subprocess
import sys

import pytest

import rl_service.net

NET = sorted(f"rl_service.net.{m.name}" for m in pkgutil.iter_modules(rl_service.net.__path__))
TORCH_FREE = [
    "sim_worker.worker",
    "rl_service.app.cli.main",  # what `navrl sim-worker` imports before sim_worker.worker
    "rl_service.config",
    "rl_service.config.learner",
    "rl_service.config.schema",
    "rl_service.families",
    "rl_service.interfaces",
    "rl_service.policy",
    "rl_service.policy.meta",
    "rl_service.tokens.rvq",
    "rl_service.tokens.vocab",
    "rl_service.app.fleet.preflight",
    "rl_service.net",
    *NET,
]


def _loaded_heavy(code: str) -> list[str]:
    """Run ``code`` in a fresh interpreter; the heavy modules it left in ``sys.modules``."""
    heavy = "sorted({'torch', 'transformers'} & set(sys.modules))"
    probe = f"{code}\nimport json, sys\nprint(json.dumps({heavy}))"
    done = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("module", TORCH_FREE)
def test_module_imports_without_torch(module):
    assert _loaded_heavy(f"import {module}") == [], f"{module} imports torch or transformers"


def test_a_worker_decodes_rvq_codes_without_torch(tmp_path):
    # What a simulator worker does with a reply: load the tokenizer, decode a code prefix
    # and integrate it in SE(2), and check the job's codebook hash.
    code = f"""
import numpy as np
from rl_service.policy.meta import check_codebook
from rl_service.tokens.rvq import RVQTokenizer
books = np.random.default_rng(0).normal(size=(3, 8, 10, 3)).astype(np.float32) * 0.01
tok = RVQTokenizer(books, np.zeros((10, 3), np.float32))
tok.save({str(tmp_path / "rvq.safetensors")!r})
tok = RVQTokenizer.load({str(tmp_path / "rvq.safetensors")!r})
check_codebook(tok.codebook_hash, tok, "the served policy")
way = tok.decode_waypoints(np.array([[1, 2]]))
assert way.shape == (1, 10, 3)
"""
    assert _loaded_heavy(code) == []


def test_policy_package_loads_backends_on_first_use():
    # The lazy re-exports still give the backend names (and then torch is loaded).
    assert _loaded_heavy("from rl_service.policy import TorchPolicy") == ["torch"]


def test_a_worker_starts_and_builds_its_scene_without_torch():
    # navrl bench sim's start-up measurement: the imports of `navrl sim-worker` and one
    # resident scene, in a fresh process of this tree.
    from rl_service.app.bench.sim import worker_startup

    got = worker_startup()
    assert got["cli_module"] == "rl_service.app.cli.main" and not got["torch"]
    assert got["import_s"] > 0 and got["scene_s"] > 0
    assert 0 < got["after_imports"]["rss_mb"] <= got["after_scene"]["hwm_mb"]

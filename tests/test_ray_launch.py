"""The Ray launcher's parts that need no cluster: config, resources per role, no-Ray errors."""

from __future__ import annotations

import subprocess
import sys

import pytest

from rl_service.config import ConfigError, load_config


def test_launcher_and_resource_settings_are_checked():
    cfg = load_config(None, ["fleet.launcher=ray", "fleet.ray.workers=[CPU=2, navrl_sim=0.1]"])
    assert cfg.fleet.launcher == "ray" and cfg.fleet.ray.workers == ("CPU=2", "navrl_sim=0.1")
    with pytest.raises(ConfigError, match="fleet.launcher"):
        load_config(None, ["fleet.launcher=k8s"])
    with pytest.raises(ConfigError, match="fleet.ray.learner.*NAME=AMOUNT"):
        load_config(None, ["fleet.ray.learner=[GPU]"])


def test_role_resources_default_and_given():
    pytest.importorskip("ray", reason='Ray is not installed (pip install -e ".[ray]")')
    from rl_service.app.fleet.ray_launch import role_resources

    cpu = load_config(None, [])
    assert {r: role_resources(cpu, r) for r in ("router", "infer", "workers", "learner")} == {
        "router": {"CPU": 1.0}, "infer": {"CPU": 1.0}, "workers": {"CPU": 1.0},
        "learner": {"CPU": 1.0},
    }  # fmt: skip
    gpu = load_config(None, ["policy.backend=hf", "policy.hf.path=m", "policy.hf.device=cuda:1"])
    assert role_resources(gpu, "infer") == {"CPU": 1.0, "GPU": 1.0}
    assert role_resources(gpu, "learner") == {"CPU": 1.0, "GPU": 1.0}
    assert role_resources(gpu, "workers") == {"CPU": 1.0}  # a simulator never loads torch
    auto = load_config(None, ["policy.backend=hf", "policy.hf.path=m", "policy.hf.device=auto"])
    assert role_resources(auto, "infer") == {"CPU": 1.0}
    given = load_config(None, ["fleet.ray.infer=[CPU=2, GPU=0.5, navrl_head=0.1]"])
    assert role_resources(given, "infer") == {"CPU": 2.0, "GPU": 0.5, "navrl_head": 0.1}


def test_without_ray_the_error_names_the_extra():
    code = (
        "import sys; sys.modules['ray'] = None\n"  # import ray raises ImportError
        "from rl_service.app.fleet import launchers\n"
        "from rl_service.app.fleet.supervisord import FleetError\n"
        "try:\n"
        "    import rl_service.app.fleet.ray_launch\n"
        "except ImportError as exc:\n"
        "    print('import:', exc)\n"
        "try:\n"
        "    launchers._ray()\n"
        "except FleetError as exc:\n"
        "    print('launcher:', exc)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True
    ).stdout
    assert (
        'import: the Ray launcher (fleet.launcher: ray) needs Ray: pip install -e ".[ray]"' in out
    )
    assert (
        'launcher: the Ray launcher (fleet.launcher: ray) needs Ray: pip install -e ".[ray]"' in out
    )

"""Tests of rl_service.config: paper defaults, docs and units, round trips, errors."""

from __future__ import annotations

import dataclasses
import inspect
import re
from pathlib import Path
from typing import get_type_hints

import pytest
import yaml

from rl_service.config import (
    ConfigError,
    NavrlConfig,
    SimConfig,
    config_from_dict,
    config_to_dict,
    describe_config,
    dump_config,
    load_config,
)
from rl_service.config.learner import GRPOConfig, PoolConfig

DEFAULT_YAML = Path(__file__).resolve().parents[1] / "deploy" / "configs" / "default.yaml"


def _get(cfg: object, key: str) -> object:
    for part in key.split("."):
        cfg = getattr(cfg, part)
    return cfg


def _section_classes() -> list[type]:
    found, todo = [], [NavrlConfig]
    while todo:
        cls = todo.pop()
        found.append(cls)
        todo += [h for h in get_type_hints(cls).values() if dataclasses.is_dataclass(h)]
    return found


# Every number the paper states, with where it states it.
PAPER_VALUES = [
    # Optimization Details and eq. grpo-advantage.
    ("learner.grpo.group_size", 8),
    ("learner.grpo.batch_seeds", 32),
    ("learner.grpo.clip_eps", 0.2),
    ("learner.grpo.kl_beta", 0.01),
    ("learner.grpo.lr", 1e-6),
    ("learner.grpo.adv_eps", 1e-6),
    # RVQ tokenizer: 3 levels x 256 codewords over 10 waypoints, lambda 0.3, K=4096 baseline.
    ("rvq.levels", 3),
    ("rvq.codebook_size", 256),
    ("rvq.horizon", 10),
    ("rvq.lam", 0.3),
    ("rvq.baseline_codebook_size", 4096),
    ("tokens.levels", 3),
    ("tokens.codebook_size", 256),
    # Camera randomisation and the episode budget T0.
    ("sim.fov_range", (90.0, 130.0)),
    ("sim.height_range", (0.5, 1.5)),
    ("sim.pitch_range", (-15.0, 15.0)),
    ("sim.max_steps", 300),
    # R_VLN.
    ("rewards.vln.success_radius", 3.0),
    ("rewards.vln.sigma_d", 3.0),
    ("rewards.vln.d_clip", 2.0),
    ("rewards.vln.timeout_penalty", 0.25),
    ("rewards.vln.t0", 300),
    # R_OBJ.
    ("rewards.obj.success_radius", 1.0),
    ("rewards.obj.sigma_d", 3.0),
    ("rewards.obj.d_clip", 1.0),
    ("rewards.obj.efficiency_bonus", 0.25),
    ("rewards.obj.proximity_weight", 0.25),
    # R_EVT.
    ("rewards.evt.alpha0", 0.14),
    ("rewards.evt.sigma_alpha", 0.35),
    ("rewards.evt.band_low", 1.5),
    ("rewards.evt.band_high", 3.0),
    ("rewards.evt.sigma_near", 0.35),
    ("rewards.evt.sigma_far", 1.0),
    ("rewards.evt.w_quality", 0.7),
    ("rewards.evt.w_motion", 0.3),
    ("rewards.evt.collision_penalty", 0.5),
    ("rewards.evt.t0", 300),
    ("rewards.evt.success_min_dist", 1.0),
    ("rewards.evt.success_max_dist", 3.0),
]


@pytest.mark.parametrize(("key", "value"), PAPER_VALUES)
def test_defaults_are_the_papers_numbers(key: str, value: object) -> None:
    assert _get(NavrlConfig(), key) == value
    assert _get(load_config(), key) == value


def test_other_briefed_defaults() -> None:
    cfg = NavrlConfig()
    assert (cfg.tokens.grid_rows, cfg.tokens.grid_cols, cfg.tokens.num_timestamps) == (8, 8, 64)
    assert (cfg.sim.image_width, cfg.sim.image_height, cfg.sim.embodiment) == (96, 96, "wheeled")
    assert (cfg.rvq.dt, cfg.rvq.seed) == (0.2, 0)
    assert (cfg.inference.max_batch, cfg.inference.max_wait_ms) == (64, 50.0)
    assert (cfg.inference.cache_timeout_s, cfg.inference.prefix_len) == (120.0, 3)
    assert cfg.inference.temperature == 1.0
    pool = cfg.learner.pool
    assert (pool.share_mixed, pool.share_always, pool.share_never) == (0.8, 0.1, 0.1)
    assert (cfg.learner.grpo.epochs, cfg.learner.grpo.decisions_per_episode) == (1, 32)
    assert cfg.transport.namespace == "navrl" and cfg.transport.mode == "peer"
    assert cfg.transport.multicast_scouting is False
    assert cfg.transport.shared_key_env == "NAVRL_FLEET_KEY"
    assert (cfg.fleet.num_sim_workers, cfg.fleet.num_infer_servers) == (2, 1)
    assert cfg.fleet.run_dir == "runs/default"


def test_every_field_has_doc_and_unit() -> None:
    for cls in _section_classes():
        for f in dataclasses.fields(cls):
            assert f.metadata.get("doc", "").strip(), f"{cls.__name__}.{f.name} has no doc"
            assert f.metadata.get("unit", "").strip(), f"{cls.__name__}.{f.name} has no unit"


def test_every_leaf_has_a_unit_comment_on_its_line() -> None:
    spoken = {"m": "metres", "frames/decision step": "frames per decision step"}
    for cls in _section_classes():
        source = inspect.getsource(cls).splitlines()
        for f in dataclasses.fields(cls):
            if f.metadata["unit"] == "section":
                continue
            line = next(s for s in source if re.match(rf"\s+{f.name}:", s))
            comment = spoken.get(f.metadata["unit"], f.metadata["unit"])
            assert line.rstrip().endswith(f"# {comment}"), (cls.__name__, line)


def test_describe_config_lists_every_leaf() -> None:
    rows = describe_config(NavrlConfig())
    keys = [key for key, *_ in rows]
    assert len(keys) == len(set(keys))
    assert ("learner.grpo.clip_eps", 0.2) in [(k, v) for k, v, *_ in rows]
    assert {key for key, _ in PAPER_VALUES} <= set(keys)
    assert all(unit and doc for _, _, unit, doc in rows)


def _changed() -> NavrlConfig:
    return load_config(
        overrides={
            "transport.connect": ["tcp/10.0.0.2:7447", "tcp/10.0.0.3:7447"],
            "transport.mode": "client",
            "sim.fov_range": [100, 120],
            "learner.grpo.lr": 3e-7,
            "learner.pool.share_mixed": 0.6,
            "learner.pool.share_never": 0.3,
            "fleet.run_dir": "runs/x y",
        }
    )


@pytest.mark.parametrize("cfg", [NavrlConfig(), _changed()], ids=["defaults", "changed"])
def test_round_trips(cfg: NavrlConfig, tmp_path: Path) -> None:
    assert config_from_dict(config_to_dict(cfg)) == cfg
    assert config_from_dict(yaml.safe_load(dump_config(cfg))) == cfg
    path = tmp_path / "cfg.yaml"
    for comments in (False, True):
        path.write_text(dump_config(cfg, comments=comments))
        assert load_config(path) == cfg


def test_default_yaml_is_the_defaults() -> None:
    text = DEFAULT_YAML.read_text()
    assert text.splitlines()[0] == "# navrl config check deploy/configs/default.yaml"
    assert load_config(DEFAULT_YAML) == NavrlConfig()

    def leaves(d: dict, prefix: str = "") -> set[str]:
        out: set[str] = set()
        for k, v in d.items():
            out |= leaves(v, f"{prefix}{k}.") if isinstance(v, dict) else {prefix + k}
        return out

    assert leaves(yaml.safe_load(text)) == {key for key, *_ in describe_config(NavrlConfig())}


def test_override_strings_dicts_and_file(tmp_path: Path) -> None:
    path = tmp_path / "c.yaml"
    path.write_text("learner:\n  grpo:\n    group_size: 4\nsim:\n  embodiment: legged\n")
    cfg = load_config(path, ["learner.grpo.clip_eps=0.1", "sim.fov_range=[95, 125]"])
    assert cfg.learner.grpo.group_size == 4  # the file's value survives
    assert cfg.learner.grpo.clip_eps == 0.1
    assert cfg.sim.embodiment == "legged"
    assert cfg.sim.fov_range == (95.0, 125.0)
    assert isinstance(cfg.sim.fov_range, tuple) and isinstance(cfg.sim.fov_range[0], float)
    # A mapping given for a section merges into it; 1e-6 (a string to PyYAML) is a float.
    cfg = load_config(path, {"learner.grpo": {"clip_eps": 0.3}, "learner.grpo.lr": "2e-6"})
    assert (cfg.learner.grpo.group_size, cfg.learner.grpo.clip_eps) == (4, 0.3)
    assert cfg.learner.grpo.lr == 2e-6
    assert load_config(None, "transport.mode=router").transport.mode == "router"


def test_empty_file_and_empty_section_are_defaults(tmp_path: Path) -> None:
    path = tmp_path / "c.yaml"
    path.write_text("# nothing\n")
    assert load_config(path) == NavrlConfig()
    path.write_text("rewards:\n  evt:\n")
    assert load_config(path) == NavrlConfig()


def test_int_for_float_and_list_for_tuple_are_converted() -> None:
    cfg = config_from_dict({"inference": {"max_wait_ms": 7}, "transport": {"listen": ["tcp/x:1"]}})
    assert cfg.inference.max_wait_ms == 7.0 and isinstance(cfg.inference.max_wait_ms, float)
    assert cfg.transport.listen == ("tcp/x:1",)
    hash(cfg)  # all fields immutable


def _error(overrides: object) -> str:
    with pytest.raises(ConfigError) as info:
        load_config(None, overrides)  # type: ignore[arg-type]
    return str(info.value)


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        # The exact message of the brief: a string where a bounded float belongs.
        (
            ["learner.grpo.clip_eps=abc"],
            "learner.grpo.clip_eps: expected a float in (0, 1), got 'abc'",
        ),
        # Unknown keys, with the closest valid key.
        (
            {"learner.grpo.clip_epsilon": 0.1},
            "learner.grpo.clip_epsilon: unknown key, did you mean 'clip_eps'?",
        ),
        ({"rewards.evtt.alpha0": 0.1}, "rewards.evtt: unknown key, did you mean 'evt'?"),
        (
            {"zzz": 1},
            "zzz: unknown key, expected one of transport, tokens, rvq, history, policy, sim,"
            " rewards, inference, learner, fleet",
        ),
        # Wrong types: a bool is not an int (nor a float), a float is not an int.
        (
            {"learner.grpo.group_size": True},
            "learner.grpo.group_size: expected an int >= 2, got True",
        ),
        (
            {"learner.grpo.group_size": 8.0},
            "learner.grpo.group_size: expected an int >= 2, got 8.0",
        ),
        ({"learner.grpo.lr": False}, "learner.grpo.lr: expected a float > 0, got False"),
        (
            {"transport.multicast_scouting": "no"},
            "transport.multicast_scouting: expected a bool, got 'no'",
        ),
        (
            {"sim.fov_range": [90, 130, 150]},
            "sim.fov_range: expected a list of 2 floats in (0, 180), got [90, 130, 150]",
        ),
        (
            {"transport.connect": "tcp/x:1"},
            "transport.connect: expected a list of strings"
            " (zenoh endpoints like tcp/127.0.0.1:7447), got 'tcp/x:1'",
        ),
        ({"history.tau_s": float("nan")}, "history.tau_s: expected a float > 0, got nan"),
        # Out of range.
        (
            {"learner.grpo.clip_eps": 1.0},
            "learner.grpo.clip_eps: expected a float in (0, 1), got 1.0",
        ),
        ({"rewards.vln.d_clip": -1}, "rewards.vln.d_clip: expected a float >= 0, got -1"),
        ({"inference.prefix_len": 4}, "inference.prefix_len: expected an int in [1, 3], got 4"),
        (
            {"transport.namespace": "a/*"},
            "transport.namespace: expected a string"
            " (zenoh key chunks without wildcards, e.g. navrl), got 'a/*'",
        ),
        # Bad choices list the choices.
        (
            {"transport.mode": "mesh"},
            "transport.mode: expected one of 'peer', 'client', 'router', got 'mesh'",
        ),
        (
            {"sim.embodiment": "drone"},
            "sim.embodiment: expected one of 'wheeled', 'legged', got 'drone'",
        ),
        # A section given as a non-mapping.
        ({"rewards.evt": [1, 2]}, "rewards.evt: expected a mapping (section), got [1, 2]"),
        ({"learner": 3}, "learner: expected a mapping (section), got 3"),
        # Cross-field checks name the keys.
        (
            {"rewards.evt.band_low": 3.5},
            "rewards.evt.band_low: expected a value < band_high (3.0), got 3.5",
        ),
        (
            {"rewards.evt.success_min_dist": 3.0},
            "rewards.evt.success_min_dist: expected a value < success_max_dist (3.0), got 3.0",
        ),
        (
            {"rewards.obj.d_clip": 2.0},
            "rewards.obj.d_clip: expected a value <= success_radius (1.0), got 2.0",
        ),
        (
            {"sim.pitch_range": [10, -10]},
            "sim.pitch_range: expected [low, high] with low <= high, got [10.0, -10.0]",
        ),
        (
            {"learner.pool.share_mixed": 0.7},
            "learner.pool: expected share_mixed + share_always + share_never == 1, got 0.9",
        ),
        ({"tokens.levels": 2}, "tokens.levels: expected a value == rvq.levels (3), got 2"),
        (
            {"rvq.codebook_size": 512},
            "tokens.codebook_size: expected a value == rvq.codebook_size (512), got 256",
        ),
        (
            {"rvq.levels": 2, "tokens.levels": 2},
            "inference.prefix_len: expected a value <= rvq.levels (2), got 3",
        ),
        (
            {"history.max_frames": 65},
            "tokens.num_timestamps: expected a value >= history.max_frames (65), got 64",
        ),
        (
            {"sim.decision_period": 2.5},
            "sim.decision_period: expected a value <= rvq.horizon * rvq.dt (2.0), got 2.5",
        ),
        (
            {"sim.max_steps": 200},
            "rewards.vln.t0: expected a value == sim.max_steps (200), got 300",
        ),
        (
            {"transport.acl_common_names": ["hosta"]},
            "transport.acl_common_names: expected mutual TLS (tls_mutual true, tls_certificate "
            "set): access control matches peers by their certificate's name, got ['hosta'] with "
            "tls_mutual True and tls_certificate ''",
        ),
        # Malformed overrides.
        (["learner.grpo.lr"], "overrides: expected 'dotted.key=value', got 'learner.grpo.lr'"),
        (["learner.grpo.lr=[1,"], "learner.grpo.lr: expected a YAML value after '=', got '[1,'"),
        (
            {"fleet.run_dir.x": 1},
            "fleet.run_dir: expected a string (a non-empty path), got {'x': 1}",
        ),
    ],
)
def test_errors_name_the_key_path(overrides: object, message: str) -> None:
    assert _error(overrides) == message


def test_override_into_a_scalar_from_a_file(tmp_path: Path) -> None:
    path = tmp_path / "c.yaml"
    path.write_text("fleet: 3\n")
    with pytest.raises(ConfigError, match=r"^fleet: expected a mapping \(section\), got 3$"):
        load_config(path, ["fleet.run_dir=x"])


def test_file_errors(tmp_path: Path) -> None:
    missing = tmp_path / "nope.yaml"
    with pytest.raises(ConfigError) as info:
        load_config(missing)
    assert str(info.value) == f"config file not found: {missing}"

    broken = tmp_path / "broken.yaml"
    broken.write_text("learner:\n  grpo: {clip_eps: 0.2\n")
    with pytest.raises(ConfigError, match=r"^invalid YAML in .*broken\.yaml: "):
        load_config(broken)

    listed = tmp_path / "list.yaml"
    listed.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError) as info:
        load_config(listed)
    assert str(info.value) == f"{listed}: expected a mapping at the top level, got [1, 2]"

    with pytest.raises(ConfigError, match="^expected a mapping at the top level, got 'x'$"):
        config_from_dict("x")  # type: ignore[arg-type]


def test_unsafe_yaml_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "evil.yaml"
    path.write_text("fleet: !!python/object/apply:os.system ['true']\n")
    with pytest.raises(ConfigError, match="invalid YAML"):
        load_config(path)


def test_frozen() -> None:
    cfg = NavrlConfig()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.learner.grpo.clip_eps = 0.5  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.learner = cfg.learner  # type: ignore[misc]


def test_post_init_validates_replace_and_direct_construction() -> None:
    grpo = NavrlConfig().learner.grpo
    with pytest.raises(ConfigError) as info:
        dataclasses.replace(grpo, clip_eps=1.5)
    assert str(info.value) == "clip_eps: expected a float in (0, 1), got 1.5"  # section-relative
    assert dataclasses.replace(grpo, clip_eps=0.1).clip_eps == 0.1
    with pytest.raises(ConfigError, match=r"^group_size: expected an int >= 2, got 1$"):
        GRPOConfig(group_size=1)
    with pytest.raises(ConfigError, match="^expected share_mixed"):
        PoolConfig(share_mixed=0.5)
    with pytest.raises(ConfigError, match=r"^fov_range: expected \[low, high\]"):
        SimConfig(fov_range=(120.0, 100.0))
    assert SimConfig(fov_range=[100, 120]).fov_range == (100.0, 120.0)  # type: ignore[arg-type]
    # Cross-section checks run on the root, with paths relative to it.
    with pytest.raises(ConfigError, match=r"^tokens\.levels: expected a value == rvq\.levels"):
        dataclasses.replace(NavrlConfig(), rvq=dataclasses.replace(NavrlConfig().rvq, levels=2))
    # A nested mapping given to a constructor is built and checked with its path.
    with pytest.raises(ConfigError, match=r"^learner\.grpo\.lr: expected a float > 0, got 0$"):
        NavrlConfig(learner={"grpo": {"lr": 0}})  # type: ignore[arg-type]


def test_every_example_config_loads_and_starts_with_its_command():
    from rl_service.app.quickstart import QUICKSTART_CONFIG

    configs = sorted(DEFAULT_YAML.parent.glob("*.yaml"))
    assert QUICKSTART_CONFIG in configs  # `navrl quickstart` without --config uses it
    for path in configs:
        load_config(path)
        assert path.read_text().startswith("# navrl "), path.name
    quick = load_config(QUICKSTART_CONFIG)
    assert quick.policy.preset == "compact" and quick.learner.sft.time_budget_min <= 30

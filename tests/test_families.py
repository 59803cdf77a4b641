"""The task-family registry (rl_service.families) and every consumer that reads it.

Walks :data:`rl_service.families.FAMILIES` through the gym registration, the simulator's
task classes, the evaluation tables, collection, the status plots, the pool, the trial and
the CLI; then adds a fourth family (monkeypatched, with no task module) and checks that the
evaluation tables give it the generic table. A last check reads the consumers' sources: no
tuple, list, set or dict of family names written out where the registry should be read.
"""

from __future__ import annotations

import ast
import math
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from rl_service import families
from rl_service.config import load_config
from rl_service.families import FAMILIES, Family, family_names, get_family

ROOT = Path(__file__).resolve().parents[1]
NAMES = family_names()
TINY = ["sim.image_width=32", "sim.image_height=32", "sim.max_steps=10", "rewards.vln.t0=10"]
FAKE = Family(
    "fake", "Fake", "navrl/Fake-v0", "tests.nowhere:FakeTask", "fake", ("SR", "SPL", "coverage")
)


def _records(task: str, n: int = 6, seed: int = 0) -> list[dict]:
    """Synthetic episode records with every field any family's table reads."""
    rng = np.random.default_rng(seed)
    kinds = {
        "vln": ("base", "direction", "ordinal"),
        "objectnav": ("seen", "synonym", "unseen"),
        "tracking": ("stt", "dt"),
    }.get(task, ("",))
    out = []
    for i in range(n):
        out.append(
            {
                "scene_type": ("apartment", "house", "outdoor")[i % 3],
                "episode_type": kinds[i % len(kinds)],
                "scene_id": f"s{i % 2}",
                "seed": i,
                **{
                    k: float(rng.random())
                    for k in ("reward", "spl", "ne", "ndtw", "tr", "coverage", "d_initial")
                },
                **{
                    k: float(rng.random() < 0.5)
                    for k in ("success", "os", "cr", "collision_person", "lost", "goal_from_start")
                },
            }
        )
    return out


def test_the_registry_is_consistent():
    assert len(set(NAMES)) == len(NAMES) and NAMES == ("vln", "objectnav", "tracking")
    assert len({f.gym_id for f in FAMILIES}) == len(FAMILIES)
    rewards = load_config(None).rewards
    for f in FAMILIES:
        assert get_family(f.name) is f
        assert f.gym_entry == f"sim_worker:{f.gym_id}"
        assert hasattr(rewards, f.reward_section), f"{f.name}: no rewards.{f.reward_section}"
        assert "SR" in f.metrics
    with pytest.raises(ValueError, match=r"expected one of \['vln', 'objectnav', 'tracking'\]"):
        get_family("nope")


@pytest.mark.parametrize("family", FAMILIES, ids=NAMES)
def test_gymnasium_has_each_family_and_makes_its_env(family):
    env = gym.make(family.gym_entry, num_scenes=1, config=load_config(None, TINY))
    try:
        assert gym.registry[family.gym_id].kwargs == {"task": family.name}
        from sim_worker.env import ENV_IDS

        assert ENV_IDS[family.name] == family.gym_id
        obs, info = env.reset(seed=0)
        assert info["task"] == family.name and obs["rgb"].shape == (32, 32, 3)
    finally:
        env.close()


def test_the_simulator_builds_each_familys_task_class():
    from sim_worker.episode_sim import TASKS

    assert tuple(TASKS) == NAMES
    for f in FAMILIES:
        module, _, cls = f.task_class.partition(":")
        assert TASKS[f.name].__module__ == module and TASKS[f.name].__name__ == cls
        assert TASKS[f.name].name == f.name  # the task's own name is the family's


def test_the_evaluation_tables_have_a_section_for_each_family(tmp_path):
    from learner.eval.evaluate import ENV_IDS
    from learner.eval.tables import LEGEND, evaluate, markdown, write_report

    assert ENV_IDS == {f.name: f.gym_entry for f in FAMILIES}
    records = {t: _records(t, seed=k) for k, t in enumerate(reversed(NAMES))}
    tables = evaluate(records)
    assert [k for k in tables if k != "mean_SR"] == list(NAMES)  # registry order
    text = markdown(tables)
    for f in FAMILIES:
        assert tables[f.name]["episodes"] == 6
        assert tables[f.name]["SR"] == np.mean([r["success"] for r in records[f.name]])
        assert f"| {f.label} |" in text
        assert all(f"- **{m}**: {LEGEND[m]}" in text for m in f.metrics)
    assert "| reward |" not in text and "**reward**" not in text  # no generic table
    paths = write_report(tables, records, tmp_path)
    assert set(paths) == {"markdown", "json", "heatmap"}
    with pytest.raises(ValueError, match="nope"):
        evaluate({"nope": _records("nope")})


def test_a_fourth_family_gets_the_generic_table(monkeypatch, tmp_path):
    from learner.eval.tables import evaluate, legend, markdown, write_report

    monkeypatch.setattr(families, "FAMILIES", (*FAMILIES, FAKE))
    assert family_names()[-1] == "fake"
    records = {t: _records(t, seed=k) for k, t in enumerate(family_names())}
    tables = evaluate(records)
    fake = tables["fake"]
    r = records["fake"]
    assert set(fake) == {"episodes", "SR", "reward", "SPL", "coverage"}
    assert fake["SPL"] == np.mean([x["spl"] for x in r])  # the metric's record key
    assert fake["coverage"] == np.mean([x["coverage"] for x in r])  # its own name
    assert fake["reward"] == np.mean([x["reward"] for x in r])
    assert math.isclose(tables["mean_SR"], np.mean([tables[t]["SR"] for t in records]))
    text = markdown(tables, "four families")
    assert "| Fake | SR | reward | SPL | coverage | episodes |" in text
    sr, rew = f"{100 * fake['SR']:.1f}", f"{fake['reward']:.2f}"
    assert f"| all | {sr} | {rew} | {100 * fake['SPL']:.1f} |" in text
    assert "- **reward**:" in "\n".join(legend(tables))
    write_report(tables, records, tmp_path)  # no KeyError anywhere on the way
    only = evaluate({"fake": r})
    assert "| Fake |" in markdown(only) and "| VLN |" not in markdown(only)


def test_collection_runs_the_families_in_registry_order():
    from learner.sft.collect import SEED_STRIDE, STOP_TASKS, TASK_ORDER, episode_seed

    assert TASK_ORDER == NAMES
    assert STOP_TASKS == tuple(f.name for f in FAMILIES if f.needs_target_seen)
    assert STOP_TASKS == ("vln", "objectnav")  # the paper's target filter
    assert [episode_seed(t, 3, 0) for t in NAMES] == [j * SEED_STRIDE + 3 for j in range(3)]


def test_the_status_plots_show_each_family_in_its_colour():
    from rl_service.app import status

    assert status.FAMILIES == NAMES
    COLOURS = status.COLOURS  # noqa: N806
    assert {f.name: COLOURS[f.name] for f in FAMILIES} == {f.name: f.colour for f in FAMILIES}
    assert len({f.colour for f in FAMILIES}) == len(FAMILIES)


def test_the_pool_draws_candidates_from_the_registry(monkeypatch, tmp_path):
    from learner.eval import poolbuild

    cfg = load_config(None)
    files = (tmp_path / "c", tmp_path / "t", tmp_path / "p")
    with pytest.raises(ValueError, match=r"expected some of \('vln', 'objectnav', 'tracking'\)"):
        poolbuild.build_from_checkpoint(cfg, *files, 6, 2, ["nope"])
    seen: list[str] = []

    class Stop(Exception):
        pass

    def read_part(path, header):
        seen.append(header["task"])
        return {}

    def fill_here(*args):
        raise Stop

    monkeypatch.setattr(poolbuild, "read_part", read_part)
    monkeypatch.setattr(poolbuild, "_fill_here", fill_here)
    monkeypatch.setattr(families, "FAMILIES", (*FAMILIES, FAKE))
    with pytest.raises(Stop):
        poolbuild.build_from_checkpoint(cfg, *files, 8, 2)
    assert seen == [*NAMES, "fake"]  # the default: every family, in registry order


def test_the_trial_scores_every_family():
    from rl_service.app import trial

    assert trial.TASKS == NAMES


def test_the_simulator_bench_runs_every_family():
    import inspect

    from rl_service.app.bench import sim

    assert inspect.signature(sim.run).parameters["tasks"].default == NAMES


@pytest.mark.parametrize("name", NAMES)
def test_the_cli_takes_each_family_for_tasks(name, tmp_path):
    from rl_service.app.cli.main import build_parser

    parser = build_parser()
    files = ["--checkpoint", str(tmp_path / "c"), "--tokenizer", str(tmp_path / "t")]
    for argv in (
        ["collect", "--out", str(tmp_path)],
        ["eval", *files, "--out", str(tmp_path)],
        ["pool", *files, "--out", str(tmp_path / "pool.json")],
    ):
        assert parser.parse_args([*argv, "--tasks", name]).tasks == name


def test_the_cli_tasks_choices_follow_the_registry(monkeypatch, tmp_path):
    from rl_service.app.cli.main import build_parser

    monkeypatch.setattr(families, "FAMILIES", (*FAMILIES, FAKE))
    args = build_parser().parse_args(["collect", "--out", str(tmp_path), "--tasks", "fake"])
    assert args.tasks == "fake"


# The consumers that read the registry, and must not write the list out again.
CONSUMERS = (
    "learner",
    "sim_worker/env.py",
    "sim_worker/episode_sim.py",
    "rl_service/app/status.py",
    "rl_service/app/trial.py",
    "rl_service/app/trial_analysis.py",
    "rl_service/app/trial_report.py",
    "rl_service/app/quickstart.py",
    "rl_service/app/bench/sim.py",
)


# Family-specific code keyed by family name: the one place a family's own table is chosen.
KEYED = {"learner/eval/tables.py": "SPECIAL"}


def _written_out_lists(path: Path) -> list[str]:
    """``file:line`` of each literal tuple / list / set / dict keys naming two or more families."""
    tree = ast.parse(path.read_text(), str(path))
    keyed = KEYED.get(str(path.relative_to(ROOT)))
    skip = set()
    for a in ast.walk(tree):
        targets = a.targets if isinstance(a, ast.Assign) else [getattr(a, "target", None)]
        if keyed is not None and keyed in [getattr(t, "id", None) for t in targets]:
            skip |= {id(n) for n in ast.walk(a)}
    out = []
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        items = node.keys if isinstance(node, ast.Dict) else getattr(node, "elts", None)
        if not isinstance(node, ast.Tuple | ast.List | ast.Set | ast.Dict) or items is None:
            continue
        names = {e.value for e in items if isinstance(e, ast.Constant) and e.value in NAMES}
        if len(names) >= 2:
            out.append(f"{path.relative_to(ROOT)}:{node.lineno}")
    return out


def test_no_consumer_writes_the_family_list_out():
    files = [p for c in CONSUMERS for p in sorted((ROOT / c).rglob("*.py")) or [ROOT / c]]
    assert [hit for f in files for hit in _written_out_lists(f)] == []


def test_the_cli_writes_no_family_list_out():
    files = sorted((ROOT / "rl_service/app/cli").rglob("*.py"))
    assert [hit for f in files for hit in _written_out_lists(f)] == []

"""`navrl plot` (the curves of a run's metrics.jsonl) and the `navrl status` table."""

from __future__ import annotations

import json

import pytest


def _write(run, rows):
    run.mkdir(parents=True, exist_ok=True)
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))


def test_plot_writes_one_png_per_curve_present(tmp_path):
    from rl_service.cli import main

    rows = [
        {"iteration": i, "reward_mean": 0.1 * i, "reward_mean/vln": 0.2, "sr": 0.1, "kl": 0.01 * i,
         "grad_snr": 0.05}
        for i in range(1, 4)
    ]  # fmt: skip
    _write(tmp_path / "new", rows)
    assert main(["plot", str(tmp_path / "new")]) == 0
    names = {"reward", "success", "kl", "grad_snr"}
    for n in names:
        png = tmp_path / "new" / f"{n}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", n
    _write(tmp_path / "old", [{k: v for k, v in r.items() if k != "grad_snr"} for r in rows])
    assert main(["plot", str(tmp_path / "old")]) == 0
    assert not (tmp_path / "old" / "grad_snr.png").exists()  # a run from before the metric
    assert (tmp_path / "old" / "kl.png").is_file()


def test_plot_of_a_folder_without_metrics_names_it(tmp_path):
    from rl_service.status import plot_run

    with pytest.raises(FileNotFoundError, match="no metrics.jsonl"):
        plot_run(tmp_path)


def test_status_table_shows_each_roles_columns():
    from rl_service.messages import StatusRecord
    from rl_service.status import format_table

    learner = StatusRecord(
        role="learner", process_id="l0", seq=3, time=0.0,
        metrics={"iteration": 3, "reward_mean": 0.25, "grad_snr": 0.125, "kl": 0.002},
    )  # fmt: skip
    worker = StatusRecord(
        role="sim_worker", process_id="w1", seq=1, time=0.0, metrics={"jobs": 4, "errors": 0}
    )
    text = format_table({("learner", "l0"): learner, ("sim_worker", "w1"): worker})
    lines = text.splitlines()
    head = next(line for line in lines if line.startswith("learner"))
    row = lines[lines.index(head) + 1]
    cell = lambda line, k: line[14 + 16 * k : 30 + 16 * k].strip()  # noqa: E731 - fixed width
    values = {cell(head, k): cell(row, k) for k in range((len(head) - 14) // 16)}
    assert values["grad_snr"] == "0.125" and values["reward_mean"] == "0.25"
    assert values["iteration"] == "3" and values["clip_fraction"] == ""  # not reported: blank
    assert "w1" in text and format_table({}) == "(no status yet)"

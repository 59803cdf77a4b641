"""``navrl plot``: the curves of a run's metrics.jsonl."""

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

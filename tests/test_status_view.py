"""`navrl plot` (the curves of a run's metrics.jsonl) and the `navrl status` table."""

from __future__ import annotations

import json

import pytest


def _write(run, rows):
    run.mkdir(parents=True, exist_ok=True)
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))


def test_plot_writes_one_png_per_curve_present(tmp_path):
    from rl_service.app.cli.main import main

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
    from rl_service.app.status import plot_run

    with pytest.raises(FileNotFoundError, match="no metrics.jsonl"):
        plot_run(tmp_path)


def test_plots_label_their_axes_use_integer_ticks_and_keep_every_family(tmp_path):
    import math

    import matplotlib.pyplot as plt

    from rl_service.app.status import SNR_NOTE, run_figures

    rows = [
        {"iteration": 1, "reward_mean": 0.2, "reward_mean/vln": 0.3, "reward_mean/tracking": 0.1,
         "sr": 0.5, "sr/vln": 0.5, "sr/tracking": 0.5, "kl": 0.0, "kl/L0": 0.0,
         "grad_snr": -0.3, "grad_signal": -1.0, "grad_noise": 20.0, "grad_groups": 8.0},
        {"iteration": 2, "reward_mean": 0.1, "reward_mean/vln": 0.1, "sr": 0.0, "sr/vln": 0.0,
         "kl": 0.01, "kl/L0": 0.02, "grad_snr": 0.5, "grad_signal": 3.0, "grad_noise": 30.0,
         "grad_groups": 8.0},  # no tracking rollouts this iteration
        {"iteration": 4, "reward_mean": 0.4, "reward_mean/tracking": 0.4, "sr": 1.0,
         "sr/tracking": 1.0, "kl": 0.02, "kl/L0": 0.03},  # iteration 3 has no record
    ]  # fmt: skip
    _write(tmp_path, rows)
    figs = run_figures(tmp_path)
    try:
        assert list(figs) == ["reward", "success", "kl", "grad_snr"]
        for name, fig in figs.items():
            ax = fig.axes[0]
            assert ax.get_xlabel() == "GRPO iteration (one policy update each)"
            assert ax.get_ylabel(), name
            fig.canvas.draw()
            ticks = [t for t in ax.get_xticks() if 0.5 <= t <= 4.5]
            assert ticks and all(t == int(t) for t in ticks), (name, ticks)
        success = figs["success"].axes[0]
        assert success.get_ylim() == (-0.03, 1.03)
        assert "fraction" in success.get_ylabel()
        for name in ("reward", "success"):  # both families on both plots, gaps as NaN
            lines = {ln.get_label(): list(ln.get_ydata()) for ln in figs[name].axes[0].lines}
            assert list(lines)[:4] == ["all families", "vln", "objectnav (no rollouts)", "tracking"]
            assert len(lines["vln"]) == 4 and all(math.isnan(y) for y in lines["vln"][2:])
            assert math.isnan(lines["tracking"][1]) and math.isnan(lines["tracking"][2])
        kl = {ln.get_label() for ln in figs["kl"].axes[0].lines}
        assert kl == {"all tokens", "L0"}
        texts = [t.get_text() for t in figs["grad_snr"].texts]
        assert texts == [SNR_NOTE] and "below 0" in SNR_NOTE
        snr = {ln.get_label(): list(ln.get_ydata()) for ln in figs["grad_snr"].axes[0].lines}
        # ratio of running means: 8 * mean(signal) / mean(noise) over the iterations so far
        assert snr["ratio of running means"][:2] == pytest.approx([8 * -1 / 20, 8 * 1 / 25])
    finally:
        for fig in figs.values():
            plt.close(fig)


def test_a_family_with_no_value_on_one_plot_is_still_in_its_legend(tmp_path):
    import matplotlib.pyplot as plt

    from rl_service.app.status import run_figures

    _write(tmp_path, [{"iteration": 1, "reward_mean": 0.1, "reward_mean/vln": 0.1,
                       "reward_mean/objectnav": 0.0, "sr": 0.0, "sr/vln": 0.0}])  # fmt: skip
    figs = run_figures(tmp_path)
    try:
        labels = [ln.get_label() for ln in figs["success"].axes[0].lines]
        # every family on every plot, also one the run never rolled
        assert labels == [
            "all families",
            "vln",
            "objectnav (no rollouts)",
            "tracking (no rollouts)",
        ]
        labels = [ln.get_label() for ln in figs["reward"].axes[0].lines]
        assert labels == ["all families", "vln", "objectnav", "tracking (no rollouts)"]
    finally:
        for fig in figs.values():
            plt.close(fig)


def _columns(header: str, row: str) -> dict[str, str]:
    """Cells of a table row by header name: a column is a run of positions not blank in both."""
    n = max(len(header), len(row))
    header, row = header.ljust(n), row.ljust(n)
    used = [header[i] != " " or row[i] != " " for i in range(n)]
    out, i = {}, 0
    while i < n:
        if not used[i]:
            i += 1
            continue
        j = i
        while j < n and used[j]:
            j += 1
        out[header[i:j].strip()] = row[i:j].strip()
        i = j
    return out


def test_status_table_shows_each_roles_columns():
    from rl_service.app.status import format_table
    from rl_service.net.messages import StatusRecord

    learner = StatusRecord(
        role="learner", process_id="l0", seq=3, time=0.0,
        metrics={"iteration": 3, "reward_mean": 0.25, "grad_snr": 0.125, "kl": 0.002},
    )  # fmt: skip
    worker = StatusRecord(
        role="sim_worker", process_id="w1", seq=1, time=0.0,
        metrics={"jobs": 4, "errors": 0, "resident_scene": "institution-train-0033"},
    )  # fmt: skip
    text = format_table({("learner", "l0"): learner, ("sim_worker", "w1"): worker})
    lines = text.splitlines()
    head = next(line for line in lines if line.startswith("learner"))
    values = _columns(head, lines[lines.index(head) + 1])
    assert values["grad_snr"] == "0.125" and values["reward_mean"] == "0.25"
    assert values["iteration"] == "3" and values["clip_fraction"] == ""  # not reported: blank
    assert values["learner"] == "l0"
    head = next(line for line in lines if line.startswith("sim_worker"))
    values = _columns(head, lines[lines.index(head) + 1])
    assert values["resident_scene"] == "institution-train-0033"  # never cut
    assert values["jobs"] == "4" and values["errors"] == "0"
    assert format_table({}) == "(no status yet)"


def test_status_table_columns_fit_their_contents():
    from rl_service.app.status import COLUMNS, format_table
    from rl_service.net.messages import StatusRecord

    metrics = {c: 123456.789 for c in COLUMNS["infer_server"]}
    rec = StatusRecord(role="infer_server", process_id="an-inference-server-id", seq=1,
                       time=0.0, metrics=metrics)  # fmt: skip
    head, row = format_table({("infer_server", rec.process_id): rec}).splitlines()
    assert head.split() == ["infer_server", *COLUMNS["infer_server"]]  # none run together
    assert row.split() == ["an-inference-server-id"] + ["1.235e+05"] * len(metrics)
    assert len(head) == len(row)  # every cell within its column, numbers right-aligned

"""The navrl command line: config commands, errors, and a small rvq benchmark."""

import json

import numpy as np

from rl_service.app.cli.main import main


def test_config_check_and_show(capsys, tmp_path):
    assert main(["config", "check", "deploy/configs/default.yaml"]) == 0
    assert "ok" in capsys.readouterr().out
    assert main(["config", "show", "--set", "learner.grpo.group_size=4"]) == 0
    out = capsys.readouterr().out
    assert "learner.grpo.group_size" in out and "rewards.vln.sigma_d" in out


def test_bad_config_is_a_clear_error_with_status_2(capsys, tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("learner:\n  grpo:\n    clip_eps: abc\n")
    assert main(["config", "check", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "learner.grpo.clip_eps: expected a float in (0, 1), got 'abc'" in err
    assert main(["config", "check", str(tmp_path / "missing.yaml")]) == 2
    assert "not found" in capsys.readouterr().err


def test_down_of_a_fleet_that_is_not_running_is_a_clear_error(capsys, tmp_path):
    assert main(["down", str(tmp_path)]) == 2  # never started here
    assert "no supervisord.conf" in capsys.readouterr().err
    sock = tmp_path / "gone.sock"
    (tmp_path / "supervisord.conf").write_text(f"[supervisorctl]\nserverurl=unix://{sock}\n")
    assert main(["down", str(tmp_path)]) == 2  # started once, supervisord gone since
    out, err = capsys.readouterr()
    assert "supervisorctl shutdown" in err and str(sock) in err and out == ""


def test_bench_rvq_small(capsys, tmp_path):
    out = tmp_path / "rvq.json"
    sets = [
        "rvq.codebook_size=16",
        "tokens.codebook_size=16",
        "rvq.baseline_codebook_size=64",
        "rvq.kmeans_iters=5",
        "rvq.refine_rounds=1",
        "rvq.beam_width=4",
    ]
    args = ["bench", "rvq", "--json", "--train", "3000", "--test", "300", "--out", str(out)]
    for s in sets:
        args += ["--set", s]
    assert main(args) == 0
    report = json.loads(out.read_text())
    assert report == json.loads(capsys.readouterr().out)
    prefix = report["rvq"]["prefix"]
    assert prefix["L1"]["ade_cm"] > prefix["L2"]["ade_cm"] > prefix["L3"]["ade_cm"]
    assert report["monotone_in_L"] is True
    assert report["baseline"]["codebook_size"] == 64
    ratio = prefix["L3"]["ade_cm"] / report["baseline"]["ade_cm"]
    assert abs(report["ratio_ade_rvq_to_baseline"] - ratio) < 1e-12
    assert report["rvq"]["encode_traj_per_s"] > 0


def test_render_episode_png_and_gif(tmp_path, capsys):
    from PIL import Image

    png, gif = tmp_path / "ep.png", tmp_path / "ep.gif"
    args = ["render-episode", "--task", "objectnav", "--scene", "apartment-val_unseen-0000"]
    assert main([*args, "--seed", "1", "--out", str(png)]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["metrics"]["success"] == 1.0
    img = np.asarray(Image.open(png).convert("RGB"))
    assert img.shape[1] > 4 * 96 and img.std() > 20  # frames and a map, not blank
    assert main([*args, "--seed", "1", "--out", str(gif)]) == 0
    assert Image.open(gif).n_frames >= 2
    assert main([*args, "--seed", "1", "--out", str(tmp_path / "ep.jpg")]) == 2
    assert "expected a .png or .gif" in capsys.readouterr().err


def test_oracle_eval_small(capsys):
    assert main(["oracle-eval", "--task", "tracking", "--episodes", "2", "--scenes", "2"]) == 0
    (result,) = json.loads(capsys.readouterr().out)
    assert result["task"] == "tracking" and 0.0 <= result["metrics"]["success"] <= 1.0
    assert "tr" in result["metrics"] and "cr" in result["metrics"]

"""Scene-clustered standard errors of evaluation means and paired arm differences, by hand."""

import math

import pytest

from learner.eval.tables import clustered_mean, paired_contrast, summary


def test_clustered_se_of_a_mean_by_hand():
    # y = 1 0 | 1 1 | 0 0 in scenes A | B | C: n 6, mean 0.5, G 3.
    # Residuals 0.5 -0.5 | 0.5 0.5 | -0.5 -0.5: scene sums S = 0, 1, -1; sum S^2 = 2.
    # se^2 = G / (G - 1) * sum S^2 / n^2 = 1.5 * 2 / 36 = 1 / 12: se = 0.288675.
    # (The naive SE treating the rows as independent: sd 0.5477 / sqrt 6 = 0.2236.)
    got = clustered_mean([1, 0, 1, 1, 0, 0], ["A", "A", "B", "B", "C", "C"])
    assert got["mean"] == 0.5 and got["n"] == 6 and got["clusters"] == 3
    assert got["se"] == pytest.approx(math.sqrt(1 / 12))
    assert got["z"] == pytest.approx(0.5 / math.sqrt(1 / 12))


def test_one_row_per_cluster_is_the_usual_se():
    # y = 1, 2, 4, 9 (mean 4): residuals -3 -2 0 5, sum of squares 38; G = n = 4:
    # se^2 = 4/3 * 38 / 16 = 3.1667 = s^2 / n with s^2 = 38 / 3.
    got = clustered_mean([1, 2, 4, 9], ["a", "b", "c", "d"])
    assert got["se"] == pytest.approx(math.sqrt(38 / 3 / 4))
    one = clustered_mean([1.0, 3.0], ["a", "a"])  # a single cluster: no SE
    assert one["mean"] == 2.0 and math.isnan(one["se"]) and math.isnan(one["z"])
    assert clustered_mean([], [])["n"] == 0
    flat = clustered_mean([0.5, 0.5], ["a", "b"])  # no spread: se 0, z inf for a nonzero mean
    assert flat["se"] == 0 and flat["z"] == math.inf
    with pytest.raises(ValueError, match="clusters"):
        clustered_mean([1, 2], ["a"])


def _rows(*cells) -> list[dict]:
    """Evaluation rows from ``(seed, sample, scene_id, success, reward)`` tuples."""
    keys = ("seed", "sample", "scene_id", "success", "reward")
    return [dict(zip(keys, c, strict=True)) for c in cells]


def _flat(by_family: dict[str, list[dict]]) -> list[dict]:
    """``family -> rows`` as one list of rows, each naming its family."""
    return [{"family": f, **r} for f, rs in by_family.items() for r in rs]


def test_paired_contrast_by_hand_per_family_and_overall():
    # Arm a and arm b on the same rows (family, seed, sample); scene in the 3rd column.
    a = {
        "vln": _rows(
            (0, 0, "s0", 1, 1.0),
            (0, 1, "s0", 1, 0.8),
            (1, 0, "s1", 0, 0.2),
            (1, 1, "s1", 1, 0.6),
        ),
        "tracking": _rows((0, 0, "s0", 0, 0.5), (1, 0, "s1", 1, 0.9)),
    }
    b = {
        "vln": _rows(
            (0, 0, "s0", 0, 0.4),
            (0, 1, "s0", 1, 0.8),
            (1, 0, "s1", 0, 0.2),
            (1, 1, "s1", 0, 0.1),
            (2, 0, "s0", 1, 1.0),  # only in b: left out of the pairs
        ),
        "tracking": _rows((0, 0, "s0", 0, 0.3), (1, 0, "s1", 0, 0.3)),
    }
    got = paired_contrast(a, b)
    assert got["rows"] == 6 and got["unpaired"] == {"a": 0, "b": 1}
    assert list(got["by"]) == ["vln", "tracking", "all"]  # registry order, then all
    # VLN SR differences d = 1 0 | 0 1 (scenes s0 | s1): mean 0.5, residuals .5 -.5 | -.5 .5,
    # scene sums 0 and 0: se 0 (every scene gained exactly one success), z inf.
    vsr = got["by"]["vln"]["SR"]
    assert vsr["mean"] == 0.5 and vsr["se"] == 0 and vsr["a"] == 0.75 and vsr["b"] == 0.25
    # VLN reward d = 0.6 0 | 0 0.5: mean 0.275; residuals .325 -.275 | -.275 .225;
    # scene sums 0.05, -0.05; se^2 = 2/1 * 0.005 / 16 = 0.000625: se 0.025.
    assert got["by"]["vln"]["reward"]["mean"] == pytest.approx(0.275)
    assert got["by"]["vln"]["reward"]["se"] == pytest.approx(0.025)
    # All rows, scenes pooled across families: SR d = 1 0 0 1 (vln) 0 1 (tracking),
    # scenes s0 s0 s1 s1 s0 s1; mean 0.5; residuals .5 -.5 -.5 .5 -.5 .5; scene sums
    # s0: .5 - .5 - .5 = -.5, s1: -.5 + .5 + .5 = .5; se^2 = 2 * 0.5 / 36: se 0.16667.
    asr = got["by"]["all"]["SR"]
    assert asr["mean"] == 0.5 and asr["clusters"] == 2 and asr["n"] == 6
    assert asr["se"] == pytest.approx(1 / 6)
    # a flat row list (with families) gives the same
    assert paired_contrast(_flat(a), _flat(b)) == got


def test_paired_contrast_refuses_rows_of_other_episodes():
    a = {"vln": _rows((0, 0, "s0", 1, 1.0))}
    with pytest.raises(ValueError, match="scene_id 's0' in rows_a but 's9'"):
        paired_contrast(a, {"vln": _rows((0, 0, "s9", 1, 1.0))})
    with pytest.raises(ValueError, match="twice"):
        paired_contrast({"vln": a["vln"] * 2}, a)
    with pytest.raises(ValueError, match="'family'"):
        paired_contrast(a["vln"], a)


def test_summary_counts_episodes_samples_and_scenes():
    recs = {
        "vln": _rows(*((s, k, f"s{s % 2}", (s + k) % 2, 0.1 * k) for s in range(3) for k in (0, 1)))
    }
    got = summary(recs)
    assert got["vln"]["rows"] == 6 and got["vln"]["episodes"] == 3
    assert got["vln"]["samples"] == 2 and got["vln"]["scenes"] == 2
    assert got["all"]["SR"]["mean"] == 0.5 and got["all"]["reward"]["mean"] == pytest.approx(0.05)

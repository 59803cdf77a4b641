"""The eval report's markdown explains every metric its tables show, once, one line each."""

from __future__ import annotations

from learner.eval.tables import LEGEND, markdown

NAN = float("nan")


def _goal_splits() -> dict:
    cell = {"episodes": 0, "SR": NAN, "OS": NAN}
    return {
        "goal_from_start": {"visible": cell, "hidden": cell},
        "start_distance": {"near": cell, "far": cell},
    }


def _tables(*tasks: str) -> dict:
    rate = {"episodes": 1, "SR": 0.0, "SPL": 0.0, "OS": 0.0}
    out: dict = {"mean_SR": 0.0}
    if "vln" in tasks:
        out["vln"] = {"episodes": 1, "NE": 4.0, "OS": 0.0, "SR": 0.0, "SPL": 0.0, "nDTW": 0.5,
                      **_goal_splits()}  # fmt: skip
    if "objectnav" in tasks:
        out["objectnav"] = {**rate, "seen": rate, "synonym": rate, "unseen": rate,
                            **_goal_splits()}  # fmt: skip
    if "tracking" in tasks:
        v = {"episodes": 1, "SR": 0.0, "TR": 0.5, "CR": 0.0, "CR_person": 0.0, "lost": 0.0}
        out["tracking"] = {"STT": v, "DT": v}
    return out


def _legend_lines(text: str) -> dict[str, str]:
    rows = [line for line in text.splitlines() if line.startswith("- **")]
    return {line[4 : line.index("**", 4)]: line for line in rows}


def test_every_metric_of_the_tables_is_explained_once():
    text = markdown(_tables("vln", "objectnav", "tracking"), "all families")
    got = _legend_lines(text)
    assert list(got) == ["NE", "OS", "SR", "SPL", "nDTW", "TR", "CR", "CR (person)", "lost"]
    assert set(got) == set(LEGEND)
    assert "geodesic distance (m)" in got["NE"] and "oracle success" in got["OS"]
    assert "tracking rate" in got["TR"] and "collision rate" in got["CR"]
    assert text.index("Metrics (") > text.index("Mean SR over task families")


def test_the_legend_names_only_the_metrics_shown():
    got = _legend_lines(markdown(_tables("tracking")))
    assert list(got) == ["SR", "TR", "CR", "CR (person)", "lost"]  # no NE, OS, SPL, nDTW
    got = _legend_lines(markdown(_tables("objectnav")))
    assert list(got) == ["OS", "SR", "SPL"]

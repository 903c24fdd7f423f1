"""The reposition trial's bookkeeping (workbench/eval/reposition.py): which true rock a segmented rock is, the
summary per rule with its paired differences over scenes, and the report when the trial runs alone."""

import numpy as np

from workbench.eval import pressing
from workbench.eval.pressing import TruthRocks
from workbench.eval.reposition import CONTROL, RULES, summarise_reposition, true_rock
from workbench.sim.physics import SettledRock


def _cube(rock_id: int, centre: tuple[float, float, float], half: float = 0.1) -> SettledRock:
    v = np.array([[x, y, z] for x in (-half, half) for y in (-half, half) for z in (-half, half)])
    faces = np.array(
        [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1], [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4],
         [1, 5, 7], [1, 7, 3]]
    )  # fmt: skip
    T = np.eye(4)
    T[:3, 3] = centre
    return SettledRock(rock_id, v, faces, T, (0.5, 0.5, 0.5), 0.02, 0.3)


def test_a_segmented_rock_is_the_true_rock_most_of_its_points_lie_on():
    truth = TruthRocks([_cube(1, (0.0, 0.0, 0.1)), _cube(2, (0.5, 0.0, 0.1))])
    rng = np.random.default_rng(0)
    on_second = np.column_stack([rng.uniform(0.42, 0.58, 40), rng.uniform(-0.08, 0.08, 40), np.full(40, 0.2)])
    spill = np.column_stack([rng.uniform(-0.08, 0.08, 10), rng.uniform(-0.08, 0.08, 10), np.full(10, 0.2)])
    assert true_rock(truth, np.concatenate([spill, on_second])) == 1
    assert true_rock(truth, spill) == 0
    assert true_rock(TruthRocks([]), spill) == -1


def _records(scenes: int, posed: dict[str, int]) -> list[dict]:
    """One rock a scene; rule r gave it a pose in the first posed[r] scenes."""
    return [
        {"config": c, "rule": rule, "pushed": rule != CONTROL, "posed_after": c < posed[rule], "passed": False}
        for c in range(scenes)
        for rule in (*RULES, CONTROL)
    ]


def test_the_summary_counts_each_rule_and_pairs_them_over_the_same_scenes():
    records = _records(12, {"topple": 12, "centre": 6, CONTROL: 0})
    records[1] |= {"passed": True}  # scene 0's centre push: the rock fell through and had no pose
    summary = summarise_reposition(records)
    rules = summary["rules"]
    assert [rules[r]["posed_after_pct"] for r in (*RULES, CONTROL)] == [100.0, 50.0, 0.0]
    assert rules["topple"]["pushed"] == 12 and rules[CONTROL]["pushed"] == 0
    assert rules["centre"]["passed"] == 1 and rules["centre"]["posed_or_passed_pct"] == 50.0
    lo, hi = rules["centre"]["ci95_pct"]
    assert lo < 50.0 < hi
    paired = summary["paired"]
    assert paired["topple - none"]["difference_pct"] == 100.0 and paired["topple - none"]["established"]
    assert paired["topple - centre"]["difference_pct"] == 50.0 and paired["topple - centre"]["established"]
    assert (
        summarise_reposition(_records(12, {"topple": 6, "centre": 6, CONTROL: 6}))["paired"]["topple - centre"][
            "difference_pct"
        ]
        == 0.0
    )


def test_the_trial_alone_reports_its_table_and_no_method_table(capsys):
    summary = summarise_reposition(_records(12, {"topple": 9, "centre": 6, CONTROL: 3}))
    pressing.print_table({"methods": {}, "paired": {}, "unavailable": {}, "variants": [], "reposition": summary})
    out = capsys.readouterr().out
    assert "no method ran" in out and "Performance metrics" not in out
    assert "reposition trial" in out and "posed after, topple - centre: +25.0 points" in out

"""The reposition trial (`workbench eval pressing --reposition-frames N`): do the suggested pushes give the rocks
with no feasible pose one?

Per scene, the pipeline runs the scene's frames; each rock that needs a push at the last (`Result.needing_push`) and
that had no pose in any of the last RECENT_FRAMES frames (one frame's poses come and go with the stereo noise) is
pushed in MuJoCo from the settled layout (the rocks reset for every push), once per rule: "topple" (the pipeline's
suggestion), "centre" (the plain baseline: toward the grate's centre). The scene is then rendered anew with the rocks
where the push left them, and a fresh pipeline runs N frames on it. The rock counts as helped where one of the poses
of its last RECENT_FRAMES frames lies on it (its nearest true surface within `OutcomeParams.off_rock_m`); a rock
that fell through the grate is counted apart ("passed"). "none" is the control: the same rock, not pushed, after N
frames of the unmoved scene. A rule that offers no reachable push for a rock leaves it unhelped.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.config import PipelineParams
from pipeline.frames import Frame, Result
from pipeline.runner import Pipeline
from workbench.eval.pressing import TruthRocks
from workbench.eval.stats import VERDICTS, paired_difference_pct, wilson_pct
from workbench.sim.physics import SettledRock
from workbench.sim.pressing import PressingScene
from workbench.sim.source import SimSource

RULES = ("topple", "centre")
CONTROL = "none"
RECENT_FRAMES = 5  # a rock has a pose when one lay on it in any of a run's last this many frames
VOTES = 25  # rock points whose nearest true rock names the rock the pipeline's rock is


def true_rock(truth: TruthRocks, points_base: np.ndarray) -> int:
    """The index of the true rock nearest most of up to VOTES of a rock's points."""
    step = max(1, len(points_base) // VOTES)
    votes = [truth.closest(p)[0] for p in points_base[::step]]
    return int(np.bincount(np.asarray(votes) + 1).argmax()) - 1


def posed_rocks(truth: TruthRocks, result: Result, off_rock_m: float) -> set[int]:
    """The true rocks one of the result's poses lies on (within `off_rock_m` of its surface)."""
    nearest = [truth.closest(p.pose.position_base) for p in result.poses]
    return {rock for rock, distance, _ in nearest if distance <= off_rock_m}


def _run(
    pipeline: Pipeline, frames: Sequence[Frame], params: PipelineParams, truth: TruthRocks, off_rock_m: float
) -> tuple[Result, set[int]]:
    """The last frame's result, and the true rocks a pose lay on in any of the last RECENT_FRAMES frames: one frame's
    poses come and go with the stereo noise."""
    result, posed = None, set()
    for k, frame in enumerate(frames):
        result = pipeline.step(frame, params)
        if k >= len(frames) - RECENT_FRAMES:
            posed |= posed_rocks(truth, result, off_rock_m)
    return result, posed


def _moved(before: SettledRock, after: SettledRock) -> tuple[float, float]:
    """(distance the rock's centre moved [m], angle it turned [deg])."""
    shift = float(np.linalg.norm(after.T_base_rock[:3, 3] - before.T_base_rock[:3, 3]))
    turn = Rotation.from_matrix(after.T_base_rock[:3, :3] @ before.T_base_rock[:3, :3].T).magnitude()
    return shift, float(np.degrees(turn))


def reposition_trials(
    source: SimSource,
    rendered: Sequence[Frame],
    make_pipeline: Callable[[], Pipeline],
    params: PipelineParams,
    scene: PressingScene,
    truth: TruthRocks,
    frames_after: int,
    off_rock_m: float,
) -> list[dict]:
    """One record per rock that needs a push and per rule (RULES, then CONTROL) for one scene (see the module
    docstring); `scene` presses the source's settled rocks, `truth` is theirs."""
    pipeline = make_pipeline()
    result, posed_before = _run(pipeline, rendered, params, truth, off_rock_m)
    rocks = {r.rock_id: r for r in result.rock_clouds.get("pcl", ())}
    # A rock the pipeline gave a pose in the last frames is not one without: its push would measure the noise.
    targets = {rock_id: true_rock(truth, rocks[rock_id].points_base) for _, rock_id, _ in result.needing_push}
    needing = [
        (rocks[i], why, targets[i]) for _, i, why in result.needing_push if targets[i] not in (-1, *posed_before)
    ]
    if not needing:
        return []
    q = rendered[-1].q
    pushes = {
        rule: {
            p.rock_id: p
            for p in pipeline.pushes(
                result,
                result.needing_push,
                q,
                dataclasses.replace(params, reposition=dataclasses.replace(params.reposition, rule=rule)),
            )
        }
        for rule in RULES
    }
    _, posed_control = _run(make_pipeline(), rendered[:frames_after], params, truth, off_rock_m)
    grate_top_z = float(np.asarray(source.rig.grate.T_base_grizzly)[2, 3])
    records = []
    for rock, reason, target in needing:
        base = {"rock_id": rock.rock_id, "target_index": target, "reason": reason}
        base["target_rock_id"] = source.rocks[target].rock_id
        for rule in RULES:
            push = pushes[rule].get(rock.rock_id)
            record = {**base, "rule": rule, "pushed": push is not None, "posed_after": False, "passed": False}
            if push is not None:
                layout = scene.push(push.start_base, push.direction_base, params.reposition.standoff_m + push.stroke_m)
                after = SimSource(
                    source.scenario, frames_after, source.seed, source.rig, rocks=layout
                )  # the scene's family and meshes are in its rocks
                _, posed = _run(make_pipeline(), list(after), params, TruthRocks(layout), off_rock_m)
                record["posed_after"] = target in posed
                record["passed"] = bool(layout[target].vertices_base()[:, 2].max() < grate_top_z)
                shift, turn = _moved(source.rocks[target], layout[target])
                others = [_moved(a, b)[0] for a, b in zip(source.rocks, layout, strict=True)]
                record |= {"shift_m": shift, "turn_deg": turn, "stroke_m": push.stroke_m}
                record["others_max_shift_m"] = max((d for i, d in enumerate(others) if i != target), default=0.0)
            records.append(record)
        records.append(
            {**base, "rule": CONTROL, "pushed": False, "posed_after": target in posed_control, "passed": False}
        )
    return records


def summarise_reposition(records: Sequence[dict]) -> dict:
    """Per rule: rocks that needed a push, pushes offered, rocks with a pose after (and those that passed the grate)
    with Wilson intervals; the paired differences of the rules and the control over scenes."""
    out: dict[str, dict] = {}
    for rule in (*RULES, CONTROL):
        mine = [r for r in records if r["rule"] == rule]
        n, posed = len(mine), sum(r["posed_after"] for r in mine)
        passed = sum(r["passed"] for r in mine)
        moved = [r for r in mine if "shift_m" in r]
        out[rule] = {
            "rocks": n,
            "pushed": sum(r["pushed"] for r in mine),
            "posed_after": posed,
            "posed_after_pct": 100.0 * posed / n if n else None,
            "ci95_pct": wilson_pct(posed, n),
            "passed": passed,
            "posed_or_passed_pct": 100.0 * sum(r["posed_after"] or r["passed"] for r in mine) / n if n else None,
            "median_turn_deg": float(np.median([r["turn_deg"] for r in moved])) if moved else None,
            "median_shift_m": float(np.median([r["shift_m"] for r in moved])) if moved else None,
        }
    paired = {}
    for a, b in (("topple", "centre"), ("topple", CONTROL), ("centre", CONTROL)):
        comparison = paired_difference_pct(*(_by_scene([r for r in records if r["rule"] == m]) for m in (a, b)))
        if comparison is not None:
            paired[f"{a} - {b}"] = comparison
    return {"rules": out, "paired": paired}


def _by_scene(records: Sequence[dict]) -> Mapping[int, tuple[int, int]]:
    by: dict[int, list[bool]] = {}
    for r in records:
        by.setdefault(r["config"], []).append(r["posed_after"])
    return {c: (sum(v), len(v)) for c, v in by.items()}


def print_reposition(summary: dict) -> None:
    """The trial's table: per rule, the share of rocks with no feasible pose that have one after."""
    print("\nreposition trial: rocks with no feasible pose (or none held), pushed by each rule, then seen anew")
    print(f"{'rule':10s}{'rocks':>7s}{'pushed':>8s}{'posed after %':>15s}{'95 %':>16s}{'passed':>8s}{'turn deg':>10s}")
    for rule, s in summary["rules"].items():
        ci = "-" if s["ci95_pct"] is None else f"[{s['ci95_pct'][0]:.1f}, {s['ci95_pct'][1]:.1f}]"
        pct = "-" if s["posed_after_pct"] is None else f"{s['posed_after_pct']:.1f}"
        turn = "-" if s["median_turn_deg"] is None else f"{s['median_turn_deg']:.0f}"
        print(f"{rule:10s}{s['rocks']:7d}{s['pushed']:8d}{pct:>15s}{ci:>16s}{s['passed']:8d}{turn:>10s}")
    for pair, c in summary["paired"].items():
        lo, hi = c["ci95_pct"]
        verdict = VERDICTS[c["established"]]
        print(f"posed after, {pair}: {c['difference_pct']:+.1f} points, 95 % [{lo:+.1f}, {hi:+.1f}] ({verdict})")

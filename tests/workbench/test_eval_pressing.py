"""`workbench eval pressing`: the outcome classifier on scripted chisel/rock traces (one per outcome), the reaching
errors, the visit order, and the MuJoCo pressing scene on a cube (a press on its top holds; one beside it misses)."""

import dataclasses

import numpy as np
import pytest

from pipeline.breaking_poses import BreakingPose, ProtoPose
from pipeline.config import HammerPercussion, PrioritisationParams
from pipeline.prioritisation import ScoredPose
from workbench.eval import pressing
from workbench.sim.physics import SettledRock
from workbench.sim.pressing import PressingParams, PressingScene
from workbench.sim.source import default_rig

RIG = default_rig()
CHISEL = RIG.machine_description().chisel
GRATE_CENTRE_TOP = RIG.grate.T_base_grizzly[:3, 3]

DT = 0.01
POSE = np.array([2.0, 0.0, 0.6])
DOWN = np.array([0.0, 0.0, -1.0])


def scripted(segments: list[tuple[float, float, bool, np.ndarray]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A trace from segments (duration [s], tip speed [m/s], touching the target, direction): (t, tip, contact).
    The tip starts 10 cm above POSE; the first sample is the start."""
    t, tip, contact = [0.0], [POSE - 0.10 * DOWN], [False]
    for duration, speed, touching, direction in segments:
        for _ in range(round(duration / DT)):
            t.append(t[-1] + DT)
            tip.append(tip[-1] + speed * DT * direction)
            contact.append(touching)
    return np.array(t), np.array(tip), np.array(contact)


APPROACH = (0.5, 0.2, False, DOWN)  # 10 cm at the unloaded chisel's speed: the tip reaches the pose


def test_success_stall_on_the_target_held_to_the_end():
    out = pressing.classify(*scripted([APPROACH, (4.5, 0.0, True, DOWN)]), POSE)
    assert out.outcome == "success" and out.touched_target
    assert out.detected_at_s == pytest.approx(0.5 + pressing.OutcomeParams().detect_window_s, abs=2 * DT)
    assert out.max_distance_after_detection_m == pytest.approx(0.0, abs=1e-9)


def test_post_contact_slip_detected_then_the_tip_leaves_the_sphere():
    side = np.array([1.0, 0.0, 0.0])
    trace = scripted([APPROACH, (1.0, 0.0, True, DOWN), (3.5, 0.1, True, side)])  # slides 35 cm along the rock
    out = pressing.classify(*trace, POSE)
    assert out.outcome == "post_contact_slip" and out.detected_at_s is not None
    assert out.max_distance_after_detection_m > 0.2


def test_post_contact_slip_when_the_target_is_lost_inside_the_sphere():
    trace = scripted([APPROACH, (1.0, 0.0, True, DOWN), (0.5, 0.1, False, DOWN), (3.0, 0.0, False, DOWN)])
    out = pressing.classify(*trace, POSE)  # the rock rolled away; the tip stops 5 cm lower on something else
    assert out.outcome == "post_contact_slip" and out.max_distance_after_detection_m < 0.2


def test_pre_contact_slip_touched_but_moving_with_the_rock():
    trace = scripted([APPROACH, (1.0, 0.08, True, DOWN), (3.5, 0.2, False, DOWN)])  # pushes the rock, then free
    out = pressing.classify(*trace, POSE)
    assert out.outcome == "pre_contact_slip" and out.detected_at_s is None and out.touched_target


def test_pre_contact_slip_a_stall_shorter_than_the_window_is_no_detection():
    window = pressing.OutcomeParams().detect_window_s
    trace = scripted([APPROACH, (window - 0.1, 0.0, True, DOWN), (4.5 - window, 0.2, False, DOWN)])
    assert pressing.classify(*trace, POSE).outcome == "pre_contact_slip"
    longer = pressing.OutcomeParams(detect_window_s=window - 0.2)
    assert pressing.classify(*trace, POSE, longer).outcome == "post_contact_slip"


def test_true_no_contact_never_touches_the_target():
    trace = scripted([APPROACH, (0.5, 0.2, False, DOWN), (4.0, 0.0, False, DOWN)])  # stops on the grate instead
    out = pressing.classify(*trace, POSE)
    assert out.outcome == "true_no_contact" and not out.touched_target and out.detected_at_s is None


def test_classify_rejects_mismatched_traces():
    t, tip, contact = scripted([APPROACH])
    with pytest.raises(ValueError, match="matching"):
        pressing.classify(t, tip[:-1], contact, POSE)


def test_reaching_errors_same_prefix_clipped_deterministic():
    params = pressing.ReachingParams(position_sigma_m=0.05, pitch_sigma_rad=0.05)  # wide: clipping happens
    dp, dpitch = pressing.reaching_errors(1000, 200, params)
    dp5, dpitch5 = pressing.reaching_errors(1000, 5, params)
    np.testing.assert_array_equal(dp[:5], dp5)
    np.testing.assert_array_equal(dpitch[:5], dpitch5)
    assert np.linalg.norm(dp, axis=1).max() <= params.position_max_m + 1e-12
    assert np.abs(dpitch).max() <= params.pitch_max_rad and np.isclose(np.abs(dpitch).max(), params.pitch_max_rad)
    assert not np.array_equal(pressing.reaching_errors(1001, 5, params)[0], dp5)


def _pose(position, yaw=0.0, pitch=-np.pi, volume=0.01, cluster=20) -> BreakingPose:
    proto = ProtoPose("pcl", 1, cluster, volume, np.asarray(position, float), np.array([0.0, 0.0, 1.0]))
    return BreakingPose(proto, np.array([0.0, 0.0, 1.0]), 0.0, pitch, yaw)


def test_reached_pose_turns_the_axis_in_the_arm_plane():
    pose = _pose(POSE, yaw=0.3, pitch=-np.pi - 0.1)
    R = pose.R_base_pose
    tip, axis = pressing.reached_pose(pose.position_base, R, np.array([0.01, 0.0, 0.0]), 0.05)
    np.testing.assert_allclose(tip, POSE + np.array([0.01, 0.0, 0.0]))
    assert abs(axis @ R[:, 1]) < 1e-12  # stays in the plane the 4-DOF arm moves in
    assert np.arccos(np.clip(axis @ R[:, 2], -1, 1)) == pytest.approx(0.05)


def test_visit_order_best_first_then_away_from_the_last_visit():
    def scored(position, volume, rank):
        return ScoredPose(_pose(position, volume=volume), np.zeros(4), rank, 5, np.zeros(5), np.zeros(5), 0.0, rank)

    big = scored([2.0, 0.0, 0.6], 0.05, 0)
    near_big = scored([2.05, 0.0, 0.6], 0.01, 1)
    far = scored([2.6, 0.5, 0.6], 0.01, 2)
    params = PrioritisationParams()
    eef = np.array([2.0, 0.0, 1.5])
    order = pressing.visit_order([far, near_big, big], eef, params)
    assert order[0] is big and order[1] is far and order[2] is near_big  # the last-visited criterion steers away
    no_last = PrioritisationParams(lambda_last_visited=0.0, lambda_volume=0.0)
    assert pressing.visit_order([far, near_big, big], eef, no_last)[0] is big  # nearest the end-effector


def _cube_rock(side: float) -> SettledRock:
    return _box_rock((side / 2, side / 2, side / 2))


def _box_rock(half: tuple[float, float, float], rock_id: int = 1, xy: tuple[float, float] = (0.0, 0.0)) -> SettledRock:
    """A box of half-extents `half` standing on the grate at `xy` from its centre."""
    v = np.array([[x, y, z] for x in (-half[0], half[0]) for y in (-half[1], half[1]) for z in (-half[2], half[2])])
    faces = np.array(
        [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1], [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4],
         [1, 5, 7], [1, 7, 3]], np.int32,
    )  # fmt: skip
    T = np.eye(4)
    T[:3, 3] = GRATE_CENTRE_TOP + np.array([*xy, half[2]])
    return SettledRock(rock_id, v, faces, T, (0.5, 0.5, 0.5), 0.02, 0.3)


def test_each_failure_gets_the_first_cause_that_holds():
    params, reaching = pressing.OutcomeParams(), pressing.ReachingParams()
    base = {
        "outcome": "post_contact_slip",
        "pose_to_rock_m": 0.005,
        "first_touch": "target",
        "max_target_displacement_m": 0.001,
        "incidence_deg": 10.0,
        "reaching_error_m": 0.01,
        "pitch_error_rad": 0.0,
    }

    def cause(**changes):
        return pressing.failure_cause(base | changes, params, 26.6, reaching)

    assert cause(outcome="success") is None
    assert cause() == "unexplained"
    assert cause(reaching_error_m=0.07) == "reach error"
    assert cause(pitch_error_rad=-0.07) == "reach error"
    assert cause(incidence_deg=40.0, reaching_error_m=0.07) == "slid off a steep face"
    assert cause(max_target_displacement_m=0.05, incidence_deg=40.0) == "rock toppled or slid"
    assert cause(first_touch="other", max_target_displacement_m=0.05) == "struck something else first"
    assert cause(pose_to_rock_m=0.05, first_touch="other") == "pose not on any rock"
    assert cause(outcome="true_no_contact", first_touch=None) == "unexplained"


def test_the_target_rock_and_the_distance_to_it_are_exact_on_a_coarse_mesh():
    """A 30 cm cube of 12 facets: 1 cm above its top's middle lies 1 cm from its surface (the facets' centroids,
    the old query, are 7 cm away), the normal there is up; beside a second cube the nearest rock is that one."""
    first = _cube_rock(0.3)
    second = _cube_rock(0.3)
    second.T_base_rock[:3, 3] += [0.5, 0.0, 0.0]
    truth = pressing.TruthRocks([first, second])
    top = GRATE_CENTRE_TOP + np.array([0.0, 0.0, 0.31])
    rock, distance, point = truth.closest(top)
    assert rock == 0 and distance == pytest.approx(0.01, abs=1e-5)
    np.testing.assert_allclose(point, top - [0.0, 0.0, 0.01], atol=1e-5)
    np.testing.assert_allclose(truth.surface_normal(rock, point), [0.0, 0.0, 1.0], atol=1e-9)
    rock, distance, _ = truth.closest(GRATE_CENTRE_TOP + np.array([0.5 + 0.17, 0.0, 0.1]))
    assert rock == 1 and distance == pytest.approx(0.02, abs=1e-5)
    assert pressing.TruthRocks([]).closest(top) == (-1, float("inf"), None)


@pytest.fixture(scope="module")
def cube_scene():
    return PressingScene([_cube_rock(0.3)], RIG.grate, CHISEL, PressingParams(duration_s=2.0))


def test_press_on_a_flat_top_holds(cube_scene):
    top = GRATE_CENTRE_TOP + np.array([0.02, 0.01, 0.3])
    trace = cube_scene.press(top - 0.1 * DOWN, DOWN, 0)
    assert trace.start_penetration_m == 0.0 and not trace.target_contact[0]
    assert trace.target_contact[-1] and trace.target_displacement_m.max() < 0.01
    assert abs(trace.tip_base[-1, 2] - top[2]) < 0.01  # stopped on the face, not through it
    out = pressing.classify_trace(trace, top)
    assert out.outcome == "success" and out.detected_at_s == pytest.approx(1.0, abs=0.1)


def test_press_beside_the_rock_misses_it(cube_scene):
    beside = GRATE_CENTRE_TOP + np.array([0.45, 0.0, 0.05])  # 30 cm clear of the cube's side, 15 cm above the grate
    trace = cube_scene.press(beside - 0.1 * DOWN, DOWN, 0)
    assert not trace.target_contact.any() and trace.tip_base[-1, 2] < GRATE_CENTRE_TOP[2] + 0.01
    assert pressing.classify_trace(trace, beside).outcome == "true_no_contact"


def test_an_untouched_layout_stays_at_rest():
    """The settled rocks, pressed by nothing (chisel far away), move less than 2 mm in a trial: what a trial measures
    is the chisel's doing, not creep of the contact model."""
    from workbench.sim.physics import settle_rocks

    scene = PressingScene(settle_rocks(6, 1003, RIG.grate), RIG.grate, CHISEL, PressingParams(duration_s=3.0))
    far = np.array([50.0, 0.0, 5.0])
    moved = [scene.press(far, DOWN, i).target_displacement_m.max() for i in range(len(scene.rocks))]
    assert max(moved) < 0.002


def test_a_push_high_on_a_tall_rock_topples_it_and_leaves_the_others_alone():
    """The chisel's point pushed across a tall box's short side, three quarters up it, by its width: the box turns
    over onto its broad face, away from the push, and a rock clear of the push stays where it was."""
    tall, aside = _box_rock((0.08, 0.16, 0.16)), _box_rock((0.1, 0.1, 0.1), 2, (0.0, -0.45))
    scene = PressingScene([tall, aside], RIG.grate, CHISEL, PressingParams())
    contact = GRATE_CENTRE_TOP + np.array([-0.08, 0.0, 0.24])
    after = scene.push(contact - np.array([0.05, 0.0, 0.0]), np.array([1.0, 0.0, 0.0]), 0.05 + 0.16)
    R = after[0].T_base_rock[:3, :3]
    assert abs(R[2, 0]) > 0.9  # its short axis (x) now stands up: it lies on its broad face
    assert after[0].T_base_rock[0, 3] > tall.T_base_rock[0, 3] + 0.05  # it fell the way it was pushed
    np.testing.assert_allclose(after[1].T_base_rock, aside.T_base_rock, atol=2e-3)
    again = scene.press(GRATE_CENTRE_TOP + np.array([0.0, -0.45, 0.3]), DOWN, 1)  # the scene resets for a trial
    assert again.target_displacement_m.max() < 0.01


def test_the_trial_physics_is_what_its_parameters_say():
    """Mass from volume at the density; rock on steel at the grate's friction (the bars take priority over rocks),
    rock on rock at the rocks'; the chisel above both."""
    params = PressingParams(rock_density_kg_m3=2700.0, rock_friction=0.8, steel_friction=0.45, friction=0.5)
    scene = PressingScene([_cube_rock(0.3)], RIG.grate, CHISEL, params)
    m = scene.model
    assert m.body_mass[scene._rock_bodies[0]] == pytest.approx(0.3**3 * 2700.0, rel=1e-6)
    boxes = [g for g in range(m.ngeom) if m.geom_type[g] == 6]  # mjGEOM_BOX: the grate's bars
    assert boxes and all(m.geom_friction[g][0] == 0.45 and m.geom_priority[g] == 1 for g in boxes)
    rock = scene._rock_geoms[0]
    assert m.geom_friction[rock][0] == 0.8 and m.geom_priority[rock] == 0
    assert m.geom_priority[m.geom("chisel_point").id] == 2 and m.geom_friction[m.geom("chisel_point").id][0] == 0.5


def test_percussion_blows_fire_only_against_something_after_the_push():
    percussion = HammerPercussion(blow_rate_hz=20.0, blow_energy_j=200.0, piston_speed_m_s=8.0)
    assert percussion.impulse_n_s == pytest.approx(50.0)
    params = PressingParams(duration_s=1.5, hammer_s=1.0, load="percussive")
    scene = PressingScene([_cube_rock(0.3)], RIG.grate, CHISEL, params, percussion=percussion)
    top = GRATE_CENTRE_TOP + np.array([0.02, 0.01, 0.3])
    trace = scene.press(top - 0.1 * DOWN, DOWN, 0)
    assert trace.t[-1] == pytest.approx(2.5)  # the push, then the hammering
    assert 19 <= trace.blows <= 20  # 20 Hz for 1 s, each against the cube
    assert pressing.classify_trace(trace, top).outcome == "success"  # a 73 kg cube on a flat top holds
    steady = PressingScene([_cube_rock(0.3)], RIG.grate, CHISEL, dataclasses.replace(params, load="constant"))
    pushed = steady.press(top - 0.1 * DOWN, DOWN, 0)
    assert pushed.blows == 0 and pushed.t[-1] == pytest.approx(1.5)
    # Axial blows on a supported rock inside the friction cone: the normal impulse grows with them, so it stays.
    assert trace.target_displacement_m.max() < 1e-3
    in_air = scene.press(np.array([50.0, 0.0, 5.0]), DOWN, 0)
    assert in_air.blows == 0  # a breaker does not fire blank
    with pytest.raises(ValueError, match="percussion"):
        PressingScene([_cube_rock(0.3)], RIG.grate, CHISEL, params)
    with pytest.raises(ValueError, match="blow_rate_hz"):
        HammerPercussion(blow_rate_hz=0.0, blow_energy_j=200.0, piston_speed_m_s=8.0)


def test_pressing_params_are_checked():
    with pytest.raises(ValueError, match="cone"):
        PressingParams(cone="round")
    with pytest.raises(ValueError, match="force_n"):
        PressingParams(force_n=0.0)
    with pytest.raises(ValueError, match="load"):
        PressingParams(load="hammering")
    with pytest.raises(ValueError, match="steel_friction"):
        PressingParams(steel_friction=-0.1)


@pytest.mark.slow
def test_evaluate_both_generators_on_the_same_scene(new_pipeline):
    from pipeline.config import PipelineParams

    metrics, failed = pressing.evaluate(
        ("ours:pcl", "centroid:pcl"),
        6,
        2,
        2,
        1000,
        new_pipeline,
        PipelineParams(),
        PressingParams(duration_s=2.0),
        pressing.ReachingParams(),
        pressing.OutcomeParams(),
        progress=False,
        variants=[PressingParams(duration_s=2.0, load="percussive", hammer_s=0.5)],
    )
    assert failed == []
    ours, centroid = metrics["methods"]["ours:pcl"], metrics["methods"]["centroid:pcl"]
    for m in (ours, centroid):
        assert m["trials"] == len(m["trials_detail"]) == sum(m["poses_per_config"]) > 0
        assert m["counts"]["no_contact"] == m["counts"]["true_no_contact"] + m["counts"]["pre_contact_slip"]
        assert sum(m["counts"][o] for o in ("success", "post_contact_slip", "no_contact")) == m["trials"]
        assert sum(m["pct"][o] for o in ("success", "post_contact_slip", "no_contact")) == pytest.approx(100.0)
    assert centroid["mean_tilt_deg"] == pytest.approx(0.0, abs=1e-6)  # orthogonal to the grate
    first = [[t for t in m["trials_detail"] if t["config"] == 0] for m in (ours, centroid)]
    k = min(map(len, first))  # the k-th visit of either method in a scene gets the same reaching error
    for a, b in zip(first[0][:k], first[1][:k], strict=True):
        assert a["reaching_error_m"] == b["reaching_error_m"] and a["pitch_error_rad"] == b["pitch_error_rad"]
    assert metrics["unavailable"] == {}
    for m in (ours, centroid):
        failed = [t for t in m["trials_detail"] if t["outcome"] != "success"]
        assert sum(m["failures_by_cause"].values()) == len(failed) and all(t["cause"] for t in failed)
        touched = [t for t in m["trials_detail"] if t["first_touch"] is not None]
        assert all(len(t["first_touch_base"]) == 3 for t in touched) and touched
        lo, hi = m["ci95_pct"]["success"]
        assert lo <= m["pct"]["success"] <= hi
    paired = metrics["paired"]["ours:pcl - centroid:pcl"]
    assert paired["difference_pct"] == pytest.approx(ours["pct"]["success"] - centroid["pct"]["success"])
    assert paired["scenes"] == 2 and paired["trials"] == [ours["trials"], centroid["trials"]]
    (hammered,) = metrics["variants"]
    assert hammered["press"]["load"] == "percussive" and metrics["press"]["load"] == "constant"
    for name, m in metrics["methods"].items():
        again = hammered["methods"][name]["trials_detail"]
        assert [(t["config"], t["rank"], t["reaching_error_m"]) for t in again] == [
            (t["config"], t["rank"], t["reaching_error_m"]) for t in m["trials_detail"]
        ]  # the same poses in the same order with the same errors
        assert all(t["blows"] == 0 for t in m["trials_detail"])
        assert any(t["blows"] > 0 for t in again)


def _trial(config, visit, rock, outcome, support_m=0.0, ends_on="bar"):
    return {"config": config, "visit": visit, "target_rock_id": rock, "outcome": outcome, "support_m": support_m,
            "ends_on": ends_on}  # fmt: skip


def test_the_first_strike_per_rock_is_its_first_visit_in_each_scene():
    trials = [
        _trial(0, 1, 1, "success"),
        _trial(0, 0, 1, "post_contact_slip"),
        _trial(0, 2, 2, "success"),
        _trial(1, 0, 1, "success"),
        _trial(1, 1, None, "true_no_contact"),  # no target rock: no rock's first strike
    ]
    first = pressing.first_per_rock(trials)
    assert [(t["config"], t["visit"]) for t in first] == [(0, 0), (0, 2), (1, 0)]
    assert pressing._success(first)["successes"] == 2


def test_trials_are_grouped_by_their_support_margin_and_those_without_one_left_out():
    trials = [_trial(0, k, 1, "success", m) for k, m in enumerate((-0.05, 0.0, 0.02, 0.03, 0.1))]
    trials.append(_trial(0, 5, 1, "success", 0.0, ends_on=""))  # no grate model
    groups = pressing.by_support(trials)
    assert [len(g) for g in groups.values()] == [1, 2, 2]


def test_the_support_method_is_compared_with_ours_on_all_trials_and_on_first_strikes():
    def scenes(outcomes):
        return [_trial(c, k, k, o) for c in range(3) for k, o in enumerate(outcomes)]

    trials = {"ours:pcl+img": scenes(["post_contact_slip", "success"]), "ours+support": scenes(["success"] * 2)}
    paired = pressing.paired_comparisons(trials)
    assert set(paired) == {"ours+support - ours:pcl+img", "ours+support - ours:pcl+img, first strike per rock"}
    assert paired["ours+support - ours:pcl+img"]["difference_pct"] == pytest.approx(50.0)


def test_the_visit_order_weighs_the_support_with_the_method_s_own_weight():
    def scored(position, support_m, rank):
        raw = np.array([0.0, 5, 0.01, 0, support_m])
        return ScoredPose(_pose(position, volume=0.01), np.zeros(4), rank, 5, np.zeros(5), raw, 0.0, rank, "bar")

    held, loose = scored([2.3, 0.0, 0.6], 0.05, 1), scored([2.0, 0.0, 0.6], -0.02, 0)
    eef = np.array([2.0, 0.0, 1.5])
    assert pressing.visit_order([loose, held], eef, PrioritisationParams())[0] is loose  # the nearer
    with_support = PrioritisationParams(lambda_support=pressing.SUPPORT_WEIGHT)
    assert pressing.visit_order([loose, held], eef, with_support)[0] is held
    assert pressing.METHODS["ours+support"].lambda_support == pressing.SUPPORT_WEIGHT
    # In the trials each method's set is ordered under its own parameters, not the run's.
    from pipeline.config import PipelineParams

    plain = PipelineParams()
    params = {"ours:pcl+img": plain, "ours+support": dataclasses.replace(plain, prioritisation=with_support)}
    orders = pressing.visit_orders({m: ([loose, held], eef) for m in params}, params)
    assert orders["ours:pcl+img"][0] is loose and orders["ours+support"][0] is held

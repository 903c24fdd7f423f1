"""Rock-breaking poses processor (paper, "Rock-breaking poses processor"): merge, de-duplicate, track and score.

    1. merge: the poses of every segmentation source form one set (the sources' rocks are not fused);
    2. redundancy filter: going through the poses by decreasing cluster size (the better supported first), a pose
       closer than `redundancy_distance_m` to one already kept is dropped;
    3. temporal consistency t_c: each pose is matched to the nearest tracked pose of the previous frames within
       `track_distance_m` (one to one, closest pairs first); a matched track counts up by one (at most t_max), a
       new pose starts a track at 0, a track not seen this frame counts down by one and is forgotten below 0;
    4. score = lambda_1 d_eef^-1 + lambda_2 t_c + lambda_3 r_v + lambda_4 d_eef- + lambda_5 s, each criterion
       min-max normalised over the current poses to [0, 1] (all equal: 0, the criterion cannot tell them apart),
       with d_eef^-1 = 1 / (d_eef + epsilon), d_eef- the distance to the last visited pose (0 for all before any
       visit) and s, not in the paper, the rock's support margin under the strike (pipeline/support.py; 0 for all
       without a grate model or with lambda_5 0);
    5. rank by decreasing score.

`PoseProcessor` holds the state that lives across frames: the tracks and the last visited pose, which a controller
reports with `visited`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.breaking_poses import BreakingPose
from pipeline.config import PrioritisationParams
from pipeline.shapes import Float, Float64, Int64, Real, checked
from pipeline.support import ENDS_ON, Support

CRITERIA = ("distance", "temporal", "volume", "last_visited", "support")
RAW_CRITERIA = ("distance_m", "temporal_frames", "volume_m3", "last_visited_m", "support_m")  # normalised from


@dataclass(frozen=True, eq=False)
class ScoredPose:
    """An output pose: reachable, tracked, scored and ranked."""

    pose: BreakingPose
    q: np.ndarray  # (4,) joint readings that put the chisel at the pose (from the IK)
    track_id: int
    temporal: int  # t_c in [0, t_max]
    criteria: np.ndarray  # (5,) normalised criteria, in CRITERIA order
    # (5,) what they were normalised from (RAW_CRITERIA): the distance to the chisel [m], t_c, the rock's volume
    # [m^3], the distance to the last visited pose [m] (0 before the first visit), the support margin [m].
    raw_criteria: np.ndarray
    score: float
    rank: int  # 0 is the pose to visit first
    ends_on: str = ""  # what the strike line ends on below the rock (support.ENDS_ON); "" where not computed


@checked
def remove_redundant(poses: list[BreakingPose], distance_m: float) -> list[BreakingPose]:
    """Poses by decreasing cluster size, each kept unless within `distance_m` of one kept before it."""
    order = sorted(range(len(poses)), key=lambda i: -poses[i].proto.cluster_size)
    kept: list[BreakingPose] = []
    for i in order:
        p = poses[i].position_base
        if all(np.linalg.norm(p - k.position_base) >= distance_m for k in kept):
            kept.append(poses[i])
    return kept


@checked
def normalise(values: Real[np.ndarray, " N"]) -> Float64[np.ndarray, " N"]:
    """Min-max normalisation to [0, 1]; all-equal values (no spread to normalise by) become 0."""
    values = np.asarray(values, np.float64)
    if len(values) == 0:
        return values
    low, span = values.min(), np.ptp(values)
    if span <= 1e-12 * max(1.0, abs(low)):
        return np.zeros_like(values)
    return (values - low) / span


@dataclass
class _Track:
    track_id: int
    position_base: np.ndarray
    count: int


class TemporalTracker:
    """Temporal consistency counters of poses across frames (step 3)."""

    def __init__(self) -> None:
        self.tracks: list[_Track] = []
        self._next_id = 0

    @checked
    def update(
        self, positions_base: Float[np.ndarray, "N 3"], params: PrioritisationParams
    ) -> tuple[Int64[np.ndarray, " N"], Int64[np.ndarray, " N"]]:
        """This frame's pose positions -> (their track ids, their counts t_c)."""
        positions_base = np.asarray(positions_base, np.float64).reshape(-1, 3)
        n = len(positions_base)
        track_of = np.full(n, -1)
        if n and self.tracks:
            old = np.array([t.position_base for t in self.tracks])
            distance = np.linalg.norm(positions_base[:, None] - old[None], axis=2)
            used = np.zeros(len(self.tracks), bool)
            for flat in np.argsort(distance, axis=None):
                i, j = divmod(int(flat), len(self.tracks))
                if distance[i, j] > params.track_distance_m:
                    break
                if track_of[i] < 0 and not used[j]:
                    track_of[i], used[j] = j, True
        survivors = []
        matched = set(track_of[track_of >= 0].tolist())
        for j, track in enumerate(self.tracks):
            if j not in matched:
                track.count -= 1
                if track.count >= 0:
                    survivors.append(track)
        ids, counts = np.zeros(n, np.int64), np.zeros(n, np.int64)
        for i in range(n):
            if track_of[i] >= 0:
                track = self.tracks[track_of[i]]
                track.count = min(track.count + 1, params.t_max)
                track.position_base = positions_base[i].copy()
            else:
                track = _Track(self._next_id, positions_base[i].copy(), 0)
                self._next_id += 1
            survivors.append(track)
            ids[i], counts[i] = track.track_id, track.count
        self.tracks = survivors
        return ids, counts


@checked
def normalised_criteria(raw: Float[np.ndarray, "N 5"], params: PrioritisationParams) -> Float64[np.ndarray, "N 5"]:
    """Raw criteria (RAW_CRITERIA order) -> the normalised ones (CRITERIA order): each min-max normalised over the
    poses, the distance to the chisel first inverted, 1 / (d_eef + epsilon), so that nearer scores higher."""
    raw = np.asarray(raw, np.float64).reshape(-1, 5)
    inverse_distance = 1.0 / (raw[:, 0] + params.distance_epsilon_m)
    return np.stack([normalise(inverse_distance), *(normalise(raw[:, j]) for j in range(1, 5))], axis=1).reshape(-1, 5)


@checked
def score(criteria: Float[np.ndarray, "N 5"], params: PrioritisationParams) -> Float64[np.ndarray, " N"]:
    """Normalised criteria, in CRITERIA order -> weighted scores."""
    weights = np.array(
        [
            params.lambda_distance,
            params.lambda_temporal,
            params.lambda_volume,
            params.lambda_last_visited,
            params.lambda_support,
        ]
    )
    return np.asarray(criteria, np.float64).reshape(-1, len(CRITERIA)) @ weights


class PoseProcessor:
    """Steps 3-5 over the merged, de-duplicated, reachable poses of a frame, and the last visited pose."""

    def __init__(self) -> None:
        self.tracker = TemporalTracker()
        self.last_visited_base: np.ndarray | None = None
        self.visits = 0  # poses reported visited

    @checked
    def visited(self, position_base: Float[np.ndarray, " 3"]) -> None:
        """A controller reached this pose: later frames favour poses away from it."""
        position_base = np.asarray(position_base, np.float64)
        if position_base.shape != (3,) or not np.all(np.isfinite(position_base)):
            raise ValueError(f"visited: expected a finite (3,) base-frame position, got {position_base!r}")
        self.last_visited_base = position_base.copy()
        self.visits += 1

    @checked
    def process(
        self,
        poses: list[BreakingPose],
        q: Float[np.ndarray, "N J"],
        eef_position_base: Float[np.ndarray, " 3"],
        params: PrioritisationParams,
        support: Support | None = None,
    ) -> tuple[ScoredPose, ...]:
        """The N poses with their IK solutions q (and their support; None: 0 for all) -> the scored poses, best
        first."""
        positions = np.array([p.position_base for p in poses]).reshape(-1, 3)
        track_ids, temporal = self.tracker.update(positions, params)
        d_eef = np.linalg.norm(positions - eef_position_base, axis=1)
        volume = np.array([p.proto.rock_volume_m3 for p in poses])
        if self.last_visited_base is None:
            d_last = np.zeros(len(poses))
        else:
            d_last = np.linalg.norm(positions - self.last_visited_base, axis=1)
        margin = np.zeros(len(poses)) if support is None else support.margin_m
        ends_on = [""] * len(poses) if support is None else [ENDS_ON[k] for k in support.ends_on]
        raw = np.stack([d_eef, temporal.astype(np.float64), volume, d_last, margin], axis=1).reshape(-1, 5)
        criteria = normalised_criteria(raw, params)
        scores = score(criteria, params)
        order = np.argsort(-scores, kind="stable")
        rank = np.empty(len(poses), np.int64)
        rank[order] = np.arange(len(poses))
        return tuple(
            ScoredPose(
                poses[i],
                q[i],
                int(track_ids[i]),
                int(temporal[i]),
                criteria[i],
                raw[i],
                float(scores[i]),
                int(rank[i]),
                ends_on[i],
            )
            for i in order
        )

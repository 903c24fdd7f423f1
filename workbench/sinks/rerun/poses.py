"""Log stage 4 to Rerun: normal clusters, proto, candidate and ranked poses (the `RerunSink` calls `log_poses`).

Entity layout (base frame = world):
    world/poses/clusters/<source>   Points3D of the source's rock points coloured by normal cluster (noise grey)
    world/poses/proto               Arrows3D along each proto pose's mean normal (grey)
    world/poses/candidates          Arrows3D of the poses that passed both angle filters, before merging (white),
                                    with per pose its source, rock and roll / pitch / yaw [deg] (CandidatePose)
    world/poses/ranked              Arrows3D of the output poses along their strike axes, ending at the pose: colour
                                    by score (blue low -> yellow high, over the frame's poses), opacity by temporal
                                    consistency (faint when new, opaque at t_max, the paper's shading), label
                                    "#rank score"; with per pose (RankedPose, in the selection panel on hover) its
                                    rank, score, track, source, rock, each criterion normalised (CRITERIA)
                                    and raw (RAW_CRITERIA: distance_m, temporal_frames, volume_m3,
                                    last_visited_m, support_m) and what its strike line ends on (ends_on)
    world/poses/best                the top-ranked pose, drawn larger
    world/poses/last_visited        the last pose a controller reported visited (lambda_4 favours poses away from it)
    world/poses/pushes              Arrows3D of the suggested pushes (pipeline/reposition.py, magenta): from where the
                                    chisel's point is lowered to where its stroke ends, label "push rock <id>"; with
                                    per push (Push) its source, rock, reason and stroke
    poses/best/<criterion>          the best pose's score and normalised criteria over time (one series each)
    poses/<count>                   per-frame counts: output, proto, soft/hard rejected, redundant, unreachable,
                                    pushes
    site/<number>                   the site's numbers (pipeline/site.py): rocks, occupancy, oversize,
                                    since_clear_s, offered, visited (a number the site cannot give is not logged)
"""

from __future__ import annotations

import colorsys
import dataclasses

import numpy as np
import pyarrow as pa
import rerun as rr

from pipeline.frames import Result
from pipeline.prioritisation import CRITERIA, RAW_CRITERIA

ARROW_LENGTH_M = 0.25
MAX_CLUSTER_POINTS = 20_000
PROTO_COLOUR = (150, 150, 150)
CANDIDATE_COLOUR = (235, 235, 235)
BEST_COLOUR = (255, 60, 60)
VISITED_COLOUR = (60, 220, 90)
PUSH_COLOUR = (230, 60, 230)  # a push is not a strike: a colour of its own, off the poses' blue-yellow scale


def score_colours(scores: np.ndarray, temporal: np.ndarray, t_max: int) -> np.ndarray:
    """(P,) scores and t_c counts -> (P, 4) uint8 RGBA: hue from blue (lowest) to yellow (highest), alpha by t_c."""
    scores = np.asarray(scores, np.float64)
    span = np.ptp(scores) if len(scores) else 0.0
    s = (scores - scores.min()) / span if span > 0 else np.ones(len(scores))
    rgb = np.array([colorsys.hsv_to_rgb(0.66 - 0.5 * v, 0.85, 1.0) for v in s]).reshape(-1, 3)
    alpha = 0.25 + 0.75 * np.clip(np.asarray(temporal, np.float64) / max(t_max, 1), 0.0, 1.0)
    return np.round(np.column_stack([rgb, alpha]) * 255).astype(np.uint8)


def cluster_colours(labels: np.ndarray) -> np.ndarray:
    """(M,) cluster labels -> (M, 3) uint8: golden-ratio hues per cluster, grey for noise (-1)."""
    labels = np.asarray(labels, np.int64)
    # One colour per distinct label, then a lookup: far cheaper than a colorsys call per point
    # (docs/experiments/performance.md).
    distinct, index = np.unique(labels, return_inverse=True)
    rgb = np.array([colorsys.hsv_to_rgb((max(k, 0) * 0.618034) % 1.0, 0.7, 0.95) for k in distinct]).reshape(-1, 3)
    rgb[distinct < 0] = 0.45
    return np.round(rgb * 255).astype(np.uint8)[index.reshape(-1)]


def log_poses(rec: rr.RecordingStream, result: Result, t_max: int, known_series: set[str]) -> None:
    """Stage 4 of one step (`known_series`: the count series already declared, updated in place)."""
    for source, generated in result.generated_poses.items():
        clusters = generated.clusters
        step = -(-len(clusters.points_base) // MAX_CLUSTER_POINTS) or 1
        rec.log(
            f"world/poses/clusters/{source}",
            rr.Points3D(clusters.points_base[::step], colors=cluster_colours(clusters.labels[::step]), radii=0.006),
        )
    protos = [p for g in result.generated_poses.values() for p in g.protos]
    rec.log(
        "world/poses/proto",
        rr.Arrows3D(
            origins=[p.position_base for p in protos],
            vectors=[0.6 * ARROW_LENGTH_M * p.normal_base for p in protos],
            colors=PROTO_COLOUR,
            radii=0.004,
        ),
    )
    candidates = [p for g in result.generated_poses.values() for p in g.poses]
    rec.log(
        "world/poses/candidates",
        rr.Arrows3D(
            origins=[p.position_base - ARROW_LENGTH_M * p.strike_axis_base for p in candidates],
            vectors=[ARROW_LENGTH_M * p.strike_axis_base for p in candidates],
            colors=CANDIDATE_COLOUR,
            radii=0.004,
        ),
        rr.DynamicArchetype(
            "CandidatePose",
            components={
                "source": pa.array([p.proto.source for p in candidates], pa.string()),
                "rock_id": pa.array([p.proto.rock_id for p in candidates], pa.int64()),
                **{
                    f"{angle}_deg": pa.array([np.degrees(getattr(p, angle)) for p in candidates], pa.float64())
                    for angle in ("roll", "pitch", "yaw")
                },
            },
        ),
    )
    ranked = result.poses
    colours = score_colours(np.array([p.score for p in ranked]), np.array([p.temporal for p in ranked]), t_max)
    rec.log(
        "world/poses/ranked",
        rr.Arrows3D(
            origins=[p.pose.position_base - ARROW_LENGTH_M * p.pose.strike_axis_base for p in ranked],
            vectors=[ARROW_LENGTH_M * p.pose.strike_axis_base for p in ranked],
            colors=colours,
            radii=0.008,
            labels=[f"#{p.rank} {p.score:.2f}" for p in ranked],
        ),
        rr.DynamicArchetype("RankedPose", components=pose_details(ranked)),
    )
    best = ranked[:1]
    rec.log(
        "world/poses/best",
        rr.Arrows3D(
            origins=[p.pose.position_base - 1.4 * ARROW_LENGTH_M * p.pose.strike_axis_base for p in best],
            vectors=[1.4 * ARROW_LENGTH_M * p.pose.strike_axis_base for p in best],
            colors=BEST_COLOUR,
            radii=0.016,
        ),
    )
    visited = [] if result.last_visited_base is None else [result.last_visited_base]
    rec.log("world/poses/last_visited", rr.Points3D(visited, colors=VISITED_COLOUR, radii=0.04, labels="visited"))
    pushes = result.pushes
    rec.log(
        "world/poses/pushes",
        rr.Arrows3D(
            origins=[p.start_base for p in pushes],
            vectors=[p.end_base - p.start_base for p in pushes],
            colors=PUSH_COLOUR,
            radii=0.012,
            labels=[f"push rock {p.rock_id}" for p in pushes],
        ),
        rr.DynamicArchetype(
            "Push",
            components={
                "source": pa.array([p.source for p in pushes], pa.string()),
                "rock_id": pa.array([p.rock_id for p in pushes], pa.int64()),
                "reason": pa.array([p.reason for p in pushes], pa.string()),
                "stroke_m": pa.array([p.stroke_m for p in pushes], pa.float64()),
            },
        ),
    )
    if best:
        for name, value in zip(("score", *CRITERIA), (best[0].score, *best[0].criteria), strict=True):
            series = f"best/{name}"
            if series not in known_series:
                rec.log(f"poses/{series}", rr.SeriesLines(names=f"best pose: {name}"), static=True)
                known_series.add(series)
            rec.log(f"poses/{series}", rr.Scalars(float(value)))
    for name, count in result.pose_counts.items():
        if name not in known_series:
            rec.log(f"poses/{name}", rr.SeriesLines(names=name), static=True)
            known_series.add(name)
        rec.log(f"poses/{name}", rr.Scalars(float(count)))
    site = {} if result.site is None else dataclasses.asdict(result.site)
    for name, value in site.items():
        if value is None:
            continue
        if f"site/{name}" not in known_series:
            rec.log(f"site/{name}", rr.SeriesLines(names=name), static=True)
            known_series.add(f"site/{name}")
        rec.log(f"site/{name}", rr.Scalars(float(value)))


def pose_details(ranked: tuple) -> dict[str, pa.Array]:
    """Per ranked pose what decided its rank: rank, score, track, source, rock, each criterion normalised and raw
    (RAW_CRITERIA) and what its strike line ends on, as the RankedPose components (typed, so that a frame without
    poses clears them too)."""
    details = {
        "rank": pa.array([p.rank for p in ranked], pa.int64()),
        "score": pa.array([p.score for p in ranked], pa.float64()),
        "track_id": pa.array([p.track_id for p in ranked], pa.int64()),
        "source": pa.array([p.pose.proto.source for p in ranked], pa.string()),
        "rock_id": pa.array([p.pose.proto.rock_id for p in ranked], pa.int64()),
    }
    for j, (name, raw) in enumerate(zip(CRITERIA, RAW_CRITERIA, strict=True)):
        details[name] = pa.array([float(p.criteria[j]) for p in ranked], pa.float64())
        details[raw] = pa.array([float(p.raw_criteria[j]) for p in ranked], pa.float64())
    details["ends_on"] = pa.array([p.ends_on for p in ranked], pa.string())
    return details

"""Reposition suggestions (beyond the paper): a push with the chisel for a rock that offers no strike, so that it
turns a flatter face up.

A rock whose every face is too steep for the angle filters gets no pose; an operator then tips it over with the
chisel's point before breaking it. The suggestion is a rule on the rock's shape as the cameras see it, not a
simulation of candidate pushes: the rule costs a few IK solves a frame, where one simulated push costs seconds of
MuJoCo (`workbench eval pressing --reposition` drives the suggested push in MuJoCo to measure the rule). In the
grate frame (z up):

- "topple" (the default): push high on the rock's side, `contact_depth_share` of its height below its top, across
  its shortest horizontal extent (the principal axis of its footprint with the least spread), so that it turns
  about its long bottom edge and lies down on a broad face; of the two senses, the one toward the grate's centre
  first (the rock stays on the grate), the other where that one is out of reach;
- "centre": the plain baseline, push at half its height toward the grate's centre.

The chisel stays vertical: a vertical axis lies in every plane the 4-DOF arm can hold, so only the tip's position
limits the push. A push is offered where the IK reaches both its start (`standoff_m` back from the contact) and its
end (`stroke_m` beyond the contact), and the column above the start, down which the chisel is lowered, is clear of
the rocks' points. Rocks that have poses but all of them outside their support polygon (where the support is
computed) get a push too: a rock moved often lands on bars.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from pipeline.config import RepositionParams
from pipeline.geometry import invert, transform_points
from pipeline.prioritisation import CRITERIA
from pipeline.shapes import Bool, Float, checked

REASONS = ("no feasible face", "poor support")
BOX_MARGIN_M = 0.03  # a pose this far outside a rock's oriented box still lies on it (the box fits the points seen)


@dataclass(frozen=True, eq=False)
class Push:
    """A suggested push of one rock: the chisel lowered vertically to `start_base`, then moved horizontally through
    `contact_base` to `end_base`."""

    source: str  # the segmentation source of the rock
    rock_id: int
    reason: str  # one of REASONS
    contact_base: np.ndarray  # (3,) where the chisel's point meets the rock's side
    direction_base: np.ndarray  # (3,) unit push direction, in the grate plane
    stroke_m: float  # how far the point moves beyond the contact
    start_base: np.ndarray  # (3,) the point's start, standoff_m back from the contact
    q: np.ndarray  # (4,) joint readings that put the point at the start

    @property
    def end_base(self) -> np.ndarray:
        return self.contact_base + self.stroke_m * self.direction_base


@checked
def on_box(
    positions_base: Float[np.ndarray, "P 3"],
    centre_base: Float[np.ndarray, " 3"],
    rotation_base: Float[np.ndarray, "3 3"],
    half_extents: Float[np.ndarray, " 3"],
) -> Bool[np.ndarray, " P"]:
    """(P,) bool: the positions within the oriented box widened by BOX_MARGIN_M."""
    local = (np.asarray(positions_base, np.float64).reshape(-1, 3) - centre_base) @ rotation_base
    return np.all(np.abs(local) <= np.asarray(half_extents) + BOX_MARGIN_M, axis=1)


def push_reasons(rocks: Sequence, candidates_base: np.ndarray, poses: Sequence) -> list[str | None]:
    """Per rock (RockCloud), why it needs a push (one of REASONS) or None: no candidate pose (of any source, (C, 3)
    positions) lies on it, or every output pose (ScoredPose) on it lies outside its support polygon (where the
    support is computed)."""
    support = CRITERIA.index("support")
    positions = np.array([p.pose.position_base for p in poses]).reshape(-1, 3)
    reasons: list[str | None] = []
    for rock in rocks:
        box = (rock.centre_base, rock.rotation_base, rock.half_extents)
        mine = [p for p, on in zip(poses, on_box(positions, *box), strict=True) if on]
        if not on_box(candidates_base, *box).any():
            reasons.append(REASONS[0])
        elif mine and all(p.ends_on and p.raw_criteria[support] < 0 for p in mine):
            reasons.append(REASONS[1])
        else:
            reasons.append(None)
    return reasons


class NeedWatch:
    """Which rocks have needed a push for `persist_frames` frames in a row: a rock's candidates come and go with the
    stereo noise from frame to frame, and a push is offered for a rock that offers no strike, not for a frame."""

    def __init__(self) -> None:
        self._history: list[np.ndarray] = []  # per recent frame, (K, 3) centres of the rocks that needed a push

    def update(
        self, centres_base: np.ndarray, needs: Sequence[bool], params: RepositionParams, match_m: float
    ) -> np.ndarray:
        """(R,) bool: of this frame's rocks (R, 3) centres that `needs` one now, those that needed one in each of
        the previous persist_frames - 1 frames too (a rock there within `match_m`)."""
        centres = np.asarray(centres_base, np.float64).reshape(-1, 3)
        needs = np.asarray(needs, bool).reshape(-1)
        self._history = [*self._history, centres[needs]][-params.persist_frames :]
        held = needs.copy()
        if len(self._history) < params.persist_frames:
            return np.zeros_like(held)
        for earlier in self._history[:-1]:
            if not len(earlier):
                return np.zeros_like(held)
            near = np.linalg.norm(centres[:, None] - earlier[None], axis=2).min(axis=1) <= match_m
            held &= near
        return held


@dataclass(frozen=True, eq=False)
class PushLine:
    """One candidate push in the grate frame, before the reachability checks."""

    contact_grate: np.ndarray  # (3,)
    direction_grate: np.ndarray  # (3,) unit, z = 0
    stroke_m: float


def push_lines(points_grate: np.ndarray, params: RepositionParams) -> list[PushLine]:
    """The rule's candidate pushes of one rock, best first (see the module docstring); none for a rock lower than
    `min_height_m` (nothing to turn over) or without points at the contact's height."""
    z = points_grate[:, 2]
    top, bottom = np.percentile(z, [98.0, 2.0])
    height = top - max(bottom, 0.0)
    if height < params.min_height_m:
        return []
    xy = points_grate[:, :2]
    centroid = xy.mean(axis=0)
    toward_centre = -centroid / max(float(np.linalg.norm(centroid)), 1e-9)
    share = params.contact_depth_share if params.rule == "topple" else 0.5
    contact_z = top - share * height
    band = points_grate[np.abs(z - contact_z) <= params.band_m, :2]
    if len(band) < 3:
        return []
    if params.rule == "topple":
        _, vectors = np.linalg.eigh(np.cov((xy - centroid).T))
        short = vectors[:, 0]  # eigh sorts ascending: the least spread first
        first = short if short @ toward_centre >= 0 else -short
        directions = [first, -first]
    else:
        directions = [toward_centre]
    lines = []
    for d in directions:
        along = xy @ d
        width = float(np.percentile(along, 98.0) - np.percentile(along, 2.0))
        # The contact: the rock's back, as seen along the push, of the band's points near the line through the band's
        # centre, at the contact's height.
        band_centre = band.mean(axis=0)
        across = (band - band_centre) @ np.array([-d[1], d[0]])
        behind = band[np.abs(across) <= params.band_m]
        back = float(((behind if len(behind) else band) - band_centre).dot(d).min())
        contact = np.r_[band_centre + back * d, contact_z]
        stroke = float(np.clip(params.stroke_share * width, params.min_stroke_m, params.max_stroke_m))
        lines.append(PushLine(contact, np.r_[d, 0.0], stroke))
    return lines


def suggest_pushes(
    rocks: Sequence,
    reasons: Sequence[str | None],
    T_base_grate: np.ndarray,
    reaches: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]],
    obstructed: Callable[[np.ndarray, np.ndarray], np.ndarray],
    params: RepositionParams,
) -> tuple[Push, ...]:
    """The pushes for `rocks` (RockClouds) with a reason (one of REASONS; None: the rock needs none).

    `reaches(points_base (N, 3), axes_base (N, 3))` is the IK: (reachable (N,) bool, q (N, 4)); `obstructed(points,
    axes)` the approach check of the column up the axis from each point (pipeline.breaking_poses)."""
    T_grate_base = invert(T_base_grate)
    down_base = -T_base_grate[:3, 2]
    wanted: list[tuple[object, str, PushLine]] = []
    for rock, reason in zip(rocks, reasons, strict=True):
        if reason is None:
            continue
        for line in push_lines(transform_points(T_grate_base, rock.points_base), params):
            wanted.append((rock, reason, line))
    if not wanted:
        return ()
    R, t = T_base_grate[:3, :3], T_base_grate[:3, 3]
    contact = np.array([R @ line.contact_grate + t for _, _, line in wanted])
    direction = np.array([R @ line.direction_grate for _, _, line in wanted])
    stroke = np.array([line.stroke_m for _, _, line in wanted])
    start = contact - params.standoff_m * direction
    end = contact + stroke[:, None] * direction
    down = np.broadcast_to(down_base, start.shape)
    ok, q_start = reaches(np.concatenate([start, end]), np.concatenate([down, down]))
    n = len(wanted)
    clear = ~obstructed(start, down)
    usable = ok[:n] & ok[n:] & clear
    pushes, done = [], set()
    for k, (rock, reason, _) in enumerate(wanted):
        key = (rock.source, rock.rock_id)
        if usable[k] and key not in done:
            done.add(key)
            pushes.append(
                Push(
                    rock.source, rock.rock_id, reason, contact[k], direction[k], float(stroke[k]), start[k], q_start[k]
                )
            )
    return tuple(pushes)

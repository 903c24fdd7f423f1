"""Occlusion management (paper, "Background model" and "Filling occluded regions"), one model per camera.

    F(t) = |I(t) - I(t-k)| > d_th                                   frame-to-frame difference
    D(t) = lambda where F(t), else max(D(t-1) - 1, 0)               dynamic matrix
    B(t) = I(t) where (D(t) = 0 or mean_Omega F(t) < v_th) and M(t) = 0, else B(t-1)
    I_filled(t) = I(t) where M(t) = 0, else B(t)

I is the self-filtered depth: NaN where the robot is or stereo gave nothing. The paper leaves NaN open; the rules
chosen here are marked "Open case" below. The update is one fused jitted kernel, faster than a numpy version. It
is resolution-agnostic; the runner feeds it the cloud's stride grid (every second pixel by default), which is all
the cloud downstream reads and keeps two cameras within the stage's budget where full resolution misses it under
load (timings: docs/experiments/performance.md).
"""

from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from pipeline.config import BackgroundParams
from pipeline.shapes import Bool, Float, Float32, checked

logger = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class BackgroundState:
    """One camera's occlusion-management outputs at frame t (read-only arrays)."""

    background_m: np.ndarray  # (H, W) float32 B(t), NaN = never observed
    dynamic: np.ndarray  # (H, W) int32 D(t) in [0, lambda]
    changed: np.ndarray  # (H, W) bool F(t)
    changed_fraction: float  # mean of F(t) over Omega, the pixels valid in both I(t) and I(t-k)
    filled_m: np.ndarray  # (H, W) float32 I_filled(t)


@jax.jit
def _update(
    depth_m: jax.Array,  # (H, W) float32
    robot_mask: jax.Array,  # (H, W) bool
    seen_before: jax.Array,  # (H, W) float32 observation of frame t-k
    background_m: jax.Array,  # (H, W) float32 B(t-1)
    dynamic: jax.Array,  # (H, W) int32 D(t-1)
    d_th_m: jax.Array,  # () float32
    lambda_frames: jax.Array,  # () int32
    v_th: jax.Array,  # () float32
) -> tuple[jax.Array, ...]:
    # Open case: M(t) = 1 pixels are unobserved even if the caller left a depth there (hoses, padding misses).
    seen = jnp.where(robot_mask, jnp.float32(jnp.nan), depth_m)
    valid, valid_before = jnp.isfinite(seen), jnp.isfinite(seen_before)
    moved = jnp.abs(seen - seen_before) > d_th_m  # False wherever either side is NaN
    # Open case: a pixel that appears (the hammer moved off it, a hole closed) has not been seen static yet, so it
    # is changed and must stay quiet lambda frames; one that disappears gives no evidence either way.
    changed = moved | (valid & ~valid_before)
    # Open case: Omega is the pixels valid in both frames. The v_th rule asks whether the observed scene changed
    # as a whole (a dump, a bumped camera); the hammer's own NaN footprint and the ground it uncovers must not
    # count, or every sweep would freeze the model. With nothing comparable there is no evidence of change.
    n_omega = jnp.count_nonzero(valid & valid_before)
    fraction = jnp.count_nonzero(moved).astype(jnp.float32) / jnp.maximum(n_omega, 1).astype(jnp.float32)
    dynamic = jnp.where(changed, lambda_frames, jnp.maximum(dynamic - 1, 0)).astype(jnp.int32)
    # Open cases: B is written only from a valid observation, so NaN never overwrites a known value; a pixel never
    # observed takes its first observation at once (an unknown B fills nothing; the first frame is this rule).
    # The paper's OR: in a frame that is static as a whole, every observed pixel updates, D(t) notwithstanding; the
    # lambda-frame wait holds only while the scene keeps changing (dust, a dump in progress, a shaking camera).
    static = (dynamic == 0) | (fraction < v_th) | jnp.isnan(background_m)
    background_m = jnp.where(valid & static, seen, background_m)
    filled_m = jnp.where(robot_mask, background_m, depth_m)  # fill(), fused here to save a pass over the image
    return seen, background_m, dynamic, changed, fraction, filled_m


@checked
def fill(
    depth_m: Float[np.ndarray, "H W"], robot_mask: Bool[np.ndarray, "H W"], background_m: Float[np.ndarray, "H W"]
) -> Float32[np.ndarray, "H W"]:
    """I_filled: the depth outside the robot mask, the background B inside (NaN where never seen)."""
    return np.where(robot_mask, background_m, depth_m).astype(np.float32, copy=False)


def _check_params(params: BackgroundParams) -> None:
    if params.k < 1 or params.lambda_frames < 1:
        raise ValueError(f"background: k and lambda_frames must be >= 1, got {params.k} and {params.lambda_frames}")


class BackgroundModel:
    """B(t), D(t) and the last k observations of one camera; its image size is fixed by the first update."""

    def __init__(self, params: BackgroundParams) -> None:
        _check_params(params)
        self.reset()

    def reset(self) -> None:
        """Forget everything: the next update starts a new model from its frame."""
        self._seen: deque[jax.Array] = deque()  # the last k observations, oldest first
        self._background_m: jax.Array | None = None
        self._dynamic: jax.Array | None = None

    @property
    def shape(self) -> tuple[int, int] | None:
        return None if self._background_m is None else self._background_m.shape

    @property
    def last_depth_m(self) -> np.ndarray | None:
        """(H, W) float32 the newest observation it was updated with (NaN where invalid or robot), None before."""
        return np.asarray(self._seen[-1]) if self._seen else None

    @checked
    def update(
        self, depth_m: Float32[np.ndarray, "H W"], robot_mask: Bool[np.ndarray, "H W"], params: BackgroundParams
    ) -> BackgroundState:
        """Self-filtered depth (NaN = invalid or robot) and robot mask M(t) -> the state at t."""
        if depth_m.ndim != 2 or depth_m.dtype != np.float32:
            raise ValueError(
                f"BackgroundModel.update: depth_m must be (H, W) float32, got {depth_m.shape} {depth_m.dtype}"
            )
        if robot_mask.shape != depth_m.shape or robot_mask.dtype != np.bool_:
            raise ValueError(f"BackgroundModel.update: robot_mask must be {depth_m.shape} bool, got {robot_mask.shape}")
        _check_params(params)
        # A new resolution (camera mode, stride) makes every stored pixel meaningless: start over, and say so.
        if self.shape is not None and self.shape != depth_m.shape:
            logger.warning("background model reset: image size changed from %s to %s", self.shape, depth_m.shape)
            self.reset()
        if self._background_m is None:
            # The scene is taken as static before its first frame: I(t-k) = I(0) for t < k, so F(0) = 0, D(0) = 0.
            first = jnp.where(robot_mask, jnp.float32(jnp.nan), depth_m)
            self._seen = deque([first] * params.k)
            self._background_m = jnp.full(depth_m.shape, jnp.nan, dtype=jnp.float32)
            self._dynamic = jnp.zeros(depth_m.shape, dtype=jnp.int32)
        # A k changed live keeps the newest observations; a longer buffer repeats the oldest, as at the first frame.
        while len(self._seen) < params.k:
            self._seen.appendleft(self._seen[0])
        while len(self._seen) > params.k:
            self._seen.popleft()
        seen, self._background_m, self._dynamic, changed, fraction, filled_m = _update(
            depth_m,
            robot_mask,
            self._seen.popleft(),
            self._background_m,
            self._dynamic,
            np.float32(params.d_th_m),
            np.int32(params.lambda_frames),
            np.float32(params.v_th),
        )
        self._seen.append(seen)
        return BackgroundState(
            background_m=np.asarray(self._background_m),
            dynamic=np.asarray(self._dynamic),
            changed=np.asarray(changed),
            changed_fraction=float(fraction),
            filled_m=np.asarray(filled_m),
        )

"""Stage 2 of the estimator: the tracking-loss policy, in bpg joint space.

A headset or controller loses tracking (``valid=False`` or a NaN/inf pose): the network still
needs all three sensors every frame. A lost controller keeps its last pose relative to the
head's heading frame (head position and yaw, so nodding does not swing the hands) for
``hold_s``, then blends to a neutral pose (the arm hanging at the body's side, from the rest
skeleton) over ``decay_s``; when tracking returns it blends from the extrapolated pose to the
measured one over ``recover_s``. A lost head holds its last pose (there is no better guess
for the anchor). docs/runtime.md, "Tracking loss".
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .kinematics import rest_positions
from .pose_flags import LOST_FLAGS, PoseFlags
from .rotations import heading_angle, matrix_to_quat, quat_slerp, quat_to_matrix, yaw_matrix
from .skeleton import HEAD_JOINT, HEAD_SENSOR

#: Sensor indices of the two controllers (``skeleton.HEAD_SENSOR`` is the headset).
LEFT_SENSOR, RIGHT_SENSOR = 1, 2


@dataclass
class TrackingPolicy:
    """What a lost controller does: hold ``hold_s``, decay to neutral over ``decay_s``,
    and blend back over ``recover_s`` once tracking returns. A lost head holds its last pose."""

    hold_s: float = 0.5
    decay_s: float = 1.0
    recover_s: float = 0.25

    def __post_init__(self) -> None:
        for k in ("hold_s", "decay_s", "recover_s"):
            v = float(getattr(self, k))
            if not (math.isfinite(v) and 0.0 <= v <= 60.0):
                raise ValueError(f"TrackingPolicy.{k} must be in [0, 60] s, got {v!r}")
            setattr(self, k, v)


def _smoothstep(x: float) -> float:
    x = min(max(x, 0.0), 1.0)
    return x * x * (3.0 - 2.0 * x)


def _blend(a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray], w: float):
    qa, qb = matrix_to_quat(a[0]), matrix_to_quat(b[0])
    return quat_to_matrix(quat_slerp(qa, qb, w)), a[1] * (1.0 - w) + b[1] * w


class TrackingFilter:
    """The tracking-loss policy (:class:`TrackingPolicy`) applied frame by frame.

    Works in bpg joint space, after the device input stage; its state is the last good head,
    each controller's last pose relative to the head's heading frame, and when it was lost or
    came back. ``apply`` is the per-frame call, ``apply_sequence`` the same over a recording.
    """

    def __init__(self, offsets: np.ndarray, policy: TrackingPolicy) -> None:
        self.policy = policy
        self.set_offsets(offsets)
        self.reset()

    def set_offsets(self, offsets: np.ndarray) -> None:
        """Default head and neutral arm poses of the rest skeleton ``offsets``."""
        rest = rest_positions(offsets)
        head = rest[HEAD_JOINT]
        self.default_head = (np.eye(3), np.array([0.0, head[1] - rest[:, 1].min(), 0.0]))
        self.neutral = {}
        for side, (shoulder, elbow, wrist), angle in ((LEFT_SENSOR, (16, 18, 20), -0.5 * np.pi),
                                                      (RIGHT_SENSOR, (17, 19, 21), 0.5 * np.pi)):
            arm = (np.linalg.norm(rest[elbow] - rest[shoulder])
                   + np.linalg.norm(rest[wrist] - rest[elbow]))
            pos = rest[shoulder] - head + np.array([0.0, -arm, 0.0])
            c, s = np.cos(angle), np.sin(angle)  # hanging arm: the T-pose arm turned about Z
            self.neutral[side] = (np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]), pos)

    def reset(self) -> None:
        """Forget the stream: nothing lost, nothing held."""
        hands = (LEFT_SENSOR, RIGHT_SENSOR)
        self.last_head: tuple[np.ndarray, np.ndarray] | None = None
        self.lost_since: dict[int, float | None] = dict.fromkeys(hands)
        self.held: dict[int, tuple | None] = dict.fromkeys(hands)
        self.last_relative: dict[int, tuple | None] = dict.fromkeys(hands)
        # (pose relative to the heading frame when tracking came back, that time)
        self.recovering_from: dict[int, tuple | None] = dict.fromkeys(hands)
        self._last_world: tuple[np.ndarray, np.ndarray] | None = None

    def apply(self, t: float, rot: np.ndarray, pos: np.ndarray, tracked: np.ndarray):
        """Fill the untracked sensors of one frame (3, 3, 3) / (3, 3) in place; returns
        (rot, pos, flags): the lost, extrapolated and recovering bits."""
        flags = PoseFlags.NONE
        if tracked[HEAD_SENSOR]:
            self.last_head = (rot[HEAD_SENSOR].copy(), pos[HEAD_SENSOR].copy())
        else:
            flags |= PoseFlags.HEAD_LOST | PoseFlags.EXTRAPOLATED
            rot[HEAD_SENSOR], pos[HEAD_SENSOR] = self.last_head or self.default_head
        if (tracked[LEFT_SENSOR] and tracked[RIGHT_SENSOR]
                and self.recovering_from[LEFT_SENSOR] is None
                and self.recovering_from[RIGHT_SENSOR] is None
                and self.lost_since[LEFT_SENSOR] is None and self.lost_since[RIGHT_SENSOR] is None):
            # every frame while tracking is good: the relative poses are computed lazily
            self._last_world = (rot.copy(), pos.copy())
            self.last_relative[LEFT_SENSOR] = self.last_relative[RIGHT_SENSOR] = None
            return rot, pos, flags
        yaw = yaw_matrix(heading_angle(rot[HEAD_SENSOR]))
        head_pos = pos[HEAD_SENSOR]
        policy = self.policy
        for s in (LEFT_SENSOR, RIGHT_SENSOR):
            if tracked[s]:
                relative = (yaw.T @ rot[s], yaw.T @ (pos[s] - head_pos))
                if self.lost_since[s] is not None:  # tracking just came back
                    self.lost_since[s] = None
                    self.recovering_from[s] = (self._last_relative_pose(s), t)
                recovery = self.recovering_from[s]
                if (recovery is not None and recovery[0] is not None
                        and t - recovery[1] < policy.recover_s):
                    weight = _smoothstep((t - recovery[1]) / policy.recover_s)
                    relative = _blend(recovery[0], relative, weight)
                    rot[s], pos[s] = yaw @ relative[0], head_pos + yaw @ relative[1]
                    flags |= PoseFlags.RECOVERING
                else:
                    self.recovering_from[s] = None
                self.last_relative[s] = relative
                continue
            flags |= LOST_FLAGS[s] | PoseFlags.EXTRAPOLATED
            if self.lost_since[s] is None:
                self.lost_since[s] = t
                self.held[s] = self._last_relative_pose(s)
                self.recovering_from[s] = None
            held, neutral = self.held[s], self.neutral[s]
            elapsed = t - self.lost_since[s]
            if held is None or elapsed >= policy.hold_s + policy.decay_s:
                relative = neutral
            elif elapsed <= policy.hold_s:
                relative = held
            else:
                weight = _smoothstep((elapsed - policy.hold_s) / policy.decay_s)
                relative = _blend(held, neutral, weight)
            self.last_relative[s] = relative
            rot[s], pos[s] = yaw @ relative[0], head_pos + yaw @ relative[1]
        self._last_world = None
        return rot, pos, flags

    def apply_sequence(self, t: np.ndarray, rot: np.ndarray, pos: np.ndarray,
                       tracked: np.ndarray) -> np.ndarray:
        """:meth:`apply` over a recording (T,), (T, 3, 3, 3), (T, 3, 3), (T, 3), in place;
        returns the flags (T,) int64. The policy is a recurrence, so this is a loop."""
        flags = np.zeros(len(t), dtype=np.int64)
        for i in range(len(t)):
            rot[i], pos[i], f = self.apply(float(t[i]), rot[i], pos[i], tracked[i])
            flags[i] = int(f)
        return flags

    def _last_relative_pose(self, s: int) -> tuple[np.ndarray, np.ndarray] | None:
        """Last output pose of hand ``s`` relative to the head's heading frame, if any."""
        if self.last_relative[s] is None and self._last_world is not None:
            rot, pos = self._last_world
            yaw = yaw_matrix(heading_angle(rot[HEAD_SENSOR]))
            self.last_relative[s] = (yaw.T @ rot[s], yaw.T @ (pos[s] - pos[HEAD_SENSOR]))
        return self.last_relative[s]

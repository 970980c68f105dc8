"""Stage 3 of the estimator: resample the device stream to the model's rate, into the window.

Devices run at 72/90/120 Hz with jitter and dropped frames; the model was trained on a
stream at its metadata's ``fps``. Model ticks ``t0 + k / fps`` (``t0`` = the stream's first
frame) strictly before the current frame are interpolated from a short history of joint
poses (lerp positions, slerp rotations) and written, once each, into the tick slots
``0 .. W-1`` of the graph's ``poses`` input, shifted in place by one slot per tick; slot ``W``
gets the pose interpolated at ``t - 1/fps`` and slot ``W + 1`` the current pose, so every
velocity the graph computes is per model frame, as in training. At the stream start the
missing ticks repeat the first one, as the training windows are padded.
docs/runtime.md, "Rates and resampling"; ``posegraph`` documents the window layout.
"""

from __future__ import annotations

import math
from bisect import bisect_right

import numpy as np

from .frame_kernels import interpolate_poses_1, matrix_to_quat_1, ticks_before_1
from .pose_flags import PoseFlags
from .resample import TimestampError, check_timestamps, interpolate_poses
from .rotations import matrix_to_quat

#: Largest accepted |timestamp|, seconds: Unix time fits with room to spare, and float64
#: still resolves 15 us there.
MAX_TIMESTAMP = 1e11
#: Largest accepted distance of a timestamp from the stream start, in model ticks (~1000
#: years at 30 fps): beyond it tick arithmetic loses integer precision.
MAX_TICKS = 2**50
#: Longest recording ``estimate_sequence`` accepts, seconds of time span; longer ones raise
#: TimestampError. Only the model ticks some frame's window uses are computed, so memory
#: follows the frame count, not the span. Set ``bpg.runtime.ticks.MAX_SEQUENCE_SECONDS`` (or
#: split the recording) to change it.
MAX_SEQUENCE_SECONDS = 24 * 3600.0
#: A gap between input frames longer than this sets ``PoseFlags.INPUT_GAP``.
GAP_SECONDS = 0.25


def ticks_before(t: np.ndarray, t0: float, fps: float) -> np.ndarray:
    """Number of model ticks ``t0 + k / fps`` strictly before each time in ``t``."""
    t = np.atleast_1d(np.asarray(t, dtype=np.float64))
    k = np.maximum(np.ceil((t - t0) * fps).astype(np.int64), 0)
    k = np.where((k > 0) & (t0 + (k - 1) / fps >= t), k - 1, k)
    return np.where(t0 + k / fps < t, k + 1, k)


def check_timestamp_array(timestamps) -> np.ndarray:
    """A recording's timestamps as float64 seconds, checked: numbers (not strings), 1-D,
    finite, within +-MAX_TIMESTAMP, strictly increasing, a time span of at most
    MAX_SEQUENCE_SECONDS; anything else raises TimestampError."""
    try:
        a = np.asarray(timestamps)
    except (TypeError, ValueError, OverflowError) as e:
        raise TimestampError(f"timestamps must be numbers ({e})") from None
    if a.dtype.kind not in "fiu":
        raise TimestampError(f"timestamps must be numbers of seconds, got dtype {a.dtype}")
    t = check_timestamps(a.astype(np.float64))
    if np.abs(t).max() > MAX_TIMESTAMP:
        raise TimestampError(f"timestamps beyond +-{MAX_TIMESTAMP:g} s")
    span = float(t[-1] - t[0])
    if span > MAX_SEQUENCE_SECONDS:
        raise TimestampError(f"recording spans {span:.6g} s, more than MAX_SEQUENCE_SECONDS = "
                             f"{MAX_SEQUENCE_SECONDS:g} s: split it, or raise the limit")
    return t


def _graph_rows(quats: list[float], positions: list[float]) -> list[float]:
    """Three sensors' quaternions (12 floats) and positions (9) as the graph's (3, 7) rows
    ``[px, py, pz, qw, qx, qy, qz]``, flattened."""
    return (positions[0:3] + quats[0:4] + positions[3:6] + quats[4:8]
            + positions[6:9] + quats[8:12])


class TickResampler:
    """The streaming resampler: a short pose history, the tick count, the window buffer.

    ``poses`` is the graph's (1, W + 2, 3, 7) float32 input, written in place (the inference
    stage binds it once). :meth:`check_time` refuses a timestamp without changing anything;
    :meth:`push` then takes the frame's joint poses and leaves the window for it in ``poses``.
    """

    def __init__(self, fps: float, window: int, poses: np.ndarray) -> None:
        self.fps = fps
        self.window = window
        self.poses = poses
        self._tick_slots = poses[0, :window]
        self._tick_rows = self._tick_slots.reshape(window, 21)  # a view: one row per tick
        self._last_slots = poses[0, window:].reshape(-1)  # a view: slots W and W + 1, flat
        if not np.shares_memory(self._last_slots, poses):
            raise ValueError("poses must be a C-contiguous (1, W + 2, 3, 7) array")
        self.reset()

    def reset(self) -> None:
        """Forget the stream: the next frame is its first (its time is ``t0``)."""
        self.t0: float | None = None
        self.t_last: float | None = None
        # the frames the next interpolations need: times, 12 quaternion and 9 position floats
        self._times: list[float] = []
        self._quats: list[list[float]] = []
        self._positions: list[list[float]] = []
        self._next_tick = 0
        self._tick_count = 0

    def check_time(self, timestamp) -> tuple[float, int]:
        """The timestamp as a float and the number of model ticks strictly before it; raises
        TimestampError (and changes nothing) for anything unusable."""
        if isinstance(timestamp, (str, bytes, bool)) or (
                isinstance(timestamp, np.ndarray) and timestamp.dtype.kind not in "fiu"):
            raise TimestampError(f"timestamp must be a number of seconds, got {timestamp!r}")
        try:
            t = float(timestamp)
        except (TypeError, ValueError, OverflowError) as e:
            raise TimestampError(f"timestamp must be a number, got {timestamp!r:.60}") from e
        if not (math.isfinite(t) and abs(t) <= MAX_TIMESTAMP):
            raise TimestampError(f"timestamp must be finite seconds within +-{MAX_TIMESTAMP:g}, "
                                 f"got {t!r}")
        if self.t_last is not None and t <= self.t_last:
            raise TimestampError(f"timestamps must strictly increase: got {t!r} after "
                                 f"{self.t_last!r} (duplicate or out-of-order frame)")
        if self.t0 is None:
            return t, 0
        span = (t - self.t0) * self.fps
        if not (math.isfinite(span) and span < MAX_TICKS):
            raise TimestampError(f"timestamp {t!r} is too far from the stream start "
                                 f"{self.t0!r} (reset() to start a new stream)")
        return t, ticks_before_1(t, self.t0, self.fps)

    def push(self, t: float, ticks_before_t: int, rot: np.ndarray, pos: np.ndarray,
             quats: list[float] | None = None) -> PoseFlags:
        """Add the frame at ``t`` (checked by :meth:`check_time`, which also counted
        ``ticks_before_t``): joint rotations (3, 3, 3) and positions (3, 3) in the bpg frame,
        and, where the caller has them, the rotations' unit quaternions (12 floats, w >= 0;
        ``DeviceInput.quats``), which saves the matrix -> quaternion conversion.
        Writes the frame's window into ``poses``; returns the WARMING_UP and INPUT_GAP bits."""
        if quats is None:
            rows = rot.ravel().tolist()
            quats = (matrix_to_quat_1(rows[0:9]) + matrix_to_quat_1(rows[9:18])
                     + matrix_to_quat_1(rows[18:27]))
        positions = pos.ravel().tolist()
        flags = PoseFlags.NONE
        if self.t0 is None:
            self.t0 = t
        elif t - self.t_last > GAP_SECONDS:
            flags = PoseFlags.INPUT_GAP
        times = self._times
        times.append(t)
        self._quats.append(quats)
        self._positions.append(positions)
        if ticks_before_t > self._next_tick:
            self._write_ticks(self._next_tick, ticks_before_t)
            self._next_tick = ticks_before_t
        before = t - 1.0 / self.fps
        # slots W (the pose at t - 1/fps) and W + 1 (the current pose) in one write
        self._last_slots[:] = (_graph_rows(*interpolate_poses_1(times, self._quats,
                                                               self._positions, before))
                               + _graph_rows(quats, positions))
        if self._tick_count == 0:
            self._tick_slots[:] = self.poses[0, self.window + 1]  # the current pose
        if self._tick_count < self.window - 1:
            flags |= PoseFlags.WARMING_UP
        # keep the last frame at or before t - 1/fps and everything after it
        j = bisect_right(times, before) - 1
        if j > 0:
            del times[:j]
            del self._quats[:j]
            del self._positions[:j]
        self.t_last = t
        return flags

    def _write_ticks(self, first: int, end: int) -> None:
        """Poses of model ticks ``first .. end - 1`` (interpolated on the history) into the
        tick slots; a gap longer than the window computes only its last ``window`` ticks."""
        w = self.window
        ks = range(max(first, end - w), end)
        m = len(ks)
        slots = self._tick_rows
        if m < w:
            slots[:w - m] = slots[m:]  # numpy copies an overlapping source first
        slots[w - m:] = [_graph_rows(*interpolate_poses_1(self._times, self._quats,
                                                          self._positions,
                                                          self.t0 + k / self.fps))
                         for k in ks]
        self._tick_count += end - first
        c = self._tick_count
        if c < w:  # stream start: slots before the first tick repeat it
            slots[:w - c] = slots[w - c]

    def sequence(self, t: np.ndarray, rot: np.ndarray, pos: np.ndarray) -> SequenceWindows:
        """The windows of a whole recording, batched (see :class:`SequenceWindows`)."""
        return SequenceWindows(t, rot, pos, self.fps, self.window)


class SequenceWindows:
    """The windows :class:`TickResampler` would write for a recording, computed batched.

    ``t`` (T,) checked timestamps, ``rot`` (T, 3, 3, 3) and ``pos`` (T, 3, 3) joint poses (bpg
    frame, after the tracking filter). Only the model ticks some frame's window uses are
    interpolated (a long gap or a sparse recording needs at most ``window`` per frame), and
    no (T, W + 2) array is built: :meth:`write` fills the graph's buffer for one frame.
    ``flags`` (T,) int64 holds the WARMING_UP and INPUT_GAP bits.
    """

    def __init__(self, t: np.ndarray, rot: np.ndarray, pos: np.ndarray, fps: float,
                 window: int) -> None:
        num, w = len(t), window
        self.window = window
        quat = matrix_to_quat(rot)
        self.flags = np.zeros(num, dtype=np.int64)
        self.flags[1:][np.diff(t) > GAP_SECONDS] |= int(PoseFlags.INPUT_GAP)
        t0 = float(t[0])
        self._ticks_before = ticks_before(t, t0, fps)
        self.flags[self._ticks_before < w - 1] |= int(PoseFlags.WARMING_UP)
        self._current = np.concatenate([pos, quat], -1)  # (T, 3, 7)
        self._slot_offsets = np.arange(-w, 0)
        used = [np.unique(np.maximum(self._ticks_before[a:a + 4096, None]
                                     + self._slot_offsets[None], 0)[
            self._ticks_before[a:a + 4096] > 0]) for a in range(0, num, 4096)]
        self._tick_index = np.unique(np.concatenate(used)) if used else np.zeros(0, np.int64)
        if len(self._tick_index):
            tick_pos, tick_quat = interpolate_poses(t, pos, quat, t0 + self._tick_index / fps)
            self._tick_poses = np.concatenate([tick_pos, tick_quat], -1)
        else:
            self._tick_poses = self._current[:1]
        prev_pos, prev_quat = interpolate_poses(t, pos, quat, t - 1.0 / fps)
        self._previous = np.concatenate([prev_pos, prev_quat], -1)

    def __len__(self) -> int:
        return len(self._current)

    def write(self, i: int, poses: np.ndarray) -> None:
        """Frame ``i``'s window into the graph's (1, W + 2, 3, 7) input ``poses``."""
        w = self.window
        n = self._ticks_before[i]
        if n == 0:
            poses[0, :w] = self._current[i]
        else:
            slots = np.searchsorted(self._tick_index, np.maximum(n + self._slot_offsets, 0))
            poses[0, :w] = self._tick_poses[slots]
        poses[0, w] = self._previous[i]
        poses[0, w + 1] = self._current[i]

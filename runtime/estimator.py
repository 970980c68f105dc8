"""Streaming full-body pose estimation from a headset and two controllers (onnxruntime + numpy).

One small class, :class:`PoseEstimator`: load an exported BPG model, feed it one device frame
at a time with :meth:`PoseEstimator.step` (any input rate, with jitter and dropped frames), or
a whole recording with :meth:`PoseEstimator.estimate_sequence` (the same stages, batched).

A frame goes through five stages, each a module of its own (docs/runtime.md, "Stages"):
device input (``device_input``: checks, convention, calibration) -> tracking filter
(``tracking``) -> tick resampler (``ticks``: history, model ticks, the window buffer) ->
inference (``inference``: the one-graph file, features to body) -> decoder (``decoder``:
output guard, head re-pinning, convention out).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import inference
from .conventions import Calibration, Convention, get_convention
from .decoder import Decoder
from .device_input import ALL_VALID, DEVICE_NAMES, DeviceInput, InputError, parse_poses
from .inference import GraphRunner, ModelLoadError
from .pose_flags import PoseFlags
from .resample import TimestampError
from .rotations import quat_to_matrix
from .skeleton import HEAD_SENSOR, NUM_JOINTS
from .ticks import MAX_TIMESTAMP, TickResampler, check_timestamp_array
from .tracking import TrackingFilter, TrackingPolicy

__all__ = [
    "Calibration", "InputError", "MAX_TIMESTAMP", "ModelLoadError", "PoseEstimator",
    "PoseFlags", "PoseResult", "SequenceResult", "TimestampError", "TrackingPolicy",
]

#: Largest accepted |rest offset| component (one bone), metres.
MAX_OFFSET = 2.0


@dataclass
class PoseResult:
    """One estimated frame, in the estimator's convention."""

    timestamp: float
    local_quat: np.ndarray  # (22, 4) w, x, y, z; joint 0 is the global root orientation
    joints: np.ndarray  # (22, 3) world positions, metres
    root_trans: np.ndarray  # (3,): joints = FK(local, rest_offsets) + root_trans
    flags: PoseFlags

    def local_matrices(self) -> np.ndarray:
        """(22, 3, 3) local rotation matrices."""
        return quat_to_matrix(self.local_quat.astype(np.float64))


@dataclass
class SequenceResult:
    """A whole recording's estimates: the arrays of T :class:`PoseResult` frames."""

    timestamps: np.ndarray  # (T,)
    local_quat: np.ndarray  # (T, 22, 4)
    joints: np.ndarray  # (T, 22, 3)
    root_trans: np.ndarray  # (T, 3)
    flags: np.ndarray  # (T,) int32 PoseFlags bits

    def __len__(self) -> int:
        return len(self.timestamps)

    def __getitem__(self, i: int) -> PoseResult:
        return PoseResult(float(self.timestamps[i]), self.local_quat[i], self.joints[i],
                          self.root_trans[i], PoseFlags(int(self.flags[i])))

    def local_matrices(self) -> np.ndarray:
        """(T, 22, 3, 3) local rotation matrices."""
        return quat_to_matrix(self.local_quat.astype(np.float64))


def _check_rest_offsets(offsets) -> np.ndarray:
    try:
        off = np.asarray(offsets, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"rest_offsets must be a (22, 3) array of numbers ({e})") from None
    if off.shape != (NUM_JOINTS, 3) or not np.isfinite(off).all():
        raise ValueError(f"rest_offsets must be finite (22, 3), got shape {off.shape}")
    if np.abs(off).max() > MAX_OFFSET:
        raise ValueError(f"rest_offsets beyond {MAX_OFFSET:g} m per bone: units must be metres")
    return off


def _scale_to_model_body(offsets: np.ndarray, model_offsets) -> float:
    """Factor on device positions before the network: the model's rest head-to-feet over the
    skeleton's, so a fitted (taller or shorter) body is shown to the network at the size it
    was trained on; the output is FK on the fitted skeleton pinned to the *measured* head.
    1.0 when either skeleton has no head above its feet (no body size to normalise)."""
    from .body import BodyFitError, head_to_feet

    try:
        return float(head_to_feet(model_offsets) / head_to_feet(offsets))
    except BodyFitError:
        return 1.0


class PoseEstimator:
    """Full-body pose from head + two controllers, one frame at a time. Not thread-safe."""

    def __init__(self, model_path: str | Path | None = None, *, threads: int = 1,
                 spinning: bool = False,
                 convention: str | Convention = "bpg", calibration: Calibration | None = None,
                 rest_offsets: np.ndarray | None = None,
                 tracking: TrackingPolicy | None = None, io_binding: bool = True) -> None:
        if not (isinstance(threads, int) and 1 <= threads <= 256):
            raise ValueError(f"threads must be an int in [1, 256], got {threads!r}")
        if model_path is None:
            from . import default_model_path

            model_path = default_model_path()
        self.model_path = Path(model_path)
        self._session, self.metadata = inference.load_session(self.model_path, threads, spinning)
        self.fps = float(self.metadata.fps)
        self.window = int(self.metadata.window)
        conv = get_convention(convention)
        self._device_input = DeviceInput(conv, calibration or Calibration.for_convention(conv))
        self._graph = GraphRunner(self._session, self.window, io_binding)
        self._resampler = TickResampler(self.fps, self.window, self._graph.poses)
        self._tracking = TrackingFilter(self.metadata.rest_offsets, tracking or TrackingPolicy())
        self._decoder = Decoder(conv, self.metadata.rest_offsets)
        self.rest_offsets = self.metadata.rest_offsets if rest_offsets is None else rest_offsets
        self.reset()

    # ------------------------------------------------------------------ state
    @property
    def convention(self) -> Convention:
        """The device API's axes: inputs are converted from it, outputs back to it."""
        return self._device_input.convention

    @convention.setter
    def convention(self, convention: str | Convention) -> None:
        conv = get_convention(convention)
        self._device_input.convention = conv
        self._decoder.convention = conv

    @property
    def calibration(self) -> Calibration:
        """Device->joint offsets (bpg axes); replacing it or one of its offsets takes effect
        at the next frame."""
        return self._device_input.calibration

    @calibration.setter
    def calibration(self, calibration: Calibration) -> None:
        self._device_input.calibration = calibration

    @property
    def tracking(self) -> TrackingPolicy:
        """The tracking-loss policy of :meth:`step` and :meth:`estimate_sequence`."""
        return self._tracking.policy

    @tracking.setter
    def tracking(self, policy: TrackingPolicy) -> None:
        self._tracking.policy = policy

    @property
    def rest_offsets(self) -> np.ndarray:
        """(22, 3) rest skeleton of the output body (metres, joint relative to its parent in
        the parent's rest frame); settable, e.g. to the user's own body."""
        return self._rest

    @rest_offsets.setter
    def rest_offsets(self, value) -> None:
        off = _check_rest_offsets(value).copy()
        self._rest = off
        self._body_scale = _scale_to_model_body(off, self.metadata.rest_offsets)
        # the graph sees the world scaled to the model's body: device positions (step()) and
        # this skeleton alike; the decoder scales its positions back
        self._graph.rest_offsets[:] = off * self._body_scale
        self._tracking.set_offsets(off)
        self._decoder.set_rest_offsets(off, self._body_scale)

    def reset(self) -> None:
        """Forget the stream: the next step() starts a new one (padding, t0, tracking)."""
        self._tracking.reset()
        self._resampler.reset()
        self._decoder.reset()

    # ------------------------------------------------------------------ body fit
    def set_rest_offsets(self, offsets: np.ndarray) -> None:
        """Use ``offsets`` (22, 3) as the rest skeleton from now on; starts a new stream
        (the tracking filter's neutral poses derive from the skeleton)."""
        self.rest_offsets = offsets  # checked; the graph's input, the filter, the decoder
        self.reset()

    def fit_body(self, height_m: float, arm_span_m: float | None = None) -> None:
        """Fit the model's rest skeleton to a user ``height_m`` tall (standing height, metres),
        optionally with the fingertip ``arm_span_m``, so the feet reach the floor
        (:func:`bpg.runtime.body.fit_rest_offsets`). Starts a new stream."""
        from .body import fit_rest_offsets

        self.set_rest_offsets(fit_rest_offsets(self.metadata.rest_offsets, height_m, arm_span_m))

    def calibrate_body(self, head, left=None, right=None, *, pose: str = "sides",
                       floor_y: float = 0.0) -> None:
        """Fit the rest skeleton to a short standing capture: ``head`` (and the controllers
        ``left``/``right``, arms at the ``pose`` "sides" or "tpose") as sequences of N device
        poses in this estimator's convention, floor at height ``floor_y`` (its up axis).
        The poses go through the convention and device->joint calibration, then
        :func:`bpg.runtime.body.fit_from_standing`. Starts a new stream."""
        from .body import BodyFitError, fit_from_standing

        joints = []
        for s, x in enumerate((head, left, right)):
            if x is None:
                joints.append(None)
                continue
            try:
                seq = list(x) if not isinstance(x, np.ndarray) or x.ndim > 1 else [x]
            except TypeError:
                raise BodyFitError(f"{DEVICE_NAMES[s]}: a sequence of poses expected") from None
            if not 1 <= len(seq) <= 10000:
                raise BodyFitError(f"{DEVICE_NAMES[s]}: 1 to 10000 poses expected, "
                                   f"got {len(seq)}")
            parsed = [parse_poses(p, DEVICE_NAMES[s]) for p in seq]
            if not all(bool(f[0]) for _, _, f in parsed):
                raise BodyFitError(f"{DEVICE_NAMES[s]}: a pose of the capture is not finite "
                                   "(tracking lost?)")
            rot = np.stack([r[0] for r, _, _ in parsed])
            pos = np.stack([p[0] for _, p, _ in parsed])
            device_rot = np.tile(np.eye(3), (len(seq), 3, 1, 1))
            device_pos = np.zeros((len(seq), 3, 3))
            device_rot[:, s], device_pos[:, s] = rot, pos
            _, joint_pos = self._device_input.to_joints(device_rot, device_pos)
            joints.append(joint_pos[:, s])
        _, floor = self.convention.to_bpg(None, np.array([0.0, float(floor_y), 0.0]))
        self.set_rest_offsets(fit_from_standing(self.metadata.rest_offsets, joints[0],
                                                joints[1], joints[2], pose=pose,
                                                floor_y=float(floor[1])))

    def _to_model_body(self, pos: np.ndarray) -> np.ndarray:
        """Joint positions as the network is shown them: scaled to the model's body size
        after a body fit (docs/runtime.md, "Body fit"); the decoder moves the result back."""
        return pos * self._body_scale if self._body_scale != 1.0 else pos

    # ------------------------------------------------------------------ streaming
    def step(self, timestamp: float, head, left, right, *,
             valid: Sequence[bool] = ALL_VALID) -> PoseResult:
        """Estimate the pose at ``timestamp`` (seconds, strictly increasing) from one frame.

        The five stages of docs/runtime.md ("Stages"), in order. Transactional: the first two
        calls do every check and raise (TimestampError, InputError) before any state changes,
        so after a refused frame the next good one continues the stream."""
        t, ticks_before_t = self._resampler.check_time(timestamp)
        rot, pos, tracked = self._device_input.frame(head, left, right, valid)
        # ---- input accepted: from here on the state changes (nothing below raises)
        rot, pos, flags = self._tracking.apply(t, rot, pos, tracked)
        # the tracking filter changes a pose only with a flag set: unflagged, the device
        # stage's quaternions are the joint rotations' (no matrix -> quaternion pass)
        window_flags = self._resampler.push(t, ticks_before_t, rot, self._to_model_body(pos),
                                            None if flags else self._device_input.quats)
        quat, joints, root, output_flags = self._decoder.decode(self._graph.run(),
                                                                pos[HEAD_SENSOR])
        if window_flags or output_flags:  # (an IntFlag "|" is a Python call: only if needed)
            flags = flags | window_flags | output_flags
        return PoseResult(t, quat, joints, root, flags)

    # ------------------------------------------------------------------ offline
    def estimate_sequence(self, timestamps, head, left, right,
                          valid=None) -> SequenceResult:
        """A whole recording through the stages of :meth:`step`, batched.

        ``head``/``left``/``right`` are (T, 4, 4) or (T, 7) arrays, ``valid`` (T, 3) booleans.
        Runs as a fresh stream (its own tracking filter and decoder) and leaves the streaming
        state of :meth:`step` untouched; the result equals a loop of :meth:`step` calls after
        :meth:`reset`. The graph runs at batch 1, once per frame.
        """
        t = check_timestamp_array(timestamps)
        num = len(t)
        rot, pos, tracked = self._device_input.sequence(num, head, left, right, valid)
        flags = TrackingFilter(self._rest, self.tracking).apply_sequence(t, rot, pos, tracked)
        windows = self._resampler.sequence(t, rot, self._to_model_body(pos))
        flags |= windows.flags
        decoder = Decoder(self.convention, self._rest, self._body_scale)
        head_pos = pos[:, HEAD_SENSOR]
        quat_out = np.empty((num, NUM_JOINTS, 4), np.float32)
        joints_out = np.empty((num, NUM_JOINTS, 3), np.float32)
        root_out = np.empty((num, 3), np.float32)
        poses = self._graph.poses
        stream_window = poses.copy()
        try:
            for i in range(num):
                windows.write(i, poses)
                quat_out[i], joints_out[i], root_out[i], output_flags = decoder.decode(
                    self._graph.run(), head_pos[i])
                flags[i] |= int(output_flags)
        finally:  # the stream of step() continues as if this call had not happened
            poses[:] = stream_window
        return SequenceResult(t.copy(), quat_out, joints_out, root_out, flags.astype(np.int32))

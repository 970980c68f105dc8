"""Stage 5 of the estimator: the graph's outputs -> the frame's pose, in the app's convention.

The graph already decodes the network's 6D, runs FK on the rest skeleton and pins the root
so the predicted head joint lands on the head it was fed (docs/runtime.md, "Output"). What
is left needs state or the app's choices: a guard that never passes a NaN on (a non-finite
network output returns the last good pose, re-pinned to the current head, flag OUTPUT_HELD;
before any good output the rest pose), the move from the head the network saw (at the model's
body size, after ``fit_body``) to the measured one, and the map back to the convention.
"""

from __future__ import annotations

import math

import numpy as np

from . import posegraph as pg
from .conventions import Convention
from .kinematics import rest_positions
from .pose_flags import PoseFlags
from .rotations import matrix_to_quat, quat_to_matrix
from .skeleton import HEAD_JOINT, NUM_JOINTS


class Decoder:
    """Graph outputs (bpg frame) of one frame -> (local_quat (22, 4), joints (22, 3),
    root_trans (3,), flags), float32 arrays the caller owns, in ``convention``."""

    def __init__(self, convention: Convention, rest_offsets: np.ndarray,
                 body_scale: float = 1.0) -> None:
        self.convention = convention
        self.set_rest_offsets(rest_offsets, body_scale)
        self.reset()

    @property
    def convention(self) -> Convention:
        return self._convention

    @convention.setter
    def convention(self, convention: Convention) -> None:
        self._convention = convention
        diagonal = convention.diagonal()
        self._identity = convention.is_identity
        # for a diagonal +-1 basis B: positions p B, local rotations B R B, i.e. a quaternion
        # (w, v) -> (w, det(B) B v)
        # float32, so each flip is one exact multiply into a float32 array
        self._position_signs = None if diagonal is None else diagonal.astype(np.float32)
        self._quat_signs = (None if diagonal is None else np.concatenate(
            [[1.0], np.prod(diagonal) * diagonal]).astype(np.float32))

    def set_rest_offsets(self, rest_offsets: np.ndarray, body_scale: float = 1.0) -> None:
        """The rest skeleton of the fallback pose (before any good output), and the factor
        the device positions were scaled by before the graph (``PoseEstimator.fit_body``)."""
        self._body_scale = body_scale
        #: the graph works in the world scaled by ``body_scale`` (device positions and the rest
        #: skeleton alike): its positions times this are the world's
        self._unscale = None if body_scale == 1.0 else np.float32(1.0 / body_scale)
        rest = rest_positions(rest_offsets)
        self._rest_head = rest[HEAD_JOINT]
        self._rest_from_head = rest - self._rest_head  # the rest pose, head at the origin

    def reset(self) -> None:
        """Forget the last good output (a new stream)."""
        # the last good output's local quats, joints and root as one flat float32 copy (bpg
        # frame, as the graph wrote it) and the factor that scaled it back to the world
        self._last_good: tuple[np.ndarray, np.ndarray | None] | None = None

    def decode(self, outputs: dict[str, np.ndarray], measured_head: np.ndarray):
        """One frame's ``outputs`` (``GraphRunner.run``) and the measured head joint position
        (3,), bpg frame -> (local_quat, joints, root_trans, OUTPUT_HELD or no flag) in the
        convention, pinned to ``measured_head``: new arrays the caller owns."""
        quat, joints, root, held = self._guard(outputs, measured_head)
        flags = PoseFlags.OUTPUT_HELD if held else PoseFlags.NONE
        return (*self.to_convention(quat, joints, root), flags)

    @staticmethod
    def _total(outputs: dict[str, np.ndarray]) -> float:
        """The sum of every output value: finite unless some value is NaN or inf (or the
        values are so large that their float64 sum overflows, ~1.8e308: no pose). On
        GraphRunner's outputs a ``sum`` over the memoryview of their one buffer (a third of
        the cost of numpy's reduction right after a graph run)."""
        memory = getattr(outputs, "memory", None)
        if memory is not None:
            return sum(memory)
        return sum(float(outputs[n].sum()) for n in pg.OUTPUTS)

    def _guard(self, outputs: dict[str, np.ndarray], measured_head: np.ndarray):
        """The bpg-frame pose of one frame, the last good one where the output is not finite.
        After a body fit the graph posed the body in the world scaled by the body scale (the
        device positions and its rest skeleton both scaled, so the head pin and the hand reach
        hold there): its positions are scaled back, which pins the body to the measured head
        and keeps the wrists on the hands. The arrays may be views of ``outputs``:
        :meth:`to_convention` makes the caller's copies."""
        frame = getattr(outputs, "frame", None)  # GraphOutputs: the views, made once
        quat, joints, root = frame or (outputs[pg.OUTPUT_QUAT][0], outputs[pg.OUTPUT_JOINTS][0],
                                       outputs[pg.OUTPUT_ROOT][0])
        if math.isfinite(self._total(outputs)):
            pose = getattr(outputs, "pose", None)
            good = (pose.copy() if pose is not None
                    else np.concatenate([quat.ravel(), joints.ravel(), root.ravel()]))
            unscale = self._unscale
            if unscale is not None:
                joints, root = joints * unscale, root * unscale
            self._last_good = (good, unscale)
            return quat, joints, root, False
        if self._last_good is None:  # the rest pose, pinned to the head
            quat = np.zeros((NUM_JOINTS, 4), np.float32)
            quat[:, 0] = 1.0
            joints_from_head, root_from_head = self._rest_from_head, -self._rest_head
        else:
            good, unscale = self._last_good
            quat = good[:4 * NUM_JOINTS].reshape(NUM_JOINTS, 4)
            joints = good[4 * NUM_JOINTS:7 * NUM_JOINTS].reshape(NUM_JOINTS, 3)
            root = good[7 * NUM_JOINTS:]
            if unscale is not None:
                joints, root = joints * unscale, root * unscale
            head = joints[HEAD_JOINT]
            joints_from_head, root_from_head = joints - head, root - head
        return (quat, (joints_from_head + measured_head).astype(np.float32),
                (root_from_head + measured_head).astype(np.float32), True)

    def to_convention(self, quat: np.ndarray, joints: np.ndarray, root: np.ndarray):
        """bpg-frame outputs -> new float32 arrays in the convention: copies for bpg, sign
        flips for a diagonal basis (one multiply each, exact), the general
        ``Convention.from_bpg`` otherwise (the same result, tested)."""
        if self._identity:
            return quat.copy(), joints.copy(), root.copy()
        if self._quat_signs is not None:
            d = self._position_signs
            return quat * self._quat_signs, joints * d, root * d
        return self.to_convention_general(quat, joints, root)

    def to_convention_general(self, quat: np.ndarray, joints: np.ndarray, root: np.ndarray):
        """:meth:`to_convention` through rotation matrices, for any orthogonal basis."""
        local, joints = self.convention.from_bpg(quat_to_matrix(quat.astype(np.float64)), joints)
        _, root = self.convention.from_bpg(None, root)
        return (matrix_to_quat(local).astype(np.float32), joints.astype(np.float32),
                root.astype(np.float32))

"""A minimal streaming estimator with the PoseEstimator interface, used only while
``bpg.runtime.estimator`` is not importable, so the harness can be exercised.

Per step: device poses (7-vectors) -> features (WindowBuffer) -> onnxruntime -> 6D -> local
rotations -> FK on the metadata skeleton -> root translation by pinning the head. No input
validation beyond finiteness, no tracking-loss handling: real figures need the real runtime.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np
from bpg.runtime.features import WindowBuffer, frame_features
from bpg.runtime.kinematics import forward_kinematics
from bpg.runtime.rotations import matrix_to_quat, quat_to_matrix, sixd_to_matrix


class InputError(ValueError):
    """Stand-in for bpg.runtime.estimator.InputError."""


@dataclass
class StandInResult:
    local_quat: np.ndarray
    joints: np.ndarray
    root_trans: np.ndarray
    flags: int = 0


class StandInEstimator:
    """Same call shape as PoseEstimator(model_path, threads=...).step(t, head, left, right)."""

    def __init__(self, model_path: str, *, threads: int = 1, spinning: bool = False) -> None:
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
        so.add_session_config_entry("session.intra_op.allow_spinning", "1" if spinning else "0")
        self.session = ort.InferenceSession(str(model_path), so,
                                            providers=["CPUExecutionProvider"])
        props = self.session.get_modelmeta().custom_metadata_map
        self.offsets = np.asarray(json.loads(props["bpg.rest_offsets"]), dtype=np.float64)
        self.buffer = WindowBuffer(int(props.get("bpg.window", 40)))
        self.input_name = self.session.get_inputs()[0].name
        self.reset()

    def reset(self) -> None:
        self.buffer.reset()
        self._prev: tuple[np.ndarray, np.ndarray] | None = None

    def step(self, timestamp: float, head, left, right, *, valid=(True, True, True)):
        dev = np.stack([np.asarray(p, dtype=np.float64) for p in (head, left, right)])
        if dev.shape != (3, 7) or not np.isfinite(dev).all():
            raise InputError("device poses must be finite 7-vectors")
        pos, rot = dev[:, :3], quat_to_matrix(dev[:, 3:])
        prev_rot, prev_pos = self._prev if self._prev is not None else (rot, pos)
        self._prev = (rot, pos)
        self.buffer.push(frame_features(rot, pos, prev_rot, prev_pos).astype(np.float32))
        out = self.session.run(None, {self.input_name: self.buffer.window()[None]})[0][0]
        local = sixd_to_matrix(out.astype(np.float64))
        _, joints = forward_kinematics(local, self.offsets)
        root = pos[0] - joints[15]
        return StandInResult(matrix_to_quat(local), joints + root, root)

"""Per-frame input features and the input window: the one implementation.

Training data, evaluation and the streaming runtime all build the network input here.

Per frame t and per sensor s in (head, left hand, right hand), 18 values, in this order
(the field's input, as AvatarPoser and AGRoL build it, in the per-sensor grouping of the BPG
authors' code; docs/model.md):

    [ rot6d(R_t) (6), rot6d(R_{t-1}^T R_t) (6), p_t (3), p_t - p_{t-1} (3) ]

so a frame is 54 values: sensor s occupies ``[18 s, 18 s + 18)``. Positions are metres in the
world frame (Y up); the delta is per frame (not scaled by fps). For the first frame of a
stream, ``t - 1`` is the frame itself (zero velocity, identity rotation velocity).

A window is the last ``window`` feature frames (40 by default, as in the field); at the start
of a stream the missing frames repeat the first frame (the authors' padding). Before it goes
to a network the window is made independent of where the user stands: the horizontal (x, z)
head position of the window's last frame is subtracted from every position (heights and deltas
are kept). Root translation is recovered afterwards by pinning the head (see
:func:`bpg.runtime.kinematics`).
"""

from __future__ import annotations

import numpy as np

from .skeleton import SENSOR_NAMES

NUM_SENSORS = 3
SENSOR_DIM = 18
FEATURE_DIM = NUM_SENSORS * SENSOR_DIM  # 54
DEFAULT_WINDOW = 40

#: Names of the 54 columns, for the model metadata and for people reading the code.
FEATURE_LAYOUT: tuple[str, ...] = tuple(
    f"{s}.{part}{i}"
    for s in SENSOR_NAMES
    for part, n in (("rot6d", 6), ("rotvel6d", 6), ("pos", 3), ("vel", 3))
    for i in range(n)
)


def frame_features(
    rot: np.ndarray, pos: np.ndarray, prev_rot: np.ndarray, prev_pos: np.ndarray
) -> np.ndarray:
    """Features of one or many frames.

    rot (..., 3, 3, 3) sensor global rotations, pos (..., 3, 3) positions, and the same for
    the previous frame. Returns (..., 54). The maths is
    :func:`bpg.runtime.posegraph.frame_features`, the function the one-graph model file is
    built from, run here on numpy arrays: training data and the shipped graph share it.
    """
    from .posegraph import NUMPY
    from .posegraph import frame_features as generic

    rot = np.asarray(rot)
    dtype = rot.dtype if rot.dtype in (np.float32, np.float64) else np.float64
    rot = rot.astype(dtype, copy=False)
    pos = np.asarray(pos, dtype=dtype)
    prev_rot = np.asarray(prev_rot, dtype=dtype)
    prev_pos = np.asarray(prev_pos, dtype=dtype)
    return generic(NUMPY, rot, pos, prev_rot, prev_pos)


def sequence_features(rot: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """Features of a whole sequence: rot (T, 3, 3, 3), pos (T, 3, 3) -> (T, 54).

    Frame 0 uses itself as the previous frame, exactly as a stream that starts there.
    """
    rot = np.asarray(rot)
    pos = np.asarray(pos)
    if rot.ndim != 4 or rot.shape[1:] != (3, 3, 3) or pos.shape != rot.shape[:1] + (3, 3):
        raise ValueError(f"expected rot (T,3,3,3) and pos (T,3,3), got {rot.shape}, {pos.shape}")
    prev = np.concatenate([np.arange(1), np.arange(len(rot) - 1)])
    return frame_features(rot, pos, rot[prev], pos[prev])


def window_indices(num_frames: int, window: int = DEFAULT_WINDOW) -> np.ndarray:
    """(T, window) indices of the causal window ending at each frame, padded at stream start."""
    t = np.arange(num_frames)[:, None] + np.arange(-window + 1, 1)[None, :]
    return np.maximum(t, 0)


def canonicalize_window(win: np.ndarray) -> np.ndarray:
    """Subtract the last frame's horizontal head position from every position column.

    win (..., window, 54) -> same shape, new array. This is the only normalisation the
    network input gets.
    """
    win = np.array(win, copy=True)
    head_x = win[..., -1:, 12].copy()  # head is sensor 0; x and z of its position
    head_z = win[..., -1:, 14].copy()
    win[..., 12::SENSOR_DIM] -= head_x[..., None]
    win[..., 14::SENSOR_DIM] -= head_z[..., None]
    return win


def sequence_windows(features: np.ndarray, window: int = DEFAULT_WINDOW) -> np.ndarray:
    """All causal network inputs of a sequence: (T, 54) -> (T, window, 54), canonicalised."""
    return canonicalize_window(features[window_indices(len(features), window)])


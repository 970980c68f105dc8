"""Resampling of pose streams in time: positions by lerp, rotations by slerp.

Used offline (AMASS at any rate -> the model's fps; device recordings) and by the streaming
runtime (device poses at 72/90/120 Hz with jitter -> the model's fps).
"""

from __future__ import annotations

import numpy as np

from .rotations import quat_slerp


class TimestampError(ValueError):
    """Timestamps are not strictly increasing or not finite."""


def check_timestamps(t: np.ndarray) -> np.ndarray:
    t = np.asarray(t, dtype=np.float64)
    if t.ndim != 1 or len(t) == 0:
        raise TimestampError(f"timestamps must be a non-empty 1-D array, got shape {t.shape}")
    if not np.isfinite(t).all():
        raise TimestampError("timestamps contain NaN or inf")
    d = np.diff(t)
    if (d <= 0).any():
        i = int(np.argmax(d <= 0))
        raise TimestampError(
            f"timestamps must strictly increase: t[{i}]={t[i]!r} then t[{i + 1}]={t[i + 1]!r}"
        )
    return t


def interpolate_poses(
    t_src: np.ndarray, pos: np.ndarray | None, quat: np.ndarray | None, t_dst: np.ndarray
) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Sample a pose stream at ``t_dst``.

    ``pos`` (N, ..., 3) is interpolated linearly, ``quat`` (N, ..., 4) (w, x, y, z) by slerp
    along the short arc. Query times outside ``[t_src[0], t_src[-1]]`` hold the end value
    (no extrapolation).
    """
    t_src = check_timestamps(t_src)
    t_dst = np.asarray(t_dst, dtype=np.float64)
    n = len(t_src)
    if n == 1:
        i0 = np.zeros(len(t_dst), dtype=np.int64)
        i1 = i0
        w = np.zeros(len(t_dst))
    else:
        i1 = np.clip(np.searchsorted(t_src, t_dst, side="right"), 1, n - 1)
        i0 = i1 - 1
        w = np.clip((t_dst - t_src[i0]) / (t_src[i1] - t_src[i0]), 0.0, 1.0)
    out_pos = out_quat = None
    if pos is not None:
        pos = np.asarray(pos)
        wp = w.reshape((-1,) + (1,) * (pos.ndim - 1)).astype(pos.dtype)
        out_pos = pos[i0] * (1 - wp) + pos[i1] * wp
    if quat is not None:
        quat = np.asarray(quat)
        wq = np.broadcast_to(w.reshape((-1,) + (1,) * (quat.ndim - 2)), quat[i0].shape[:-1])
        out_quat = quat_slerp(quat[i0], quat[i1], wq).astype(quat.dtype)
    return out_pos, out_quat


def resample_times(t_start: float, t_end: float, fps: float) -> np.ndarray:
    """Regular times ``t_start + k / fps`` that lie within ``[t_start, t_end]``."""
    n = int(np.floor((t_end - t_start) * fps + 1e-6)) + 1
    return t_start + np.arange(n) / fps

"""Pictures of a prediction: ground truth and prediction side by side, joints coloured by error.

Optional extra ``render`` (matplotlib, pillow), imported only when a function here is called.
Front view (camera on +Z looking at the body, +X to the right, +Y up), both panels shifted by
the ground-truth pelvis so a walking subject stays in frame; joint colour = position error in
cm (the BPG paper's Figure 2 style). ``.gif`` -> animation, ``.png`` -> a strip of frames.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from ..io.atomic import atomic_write_bytes
from ..skeleton import BONES

MAX_ERROR_CM = 20.0


def _setup():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _panels(pred: np.ndarray, gt: np.ndarray | None):
    """Shift both by the gt (or pred) pelvis x/z; returns pred, gt, per-joint error [cm]."""
    ref = (gt if gt is not None else pred)[:, :1, :] * np.array([1.0, 0.0, 1.0])
    p = pred - ref
    g = None if gt is None else gt - ref
    err = (np.zeros(pred.shape[:2]) if gt is None
           else np.linalg.norm(pred - gt, axis=-1) * 100.0)
    return p, g, err


def _draw(ax, joints: np.ndarray, err: np.ndarray | None, cmap, title: str, lim) -> None:
    ax.clear()
    for a, b in BONES:
        ax.plot(joints[[a, b], 0], joints[[a, b], 1], color="0.6", lw=2, zorder=1)
    c = "tab:blue" if err is None else cmap(np.clip(err / MAX_ERROR_CM, 0, 1))
    ax.scatter(joints[:, 0], joints[:, 1], c=c, s=18, zorder=2)
    ax.set_xlim(*lim[0])
    ax.set_ylim(*lim[1])
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(title, fontsize=9)


def _legend(fig, axes, cmap) -> None:
    """Colour bar of the joint-error colours (0 to MAX_ERROR_CM, clipped above)."""
    import matplotlib as mpl

    sm = mpl.cm.ScalarMappable(norm=mpl.colors.Normalize(0.0, MAX_ERROR_CM), cmap=cmap)
    bar = fig.colorbar(sm, ax=axes, orientation="horizontal", fraction=0.05, pad=0.02,
                       aspect=30, extend="max")
    bar.set_label("joint position error [cm] (grey lines: bones)", fontsize=8)
    bar.ax.tick_params(labelsize=7)


def frame_durations_ms(n: int, stride: int, fps: float) -> list[int]:
    """GIF frame delays (multiples of 10 ms, the format's unit) whose running sum stays
    within 5 ms of the true time of frame ``i``, ``i * stride / fps``: e.g. 15 fps plays as
    70, 70, 60 ms, not 60 ms throughout (10 % fast)."""
    cs = [round(100.0 * i * stride / fps) for i in range(n + 1)]
    return [10 * max(1, b - a) for a, b in zip(cs[:-1], cs[1:], strict=True)]


def _limits(*arrays: np.ndarray | None):
    a = np.concatenate([x.reshape(-1, 3) for x in arrays if x is not None])
    lo, hi = a.min(0) - 0.2, a.max(0) + 0.2
    return (lo[0], hi[0]), (lo[1], hi[1])


def _check(pred: np.ndarray, gt: np.ndarray | None) -> np.ndarray:
    pred = np.asarray(pred, dtype=np.float64)
    if pred.ndim != 3 or pred.shape[1:] != (22, 3) or len(pred) == 0:
        raise ValueError(f"joints must be (T, 22, 3) with T >= 1, got {pred.shape}")
    if gt is not None and np.shape(gt) != pred.shape:
        raise ValueError(f"ground truth {np.shape(gt)} and prediction {pred.shape} differ")
    return pred


def render_strip(path: str | Path, pred: np.ndarray, gt: np.ndarray | None = None,
                 num: int = 6) -> Path:
    """PNG of ``num`` evenly spaced frames: truth above, prediction (coloured by error) below."""
    plt = _setup()
    pred = _check(pred, gt)
    p, g, err = _panels(pred, None if gt is None else np.asarray(gt, np.float64))
    idx = np.unique(np.linspace(0, len(p) - 1, num).round().astype(int))
    rows = 1 if g is None else 2
    fig, axes = plt.subplots(rows, len(idx), figsize=(1.8 * len(idx), 3.2 * rows), squeeze=False)
    cmap = plt.get_cmap("plasma")
    for c, i in enumerate(idx):
        lim = _limits(p[i:i + 1], None if g is None else g[i:i + 1])
        if g is not None:
            _draw(axes[0, c], g[i], None, cmap, f"truth #{i}", lim)
        _draw(axes[rows - 1, c], p[i], None if g is None else err[i], cmap,
              f"pred #{i}" + ("" if g is None else f" {err[i].mean():.1f} cm"), lim)
    if g is not None:
        _legend(fig, axes, cmap)
    else:
        fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    return atomic_write_bytes(path, buf.getvalue())


def render_gif(path: str | Path, pred: np.ndarray, gt: np.ndarray | None = None,
               fps: float = 30.0, max_frames: int = 150, out_fps: float = 15.0) -> Path:
    """Animated GIF, truth left and prediction right, at most ``max_frames`` frames, with a
    colour bar of the error colours; frame delays follow the recording's own clock
    (:func:`frame_durations_ms`)."""
    plt = _setup()
    if not (np.isfinite(fps) and 0.1 <= fps <= 10000):
        raise ValueError(f"fps must be in [0.1, 10000], got {fps!r}")
    from PIL import Image

    pred = _check(pred, gt)
    p, g, err = _panels(pred, None if gt is None else np.asarray(gt, np.float64))
    stride = max(1, int(round(fps / out_fps)))
    idx = np.arange(0, len(p), stride)[:max_frames]
    lim = _limits(p[idx], None if g is None else g[idx])
    cols = 1 if g is None else 2
    fig, axes = plt.subplots(1, cols, figsize=(2.6 * cols, 3.6 + (0.5 if g is not None else 0)),
                             squeeze=False)
    cmap = plt.get_cmap("plasma")
    if g is not None:
        _legend(fig, axes, cmap)
    frames = []
    for i in idx:
        if g is not None:
            _draw(axes[0, 0], g[i], None, cmap, "ground truth", lim)
        _draw(axes[0, cols - 1], p[i], None if g is None else err[i], cmap,
              "prediction" + ("" if g is None else f", mean error {err[i].mean():.1f} cm"), lim)
        fig.canvas.draw()
        rgba = np.asarray(fig.canvas.buffer_rgba())
        frames.append(Image.fromarray(rgba[..., :3].copy()))
    plt.close(fig)
    buf = io.BytesIO()
    frames[0].save(buf, format="GIF", save_all=True, append_images=frames[1:],
                   duration=frame_durations_ms(len(frames), stride, fps), loop=0)
    return atomic_write_bytes(path, buf.getvalue())


def render(path: str | Path, pred: np.ndarray, gt: np.ndarray | None = None,
           fps: float = 30.0) -> Path:
    """``.png`` -> :func:`render_strip`, ``.gif`` -> :func:`render_gif`; any other name
    raises ValueError (the bytes would not match the name)."""
    suffix = Path(path).suffix.lower()
    if suffix == ".png":
        return render_strip(path, pred, gt)
    if suffix == ".gif":
        return render_gif(path, pred, gt, fps=fps)
    raise ValueError(f"{path}: render writes .gif or .png, not {suffix or 'no extension'!r}")

"""AMASS (SMPL+H G) -> bpg-motion cache, with the rest skeleton built by smplx.

For users who hold the AMASS and SMPL+H licences. Reads ``root/<dataset>/**/*.npz`` (keys
``poses``, ``trans``, ``betas``, ``gender``, ``mocap_framerate``), resamples to ``fps`` (slerp
on local rotations, lerp on the translation), converts AMASS's Z-up world to our Y-up world and
writes ``out/amass/<dataset>/<rel path with / -> __>.npz`` via :meth:`Motion.save`.

Rest skeleton: the first 22 joints of the SMPL+H model at zero pose, computed by smplx. By
default the male model with zero betas for everyone (the protocol of the public baselines,
AvatarPoser and BPG); ``use_subject_betas=True`` uses each subject's betas and gender model
instead.

See docs/amass.md for the folder layout and the licences.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from bpg.runtime.io.atomic import atomic_write_text
from bpg.runtime.io.motion import Motion
from bpg.runtime.resample import interpolate_poses, resample_times
from bpg.runtime.rotations import axis_angle_to_matrix, matrix_to_quat
from bpg.runtime.skeleton import NUM_JOINTS, PARENTS

LICENCE = "AMASS (non-commercial research licence; see amass.is.tue.mpg.de)"
GENDERS = ("male", "female", "neutral")
REQUIRED_SEQ_KEYS = ("poses", "trans", "betas", "gender", "mocap_framerate")
REQUIRED_MODEL_KEYS = ("v_template", "shapedirs", "posedirs", "J_regressor", "weights",
                       "kintree_table", "f")
MODEL_HELP = (
    "Get the SMPL+H body model from https://mano.is.tue.mpg.de/ (Downloads: 'Extended SMPL+H "
    "model', the one used in AMASS; see also the AMASS download page amass.is.tue.mpg.de) and "
    "unpack it so that <body-models>/smplh/{male,female,neutral}/model.npz exist "
    "(<body-models>/smplh/SMPLH_MALE.npz etc. also work)."
)

#: AMASS world (Z up) -> bpg world (Y up): (x, y, z) -> (x, z, -y), a proper rotation.
R_ZUP_TO_YUP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])

#: Output ticks this close (in output frames) past the last input sample are kept.
_END_TOLERANCE_FRAMES = 1e-3

#: smplx's default SMPL+H extra-keypoint vertex ids need a 6890-vertex mesh.
_SMPLH_NUM_VERTS = 6890
_EXTRA_VERTEX_NAMES = (
    "nose", "reye", "leye", "rear", "lear", "LBigToe", "LSmallToe", "LHeel", "RBigToe",
    "RSmallToe", "RHeel", "lthumb", "lindex", "lmiddle", "lring", "lpinky", "rthumb", "rindex",
    "rmiddle", "rring", "rpinky",
)


class BodyModelError(FileNotFoundError):
    """The SMPL+H body model file is missing or lacks keys; the message says what to get."""


class AmassSequenceError(ValueError):
    """An AMASS file is not a usable SMPL+H G motion sequence (the reason is the message)."""


# ---------------------------------------------------------------- body model (smplx)


def find_body_model(body_models: str | os.PathLike, gender: str) -> Path:
    """Path of the SMPL+H ``.npz`` for ``gender`` under ``body_models``, or BodyModelError."""
    if gender not in GENDERS:
        raise ValueError(f"gender must be one of {GENDERS}, got {gender!r}")
    bm = Path(body_models)
    up = gender.upper()
    candidates = [
        bm / "smplh" / gender / "model.npz",
        bm / gender / "model.npz",  # body_models given as the smplh folder itself
        bm / "smplh" / f"SMPLH_{up}.npz",
        bm / f"SMPLH_{up}.npz",
    ]
    for c in candidates:
        if c.is_file():
            return c
    tried = "\n  ".join(str(c) for c in candidates)
    raise BodyModelError(
        f"SMPL+H {gender} body model not found; looked for:\n  {tried}\n{MODEL_HELP}"
    )


def load_body_model_arrays(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read the arrays smplx needs from a SMPL+H ``.npz`` (no pickle), adding hand PCA keys.

    AMASS's SMPL+H files lack ``hands_components{l,r}`` / ``hands_mean{l,r}``, which smplx's
    SMPLH reads even with ``use_pca=False``; identity and zeros are added (unused here).
    """
    path = Path(path)
    try:
        z = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise BodyModelError(f"{path}: unreadable body model file ({e}). {MODEL_HELP}") from e
    with z:
        missing = [k for k in REQUIRED_MODEL_KEYS if k not in z.files]
        if missing:
            raise BodyModelError(
                f"{path}: not a SMPL+H model file, missing keys {missing}. {MODEL_HELP}"
            )
        try:
            data = {k: np.asarray(z[k]) for k in REQUIRED_MODEL_KEYS}
            for k in ("hands_componentsl", "hands_componentsr", "hands_meanl", "hands_meanr"):
                if k in z.files:
                    data[k] = np.asarray(z[k])
        except ValueError as e:  # e.g. an object array that would need pickle
            raise BodyModelError(f"{path}: unreadable body model array ({e}). {MODEL_HELP}") from e
    kt = data["kintree_table"]
    if kt.ndim != 2 or kt.shape[0] != 2 or kt.shape[1] < NUM_JOINTS:
        raise BodyModelError(f"{path}: kintree_table has shape {kt.shape}, expected (2, 52)")
    parents = [int(p) for p in kt[0, :NUM_JOINTS]]
    parents[0] = -1
    if tuple(parents) != PARENTS:
        raise BodyModelError(f"{path}: first 22 joints' parents {parents} differ from SMPL's")
    n_hand = 3 * 15
    data.setdefault("hands_componentsl", np.eye(n_hand))
    data.setdefault("hands_componentsr", np.eye(n_hand))
    data.setdefault("hands_meanl", np.zeros(n_hand))
    data.setdefault("hands_meanr", np.zeros(n_hand))
    return data


def _vertex_ids(num_verts: int) -> dict[str, int] | None:
    """smplx's default ids for a full SMPL+H mesh; vertex 0 for smaller (test) meshes.

    The extra keypoints smplx appends are never used here (only joints 0..21 are).
    """
    if num_verts >= _SMPLH_NUM_VERTS:
        return None
    return {name: 0 for name in _EXTRA_VERTEX_NAMES}


def make_smplh(data: dict[str, np.ndarray], betas: np.ndarray | None = None,
               dtype: Any = None) -> Any:
    """A ``smplx.SMPLH`` module (batch 1) from model arrays, with ``betas`` baked in.

    smplx keeps at most 10 betas unless the file has 300 shape components, so the subject's
    shape is applied to the template instead: ``v_template + shapedirs[..., :n] @ betas``
    (exactly smplx's shape blend) and the module's own betas stay zero.
    """
    try:
        import smplx
        import torch
        from smplx.utils import Struct
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError(
            "AMASS preparation needs torch and smplx: pip install -e '.[train]'"
        ) from e
    dtype = torch.float64 if dtype is None else dtype
    v_template = np.asarray(data["v_template"], dtype=np.float64)
    if betas is not None and len(betas):
        sd = np.asarray(data["shapedirs"], dtype=np.float64)
        n = min(len(betas), sd.shape[-1])
        v_template = v_template + sd[..., :n] @ np.asarray(betas[:n], dtype=np.float64)
    with contextlib.redirect_stdout(io.StringIO()):  # smplx prints a 10-betas warning
        model = smplx.SMPLH(
            model_path="",  # unused: the arrays come in data_struct
            data_struct=Struct(**data),
            v_template=v_template,
            ext="npz",
            use_pca=False,
            flat_hand_mean=True,
            batch_size=1,
            vertex_ids=_vertex_ids(v_template.shape[0]),
            dtype=dtype,
        )
    return model


def rest_joints(model: Any) -> np.ndarray:
    """Rest (zero pose, zero translation) positions of the first 22 joints, (22, 3), metres."""
    import torch

    with torch.no_grad():
        out = model()  # module parameters are all zero: rest pose
    return out.joints[0, :NUM_JOINTS].detach().cpu().numpy().astype(np.float64)


def rest_offsets(rest: np.ndarray) -> np.ndarray:
    """(22, 3) rest joint positions -> offsets to the parent, ``offsets[0] = 0``."""
    rest = np.asarray(rest, dtype=np.float64)
    off = np.zeros_like(rest)
    for j in range(1, NUM_JOINTS):
        off[j] = rest[j] - rest[PARENTS[j]]
    return off


class _SkeletonCache:
    """Rest joints per (gender, betas), building smplx modules lazily."""

    def __init__(self, body_models: str | os.PathLike) -> None:
        self.body_models = Path(body_models)
        self._arrays: dict[str, dict[str, np.ndarray]] = {}
        self._paths: dict[str, Path] = {}
        self._rest: dict[tuple[str, bytes], np.ndarray] = {}

    def model_path(self, gender: str) -> Path:
        if gender not in self._paths:
            self._paths[gender] = find_body_model(self.body_models, gender)
        return self._paths[gender]

    def num_shape_components(self, gender: str) -> int:
        return int(self._data(gender)["shapedirs"].shape[-1])

    def _data(self, gender: str) -> dict[str, np.ndarray]:
        if gender not in self._arrays:
            self._arrays[gender] = load_body_model_arrays(self.model_path(gender))
        return self._arrays[gender]

    def rest(self, gender: str, betas: np.ndarray | None) -> np.ndarray:
        b = np.zeros(0) if betas is None else np.asarray(betas, dtype=np.float64).ravel()
        n = min(len(b), self.num_shape_components(gender))
        b = b[:n]
        key = (gender, b.tobytes())
        if key not in self._rest:
            self._rest[key] = rest_joints(make_smplh(self._data(gender), b))
        return self._rest[key]


# ---------------------------------------------------------------- AMASS sequences


@dataclass
class AmassSequence:
    """One AMASS SMPL+H G file, as stored (Z-up world, source frame rate)."""

    root_orient: np.ndarray  # (N, 3) axis-angle
    body_pose: np.ndarray  # (N, 21, 3) axis-angle
    trans: np.ndarray  # (N, 3)
    betas: np.ndarray  # (B,)
    gender: str
    fps: float


def _decode_gender(g: np.ndarray) -> str:
    """AMASS stores gender as a 0-d str array in some files and bytes (b'female') in others."""
    v = np.asarray(g)
    if v.size != 1:
        raise AmassSequenceError(f"'gender' has shape {v.shape}, expected a single value")
    x = v.reshape(-1)[0]
    if isinstance(x, bytes | np.bytes_):
        x = x.decode("utf-8", errors="replace")
    s = str(x).strip().lower()
    if s not in GENDERS:
        raise AmassSequenceError(f"unknown gender {s!r} (expected one of {GENDERS})")
    return s


def load_amass_sequence(path: str | os.PathLike) -> AmassSequence:
    """Read one AMASS SMPL+H G ``.npz``; AmassSequenceError says why a file is unusable."""
    path = Path(path)
    try:
        z = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as e:
        raise AmassSequenceError(f"unreadable npz ({e})") from e
    with z:
        missing = [k for k in REQUIRED_SEQ_KEYS if k not in z.files]
        if missing:
            hint = ""
            if "mocap_frame_rate" in z.files:
                hint = " (looks like an AMASS SMPL-X G file; download the SMPL+H G archives)"
            elif "poses" not in z.files:
                hint = " (not a motion sequence, e.g. shape.npz)"
            raise AmassSequenceError(f"missing keys {missing}{hint}")
        try:
            poses = np.asarray(z["poses"], dtype=np.float64)
            trans = np.asarray(z["trans"], dtype=np.float64)
            betas = np.asarray(z["betas"], dtype=np.float64).reshape(-1)
            gender = _decode_gender(z["gender"])
            fps = float(np.asarray(z["mocap_framerate"]).reshape(-1)[0])
        except (ValueError, TypeError, IndexError) as e:
            if isinstance(e, AmassSequenceError):
                raise
            raise AmassSequenceError(f"bad array ({e})") from e
    if poses.ndim != 2 or poses.shape[1] < 66:
        raise AmassSequenceError(f"'poses' has shape {poses.shape}, expected (N, >=66)")
    if trans.shape != (poses.shape[0], 3):
        raise AmassSequenceError(f"'trans' has shape {trans.shape}, expected ({len(poses)}, 3)")
    if not (np.isfinite(fps) and fps > 0):
        raise AmassSequenceError(f"mocap_framerate {fps!r} is not a positive number")
    if len(poses) < 2:
        raise AmassSequenceError(f"only {len(poses)} frame(s)")
    if not (np.isfinite(poses[:, :66]).all() and np.isfinite(trans).all()):
        raise AmassSequenceError("poses or trans contain NaN or inf")
    return AmassSequence(
        root_orient=poses[:, :3],
        body_pose=poses[:, 3:66].reshape(-1, 21, 3),
        trans=trans,
        betas=betas,
        gender=gender,
        fps=fps,
    )


def amass_to_motion(seq: AmassSequence, rest: np.ndarray, fps: float = 60.0, source: str = "",
                    name: str = "") -> Motion:
    """AMASS sequence + rest joints (22, 3) of its body model -> a Y-up :class:`Motion`.

    The root rotates about the pelvis joint, so the pelvis world position is
    ``R_fix @ (trans + rest[0])``; the root orientation is left-multiplied by ``R_fix``; the
    other local rotations are unchanged (SMPL's body frame is already Y up, facing +Z).
    Resampling: slerp on local rotations, lerp on the pelvis position.
    """
    if not (np.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be positive, got {fps!r}")
    rest = np.asarray(rest, dtype=np.float64)
    aa = np.concatenate([seq.root_orient[:, None, :], seq.body_pose], axis=1)  # (N, 22, 3)
    rot = axis_angle_to_matrix(aa)
    rot[:, 0] = R_ZUP_TO_YUP @ rot[:, 0]
    quat = matrix_to_quat(rot)
    root_pos = (seq.trans + rest[0]) @ R_ZUP_TO_YUP.T
    n = len(quat)
    t_src = np.arange(n, dtype=np.float64) / seq.fps
    # A rate like 120.00004577636719 makes the clip end a hair before the last 60 fps tick;
    # 1e-3 of a frame of tolerance keeps that tick (held, not extrapolated), as stride 2 would.
    t_dst = resample_times(0.0, float(t_src[-1]) + _END_TOLERANCE_FRAMES / fps, fps)
    pos_out, quat_out = interpolate_poses(t_src, root_pos, quat, t_dst)
    return Motion(
        local_quat=quat_out,
        root_trans=pos_out,
        offsets=rest_offsets(rest),
        fps=float(fps),
        source=source,
        licence=LICENCE,
        name=name,
    )


# ---------------------------------------------------------------- the whole preparation


def _parse_datasets(datasets: str | Iterable[str]) -> list[str]:
    items = datasets.split(",") if isinstance(datasets, str) else list(datasets)
    out = [str(d).strip().strip("/") for d in items if str(d).strip()]
    if not out:
        raise ValueError("no AMASS datasets given (e.g. CMU,BMLrub,HDM05)")
    return out


def output_path(out: str | os.PathLike, dataset: str, rel: str) -> Path:
    """``out/amass/<dataset>/<rel with / -> __>`` (rel is relative to root/<dataset>)."""
    return Path(out) / "amass" / dataset / rel.replace("/", "__")


def _existing_frames(path: Path, fps: float) -> int | None:
    """Frame count of an already prepared file at this fps, or None to (re)write it."""
    try:
        with np.load(path, allow_pickle=False) as z:
            if str(z["format"]) != "bpg-motion" or abs(float(z["fps"]) - fps) > 1e-6:
                return None
            return int(z["root_trans"].shape[0])
    except (OSError, ValueError, KeyError, EOFError):
        return None


def _check_settings(summary_path: Path, settings: dict[str, Any]) -> None:
    """Refuse to mix caches prepared with other settings (betas mode changes every file)."""
    if not summary_path.is_file():
        return
    try:
        old = json.loads(summary_path.read_text(encoding="utf-8")).get("settings", {})
    except (OSError, ValueError):
        return
    for k in ("fps", "use_subject_betas"):
        if k in old and old[k] != settings[k]:
            raise ValueError(
                f"{summary_path.parent} was prepared with {k}={old[k]!r}, now {settings[k]!r}; "
                "use another --out folder or delete that one"
            )


def prepare_amass(
    root: str | os.PathLike,
    body_models: str | os.PathLike,
    datasets: Sequence[str] | str,
    out: str | os.PathLike,
    fps: float = 60.0,
    use_subject_betas: bool = False,
    progress: bool = True,
) -> dict:
    """Convert AMASS SMPL+H G datasets to the bpg-motion cache; returns (and writes) a summary.

    ``root/<dataset>/**.npz`` -> ``out/amass/<dataset>/<rel path, / -> __>.npz``. Existing
    outputs at the same fps are kept (idempotent). Files that are not SMPL+H G sequences (e.g.
    ``shape.npz``) are skipped with a reason. The summary (also ``out/amass/summary.json``)
    holds ``sequences``, ``frames``, ``hours``, ``written``, ``existing``, ``skipped`` (list of
    ``{"file", "reason"}``), ``per_dataset`` and ``settings``.
    """
    root = Path(root)
    fps = float(fps)
    if not (np.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be positive, got {fps!r}")
    names = _parse_datasets(datasets)
    if not root.is_dir():
        raise FileNotFoundError(
            f"AMASS root {root} is not a folder. Download the SMPL+H G archives of "
            f"{', '.join(names)} from https://amass.is.tue.mpg.de/ and unpack them there, "
            "so that <root>/CMU/01/01_01_poses.npz etc. exist."
        )
    missing = [d for d in names if not (root / d).is_dir()]
    if missing:
        have = sorted(p.name for p in root.iterdir() if p.is_dir())
        raise FileNotFoundError(
            f"AMASS dataset folder(s) {missing} not found under {root} (found: {have}). "
            "Download their SMPL+H G archives from https://amass.is.tue.mpg.de/ and unpack "
            "them into that folder."
        )
    skeletons = _SkeletonCache(body_models)
    default_gender = "male"
    if not use_subject_betas:
        skeletons.model_path(default_gender)  # fail early with the download message
    settings = {"fps": fps, "use_subject_betas": bool(use_subject_betas),
                "datasets": names, "betas": "subject" if use_subject_betas else "zero"}
    out_root = Path(out) / "amass"
    summary_path = out_root / "summary.json"
    _check_settings(summary_path, settings)
    # Record the settings first, so an interrupted run also guards its partial cache.
    atomic_write_text(summary_path, json.dumps({"settings": settings, "complete": False}) + "\n")

    files = [(d, p) for d in names for p in sorted((root / d).rglob("*.npz")) if p.is_file()]
    total_frames = 0
    hours = 0.0
    written = existing = 0
    skipped: list[dict[str, str]] = []
    per_dataset: dict[str, dict[str, float]] = {
        d: {"sequences": 0, "frames": 0, "hours": 0.0} for d in names
    }
    iterator: Iterable[tuple[str, Path]] = files
    if progress:
        from tqdm import tqdm

        iterator = tqdm(files, desc="AMASS", unit="file")
    for d, p in iterator:
        rel = p.relative_to(root / d).as_posix()
        dst = output_path(out, d, rel)
        n_frames = _existing_frames(dst, fps) if dst.is_file() else None
        if n_frames is not None:
            existing += 1
        else:
            try:
                seq = load_amass_sequence(p)
            except AmassSequenceError as e:
                skipped.append({"file": f"{d}/{rel}", "reason": str(e)})
                continue
            if use_subject_betas:
                rest = skeletons.rest(seq.gender, seq.betas)
            else:
                rest = skeletons.rest(default_gender, None)
            motion = amass_to_motion(
                seq, rest, fps=fps, source=f"amass/{d}/{rel}", name=rel.removesuffix(".npz")
            )
            motion.save(dst)
            n_frames = motion.num_frames
            written += 1
        total_frames += n_frames
        hours += n_frames / fps / 3600.0
        pd = per_dataset[d]
        pd["sequences"] += 1
        pd["frames"] += n_frames
        pd["hours"] += n_frames / fps / 3600.0
    summary = {
        "sequences": written + existing,
        "frames": total_frames,
        "hours": hours,
        "written": written,
        "existing": existing,
        "skipped": skipped,
        "per_dataset": per_dataset,
        "settings": settings,
        "body_models": {g: str(p) for g, p in skeletons._paths.items()},
        "licence": LICENCE,
        "complete": True,
    }
    atomic_write_text(summary_path, json.dumps(summary, indent=2) + "\n")
    return summary

"""Body fit: simulated users of 1.50 / 1.70 / 1.90 m keep their feet on the floor.

A simulated user is a real motion (the shipped Bandai sample walk, its double-support frame
held still, real standing clips of the test split and the double-support frames of the
validation clips held still when ../shared/data is present) whose
skeleton and root path are scaled uniformly so the standing head joint sits where a person of
that height carries it (``body.head_height_for``); its device poses are its head and wrist
joints by FK (sensor = joint, convention "bpg"), run through the shipped model with
``fit_body(height)``.

Floor measure: per frame, the height of the lowest predicted foot joint (SMPL left/right foot,
joints 10 and 11, the toe bases) minus that of the true user's; the test asks for a mean
absolute value <= 2 cm over the clip (and reports the signed mean and the 95th percentile).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from bpg.runtime import body
from bpg.runtime.estimator import PoseEstimator
from bpg.runtime.io.motion import Motion
from bpg.runtime.kinematics import forward_kinematics, rest_positions
from bpg.runtime.rotations import matrix_to_quat
from bpg.runtime.tools import body_measure
from bpg.runtime.tools.run_cli import DEFAULT_MODEL, load_motion_bvh

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "runtime" / "assets" / "sample_dataset-1_walk_happy_001.bvh.gz"
BANDAI = ROOT.parent / "shared" / "data" / "bandai-namco-motion"
CMU = ROOT.parent / "shared" / "data" / "cmu-acrnn"
#: test-split clips (versions 1 and 2 of the split) of people standing: waving, arms raised
STANDING_REAL = [BANDAI / "dataset-2" / "data" / f"dataset-2_{n}.bvh.gz" for n in
                 ("wave-right-hand_normal_021", "wave-left-hand_normal_005",
                  "raise-up-both-hands_normal_011")]
#: a stylised one (a stooped old man waving): the model itself misplaces its feet
STANDING = BANDAI / "dataset-1" / "data" / "dataset-1_bye_old_001.bvh.gz"
HEIGHTS = (1.50, 1.70, 1.90)


@pytest.fixture(scope="module")
def est():
    if not DEFAULT_MODEL.is_file():
        pytest.skip("shipped model absent")
    return PoseEstimator(DEFAULT_MODEL)


@pytest.fixture(scope="module")
def walk() -> Motion:
    return load_motion_bvh(SAMPLE)


scaled_user = body_measure.simulated_user
floor_error = body_measure.floor_error
held_frame = body_measure.held_frame


def _check_feet(est, motion, height, what):
    user = scaled_user(motion, height)
    est.fit_body(height)
    d = floor_error(est, user)
    assert np.abs(d).mean() <= 0.02, (
        f"{what} {height} m: feet {100 * d.mean():+.2f} cm (mean |.| {100 * np.abs(d).mean():.2f},"
        f" p95 {100 * np.percentile(np.abs(d), 95):.2f})")
    return d


@pytest.mark.parametrize("height", HEIGHTS)
def test_feet_on_floor_walking(est, walk, height):
    fitted = np.abs(_check_feet(est, walk, height, "walking")).mean()
    # the unfitted default skeleton is off by more than the tolerance at 1.50 and 1.90 m, and
    # by over twice the fitted error
    if height != 1.70:
        est.set_rest_offsets(est.metadata.rest_offsets)
        unfitted = np.abs(floor_error(est, scaled_user(walk, height))).mean()
        assert unfitted > max(0.02, 2 * fitted), (unfitted, fitted)


def _validation_held_clips() -> list[Path]:
    """``bpg bench held-still``'s validation clips as the shared data's BVH files."""
    from bpg.bench.held_still import clip_names

    return [BANDAI / n.split("_")[0] / "data" / f"{n}.bvh.gz" if src == "bandai"
            else CMU / n.rsplit("_", 1)[0] / f"{n.rsplit('_', 1)[1]}.bvh.gz"
            for src, n in clip_names("val")]


@pytest.fixture(scope="module")
def held_validation_frames() -> list[Motion]:
    clips = _validation_held_clips()
    missing = [p for p in clips if not p.is_file()]
    if missing:
        pytest.skip(f"../shared/data clips absent ({missing[0]})")
    return [held_frame(load_motion_bvh(p)) for p in clips]


@pytest.mark.parametrize("height", HEIGHTS)
def test_feet_on_floor_standing_still(est, held_validation_frames, height):
    """Standing still in the poses of real motion: each validation clip's double-support
    frame held still for 3 s. The median clip keeps its feet within 2 cm: from three still
    sensors a frozen stride is ambiguous (single frames range from 0.1 to 17 cm, so one frame
    ranks models by chance: docs/decisions.md, "Held-still feet on many clips")."""
    est.fit_body(height)
    err = [float(np.abs(floor_error(est, scaled_user(m, height))).mean())
           for m in held_validation_frames]
    assert len(err) >= 20 and np.median(err) <= 0.02, (
        f"{height} m: median {100 * np.median(err):.2f} cm over {len(err)} held frames")


def _fitted_and_scaled_native(est, motion, height) -> tuple[float, float]:
    """(mean feet error of ``motion`` as a ``height`` user after the fit, the model's own mean
    error at the training size times the fit's scale ``s``)."""
    est.set_rest_offsets(est.metadata.rest_offsets)
    native = floor_error(est, motion).mean()
    est.fit_body(height)
    d = floor_error(est, scaled_user(motion, height)).mean()
    s = body.head_height_for(height) / body.standing_head_height(motion.offsets)
    return float(d), float(s * native)


@pytest.mark.parametrize("height", HEIGHTS)
def test_held_frame_feet_scale_with_the_fit(est, walk, height):
    """The sample walk's double-support frame held still: whatever the model itself makes of
    it at the training size, the fit carries that over scaled and adds nothing."""
    d, scaled_native = _fitted_and_scaled_native(est, held_frame(walk), height)
    assert abs(d) <= abs(scaled_native) + 0.0005, (d, scaled_native)


@pytest.mark.skipif(not all(p.is_file() for p in STANDING_REAL),
                    reason="../shared/data Bandai dataset-2 absent")
@pytest.mark.parametrize("height", HEIGHTS)
def test_feet_on_floor_standing_real(est, height):
    for p in STANDING_REAL:
        _check_feet(est, load_motion_bvh(p), height, f"standing ({p.name})")


@pytest.mark.skipif(not STANDING.is_file(), reason="../shared/data Bandai dataset-1 absent")
@pytest.mark.parametrize("height", HEIGHTS)
def test_feet_standing_real_scale_with_the_fit(est, height):
    """On a real stylised standing clip the model itself misplaces the feet at the training
    size (bye_old_001: several cm below the floor, the pose error of a stooped style); the
    fit must carry that error over scaled, not add to it."""
    d, scaled_native = _fitted_and_scaled_native(est, load_motion_bvh(STANDING), height)
    assert abs(d - scaled_native) <= 0.005, (d, scaled_native)


def test_fit_rest_offsets_geometry():
    off = _model_offsets()
    for h in HEIGHTS:
        fit = body.fit_rest_offsets(off, h)
        assert body.standing_head_height(fit) == pytest.approx(0.936 * h - 0.10)
        s = fit / np.where(off == 0, 1, off)
        assert np.allclose(s[off != 0], s[off != 0].flat[0])  # uniform: proportions kept
    fit = body.fit_rest_offsets(off, 1.70, arm_span_m=1.75)
    span = body.wrist_span(fit) + 2 * body.HAND_LENGTH_RATIO * 1.70
    assert span == pytest.approx(1.75, abs=1e-3)  # exact for arms along X
    base = body.fit_rest_offsets(off, 1.70)
    same = [j for j in range(22) if j not in (18, 19, 20, 21)]
    np.testing.assert_allclose(fit[same], base[same])  # only the upper arms and forearms
    assert body.standing_head_height(fit) == pytest.approx(body.standing_head_height(base))


def _model_offsets():
    from bpg.bench.fixtures import REST_OFFSETS
    return REST_OFFSETS


@pytest.mark.parametrize("kw", [dict(height_m=0.5), dict(height_m=3.0), dict(height_m="1.7"),
                                dict(height_m=float("nan")), dict(height_m=10**400),
                                dict(height_m=1.7, arm_span_m=3.0),
                                dict(height_m=1.7, arm_span_m=float("inf"))])
def test_fit_rejects_out_of_range(kw):
    with pytest.raises(body.BodyFitError):
        body.fit_rest_offsets(_model_offsets(), **kw)


def _standing_capture(off: np.ndarray, pose: str, n: int = 30):
    """Head and wrist joint positions of skeleton ``off`` standing (head at its standing
    height, trunk upright) with the arms out (tpose) or hanging (sides)."""
    rest = rest_positions(off)
    lift = body.standing_head_height(off) - rest[15, 1]
    local = np.tile(np.eye(3), (22, 1, 1))
    if pose == "sides":  # shoulders turned 90 deg about Z: arms straight down
        c, s = 0.0, 1.0
        local[16] = [[c, s, 0], [-s, c, 0], [0, 0, 1]]
        local[17] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    _, p = forward_kinematics(local, off, np.array([0.0, lift, 0.0]))
    rng = np.random.default_rng(0)
    jit = rng.normal(0, 0.003, (n, 3, 3))
    return [p[j] + jit[:, k] for k, j in enumerate((15, 20, 21))]


@pytest.mark.parametrize("pose", ["sides", "tpose"])
def test_fit_from_standing_recovers_the_body(pose):
    user = body.fit_arm_span(body.fit_rest_offsets(_model_offsets(), 1.83), 1.95, 1.83)
    head, left, right = _standing_capture(user, pose)
    fit = body.fit_from_standing(_model_offsets(), head, left, right, pose=pose)
    np.testing.assert_allclose(fit, user, atol=0.01)
    only_h = body.fit_from_standing(_model_offsets(), head)
    assert body.standing_head_height(only_h) == pytest.approx(body.standing_head_height(user),
                                                              abs=0.005)


def test_fit_from_standing_rejects_bad_captures():
    off = _model_offsets()
    head, left, right = _standing_capture(body.fit_rest_offsets(off, 1.7), "sides")
    moving = head + np.linspace(0, 0.2, len(head))[:, None] * [0, 1, 0]
    for args, kw in (((moving,), {}), ((head * 100,), {}), ((head, left), {}),
                     ((head, left, right), dict(pose="tpose")),  # arms down, called T-pose
                     ((head, left, right), dict(pose="x")), ((head[:, :2],), {}),
                     ((np.full_like(head, np.nan),), {})):
        with pytest.raises(body.BodyFitError):
            body.fit_from_standing(off, *args, **kw)


def test_estimator_calibrate_body_openxr(est):
    """calibrate_body takes device poses in the estimator's convention (here OpenXR: the
    HMD 0.10 m above / 0.08 m in front of the head joint, -Z forward) and fits the body."""
    from bpg.runtime.conventions import Calibration, get_convention

    xr = PoseEstimator(DEFAULT_MODEL, convention="openxr")
    user = body.fit_rest_offsets(xr.metadata.rest_offsets, 1.85)
    head, left, right = _standing_capture(user, "tpose")
    conv, cal = get_convention("openxr"), Calibration.for_convention("openxr")
    eye = np.tile(np.eye(3), (len(head), 3, 1, 1))
    rd, pd = cal.invert(eye, np.stack([head, left, right], 1))
    rd, pd = conv.from_bpg(rd, pd)
    dev = [np.concatenate([pd[:, s], matrix_to_quat(rd[:, s])], -1) for s in range(3)]
    xr.calibrate_body(dev[0], dev[1], dev[2], pose="tpose")
    np.testing.assert_allclose(xr.rest_offsets, user, atol=0.01)
    xr.fit_body(1.85)
    np.testing.assert_allclose(xr.rest_offsets, user, atol=1e-9)
    with pytest.raises(ValueError):
        xr.fit_body(7.0)

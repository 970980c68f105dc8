"""Fit the rest skeleton to the user: from a height (and arm span) or a standing calibration.

Why: the runtime pins the root so the predicted head joint lands on the measured one, so the
feet end up one *skeleton* below the head. With the model's default skeleton (1.30 m from
head joint to feet) a tall user's feet sink through the floor and a short user's float. A
fitted skeleton puts them back on the floor.

How (all proportions come from the model's own rest skeleton; nothing is learnt here):

1. **Height -> head-joint height.** A standing adult's eye height is ``EYE_HEIGHT_RATIO`` =
   0.936 of the stature (Drillis & Contini 1966 segment proportions, as tabulated in Winter,
   *Biomechanics and Motor Control of Human Movement*); the SMPL head joint sits
   ``HEAD_JOINT_BELOW_EYES`` = 0.10 m below the eyes (the same offset the headset calibration
   of :mod:`.conventions` uses between the HMD origin and the head joint). So a user of
   height ``H`` stands with the head joint at ``0.936 H - 0.10`` m above the floor.
2. **Head-joint height -> uniform scale.** A skeleton whose rest pose (T-pose) spans ``d``
   from the head joint down to its lowest foot joint stands with its head joint
   ``STANDING_HEAD_RATIO * d`` above the floor (the standing pose has the feet pitched, so the
   ankles sit above the toes and the head is higher than ``d``). ``STANDING_HEAD_RATIO`` =
   1.065 is measured on the training data: the median head-joint height of the standing clips
   of Bandai Namco dataset-1 (``bye``, ``byebye``, ``guide``: 40 clips, floor at y = 0) over their
   skeleton's ``d`` (command:
   ``python -m bpg.runtime.tools.body_measure ratio CACHE/bandai/dataset-1``).
   Every offset (legs, trunk, arms, feet) is multiplied by ``s = head height / (1.065 d)``:
   the model's proportions at the user's size, head joint at the right height, feet on the
   floor.
3. **Arm span (optional)** scales the arm chain (upper arm and forearm: the offsets of the
   elbows and wrists) by a further factor ``k`` so the T-pose fingertip span equals the given
   span: span = wrist-to-wrist span of the scaled skeleton with arms ``k`` times longer plus
   two hands of ``HAND_LENGTH_RATIO`` = 0.108 of the height (Drillis & Contini).

The standing calibration (:func:`fit_from_standing`) measures instead of assuming: the head
joint's height above the floor over a second of standing gives ``s`` through step 2 directly,
and the wrists (controllers after the device->joint calibration) held at the sides or in a
T-pose give ``k``.
"""

from __future__ import annotations

import math

import numpy as np

from .kinematics import rest_positions
from .skeleton import NUM_JOINTS, SENSOR_JOINTS

#: eye height / stature (Drillis & Contini 1966)
EYE_HEIGHT_RATIO = 0.936
#: head joint below the eyes (= the HMD origin), metres; as Calibration.for_convention("openxr")
HEAD_JOINT_BELOW_EYES = 0.10
#: standing head-joint height above the floor / rest head-to-lowest-foot-joint distance,
#: measured on Bandai Namco dataset-1 standing clips (see the module docstring)
STANDING_HEAD_RATIO = 1.065
#: hand length (wrist to fingertip) / stature (Drillis & Contini 1966)
HAND_LENGTH_RATIO = 0.108
#: accepted user heights, metres
HEIGHT_RANGE = (1.0, 2.5)
#: accepted arm span / height
ARM_SPAN_RATIO_RANGE = (0.8, 1.25)
#: accepted arm-chain scale relative to the height-fitted skeleton
ARM_SCALE_RANGE = (0.6, 1.6)
#: a standing calibration whose head moves more than this (metres, max - min of the height)
#: is not standing still
STANDING_HEAD_TOLERANCE = 0.05

FOOT_JOINTS = (7, 8, 10, 11)  # ankles and feet (toe bases)
LEFT_ARM = (18, 20)  # elbow, wrist: their offsets are the upper arm and the forearm
RIGHT_ARM = (19, 21)
SHOULDERS = (16, 17)
HEAD_JOINT, LEFT_WRIST, RIGHT_WRIST = SENSOR_JOINTS


class BodyFitError(ValueError):
    """A body measurement is out of range or a calibration capture is unusable."""


def _check_offsets(offsets: np.ndarray) -> np.ndarray:
    off = np.asarray(offsets, dtype=np.float64)
    if off.shape != (NUM_JOINTS, 3) or not np.isfinite(off).all():
        raise BodyFitError(f"rest offsets must be finite (22, 3), got shape {off.shape}")
    return off


def head_to_feet(offsets: np.ndarray) -> float:
    """Rest-pose distance ``d`` from the head joint down to the lowest foot joint, metres."""
    rest = rest_positions(_check_offsets(offsets))
    d = float(rest[HEAD_JOINT, 1] - rest[list(FOOT_JOINTS), 1].min())
    if not d > 0.1:
        raise BodyFitError(f"rest skeleton's head is not above its feet (d = {d:.3g} m)")
    return d


def head_height_for(height_m: float) -> float:
    """Standing head-joint height above the floor for a user ``height_m`` tall."""
    return EYE_HEIGHT_RATIO * height_m - HEAD_JOINT_BELOW_EYES


def standing_head_height(offsets: np.ndarray) -> float:
    """Head-joint height above the floor of this skeleton standing (step 2 of the module)."""
    return STANDING_HEAD_RATIO * head_to_feet(offsets)


def _number(x, what: str, lo: float, hi: float) -> float:
    try:
        v = float(x)
    except (TypeError, ValueError, OverflowError):
        raise BodyFitError(f"{what} must be a number, got {x!r}") from None
    if isinstance(x, (str, bytes)) or not (math.isfinite(v) and lo <= v <= hi):
        raise BodyFitError(f"{what} must be a number in [{lo:g}, {hi:g}], got {x!r}")
    return v


def _arm_length(off: np.ndarray) -> float:
    """Upper arm + forearm length, mean of the two sides."""
    return 0.5 * sum(float(np.linalg.norm(off[list(side)], axis=-1).sum())
                     for side in (LEFT_ARM, RIGHT_ARM))


def _scale_arms(off: np.ndarray, k: float) -> np.ndarray:
    out = off.copy()
    out[list(LEFT_ARM + RIGHT_ARM)] *= k
    return out


def wrist_span(offsets: np.ndarray) -> float:
    """T-pose distance between the wrist joints, metres."""
    rest = rest_positions(_check_offsets(offsets))
    return float(np.linalg.norm(rest[LEFT_WRIST] - rest[RIGHT_WRIST]))


def scale_to_head_height(offsets: np.ndarray, head_height_m: float) -> np.ndarray:
    """Uniformly scaled offsets whose standing head joint is ``head_height_m`` above the floor."""
    off = _check_offsets(offsets)
    return off * (head_height_m / standing_head_height(off))


def fit_arm_span(offsets: np.ndarray, arm_span_m: float, height_m: float) -> np.ndarray:
    """Scale the arm chain of (height-fitted) ``offsets`` to a fingertip span ``arm_span_m``."""
    off = _check_offsets(offsets)
    hands = 2.0 * HAND_LENGTH_RATIO * height_m
    arms = 2.0 * _arm_length(off)
    fixed = wrist_span(off) - arms  # shoulder to shoulder (collars, clavicles)
    k = (arm_span_m - hands - fixed) / arms
    lo, hi = ARM_SCALE_RANGE
    if not lo <= k <= hi:
        raise BodyFitError(f"arm span {arm_span_m:.3f} m needs arms {k:.2f}x the skeleton's "
                           f"(accepted {lo}-{hi}x): check the height and span")
    return _scale_arms(off, k)


def fit_rest_offsets(offsets: np.ndarray, height_m: float,
                     arm_span_m: float | None = None) -> np.ndarray:
    """The rest skeleton ``offsets`` (22, 3) fitted to a user ``height_m`` tall (standing
    height, metres) and optionally ``arm_span_m`` (fingertip to fingertip in a T-pose).

    Uniform scale so the standing head joint sits at ``0.936 H - 0.10`` m and the feet reach
    the floor; the arm span, if given, then scales the upper arms and forearms (module
    docstring). Raises :class:`BodyFitError` for values out of range.
    """
    h = _number(height_m, "height_m", *HEIGHT_RANGE)
    off = scale_to_head_height(offsets, head_height_for(h))
    if arm_span_m is not None:
        lo, hi = ARM_SPAN_RATIO_RANGE
        span = _number(arm_span_m, "arm_span_m", lo * h, hi * h)
        off = fit_arm_span(off, span, h)
    return off


def _positions(x, what: str, n: int | None = None) -> np.ndarray:
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise BodyFitError(f"{what}: not a numeric array ({e})") from None
    if a.ndim != 2 or a.shape[1] != 3 or len(a) == 0 or (n is not None and len(a) != n):
        want = "(N, 3)" if n is None else f"({n}, 3)"
        raise BodyFitError(f"{what}: positions must be {want}, got shape {a.shape}")
    if not np.isfinite(a).all() or np.abs(a).max() > 1e3:
        raise BodyFitError(f"{what}: positions must be finite metres (|x| <= 1000)")
    return a


def fit_from_standing(offsets: np.ndarray, head: np.ndarray, left: np.ndarray | None = None,
                      right: np.ndarray | None = None, *, pose: str = "sides",
                      floor_y: float = 0.0) -> np.ndarray:
    """Rest skeleton fitted to a short standing capture (a few frames, standing still).

    ``head``, ``left``, ``right``: (N, 3) head-joint and wrist-joint positions in the bpg
    world (+Y up; device poses after the convention map and the device->joint calibration,
    which :meth:`PoseEstimator.calibrate_body` applies); ``floor_y`` the floor's height.
    ``pose``: ``"sides"`` (arms hanging straight down: shoulder height minus wrist height is
    the arm length) or ``"tpose"`` (arms straight out: wrist-to-wrist distance is the span).
    Without wrists only the height is fitted.
    """
    if pose not in ("sides", "tpose"):
        raise BodyFitError(f"pose must be 'sides' or 'tpose', got {pose!r}")
    off = _check_offsets(offsets)
    head_pos = _positions(head, "head")
    floor = _number(floor_y, "floor_y", -1e3, 1e3)
    head_y = head_pos[:, 1] - floor
    if head_y.max() - head_y.min() > STANDING_HEAD_TOLERANCE:
        raise BodyFitError(f"the head moved {100 * (head_y.max() - head_y.min()):.1f} cm up/down "
                           "during the capture: stand still")
    head_h = float(np.median(head_y))
    lo, hi = (head_height_for(v) for v in HEIGHT_RANGE)
    if not lo <= head_h <= hi:
        raise BodyFitError(f"head joint {head_h:.2f} m above the floor is outside "
                           f"[{lo:.2f}, {hi:.2f}] m (a {HEIGHT_RANGE[0]}-{HEIGHT_RANGE[1]} m "
                           "user): is the floor at floor_y, are units metres and +Y up?")
    off = scale_to_head_height(off, head_h)
    if left is None and right is None:
        return off
    if left is None or right is None:
        raise BodyFitError("give both wrists (left and right) or neither")
    left_pos = _positions(left, "left", len(head_pos))
    right_pos = _positions(right, "right", len(head_pos))
    arm = _arm_length(off)
    if pose == "tpose":
        span = float(np.median(np.linalg.norm(left_pos - right_pos, axis=-1)))
        k = 1.0 + (span - wrist_span(off)) / (2.0 * arm)
    else:
        rest = rest_positions(off)
        shoulder_y = head_h - (rest[HEAD_JOINT, 1] - rest[list(SHOULDERS), 1].mean())
        drop = float(np.median(np.concatenate([left_pos[:, 1], right_pos[:, 1]])) - floor)
        k = (shoulder_y - drop) / arm
    lo_k, hi_k = ARM_SCALE_RANGE
    if not lo_k <= k <= hi_k:
        what = "wrist span" if pose == "tpose" else "shoulder-to-wrist drop"
        raise BodyFitError(f"the {what} gives arms {k:.2f}x the skeleton's (accepted "
                           f"{lo_k}-{hi_k}x): were the arms {'out' if pose == 'tpose' else 'down'}"
                           f" (pose={pose!r})?")
    return _scale_arms(off, k)

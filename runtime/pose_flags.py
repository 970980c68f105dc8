"""The per-frame status bits of a pose estimate, set by the estimator's stages.

Their own module because every stage sets some of them (the tracking filter the lost and
extrapolated bits, the tick resampler the warm-up and gap bits, the decoder the output hold)
and apps test them by value (docs/runtime.md, "Tracking loss"; docs/wire-format.md).
"""

from __future__ import annotations

import enum


class PoseFlags(enum.IntFlag):
    """Per-frame status bits of a ``PoseResult``."""

    NONE = 0
    #: the window still holds stream-start padding (fewer than ``window - 1`` model ticks)
    WARMING_UP = 1
    HEAD_LOST = 2
    LEFT_LOST = 4
    RIGHT_LOST = 8
    #: some sensor pose fed to the network was not measured this frame (held or decayed)
    EXTRAPOLATED = 16
    #: a controller came back and is being blended from the extrapolated pose to the measured
    RECOVERING = 32
    #: the network output was not finite: the last good local pose is returned
    OUTPUT_HELD = 64
    #: more than ``ticks.GAP_SECONDS`` since the previous input frame (bridged by interpolation)
    INPUT_GAP = 128


#: The lost bit of each sensor, in sensor order (head, left, right).
LOST_FLAGS = (PoseFlags.HEAD_LOST, PoseFlags.LEFT_LOST, PoseFlags.RIGHT_LOST)

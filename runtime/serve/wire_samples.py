"""The sample frames of docs/wire-format.md, and the command that writes them into the doc.

    python -m bpg.runtime.serve.wire_samples            # print every sample
    python -m bpg.runtime.serve.wire_samples --write docs/wire-format.md

The doc holds each sample in a block after a ``<!-- sample:NAME -->`` marker; ``--write``
replaces those blocks (atomically) with :func:`sample_frames`, and tests/test_wire.py fails
if the doc and the code drift apart. The samples are built from fixed values, not typed.

The sample user stands at the origin with the head joint at 1.60 m, identity orientation,
the controllers at hip height rotated +-120 degrees about (1, 1, 1). The POSE_REPLY is the
rest pose (every local rotation identity) on :data:`SAMPLE_REST_OFFSETS`, placed as the
server places every reply: joints = FK(rest offsets, rotations) + root, with root chosen so
that the head joint (15) lands on the measured head position. So joint 0 (pelvis) equals the
root translation, as in every real reply.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

import numpy as np

from ..io.atomic import atomic_write_text
from ..kinematics import forward_kinematics
from ..skeleton import HEAD_JOINT, HEAD_SENSOR
from . import wire
from .wire import ErrorCode, MsgType, NoticeCode

#: A round-number adult rest skeleton (parent-relative offsets, metres, bpg axes), for the
#: samples only; real replies use the model's (or the fitted body's) skeleton.
SAMPLE_REST_OFFSETS = np.array([
    [0.0, 0.0, 0.0], [0.06, -0.09, 0.0], [-0.06, -0.09, 0.0], [0.0, 0.11, 0.0],
    [0.04, -0.38, 0.0], [-0.04, -0.38, 0.0], [0.0, 0.13, 0.0], [0.0, -0.40, -0.04],
    [0.0, -0.40, -0.04], [0.0, 0.06, 0.0], [0.0, -0.06, 0.12], [0.0, -0.06, 0.12],
    [0.0, 0.21, 0.0], [0.08, 0.12, 0.0], [-0.08, 0.12, 0.0], [0.0, 0.09, 0.0],
    [0.10, 0.03, 0.0], [-0.10, 0.03, 0.0], [0.26, 0.0, 0.0], [-0.26, 0.0, 0.0],
    [0.26, 0.0, 0.0], [-0.26, 0.0, 0.0],
])
SAMPLE_SESSION = 0x2A  # the server's session number, in server frames
SAMPLE_TOKEN = bytes(range(0xA0, 0xB0))
SAMPLE_NONCE = bytes(range(0x10, 0x20))
SAMPLE_SECRET = b"correct horse battery staple"


def sample_poses() -> np.ndarray:
    return np.array(
        [[0.0, 1.6, 0.0, 1.0, 0.0, 0.0, 0.0],
         [0.25, 1.0, 0.25, 0.5, 0.5, 0.5, 0.5],
         [-0.25, 1.0, 0.25, 0.5, -0.5, -0.5, -0.5]], dtype=np.float32)


def sample_reply_arrays() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(local_quat (22, 4), joints (22, 3), root (3,)) of the sample POSE_REPLY."""
    quat = np.zeros((wire.NUM_JOINTS, 4))
    quat[:, 0] = 1.0
    _, fk = forward_kinematics(np.tile(np.eye(3), (wire.NUM_JOINTS, 1, 1)), SAMPLE_REST_OFFSETS)
    head = sample_poses()[HEAD_SENSOR, :3].astype(np.float64)
    root = head - fk[HEAD_JOINT]
    return quat, fk + root, root


def sample_frames() -> dict[str, bytes]:
    """Every sample of docs/wire-format.md, in the order of the doc."""
    quat, joints, root = sample_reply_arrays()
    s = SAMPLE_SESSION
    return {
        "hello": wire.pack_hello(1),
        "challenge": wire.pack_challenge(1, SAMPLE_NONCE),
        "auth": wire.pack_auth(2, wire.auth_mac(SAMPLE_SECRET, SAMPLE_NONCE,
                                                bytes(wire.TOKEN_SIZE))),
        "welcome": wire.pack_welcome(wire.Welcome(
            s, 2, SAMPLE_TOKEN, wire.WELCOME_AUTHENTICATED, 0, 10.0, 2.0)),
        "hello_resume": wire.pack_hello(1, SAMPLE_TOKEN),
        "body": wire.pack_body(3, 1.75, 1.78),
        "body_reply": wire.pack_body_reply(s, 3, 1.75, 1.78, SAMPLE_REST_OFFSETS),
        "pose_request": wire.pack_pose_request(0, 7, 1.5, sample_poses()),
        "pose_reply": wire.pack_pose_reply(s, 7, 1.5, 0, quat, joints, root, server_us=480),
        "error": wire.pack_error(s, 8, ErrorCode.BAD_TIMESTAMP,
                                 "timestamp 1.5 is not at least 0.0001 s after the previous "
                                 "frame's 1.5", MsgType.POSE_REQUEST),
        "stats_request": wire.pack_stats_request(0, 9),
        "stats_reply": wire.pack_stats_reply(wire.StatsReply(
            s, 9, uptime_s=12.5, active_sessions=1, max_sessions=8, total_frames=1125,
            total_rejects=1, session_frames=1125, session_rejects=1,
            total_latency=wire.LatencyStats(480.0, 520.0, 900.0, 1500.0),
            session_latency=wire.LatencyStats(480.0, 520.0, 900.0, 1500.0), connections=1)),
        "notice": wire.pack_notice(s, NoticeCode.IDLE_TIMEOUT,
                                   "no pose request for 10 s"),
        "v1_refusal": wire.pack_error(0, 7, ErrorCode.BAD_VERSION,
                                      "wire v1 is no longer served; this server speaks v2 "
                                      "(docs/wire-format.md)", MsgType.POSE_REQUEST,
                                      version=wire.LEGACY_VERSION),
    }


_BLOCK = re.compile(r"(<!-- sample:(\w+) -->\s*```text\n)(.*?)(```)", re.S)


def doc_samples(text: str) -> dict[str, str]:
    """name -> hex text of each sample block of the doc."""
    return {m.group(2): m.group(3).strip() for m in _BLOCK.finditer(text)}


def rewrite_doc(text: str) -> str:
    """The doc with every sample block replaced by the code's frame; unknown names raise."""
    frames = sample_frames()

    def sub(m: re.Match) -> str:
        name = m.group(2)
        if name not in frames:
            raise KeyError(f"the doc has a sample block {name!r} the code does not make")
        return m.group(1) + wire.hexdump(frames[name]) + "\n" + m.group(4)

    return _BLOCK.sub(sub, text)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bpg.runtime.serve.wire_samples",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--write", type=Path, default=None,
                    help="rewrite the sample blocks of this doc (docs/wire-format.md)")
    args = ap.parse_args(argv)
    if args.write is None:
        for name, frame in sample_frames().items():
            print(f"{name} ({len(frame)} bytes)\n{wire.hexdump(frame)}\n")
        return 0
    text = args.write.read_text()
    missing = set(sample_frames()) - set(doc_samples(text))
    new = rewrite_doc(text)
    atomic_write_text(args.write, new)
    print(f"wrote {args.write}" + (f" (no block yet for: {', '.join(sorted(missing))})"
                                  if missing else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())

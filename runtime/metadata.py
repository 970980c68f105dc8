"""The model's self-description, stored in the ONNX file's ``metadata_props``.

The exporter writes it, the runtime reads and checks it at load. Every value is a string;
structured values are JSON. Keys (all prefixed ``bpg.``):

=====================  ==================================================================
``bpg.schema_version`` integer as text; bumped on any incompatible change
``bpg.config``         model configuration name ("edge", "paper", ...)
``bpg.window``         input window length in frames (40)
``bpg.fps``            frame rate the model was trained at
``bpg.sensors``        JSON list of sensor names, in input order (head, left_hand, right_hand)
``bpg.sensor_joints``  JSON list of the SMPL joint index of each sensor
``bpg.feature_layout`` JSON list of the 54 feature column names (features.FEATURE_LAYOUT)
``bpg.canonicalization`` how a window is normalised ("head_xz_last_frame")
``bpg.joint_names``    JSON list of the 22 joint names
``bpg.parents``        JSON list of the 22 parents
``bpg.rest_offsets``   JSON 22x3 list, metres: the default rest skeleton for FK
``bpg.input_name`` / ``bpg.output_name``  the device-window input ``poses`` (1, window + 2,
                       3, 7) and the first output ``local_quat`` (1, 22, 4) of the one-graph
                       file (all inputs and outputs: ``bpg.runtime.posegraph``)
``bpg.rotation_repr``  "6d_first_two_columns_gram_schmidt"
``bpg.normalization``  JSON object of normalisation constants, or "{}" if none
``bpg.training_data``  free text: dataset(s) and split
``bpg.licence``        licence of the weights (Bandai attribution, non-commercial)
``bpg.metrics``        JSON object: test-split metrics of this model
``bpg.weights_sha256`` hash of the float weights before export
``bpg.git_commit`` / ``bpg.export_date`` / ``bpg.precision`` ("fp32" or "int8")
``bpg.hand_reach``     the graph's last stage: "none" (the network's arms), "two_bone_arms"
                       (the arms reach the tracked hands) or "swing_arms" (swung towards
                       them; ``bpg.runtime.reach``); files from before the key: "none"
=====================  ==================================================================
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field

import numpy as np

from .features import FEATURE_DIM, FEATURE_LAYOUT
from .skeleton import JOINT_NAMES, NUM_JOINTS, PARENTS, SENSOR_JOINTS, SENSOR_NAMES

#: 2 = one-graph files (device window + rest skeleton in, body out; docs/export.md). Schema 1
#: files (features (1, W, 54) in, rot6d out) are refused with a message to re-export.
SCHEMA_VERSION = 2
PREFIX = "bpg."
BANDAI_ATTRIBUTION = (
    "Bandai-Namco-Research-Motiondataset, \u00a9 Bandai Namco Research Inc., CC BY-NC 4.0"
)
BANDAI_LICENCE = (
    f"Trained on the {BANDAI_ATTRIBUTION}. Non-commercial use only "
    "(https://creativecommons.org/licenses/by-nc/4.0/)."
)
#: The acknowledgement the CMU Graphics Lab Motion Capture Database asks for
#: (../shared/data/cmu-acrnn/README.md): in every CMU motion file and CMU-trained model.
CMU_ACKNOWLEDGEMENT = (
    "CMU Graphics Lab Motion Capture Database: The data used in this project was obtained "
    "from mocap.cs.cmu.edu. The database was created with funding from NSF EIA-0196217."
)


def licence_for(training_data: str) -> str:
    """A model's licence text: the Bandai terms, plus the CMU acknowledgement when its
    training data (the checkpoint's description, which names the split) includes CMU."""
    if "cmu" in str(training_data).lower():
        return f"{BANDAI_LICENCE} Also trained on CMU data. {CMU_ACKNOWLEDGEMENT}"
    return BANDAI_LICENCE


#: Longest metadata value read, characters; deepest JSON nesting; window and fps ranges;
#: largest |rest offset| component (one bone), metres.
MAX_VALUE_CHARS = 1 << 20
MAX_JSON_DEPTH = 32
MAX_WINDOW = 10000
FPS_RANGE = (1.0, 1000.0)
MAX_REST_OFFSET = 2.0
#: keys added after schema 2 was fixed, and what a file without one (exported before) did
OPTIONAL_KEYS = {"hand_reach": "none"}
#: ``bpg.hand_reach`` values: no reach, or one of ``bpg.runtime.reach.MODES``
HAND_REACH_MODES = ("none", "two_bone_arms", "swing_arms")


def _is_int(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _check_nesting(raw: str, key: str) -> None:
    """Refuse JSON nested deeper than MAX_JSON_DEPTH before parsing it (the parser
    recurses; a crafted value would raise RecursionError)."""
    depth = 0
    in_str = esc = False
    for c in raw:
        if in_str:
            if esc:
                esc = False
            elif c == "\\":
                esc = True
            elif c == '"':
                in_str = False
        elif c == '"':
            in_str = True
        elif c in "[{":
            depth += 1
            if depth > MAX_JSON_DEPTH:
                raise MetadataError(f"model metadata {key!r} is nested deeper than "
                                    f"{MAX_JSON_DEPTH}")
        elif c in "]}":
            depth -= 1


class MetadataError(ValueError):
    """The model file's metadata is missing, malformed or incompatible with this runtime."""


@dataclass
class ModelMetadata:
    config: str
    window: int
    fps: float
    rest_offsets: list[list[float]]
    training_data: str = ""
    licence: str = ""
    metrics: dict = field(default_factory=dict)
    normalization: dict = field(default_factory=dict)
    weights_sha256: str = ""
    git_commit: str = ""
    export_date: str = ""
    precision: str = "fp32"
    input_name: str = "poses"
    output_name: str = "local_quat"
    schema_version: int = SCHEMA_VERSION
    sensors: list[str] = field(default_factory=lambda: list(SENSOR_NAMES))
    sensor_joints: list[int] = field(default_factory=lambda: list(SENSOR_JOINTS))
    feature_layout: list[str] = field(default_factory=lambda: list(FEATURE_LAYOUT))
    canonicalization: str = "head_xz_last_frame"
    joint_names: list[str] = field(default_factory=lambda: list(JOINT_NAMES))
    parents: list[int] = field(default_factory=lambda: list(PARENTS))
    rotation_repr: str = "6d_first_two_columns_gram_schmidt"
    hand_reach: str = "none"

    def to_props(self) -> dict[str, str]:
        out = {}
        for k, v in asdict(self).items():
            out[PREFIX + k] = v if isinstance(v, str) else json.dumps(v)
        return out

    @classmethod
    def from_props(cls, props: dict[str, str]) -> ModelMetadata:
        if PREFIX + "schema_version" not in props:
            raise MetadataError(
                "model file has no bpg metadata (bpg.schema_version missing): "
                "was it exported with `bpg export`?"
            )
        kwargs = {}
        for name, f in cls.__dataclass_fields__.items():
            key = PREFIX + name
            if key not in props and name in OPTIONAL_KEYS:
                kwargs[name] = OPTIONAL_KEYS[name]  # a file from before the key
                continue
            if key not in props:
                raise MetadataError(f"model metadata lacks {key!r}")
            raw = props[key]
            if not isinstance(raw, str) or len(raw) > MAX_VALUE_CHARS:
                raise MetadataError(f"model metadata {key!r} is longer than {MAX_VALUE_CHARS} "
                                    "characters")
            if f.type in ("str",):
                kwargs[name] = raw
            else:
                _check_nesting(raw, key)
                try:
                    kwargs[name] = json.loads(raw)
                except (json.JSONDecodeError, RecursionError, ValueError) as e:
                    raise MetadataError(f"model metadata {key!r} is not valid JSON: "
                                        f"{str(e)[:200]}") from None
        meta = cls(**kwargs)
        try:
            meta.validate()
        except (TypeError, ValueError, OverflowError) as e:  # JSON of the wrong type or shape
            if isinstance(e, MetadataError):
                raise
            raise MetadataError(f"model metadata has a value of the wrong type: "
                                f"{str(e)[:200]}") from None
        return meta

    def validate(self) -> None:
        """Check this runtime can run the model; raise MetadataError saying what differs."""
        if _is_int(self.schema_version) and self.schema_version == 1:
            raise MetadataError(
                "model file is in the schema-1 format (features (1, W, 54) -> rot6d), which "
                "this runtime no longer runs: re-export it with `bpg export CHECKPOINT` (the "
                "checkpoint of a shipped schema-1 file can be recovered with "
                "`python -m bpg.export.recover_checkpoint`, docs/export.md)"
            )
        if not _is_int(self.schema_version) or self.schema_version != SCHEMA_VERSION:
            raise MetadataError(f"model metadata schema {str(self.schema_version)[:40]}, "
                                f"this runtime reads {SCHEMA_VERSION}")
        for name, f in self.__dataclass_fields__.items():
            v = getattr(self, name)
            if f.type == "str" and not isinstance(v, str):
                raise MetadataError(f"model metadata {name!r} must be a string")
            if f.type == "dict" and not isinstance(v, dict):
                raise MetadataError(f"model metadata {name!r} must be a JSON object")
        if list(self.joint_names) != list(JOINT_NAMES) or list(self.parents) != list(PARENTS):
            raise MetadataError("model skeleton differs from the SMPL-22 skeleton of this runtime")
        if list(self.sensor_joints) != list(SENSOR_JOINTS):
            raise MetadataError(f"model sensor joints {self.sensor_joints} != {SENSOR_JOINTS}")
        if list(self.feature_layout) != list(FEATURE_LAYOUT):
            raise MetadataError("model feature layout differs from this runtime's features")
        if self.hand_reach not in HAND_REACH_MODES:
            raise MetadataError(f"unknown hand reach {self.hand_reach[:40]!r} (this runtime "
                                f"knows {', '.join(HAND_REACH_MODES)})")
        if self.canonicalization != "head_xz_last_frame":
            raise MetadataError(f"unknown window canonicalization {self.canonicalization!r}")
        off = np.asarray(self.rest_offsets, dtype=np.float64)
        if off.shape != (NUM_JOINTS, 3) or not np.isfinite(off).all():
            raise MetadataError(f"rest_offsets must be finite 22x3, got shape {off.shape}")
        if np.abs(off).max() > MAX_REST_OFFSET:
            raise MetadataError(f"rest_offsets beyond {MAX_REST_OFFSET:g} m per bone (units "
                                "must be metres)")
        if not (_is_int(self.window) and 1 <= self.window <= MAX_WINDOW):
            raise MetadataError(f"bad window length {str(self.window)[:40]} (1 to {MAX_WINDOW})")
        lo, hi = FPS_RANGE
        if not (isinstance(self.fps, (int, float)) and not isinstance(self.fps, bool)
                and math.isfinite(self.fps) and lo <= self.fps <= hi):
            raise MetadataError(f"bad fps {str(self.fps)[:40]} (expected {lo:g} to {hi:g})")
        for name in ("input_name", "output_name"):
            if not 1 <= len(getattr(self, name)) <= 256:
                raise MetadataError(f"model metadata {name!r} must be 1 to 256 characters")

    @property
    def feature_shape(self) -> tuple[int, int, int]:
        """Shape of the network's feature window inside the graph (1, window, 54)."""
        return (1, int(self.window), FEATURE_DIM)

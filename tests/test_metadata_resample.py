"""Model metadata round trip and validation; pose-stream resampling."""

import numpy as np
import pytest
from bpg.runtime.metadata import MetadataError, ModelMetadata
from bpg.runtime.resample import TimestampError, interpolate_poses, resample_times
from bpg.runtime.rotations import axis_angle_to_quat, quat_to_axis_angle


def _meta(**kw):
    base = dict(config="edge", window=40, fps=30.0, rest_offsets=np.zeros((22, 3)).tolist())
    base.update(kw)
    return ModelMetadata(**base)


def test_metadata_round_trip():
    m = _meta(metrics={"mpjpe_cm": 5.0})
    props = m.to_props()
    assert all(isinstance(v, str) for v in props.values())
    assert ModelMetadata.from_props(props) == m


def test_metadata_rejects_mismatches():
    props = _meta().to_props()
    with pytest.raises(MetadataError, match="no bpg metadata"):
        ModelMetadata.from_props({})
    bad = dict(props)
    del bad["bpg.window"]
    with pytest.raises(MetadataError, match="bpg.window"):
        ModelMetadata.from_props(bad)
    for key, value, match in (("bpg.parents", "[0]", "skeleton"),
                              ("bpg.schema_version", "99", "schema"),
                              ("bpg.rest_offsets", "[[1, 2]]", "rest_offsets"),
                              ("bpg.metrics", "{not json", "JSON")):
        with pytest.raises(MetadataError, match=match):
            ModelMetadata.from_props(dict(props, **{key: value}))


def test_interpolate_poses_lerp_slerp_and_hold():
    t = np.array([0.0, 0.1, 0.25])
    pos = np.array([[0.0, 0, 0], [1.0, 0, 0], [1.0, 3.0, 0]])
    quat = axis_angle_to_quat(np.array([[0, 0, 0], [0, 0.2, 0], [0, 0.8, 0.0]]))
    p, q = interpolate_poses(t, pos, quat, np.array([-1.0, 0.05, 0.175, 9.0]))
    np.testing.assert_allclose(p, [[0, 0, 0], [0.5, 0, 0], [1, 1.5, 0], [1, 3, 0]], atol=1e-12)
    np.testing.assert_allclose(quat_to_axis_angle(q)[:, 1], [0, 0.1, 0.5, 0.8], atol=1e-12)


def test_timestamps_checked():
    with pytest.raises(TimestampError, match="strictly increase"):
        interpolate_poses(np.array([0.0, 0.1, 0.1]), np.zeros((3, 3)), None, np.array([0.0]))
    with pytest.raises(TimestampError, match="NaN"):
        interpolate_poses(np.array([0.0, np.nan]), np.zeros((2, 3)), None, np.array([0.0]))
    assert len(resample_times(0.0, 1.0, 30.0)) == 31


def test_metadata_wrong_types_are_metadata_errors():
    props = _meta().to_props()
    for key, value in (("bpg.window", '"forty"'), ("bpg.fps", '"x"'),
                       ("bpg.rest_offsets", '[["a", "b", "c"]]'), ("bpg.schema_version", "[]")):
        with pytest.raises(MetadataError):
            ModelMetadata.from_props(dict(props, **{key: value}))


def test_metadata_rejects_infinite_fps():
    with pytest.raises(MetadataError, match="fps"):
        ModelMetadata.from_props(dict(_meta().to_props(), **{"bpg.fps": "1e999"}))

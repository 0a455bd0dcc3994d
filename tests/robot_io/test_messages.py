"""The wire codec: exact round trips, typed errors, schemas Foxglove can read."""

from __future__ import annotations

import json

import numpy as np
import pytest

from robot_io.messages import (
    BY_KIND,
    MESSAGE_TYPES,
    WIRE_VERSION,
    ActionCommand,
    CameraImage,
    Heartbeat,
    MalformedMessage,
    Observation,
    PolicyWeights,
    TransitionBatch,
    WrongVersion,
    decode,
    encode,
    floats,
    json_schema,
)


def test_observation_round_trip_is_bit_exact():
    rng = np.random.default_rng(0)
    obs = rng.standard_normal(42).astype(np.float32) * np.float32(1e3)
    msg = Observation(episode=3, step=7, obs=floats(obs), reward=1.0, success=True)
    back = decode(Observation, encode(msg))
    assert back == msg
    assert back.obs_array().dtype == np.float32
    np.testing.assert_array_equal(back.obs_array(), obs)  # bit-identical, not approximately


def test_bytes_travel_as_base64():
    data = bytes(range(256)) * 3
    msg = PolicyWeights(version=4, config={"kind": "tanh_gaussian"}, data=data)
    wire = encode(msg)
    assert isinstance(json.loads(wire)["data"], str)
    assert decode(PolicyWeights, wire).data == data


@pytest.mark.parametrize(
    "payload,needle",
    [
        (b"\x00\xffnot json", "payload"),
        (b"[1, 2]", "payload"),
        (b'{"episode": 1, "step": "x", "obs": []}', "step"),
        (b'{"episode": 1, "step": 2}', "obs"),
        (b'{"episode": 1, "step": 2, "obs": [1.0], "surprise": 1}', "surprise"),
    ],
)
def test_malformed_payloads_raise_a_typed_error_naming_the_field(payload, needle):
    with pytest.raises(MalformedMessage, match=needle):
        decode(Observation, payload)


def test_wrong_version_is_its_own_error():
    wire = json.loads(encode(ActionCommand(episode=0, step=1, action=[0.0] * 7)))
    wire["v"] = WIRE_VERSION + 1
    with pytest.raises(WrongVersion, match="version"):
        decode(ActionCommand, json.dumps(wire).encode())
    wire["future_field"] = [1, 2, 3]  # a newer version with new fields: still WrongVersion
    with pytest.raises(WrongVersion):
        decode(ActionCommand, json.dumps(wire).encode())


def test_a_message_of_another_type_is_refused():
    hb = Heartbeat(role="robot", pid=1, state="running", period_s=0.5)
    with pytest.raises(MalformedMessage):
        decode(TransitionBatch, encode(hb))


def test_every_type_has_a_json_schema_with_header_fields():
    assert len(BY_KIND) == len(MESSAGE_TYPES)
    for cls in MESSAGE_TYPES:
        schema = json.loads(json_schema(cls))
        assert schema["type"] == "object"
        assert {"v", "seq", "stamp"} <= set(schema["properties"]), cls
        if cls is CameraImage:  # Foxglove's own schema name: its Image panel shows it
            assert schema["title"] == "foxglove.CompressedImage"
            assert {"timestamp", "frame_id", "format", "data"} <= set(schema["properties"])
        else:
            assert schema["title"] == f"hilserve.{cls.__name__}"

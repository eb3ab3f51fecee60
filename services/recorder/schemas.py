"""The channels of a recording and their schemas, each derived once from a declaration.

Wire messages are written as their JSON meaning (``Message.to_dict()``) with a JSON Schema made from the
message's own field declarations (proto/curvvae_proto/messages.py): the Python type of each field, and for
float arrays the rank their shape declares. JSON is what Foxglove reads without a plug-in, and it loses
nothing: ``from_dict`` of what is written gives back a message equal to the one received, which encodes to
the same msgpack bytes (floats are written in their shortest round-trip form), so no second channel of raw
bytes is needed for replay.

The 3D view uses Foxglove's well-known schemas (protobuf, from the foxglove-sdk package): the arm's link
frames (``foxglove.FrameTransforms``), its geometry, the planned and the executed fork-tip paths
(``foxglove.SceneUpdate``).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import typing
from typing import Any

import msgspec
import numpy as np
from curvvae_proto import messages as M
from curvvae_proto.codec import Message
from curvvae_proto.keys import Keys

__all__ = ["Channel", "COMMAND_FIELDS", "WIRE_CHANNELS", "DERIVED_CHANNELS", "QUERIED_CHANNELS", "json_schema",
           "command_schema", "channel_for_key", "topic_of", "foxglove_schema", "ROBOT_DESCRIPTION"]


def _array_type(rank: int) -> Any:
    t: Any = float
    for _ in range(rank):
        t = list[t]
    return t


def _field_type(cls: type[Message], f: dataclasses.Field, hint: Any) -> Any:
    """The JSON meaning's type of one field: the declared Python type, float arrays as nested lists."""
    if hint is np.ndarray:
        return _array_type(len(getattr(f.metadata["kind"], "shape", (None,))))
    if hint is bytes:
        return str  # base64 text in the meaning (codec Bytes)
    return hint


@functools.cache
def json_schema(cls: type[Message]) -> bytes:
    """The JSON Schema of ``cls.to_dict()``, built from the message's declarations (msgspec writes it)."""
    hints = typing.get_type_hints(cls)
    fields = []
    for f in dataclasses.fields(cls):
        tp = _field_type(cls, f, hints[f.name])
        fields.append((f.name, tp))
    struct = msgspec.defstruct(cls.__name__, fields, module=cls.__module__)
    schema = msgspec.json.schema(struct)
    body = schema["$defs"][cls.__name__]
    body["description"] = (cls.__doc__ or "").strip().splitlines()[0]
    return json.dumps(body, sort_keys=True).encode()


# What a command channel holds besides the parsed command: its bytes as they came (z_put's text, or msgpack
# in base64) and their Zenoh encoding, so replay can send exactly what was sent.
COMMAND_FIELDS = (("payload_text", str), ("payload_base64", str), ("encoding", str))


@functools.cache
def command_schema(cls: type[Message]) -> bytes:
    """A command channel's schema: the raw payload (COMMAND_FIELDS) and ``command``, the message it parses to."""
    inner = json.loads(json_schema(cls))
    props = {name: {"type": "string"} for name, _ in COMMAND_FIELDS}
    props["command"] = inner
    return json.dumps({"title": f"{cls.__name__}Put", "type": "object", "properties": props,
                       "required": [n for n, _ in COMMAND_FIELDS] + ["command"]}, sort_keys=True).encode()


@dataclasses.dataclass(frozen=True)
class Channel:
    topic: str  # Foxglove topic: "/" + the key without its prefix
    schema_name: str
    schema_encoding: str  # "jsonschema" or "protobuf"
    message_encoding: str  # "json" or "protobuf"
    message: type[Message] | None = None  # the wire message it holds (None: a derived channel)

    @property
    def schema(self) -> bytes:
        if self.schema_encoding == "protobuf":
            return foxglove_schema(self.schema_name).data
        if self.topic in ("/fork/latent", "/fork/baseline"):
            return command_schema(self.message)
        if self.message is not None:
            return json_schema(self.message)
        return _DERIVED_JSON[self.schema_name]


def _wire(topic: str, cls: type[Message]) -> Channel:
    return Channel(topic, f"curvvae.{cls.__name__}", "jsonschema", "json", cls)


# every key of the wire contract that carries samples (puts), by its key relative to the prefix
WIRE_CHANNELS: dict[str, Channel] = {
    "fork/latent": Channel("/fork/latent", "curvvae.LatentCommandPut", "jsonschema", "json", M.LatentCommand),
    "fork/baseline": Channel("/fork/baseline", "curvvae.BaselineCommandPut", "jsonschema", "json", M.BaselineCommand),
    "controller/trajectory": _wire("/controller/trajectory", M.JointTrajectory),
    "controller/hold": _wire("/controller/hold", M.HoldCommand),
    "controller/state": _wire("/controller/state", M.ControllerState),
    "robot/effort": _wire("/robot/effort", M.RobotEffort),
    "robot/state": _wire("/robot/state", M.RobotState),
    "trials/prompt": _wire("/trials/prompt", M.TrialPrompt),
    "trials/answer": _wire("/trials/answer", M.TrialAnswer),
    "events": _wire("/events", M.Event),  # one channel per service: /events/<service>
}

# what the recorder asks for once an execution's hold ends (queries: a subscriber never sees their replies)
QUERIED_CHANNELS: dict[str, Channel] = {
    "model/info": _wire("/model/info", M.ModelInfo),
    "model/trajectory": _wire("/model/trajectory", M.TrajectoryReply),
    "planner/plan": _wire("/planner/plan", M.PlanReply),
}

ROBOT_DESCRIPTION = "curvvae.RobotDescription"
_DERIVED_JSON = {ROBOT_DESCRIPTION: json.dumps({
    "title": "RobotDescription", "type": "object", "description": "the arm's URDF (the Foxglove 3D panel's URDF "
    "layer reads it from this topic)", "properties": {"data": {"type": "string"}}, "required": ["data"]}).encode()}

DERIVED_CHANNELS: dict[str, Channel] = {
    "frames": Channel("/tf", "foxglove.FrameTransforms", "protobuf", "protobuf"),
    "scene": Channel("/scene", "foxglove.SceneUpdate", "protobuf", "protobuf"),
    "robot_description": Channel("/robot_description", ROBOT_DESCRIPTION, "jsonschema", "json"),
}


@functools.cache
def foxglove_schema(name: str):
    """A Foxglove well-known schema (name, encoding, data) from foxglove-sdk."""
    import foxglove.messages as fm

    return getattr(fm, name.removeprefix("foxglove.")).get_schema()


def topic_of(keys: Keys, key: str) -> str | None:
    """The key relative to the prefix (``robot/state``; ``events/<service>``), or None outside the contract."""
    if key in (keys.fork_latent, keys.fork_baseline):
        return key
    head = keys.prefix + "/"
    return key[len(head):] if key.startswith(head) else None


def channel_for_key(rel: str) -> Channel | None:
    """The channel of a key relative to the prefix; events get one channel per service."""
    if rel.startswith("events/"):
        return dataclasses.replace(WIRE_CHANNELS["events"], topic="/" + rel)
    return WIRE_CHANNELS.get(rel)

"""Message encoding of the live stream: the seam where the log's encoding plugs in.

The live stream speaks the schemas of the log. :class:`JsonEncoder` (today's) encodes with the
JSON Schemas of :mod:`ncic.record.schemas` and splits a per-tick row with
:func:`ncic.record.layout.tick_messages`, exactly as the recorder does, so a live message and
the logged message of the same tick are the same JSON document.

A binary log encoding (ros2msg/CDR, protobuf) plugs in by providing an object with the same
three methods (:class:`LiveEncoder`) and passing it as ``LiveStream(encoder=...)``:

* ``channels(topics)`` — one :class:`ChannelSpec` per topic (message encoding, schema name,
  schema encoding, schema bytes), advertised to clients as given;
* ``encode(topic, t, msg)`` — one message pushed as a dict (``/tf``, ``/scene``, the per-topic
  pushes of today's runner) to bytes;
* ``encode_tick(layout, row, sphere_names, radii)`` — one per-tick row to
  ``[(topic, bytes), ...]``.

All three run on the live stream's own thread, never on the control thread.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from ncic.record.layout import TickLayout, tick_messages
from ncic.record.schemas import TOPIC_SCHEMAS, schema_name

#: the robot description channel: Foxglove's 3-D panel loads the URDF in the ``data`` field of
#: the latest message on ``/robot_description`` (any schema), as ROS's std_msgs/String has it
ROBOT_DESCRIPTION = "/robot_description"
ROBOT_DESCRIPTION_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "ncic.RobotDescription",
    "type": "object",
    "properties": {"data": {"type": "string", "description": "URDF XML"}},
    "required": ["data"],
}


@dataclass(frozen=True)
class ChannelSpec:
    """What a channel advertises: topic, message encoding and its schema."""

    topic: str
    message_encoding: str
    schema_name: str
    schema_encoding: str
    schema: bytes


class LiveEncoder(Protocol):
    def channels(self, topics: list[str]) -> list[ChannelSpec]: ...

    def encode(self, topic: str, t: float, msg: dict) -> bytes: ...

    def encode_tick(self, layout: TickLayout, row: np.ndarray, sphere_names: list[str],
                    radii: np.ndarray) -> list[tuple[str, bytes]]: ...


def _default(o):
    """numpy values that slipped into a message (the recorder turns them into lists too)."""
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"cannot encode a {type(o).__name__}")


class JsonEncoder:
    """JSON messages with the log's JSON Schemas (``message_encoding = "json"``)."""

    message_encoding = "json"

    def __init__(self, schemas: dict[str, dict] | None = None) -> None:
        self.schemas = dict(TOPIC_SCHEMAS if schemas is None else schemas)
        self.schemas.setdefault(ROBOT_DESCRIPTION, ROBOT_DESCRIPTION_SCHEMA)
        # compact separators: the same values, fewer bytes on the wire
        self._dumps = json.JSONEncoder(separators=(",", ":"), default=_default).encode

    def channels(self, topics: list[str]) -> list[ChannelSpec]:
        out = []
        for topic in topics:
            s = self.schemas[topic]
            out.append(ChannelSpec(topic, "json", schema_name(topic, s), "jsonschema", json.dumps(s).encode()))
        return out

    def encode(self, topic: str, t: float, msg: dict) -> bytes:
        return self._dumps(msg).encode()

    def encode_tick(self, layout: TickLayout, row: np.ndarray, sphere_names: list[str],
                    radii: np.ndarray) -> list[tuple[str, bytes]]:
        return [(topic, self._dumps(m).encode()) for topic, m in tick_messages(layout, row, sphere_names, radii)]


class LogEncoder(JsonEncoder):
    """The log's own encoding (the default): the per-tick topics as CDR with the log's ros2msg
    schemas (:mod:`ncic.record.tickcodec`, the same bytes the recorder writes for a row), the
    others (``/tf``, ``/scene``, ``/events``, ``/robot_description``) as JSON with their JSON
    Schemas — exactly the channels of the MCAP file."""

    def __init__(self, schemas: dict[str, dict] | None = None) -> None:
        super().__init__(schemas)
        self._codecs: dict[str, object] = {}
        self._codec_key = None

    def channels(self, topics: list[str]) -> list[ChannelSpec]:
        from ncic.record.schemas import ROS2MSG

        out = []
        for topic in topics:
            if topic in ROS2MSG:
                name, text = ROS2MSG[topic]
                out.append(ChannelSpec(topic, "cdr", name, "ros2msg", text.encode()))
            else:
                out.extend(super().channels([topic]))
        return out

    def bind_layout(self, layout: TickLayout, sphere_names: list[str], radii: np.ndarray) -> None:
        """Build the run's per-tick codecs (before any message of those topics is encoded)."""
        self._codecs_for(layout, sphere_names, radii)

    def _codecs_for(self, layout: TickLayout, sphere_names: list[str], radii: np.ndarray) -> dict:
        key = (layout, tuple(sphere_names))
        if key != self._codec_key:
            from ncic.record.tickcodec import topic_codecs

            self._codecs = {c.topic: c for c in topic_codecs(layout, list(sphere_names), radii)}
            self._codec_key = key
        return self._codecs

    def encode(self, topic: str, t: float, msg: dict) -> bytes:
        codec = self._codecs.get(topic)
        if codec is not None:  # a per-tick topic pushed as a dict (safe-stop ticks)
            return codec.encode_dict(msg)
        return super().encode(topic, t, msg)

    def encode_tick(self, layout: TickLayout, row: np.ndarray, sphere_names: list[str],
                    radii: np.ndarray) -> list[tuple[str, bytes]]:
        codecs = self._codecs_for(layout, sphere_names, radii)
        return [(topic, c.encode(row)) for topic, c in codecs.items()]

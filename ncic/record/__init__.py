"""MCAP recording off the control hot path (DESIGN.md "Log"; issue 6).

>>> rec = Recorder(path, metadata={"ncic": {...}}, attachments=[("robot.urdf", "application/xml", b)])
>>> h = rec.add_topic("/joint_state", TOPIC_SCHEMAS["/joint_state"])
>>> rec.push(h, t, {"t": t, "position": q, ...})     # never blocks
>>> rec.event(t, "start", "scenario started")
>>> stats = rec.close()
"""

from .recorder import Recorder, snapshot
from .schemas import TOPIC_SCHEMAS, frame_transforms, scene_update
from .writer import RecorderStats

__all__ = ["Recorder", "RecorderStats", "TOPIC_SCHEMAS", "frame_transforms", "scene_update", "snapshot"]

"""MCAP recording off the control hot path (README "Log (MCAP)").

>>> rec = Recorder(path, metadata={"ncic": {...}}, attachments=[("robot.urdf", "application/xml", b)])
>>> rec.add_tick_layout(TickLayout(m, k, p), sphere_names, radii)   # the per-tick topics, CDR
>>> rec.push_tick(row)                               # one float64 row per tick; never blocks
>>> tf = rec.add_topic("/tf", TOPIC_SCHEMAS["/tf"])  # a JSON topic
>>> rec.push(tf, t, frame_transforms(t, frames))     # never blocks
>>> rec.event(t, "start", "scenario started")
>>> stats = rec.close()
"""

from .layout import TickLayout
from .recorder import Recorder, snapshot
from .schemas import ROS2MSG, TOPIC_SCHEMAS, frame_transforms, scene_update
from .writer import RecorderStats

__all__ = ["ROS2MSG", "Recorder", "RecorderStats", "TOPIC_SCHEMAS", "TickLayout", "frame_transforms", "scene_update",
           "snapshot"]

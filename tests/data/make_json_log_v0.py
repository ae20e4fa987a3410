"""Wrote tests/data/json_log_v0.mcap with the recorder of commit 645b4d2 (every topic JSON, mcap.writer.Writer):

    git archive 645b4d2 ncic | tar -x -C /tmp/old && PYTHONPATH=/tmp/old python tests/data/make_json_log_v0.py OUT
"""
import math
import sys

from ncic.record import TOPIC_SCHEMAS, Recorder, frame_transforms

out = sys.argv[1]
rec = Recorder(out, {"ncic": {"version": "0.1.0", "config": "name: v0\n", "urdf_sha256": "0" * 64}},
               [("robot.urdf", "application/xml", b"<robot name='v0'/>")], mode="inline")
tops = ["/joint_state", "/end_effector", "/objects", "/virtual_spheres", "/contact", "/loop", "/tf"]
h = {tp: rec.add_topic(tp, TOPIC_SCHEMAS[tp]) for tp in tops}
rec.event(0.0, "start", "v0 log")
for k in range(300):
    t = k * 1e-3
    q = [math.sin(t * (j + 1)) for j in range(4)]
    rec.push(h["/joint_state"], t, {"t": t, "position": q, "velocity": [2 * x for x in q], "acceleration": [0.0] * 4,
                                    "torque": [k * 0.01 * (j + 1) for j in range(4)], "saturated": [k == 150] + [False] * 3})
    rec.push(h["/end_effector"], t, {"t": t, "position": [0.5, t, 0.0], "desired": [0.5, 0.0, 0.0], "velocity": [0.0, 1.0, 0.0]})
    rec.push(h["/objects"], t, {"t": t, "positions": [[1.0 - t, 0.4, 0.0]], "valid": [True], "stamp": t})
    rec.push(h["/virtual_spheres"], t, {"t": t, "spheres": [
        {"name": "ee", "center": [0.5, t, 0.0], "radius": 0.1, "force": [0.0, -k * 0.1, 0.0], "active": k >= 100}]})
    rec.push(h["/contact"], t, {"t": t, "force": [0.0, 0.0, 0.0]})
    rec.push(h["/loop"], t, {"t": t, "period": 1e-3, "compute": 5e-5, "overrun": False})
    if k % 33 == 0:
        rec.push(h["/tf"], t, frame_transforms(t, [("world", "ee", [0.5, t, 0.0], [0, 0, 0, 1])]))
rec.event(0.299, "stop", "done")
print(rec.close())

"""/tf's body poses, compiled (ncic.frames.BodyPoses), are Pinocchio's frame placements.

``updateFramePlacements`` + ``Quaternion(rotation)`` per body frame is the reference
(``RobotModel.link_frames``); the compiled poses compose the same joint placements with the
same quaternion construction, so they agree to rounding — on this machine bit for bit — at
random states of the planar arm and the Panda, with every branch of the quaternion construction
(trace > 0 and each largest-diagonal case) exercised by the Panda's rotations.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
import yaml

from ncic.config import parse
from ncic.frames import BodyPoses
from ncic.runner import Session


@pytest.mark.parametrize("cfg", ["config/paper/fig11a_alpha1.yaml", "config/panda_demo.yaml"])
def test_body_poses_are_pinocchios_frame_placements(cfg):
    s = Session(parse(yaml.safe_load(open(cfg))), progress=False, record=False, fast=True, duration=0.01)
    model = s.controller.model
    kern = s.controller._tk
    poses = BodyPoses(model.model, kern.addr[5])
    branches = set()
    for _ in range(200):
        q = pin.randomConfiguration(model.model, -np.pi * np.ones(model.m), np.pi * np.ones(model.m))
        pin.forwardKinematics(model.model, model.data, q)  # the joint placements the kernel reads
        got = poses()
        ref = model.link_frames()
        assert [g[1] for g in got] == [r[0] for r in ref]
        for (_w, _name, p, quat), (_n, p_ref, quat_ref) in zip(got, ref):
            np.testing.assert_allclose(p, p_ref, rtol=0, atol=1e-15)
            np.testing.assert_allclose(quat, quat_ref, rtol=0, atol=4e-16)
            assert abs(np.linalg.norm(quat) - 1.0) < 1e-15
        for _n, _p, quat_ref in ref:
            R = pin.Quaternion(quat_ref).toRotationMatrix()
            branches.add(-1 if np.trace(R) > 0 else int(np.argmax(np.diag(R))))
    if "panda" in cfg:
        assert branches == {-1, 0, 1, 2}

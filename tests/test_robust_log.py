"""The robust law's /robust topic: X_v, e = X − X_v and E_V, consistent with /end_effector."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ncic.cli import main
from ncic.logs import scan

CFG = Path(__file__).resolve().parents[1] / "config" / "paper" / "fig17_step_Bo.yaml"


def test_robust_topic_is_consistent_with_the_end_effector(tmp_path):
    out = tmp_path / "f17.mcap"
    assert main(["run", str(CFG), "--fast", "--quiet", "--duration", "1.0", "--out", str(out)]) == 0
    s = scan(out)
    ee = {round(m["t"], 6): m for _t, _ns, m in s.decoded("/end_effector")}
    rob = [m for _t, _ns, m in s.decoded("/robust")]
    assert len(rob) == 1000 and len(ee) == 1000
    err = []
    for m in rob:
        x = np.asarray(ee[round(m["t"], 6)]["position"])
        # held between the 2.6 ms control ticks, like /end_effector: e = X − X_v at the same tick
        np.testing.assert_allclose(np.asarray(m["ideal"]) + np.asarray(m["error"]), x, atol=1e-12)
        err.append(np.linalg.norm(m["error"]))
    assert max(err) < 4e-3  # the paper's bound on |X − X_v| (Sec. V), 15 % model error
    assert max(np.linalg.norm(m["correction"]) for m in rob) > 0.1  # E_V acts (N)

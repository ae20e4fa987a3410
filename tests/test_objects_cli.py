"""``ncic sensors check`` against a sender on 127.0.0.1 and ``ncic sensors calibrate-plane``."""

from __future__ import annotations

import socket
import time

import numpy as np
import yaml

from hal.objects.sender import ObjectSender, SenderConfig, cosine_motion
from ncic.cli import main


def _port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


def _config(tmp_path, source) -> str:
    p = tmp_path / "c.yaml"
    p.write_text(yaml.safe_dump({
        "robot": {"name": "dd3"}, "controller": {"acceleration": "measured", "estimator": {"objects": "kalman"}},
        "objects": {"source": source}}))
    return str(p)


def test_sensors_check_prints_rate_latency_dropouts_and_positions(tmp_path, capsys):
    port = _port()
    cfg = _config(tmp_path, {"kind": "udp", "port": port, "points": ["led"], "clock_offset_s": 0.0})
    snd = ObjectSender(SenderConfig(port=port, rate_hz=100, latency_s=0.01, loss=0.1, seed=2),
                       cosine_motion([0.5, 0.1, 0.0], [0.0, 0.0, 0.0], 4.0), epoch=time.time()).start()
    try:
        assert main(["sensors", "check", cfg, "--seconds", "1.2"]) == 0
    finally:
        snd.stop()
    out = capsys.readouterr().out
    assert "udp 127.0.0.1" in out and "led (0.5000, 0.1000, 0.0000)" in out
    frames = int(out.split("frames")[1].split()[0])
    assert 60 < frames <= 121  # 100 Hz for 1.2 s, 10 % lost
    p50 = float(out.split("latency     p50 ")[1].split()[0])
    assert 9.5 < p50 < 60.0  # ms: the 10 ms the sender waits, plus scheduling on a loaded machine
    lost = int(out.split("lost ")[1].split(",")[0])
    assert lost >= 3


def test_sensors_check_without_frames_exits_1_and_bad_config_exits_2(tmp_path, capsys):
    cfg = _config(tmp_path, {"kind": "udp", "port": _port(), "points": ["led"]})
    assert main(["sensors", "check", cfg, "--seconds", "0.3"]) == 1
    bad = _config(tmp_path, {"kind": "udp", "port": 0, "points": ["led"]})
    assert main(["sensors", "check", bad]) == 2
    assert capsys.readouterr().err.strip().endswith("objects.source.port: must be >= 1")


def test_calibrate_plane_prints_the_homography_and_its_error(tmp_path, capsys):
    H = np.array([[400.0, 30.0, 50.0], [-20.0, -380.0, 300.0], [0.1, 0.2, 1.0]])
    rng = np.random.default_rng(0)
    world = [(x, y) for x in (0.0, 0.4, 0.8) for y in (-0.3, 0.0, 0.3)]
    corr = []
    for w in world:
        p = H @ [w[0], w[1], 1.0]
        corr.append({"pixel": (p[:2] / p[2] + rng.normal(0, 0.3, 2)).tolist(), "world": list(w)})
    f = tmp_path / "plane.yaml"
    f.write_text(yaml.safe_dump({"correspondences": corr}))
    assert main(["sensors", "calibrate-plane", str(f)]) == 0
    out = capsys.readouterr().out
    rms_px = float(out.split("mm); RMS ")[1].split()[0])
    assert 0.05 < rms_px < 0.6  # the 0.3 px noise the correspondences carry
    f.write_text(yaml.safe_dump({"correspondences": corr[:3]}))
    assert main(["sensors", "calibrate-plane", str(f)]) == 2
    assert "correspondences: need at least 4" in capsys.readouterr().err


def test_hardware_templates_validate(capsys):
    from pathlib import Path

    root = Path(__file__).resolve().parents[1] / "config/hardware"
    udp = str(root / "mit_dd3_udp.yaml")
    sets = ["--set", "backend.simulate=true", "--set", "backend.buses[0].interface=virtual",
            "--set", "backend.buses[1].interface=virtual", "--set", f"objects.source.port={_port()}",
            "--set", "objects.source.host=127.0.0.1"]
    assert main(["check", udp, *sets]) == 0
    assert "# objects source\n  udp 127.0.0.1:" in capsys.readouterr().out
    # real drives (simulate: false): a live source is accepted without simulated objects
    assert main(["check", udp, *sets[6:]]) == 0
    assert "# objects source\n  udp 127.0.0.1:" in capsys.readouterr().out
    assert main(["sensors", "calibrate-plane", str(root / "mit_dd3_camera.yaml")]) == 0
    rms_mm = float(capsys.readouterr().out.split("reprojection error  RMS ")[1].split()[0])
    assert rms_mm < 1.0


def test_object_sender_tool_as_a_process():
    """tools/object_sender.py in its own process, JSON at 100 Hz for 0.5 s, into a udp source."""
    import subprocess
    import sys
    from pathlib import Path

    from hal.objects.config import UdpSourceCfg
    from hal.objects.udp import UdpSource

    src = UdpSource(UdpSourceCfg.model_validate({"kind": "udp", "port": _port(), "points": ["led"]}))
    src.configure()
    src.activate()
    try:
        tool = Path(__file__).resolve().parents[1] / "tools/object_sender.py"
        r = subprocess.run([sys.executable, str(tool), "--port", str(src.address[1]), "--format", "json",
                            "--duration", "0.5", "--names", "led", "--start-in", "0.2"],
                           capture_output=True, text=True, timeout=30)
        assert r.returncode == 0, r.stderr
        assert "sent 50" in r.stderr
        t_end = time.monotonic() + 2.0
        while src.counts["received"] < 50 and time.monotonic() < t_end:
            time.sleep(0.01)
        assert src.counts["accepted"] == 50 and src.counts["lost"] == 0
        p = src.read(0.0).positions[0]
        assert abs(p[1] - 0.11720439) < 1e-9 and 0.17 < p[0] < 0.78  # the Fig. 21 sweep
    finally:
        src.close()

"""config/foxglove_layout.json (issue 13, item 3): every panel reads a topic that the log and the
live stream carry (or a user script's output), and the layout's user scripts compute what they
claim — |X − X_d| and each sphere's surface distance to the nearest object — on a real log.

The user scripts are TypeScript run by the Foxglove app. Here they run under node (skipped if
absent) after their type annotations are stripped: they are written in a plain subset
(``type`` lines, ``name: Type`` annotations, ``as Type`` casts) so that stripping is a few
regular expressions.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from ncic.cli import main
from ncic.logs.reader import scan
from ncic.record import TOPIC_SCHEMAS

ROOT = Path(__file__).resolve().parents[1]
LAYOUT = json.loads((ROOT / "config" / "foxglove_layout.json").read_text())
SCRIPTS = {v["name"]: v["sourceCode"] for v in LAYOUT["userNodes"].values()}
NODE = shutil.which("node")


def _script_io(src: str) -> tuple[list[str], str]:
    inputs = json.loads(re.search(r"export const inputs = (\[.*?\]);", src).group(1))
    output = re.search(r'export const output = "([^"]+)";', src).group(1)
    return inputs, output


def _panels(node) -> list[str]:
    if isinstance(node, str):
        return [node]
    return _panels(node["first"]) + _panels(node["second"])


def test_layout_reads_only_topics_that_exist():
    streamed = set(TOPIC_SCHEMAS) | {"/robot_description"}
    outputs = set()
    for src in SCRIPTS.values():
        inputs, output = _script_io(src)
        assert set(inputs) <= streamed
        assert output.startswith("/studio_script/")
        outputs.add(output)
    panels = _panels(LAYOUT["layout"])
    assert panels[0].startswith("3D!")  # the 3-D view opens first (left)
    assert set(panels) == set(LAYOUT["configById"])
    kinds = {p.split("!")[0] for p in panels}
    assert {"3D", "Plot", "Log"} <= kinds
    for pid in panels:
        cfg = LAYOUT["configById"][pid]
        for path in cfg.get("paths", []):
            topic = re.match(r"(/[\w/]+)", path["value"]).group(1)
            assert topic in streamed | outputs, path["value"]
        if "topicToRender" in cfg:
            assert cfg["topicToRender"] in outputs
    three = LAYOUT["configById"][panels[0]]
    assert {"/tf", "/scene", "/robot_description"} <= set(three["topics"])
    plotted = " ".join(p["value"] for c in LAYOUT["configById"].values() for p in c.get("paths", []))
    for what in ("ee_error.error", ".force", ".distance"):
        assert what in plotted


def _strip_types(src: str) -> str:
    out = []
    for line in src.splitlines():
        if re.match(r"\s*(import|type)\b", line):
            continue
        line = re.sub(r"\b(let|const)\s+(\w+)\s*:\s*[^=]+=", r"\1 \2 =", line)
        m = re.match(r"(.*function \w+)\((.*)\)\s*:\s*[^{]+\{\s*$", line)
        if m:
            params = re.sub(r"(\w+)\s*:\s*[^,]+", r"\1", m.group(2))
            line = f"{m.group(1)}({params}) {{"
        line = re.sub(r" as [A-Z]\w*", "", line)
        out.append(line)
    return "\n".join(out)


def _run_script(src: str, events: list[dict], tmp: Path) -> list:
    (tmp / "script.mjs").write_text(_strip_types(src))
    (tmp / "events.json").write_text(json.dumps(events))
    (tmp / "run.mjs").write_text(
        'import { readFileSync } from "fs";\n'
        'import script from "./script.mjs";\n'
        'const evs = JSON.parse(readFileSync(process.argv[2], "utf8"));\n'
        'console.log(JSON.stringify(evs.map((e) => script(e) ?? null)));\n')
    r = subprocess.run([NODE, str(tmp / "run.mjs"), str(tmp / "events.json")], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


@pytest.fixture(scope="module")
def log(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("layout") / "run.mcap"
    assert main(["run", str(ROOT / "config" / "demo.yaml"), "--fast", "--quiet", "--duration", "0.4", "--out", str(out),
                 "--set", "objects[0].motion={kind: linear, start: [0.0, 0.40, 0], velocity: [0.35, 0, 0]}"]) == 0
    return out


def _events(path: Path, topics: list[str]) -> list[dict]:
    evs = []
    for topic, ns, m in scan(path).decoded():
        if topic in topics:
            evs.append({"topic": topic, "receiveTime": {"sec": ns // 10**9, "nsec": ns % 10**9}, "message": m})
    return evs


@pytest.mark.skipif(NODE is None, reason="node is not installed")
def test_ee_error_script_is_the_norm_of_x_minus_xd(log, tmp_path):
    src = SCRIPTS["ncic |X - X_d|"]
    evs = _events(log, _script_io(src)[0])
    out = _run_script(src, evs, tmp_path)
    X = np.array([e["message"]["position"] for e in evs])
    Xd = np.array([e["message"]["desired"] for e in evs])
    err = np.array([o["error"] for o in out])
    np.testing.assert_allclose(err, np.linalg.norm(X - Xd, axis=1), rtol=1e-12, atol=1e-18)
    assert len(out) == len(evs) > 100


@pytest.mark.skipif(NODE is None, reason="node is not installed")
def test_sphere_script_distance_matches_the_controllers_activity(log, tmp_path):
    """distance_i = min_j |X_j − c_i| − r_i over the tick's valid object points; its sign is
    the controller's own ``active`` flag (an object inside the sphere, eq. 11)."""
    src = SCRIPTS["ncic sphere force and distance"]
    evs = _events(log, _script_io(src)[0])
    out = _run_script(src, evs, tmp_path)
    n_active = checked = 0
    objects = None
    for e, o in zip(evs, out):
        m = e["message"]
        if e["topic"] == "/objects":
            assert o is None
            objects = np.array(m["positions"], dtype=float).reshape(-1, 3)[np.array(m["valid"], dtype=bool)]
            continue
        assert o["t"] == m["t"]
        for s, so in zip(m["spheres"], o["spheres"]):
            c, r = np.array(s["center"]), s["radius"]
            d = float(np.min(np.linalg.norm(objects - c, axis=1)) - r)
            assert so["distance"] == pytest.approx(d, rel=1e-12, abs=1e-15)
            assert so["force"] == pytest.approx(float(np.linalg.norm(s["force"])), rel=1e-12, abs=1e-15)
            if abs(d) > 1e-9:
                assert (d < 0) == s["active"]
                checked += 1
            n_active += s["active"]
        assert o["nearest"] == pytest.approx(min(x["distance"] for x in o["spheres"]), abs=1e-15)
    assert n_active > 0 and checked > 100


@pytest.mark.skipif(NODE is None, reason="node is not installed")
def test_event_script_makes_log_messages(log, tmp_path):
    src = SCRIPTS["ncic event log"]
    evs = _events(log, ["/events"])
    out = _run_script(src, evs, tmp_path)
    kinds = [e["message"]["kind"] for e in evs]
    assert kinds[0] == "start" and kinds[-1] == "stop"
    for e, o in zip(evs, out):
        assert o["timestamp"] == e["receiveTime"] and o["name"] == "ncic"
        assert o["message"].startswith(f"{e['message']['kind']}: {e['message']['reason']}")
        # foxglove.Log levels: 2 INFO, 3 WARNING, 4 ERROR
        want = {"fault": 4, "singularity": 3, "recorder_drop": 3, "disabled": 3}.get(e["message"]["kind"], 2)
        assert o["level"] == want

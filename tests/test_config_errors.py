"""Bad input is refused before anything moves (issue 4, items 6 and 8).

Every file in ``tests/bad_configs/`` is a valid config with one thing wrong; its first line is
``# expect: <text>`` (a substring of the error: the key path, or the file) and optional
``# set: KEY=VALUE`` lines are passed as ``--set``. ``ncic run`` and ``ncic check`` must exit 2
with exactly one line on stderr containing the expected text, the backend must never be
activated and no MCAP file may appear.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from hal.base import Backend
from ncic.cli import main
from ncic.config import ConfigError, apply_set, load_config

HERE = Path(__file__).resolve().parent
CORPUS = HERE / "bad_configs"
GOOD = CORPUS / "assets" / "good.yaml"
FILES = sorted(CORPUS.glob("*.yaml"))


def _header(path: Path) -> tuple[str, list[str]]:
    lines = path.read_text().splitlines()
    assert lines and lines[0].startswith("# expect: "), f"{path.name}: first line must be '# expect: ...'"
    expect = lines[0].removeprefix("# expect: ").strip()
    sets = [ln.removeprefix("# set: ").strip() for ln in lines if ln.startswith("# set: ")]
    return expect, sets


@pytest.fixture
def activations(monkeypatch, tmp_path):
    """Count Backend.activate() calls (nothing may move) and run from an empty directory, so
    that a default ``runs/<name>.mcap`` would show up there."""
    calls: list[str] = []
    real = Backend.activate

    def spy(self):
        calls.append(type(self).__name__)
        return real(self)

    monkeypatch.setattr(Backend, "activate", spy)
    monkeypatch.chdir(tmp_path)
    return calls


def _mcaps(root: Path) -> list[Path]:
    return sorted(root.rglob("*.mcap"))


def test_corpus_is_large_enough():
    assert len(FILES) >= 25
    for f in FILES:
        _header(f)


@pytest.mark.parametrize("command", ["run", "check"])
@pytest.mark.parametrize("path", FILES, ids=[f.stem for f in FILES])
def test_bad_config_refused(path: Path, command: str, capsys, activations, tmp_path):
    expect, sets = _header(path)
    argv = [command, str(path)] + [a for s in sets for a in ("--set", s)]
    if command == "run":
        argv += ["--fast", "--quiet", "--out", str(tmp_path / "out.mcap")]
    rc = main(argv)
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert rc == 2, err
    assert len(lines) == 1, f"expected one stderr line, got {lines}"
    assert lines[0].startswith("ncic: ")
    assert expect in lines[0], f"{expect!r} not in {lines[0]!r}"
    assert activations == [], "the backend was activated for a bad config"
    assert _mcaps(tmp_path) == [], "an MCAP file was created for a bad config"


def test_good_config_runs_and_records(capsys, activations, tmp_path):
    """The control: the corpus's base config itself runs, activates once and records, so the
    assertions above can fail."""
    out = tmp_path / "good.mcap"
    rc = main(["run", str(GOOD), "--fast", "--quiet", "--out", str(out)])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    assert activations == ["SimBackend"]
    assert out.is_file() and out.stat().st_size > 0
    assert main(["check", str(GOOD)]) == 0


def test_subprocess_smoke(tmp_path):
    """The installed entry point: exit code 2, one stderr line, nothing recorded."""
    exe = Path(sys.executable).with_name("ncic")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "ncic"]
    bad = CORPUS / "sphere_link_missing.yaml"
    p = subprocess.run(cmd + ["run", str(bad), "--fast", "--out", str(tmp_path / "x.mcap")],
                       capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert p.returncode == 2, p.stderr
    assert p.stderr.strip().splitlines() == [p.stderr.strip()]
    assert "controller.spheres[1].at" in p.stderr
    assert "Traceback" not in p.stderr
    assert _mcaps(tmp_path) == []


def test_missing_file_names_the_file(capsys, activations, tmp_path):
    rc = main(["check", str(tmp_path / "nope.yaml")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "nope.yaml: config file not found" in err[0]


def test_bad_duration_argument(capsys, activations):
    rc = main(["run", str(GOOD), "--duration", "-1"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and err == ["ncic: --duration: must be > 0"]
    assert activations == []


def test_unwritable_output_is_a_config_error(capsys, activations, tmp_path):
    """--out below a regular file cannot be created: exit 2 before the backend is enabled."""
    blocker = tmp_path / "file"
    blocker.write_text("x")
    rc = main(["run", str(GOOD), "--fast", "--quiet", "--out", str(blocker / "sub" / "x.mcap")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith("ncic: record.path: cannot write")
    assert activations == []


# --- apply_set and the pydantic error mapping, directly ------------------------------------
def test_apply_set_builds_nested_paths_and_lists():
    raw = {"controller": {"spheres": [{"name": "a"}]}}
    apply_set(raw, "controller.spheres[0].Ko=[200, 100]")
    apply_set(raw, "controller.spheres[1]={name: b, radius: 0.1}")  # appending at len() is allowed
    apply_set(raw, "loop.rate_hz=500")
    assert raw["controller"]["spheres"][0]["Ko"] == [200, 100]
    assert raw["controller"]["spheres"][1] == {"name": "b", "radius": 0.1}
    assert raw["loop"] == {"rate_hz": 500}


@pytest.mark.parametrize("assignment, expect", [
    ("novalue", "expected KEY.PATH[INDEX]=VALUE"),
    ("a.b[x]=1", "expected KEY.PATH[INDEX]=VALUE"),
    ("controller.Me={a: [1}", "value is not valid YAML"),
    ("controller.spheres[2]=1", "index [2] out of range"),
    ("name.x=1", "not a mapping"),
])
def test_apply_set_errors(assignment, expect):
    raw = {"name": "run", "controller": {"spheres": []}}
    with pytest.raises(ConfigError) as e:
        apply_set(raw, assignment)
    assert str(e.value).startswith("--set ") and expect in str(e.value)
    assert "\n" not in str(e.value)


def test_load_config_with_sets_validates_the_result(tmp_path):
    cfg, _ = load_config(GOOD, ["controller.spheres[0].radius=0.25", "loop.rate_hz=200"])
    assert cfg.controller.spheres[0].radius == 0.25 and cfg.loop.rate_hz == 200
    with pytest.raises(ConfigError, match=r"^loop\.rate_hz: must be >= 1"):
        load_config(GOOD, ["loop.rate_hz=0"])


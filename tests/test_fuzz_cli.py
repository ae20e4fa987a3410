"""The command line as a door for hostile input (issue 14, item 3): ``--set`` paths and values,
``--duration``, ``--out``, and the config file itself (a directory, binary bytes, random text,
a 50 MB file, a YAML alias bomb, deep nesting) and the URDF it names (a device, a directory,
a 100 MB file, binary bytes).

Property: ``ncic check``/``ncic run`` exit 0, or exit 2 with one stderr line naming where
(``--set …``, ``--duration``, ``--out``/``record.path``, the file, or a key path); never a
traceback, in bounded time (in-process calls) and memory (the subprocess checks measure the
child's peak RSS). Hypothesis runs derandomized, no deadline, no example database.
"""

from __future__ import annotations

import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from fuzz_support import COUNTS, OUTCOMES, assert_refused, call, hostile_values, report
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

HERE = Path(__file__).resolve().parent
GOOD = HERE / "bad_configs" / "assets" / "good.yaml"


def fuzz(n: int) -> settings:
    return settings(max_examples=n, derandomize=True, deadline=None, database=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])

_BOMB = "\n".join(["a0: &a0 [x, x, x, x, x, x, x, x, x, x]"]
                  + [f"a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * 10) + "]" for i in range(1, 9)]
                  + ["robot: {name: planar4}"]) + "\n"  # 10^9 values once expanded


# --- --set ----------------------------------------------------------------------------------
_ident = st.text(alphabet="abcdefghijklmnopqrstuvwxyzMBKeo_0123456789", min_size=0, max_size=8)
_known = st.sampled_from(["controller", "spheres", "Me", "Ko", "robot", "q0", "loop", "rate_hz", "objects",
                          "position", "safety", "tau_max", "backend", "camera", "name", "record", "path"])
_index = st.one_of(st.integers(0, 3), st.sampled_from([-1, 10**6, 10**30])).map(lambda i: f"[{i}]")
_part = st.tuples(st.one_of(_known, _ident), st.lists(st.one_of(_index, st.sampled_from(["[", "]", "[x]", "[]"])),
                                                      max_size=2)).map(lambda t: t[0] + "".join(t[1]))
_paths = st.one_of(
    st.lists(_part, min_size=1, max_size=5).map(".".join),
    st.sampled_from(["", ".", "..", "a..b", ".a", "a.", "=", "[0]", "controller.spheres[0]..Ko", "1abc", "a b",
                     "controller.spheres[0].", "é", "a\x00b", "controller.Me[0][0][0]", "objects[0].kind"]),
)
_value_text = st.one_of(
    hostile_values.map(lambda v: yaml.safe_dump(v, default_flow_style=True, width=10**9).strip()
                       if not isinstance(v, list) or len(v) < 1000 else "[1]"),
    st.sampled_from(["", "[", "{a: [1}", "&a [*a]", "!!python/object/apply:os.system [ls]", "*undefined",
                     "[" * 200, ".inf", "-.inf", ".nan", "1e30", "0x10", "~", "'", '"', "\t", "a: b: c",
                     "[[1, 2], [3]]", "{kind: point}", "--- 1\n--- 2"]),
    st.text(max_size=20),
)


@fuzz(400)
@given(path=_paths, value=_value_text, sep=st.sampled_from(["=", "=", " = ", "==", ":"]))
def test_set_any_path_any_value(path, value, sep, tmp_path):
    COUNTS["cli:--set"] += 1
    rc, out, err = call(["check", str(GOOD), "--set", f"{path}{sep}{value}"])
    if rc == 0:
        OUTCOMES["cli:--set accepted"] += 1
        return
    m = assert_refused(rc, err, f"--set {path}{sep}{value!r}")
    OUTCOMES["cli:--set refused"] += 1
    assert m.group("where").startswith(("--set", "controller", "robot", "loop", "objects", "safety", "backend",
                                        "record", "name", "seed", "description", "<root>")) or \
        m.group("where").split(".")[0].split("[")[0] in path, err


# --- --duration -----------------------------------------------------------------------------
@fuzz(150)
@given(d=st.one_of(st.floats(allow_nan=True, allow_infinity=True).map(repr),
                   st.sampled_from(["nan", "inf", "-inf", "-0", "0", "1e300", "1e7000", "", "abc", "0x1p3", "1e-400",
                                    "10000001"]),
                   st.text(max_size=6)))
def test_duration_refused_unless_sane(d, tmp_path):
    try:
        x = float(d)
    except ValueError:
        x = None
    if x is not None and 0 < x <= 1e7:
        return  # a sane duration would run; the valid case is test_duration_tiny_runs
    COUNTS["cli:--duration"] += 1
    rc, out, err = call(["run", str(GOOD), "--fast", "--quiet", "--no-record", f"--duration={d}"])
    m = assert_refused(rc, err, f"--duration {d!r}")
    assert "--duration" in err and m
    OUTCOMES["cli:--duration refused"] += 1


def test_duration_tiny_runs(tmp_path):
    rc, out, err = call(["run", str(GOOD), "--fast", "--quiet", "--no-record", "--duration", "1e-3"])
    assert rc == 0, err


# --- --out ----------------------------------------------------------------------------------
def _unwritable(tmp_path: Path) -> list[str]:
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    (tmp_path / "a_dir").mkdir()
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    return [str(tmp_path / "a_dir"), str(blocker / "x.mcap"), str(blocker), "/proc/ncic_fuzz.mcap",
            "/proc/self/ncic/x.mcap", " ", "a\x00b.mcap"] + ([str(ro / "x.mcap")] if os.geteuid() != 0 else [])


def test_out_unwritable_places(tmp_path):
    """--out onto a directory, below a file, onto a file's name-as-dir, into /proc, empty, NUL:
    exit 2 naming the output before the drives are enabled."""
    for out in _unwritable(tmp_path):
        COUNTS["cli:--out"] += 1
        rc, _, err = call(["run", str(GOOD), "--fast", "--quiet", "--duration", "0.01", "--out", out])
        if out == str(tmp_path / "a_file"):  # an existing regular file is overwritten, as documented
            assert rc == 0, err
            continue
        m = assert_refused(rc, err, f"--out {out!r}")
        assert m.group("where").startswith(("record.path", "--out")), err


# --- the config file ------------------------------------------------------------------------
def _file_cases(tmp_path: Path) -> dict[str, Path]:
    d = tmp_path / "cases"
    d.mkdir()
    big = d / "big.yaml"
    with open(big, "wb") as f:  # 50 MB (sparse): refused by size before it is read
        f.truncate(50 * 1024 * 1024)
    cases = {
        "directory": d,
        "empty": d / "empty.yaml",
        "binary": d / "binary.yaml",
        "nul": d / "nul.yaml",
        "latin1": d / "latin1.yaml",
        "big": big,
        "bomb": d / "bomb.yaml",
        "deep": d / "deep.yaml",
        "recursive": d / "recursive.yaml",
        "list": d / "list.yaml",
        "scalar": d / "scalar.yaml",
        "two_docs": d / "two_docs.yaml",
        "python_tag": d / "python_tag.yaml",
        "int_keys": d / "int_keys.yaml",
        "long_list": d / "long_list.yaml",
    }
    cases["empty"].write_bytes(b"")
    cases["binary"].write_bytes(bytes(range(256)) * 40)
    cases["nul"].write_bytes(GOOD.read_bytes().replace(b"name: bad", b"name: b\x00ad"))
    cases["latin1"].write_bytes("name: caf\xe9\n".encode("latin-1"))
    cases["bomb"].write_text(_BOMB)
    cases["deep"].write_text("robot: " + "[" * 500 + "]" * 500 + "\n")
    cases["recursive"].write_text("robot: &r {name: planar4, x: *r}\n")
    cases["list"].write_text("- robot\n- controller\n")
    cases["scalar"].write_text("42\n")
    cases["two_docs"].write_text("robot: {name: planar4}\n---\nrobot: {name: dd3}\n")
    cases["python_tag"].write_text("robot: !!python/object/apply:os.system [echo pwned]\n")
    cases["int_keys"].write_text("1: 2\nrobot: {name: planar4}\n")
    cases["long_list"].write_text(GOOD.read_text() + "description: [" + ", ".join(["1"] * 30000) + "]\n")
    return cases


@pytest.mark.parametrize("command", ["check", "run"])
def test_hostile_config_files(command, tmp_path):
    for kind, path in _file_cases(tmp_path).items():
        COUNTS["cli:config file"] += 1
        argv = [command, str(path)] + (["--fast", "--quiet", "--no-record"] if command == "run" else [])
        t0 = time.monotonic()
        rc, _, err = call(argv)
        dt = time.monotonic() - t0
        m = assert_refused(rc, err, kind)
        assert m.group("where").startswith(str(path)) or kind in ("int_keys", "long_list"), (kind, err)
        assert dt < 10.0, f"{kind}: {dt:.1f} s"


@fuzz(200)
@given(blob=st.one_of(st.binary(max_size=300), st.text(max_size=300).map(str.encode),
                      st.binary(max_size=200).map(lambda b: GOOD.read_bytes()[: len(b)] + b)))
def test_random_bytes_as_config(blob, tmp_path):
    COUNTS["cli:random config bytes"] += 1
    f = tmp_path / "random.yaml"
    f.write_bytes(blob)
    rc, _, err = call(["check", str(f)])
    if rc == 0:
        return
    m = assert_refused(rc, err, repr(blob[:60]))
    where = m.group("where")
    assert where.startswith(str(f)) or where.split(".")[0].split("[")[0] in (
        "robot", "controller", "objects", "loop", "name", "seed", "description", "backend", "record", "safety",
        "<root>") or where.split(".")[0].split("[")[0] in blob.decode("utf-8", "replace"), err


# --- the real entry point -------------------------------------------------------------------
def _exe() -> list[str]:
    exe = Path(sys.executable).with_name("ncic")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "ncic"]


@pytest.mark.parametrize("case", ["bomb", "binary", "big", "duration_nan", "set_bad"])
def test_subprocess_bounded_time_and_memory(case, tmp_path):
    """The installed ``ncic``: exit 2, one line, no traceback, within 60 s and 1.5 GB peak RSS."""
    files = _file_cases(tmp_path)
    argv = {"bomb": ["check", str(files["bomb"])], "binary": ["check", str(files["binary"])],
            "big": ["check", str(files["big"])],
            "duration_nan": ["run", str(GOOD), "--fast", "--duration", "nan"],
            "set_bad": ["check", str(GOOD), "--set", "controller.Me=[[1, 2], [3]]"]}[case]
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    p = subprocess.run(_exe() + argv, capture_output=True, text=True, cwd=tmp_path, timeout=60)
    peak_kb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    assert_refused(p.returncode, p.stderr, case)
    assert "Traceback" not in p.stderr
    assert max(before, peak_kb) < 1_500_000, f"peak RSS {peak_kb} kB"


def test_hostile_urdf_paths(tmp_path):
    """robot.urdf naming a device, a directory, a 100 MB file, binary bytes or a config: exit 2
    naming robot.urdf, without reading a device or a huge file."""
    big = tmp_path / "big.urdf"
    with open(big, "wb") as fh:
        fh.truncate(100 << 20)
    binary = tmp_path / "binary.urdf"
    binary.write_bytes(bytes(range(256)) * 10)
    for urdf in ["/dev/zero", "/dev/urandom", str(tmp_path), str(big), str(binary), str(GOOD), ""]:
        COUNTS["cli:robot.urdf"] += 1
        t0 = time.monotonic()
        rc, _, err = call(["check", str(GOOD), "--set", "robot.name=null", "--set", f"robot.urdf={urdf!s}"])
        m = assert_refused(rc, err, f"urdf {urdf!r}")
        assert m.group("where").startswith("robot"), err
        assert time.monotonic() - t0 < 10


def test_fuzz_counts_cli():
    figures = report("cli:")
    if sum(figures.values()) < 400:
        pytest.skip("only part of the module ran")
    assert figures["cli:--set"] >= 400

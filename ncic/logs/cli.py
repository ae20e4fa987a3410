"""``ncic log info|check|recover|plot|export|stats FILE.mcap``.

Exit codes: 0 ok; 1 problems found (check); 2 bad input (missing, non-MCAP, damaged or
foreign file that cannot be read, bad arguments, an unwritable output) with one clear line on
stderr, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from ncic.report import reporter

from .reader import LogError


def _fail(cmd: str, msg: str, code: int) -> int:
    reporter.err(f"ncic log {cmd}: {msg}")
    return code


def _guard(cmd: str, fn, args) -> int:
    if not Path(args.file).is_file():
        return _fail(cmd, f"{args.file}: no such file", 2)
    try:
        return fn(args)
    except LogError as e:
        return _fail(cmd, str(e), 2)
    except OSError as e:
        return _fail(cmd, f"{getattr(e, 'filename', None) or args.file}: {e.strerror or e}", 2)
    except MemoryError:
        return _fail(cmd, f"{args.file}: a record is too large to read", 2)
    except Exception as e:  # a damaged or foreign file: one line, never a traceback (NCIC_DEBUG=1 shows it)
        if os.environ.get("NCIC_DEBUG"):
            raise
        msg = " ".join(str(e).split())[:300]
        return _fail(cmd, f"{args.file}: cannot read this recording ({type(e).__name__}: {msg})", 2)


def _info(a) -> int:
    from .info import format_info, info

    d = info(a.file)
    reporter.out(json.dumps(d, indent=2, default=str) if a.json else format_info(d))
    return 0


def _check(a) -> int:
    from .check import check, format_check

    r = check(a.file)
    reporter.out(format_check(r))
    return r.exit_code


def _recover(a) -> int:
    from .check import check
    from .recover import recover

    out = a.out or str(Path(a.file).with_suffix("")) + ".recovered.mcap"
    rep = recover(a.file, out)
    verdict = check(out)
    reporter.out(f"{rep.out}: {rep.messages} messages recovered "
                 f"({rep.unreadable_bytes} B of the source unreadable); check: {'OK' if verdict.ok else 'PROBLEMS'}")
    return 0


def _plot(a) -> int:
    from .plot import plot

    out = a.out or str(Path(a.file).with_suffix(".png"))
    plot(a.file, out, topic=a.topic, width_px=a.width, height_px=a.height)
    reporter.out(out)
    return 0


def _export(a) -> int:
    from .export import ExportError, export

    try:
        files = export(a.file, a.format, a.out_dir)
    except ExportError as e:
        return _fail("export", str(e), 2)
    for topic, f in files.items():
        reporter.out(f"{topic} -> {f}")
    return 0


def _stats(a) -> int:
    from .stats import format_stats, stats

    d = stats(a.file)
    reporter.out(json.dumps(d, indent=2) if a.json else format_stats(d))
    return 0


_COMMANDS = {"info": _info, "check": _check, "recover": _recover, "plot": _plot, "export": _export,
             "stats": _stats}


def register_log_commands(subparsers) -> argparse.ArgumentParser:
    """Add ``log`` with its sub-commands; each parsed namespace has ``func(args) -> int``."""
    p = subparsers.add_parser("log", help="inspect, check, repair, plot and export MCAP recordings")
    sub = p.add_subparsers(dest="log_command", metavar="{info,check,recover,plot,export,stats}")
    sub.required = True

    def add(name: str, help_: str) -> argparse.ArgumentParser:
        q = sub.add_parser(name, help=help_)
        q.add_argument("file", help="recording (.mcap)")
        q.set_defaults(func=lambda args, _n=name: _guard(_n, _COMMANDS[_n], args))
        return q

    add("info", "duration, topics, rates, metadata, faults").add_argument("--json", action="store_true")
    add("check", "schemas, timestamps, gaps, drops, truncation (exit 1 on problems)")
    add("recover", "write a complete file from everything readable").add_argument("--out", "-o")
    q = add("plot", "paper-style PNG of the run")
    q.add_argument("--out", "-o")
    q.add_argument("--topic")
    q.add_argument("--width", type=int, default=1200)
    q.add_argument("--height", type=int, default=900)
    q = add("export", "one CSV (or parquet) per topic")
    q.add_argument("--format", choices=["csv", "parquet"], default="csv")
    q.add_argument("--out-dir", default=".")
    add("stats", "control quality: jitter, saturation, distances, forces, tracking").add_argument(
        "--json", action="store_true")
    return p


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="ncic")
    register_log_commands(parser.add_subparsers(dest="command"))
    args = parser.parse_args(argv)
    if not hasattr(args, "func"):
        parser.print_help()
        return 2
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())

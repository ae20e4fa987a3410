"""``ncic`` command line: run, check, log, replay, sweep.

Exit codes (the CLI's contract, README "Quickstart"): 0 success (also a run stopped by one SIGINT/SIGTERM: safe
stop, then exit); 2 bad input (config, file, arguments) with one line naming the key path or
file, before anything moves; 1 a runtime fault, its reason printed and recorded on ``/events``;
128 + N when a second signal N stopped the run at once (130 SIGINT, 143 SIGTERM).
"""

from __future__ import annotations

import argparse
import functools
import sys
from pathlib import Path

import numpy as np

from ncic import __version__
from ncic.config import TIME_MAX, ConfigError, dump_yaml, load_config
from ncic.report import reporter


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # argparse's default exit code is 2 as well
        self.exit(2, f"ncic: error: {message}\n")


def _session(args, **session_kwargs):
    cfg, raw = load_config(args.config, args.set or [])
    from ncic.runner import Session  # (after the config: a refused one exits before the ~0.5 s import)

    text = Path(args.config).read_text()
    return Session(cfg, config_text=text if not args.set else dump_yaml(cfg),
                   base_dir=Path(args.config).resolve().parent, **session_kwargs)


def _verdicts(session) -> tuple[list[str], bool, str]:
    """The stability verdict lines, whether all are stable, and the one-line error naming the
    first unstable part by its key path (``controller.spheres[i]`` or ``controller``)."""
    from ncic.stability import end_effector_verdict, sphere_verdicts

    lines = []
    ok_ee, line = end_effector_verdict(session.controller)
    lines.append(line)
    verdicts = sphere_verdicts(session.controller)
    lines += [v.line() for v in verdicts]
    error = ""
    hint = " (set controller.allow_unstable: true to run anyway)"
    if not ok_ee:
        error = f"controller: end-effector impedance (Me, Be, Ke) is unstable: {line.strip()}{hint}"
    else:
        bad = [(i, v) for i, v in enumerate(verdicts) if not v.stable]
        if bad:
            i, v = bad[0]
            more = f" (and {len(bad) - 1} more)" if len(bad) > 1 else ""
            error = (f"controller.spheres[{i}]: design of sphere {v.name!r} is unstable: "
                     f"{'; '.join(v.reasons)}{more}{hint}")
    return lines, ok_ee and all(v.stable for v in verdicts), error


def cmd_check(args) -> int:
    s = _session(args, progress=False)
    reporter.out(f"# ncic {__version__}: {args.config} is valid\n# resolved config")
    reporter.out(dump_yaml(s.cfg).rstrip())
    reporter.out("# runtime settings (ncic.resolve: what the run is built from)")
    for line in s.run_settings.lines():
        reporter.out(line)
    lim = s.limits
    reporter.out("# limits in force")
    reporter.out(f"  joints        {', '.join(s.robot.joint_names)}")
    reporter.out(f"  tau_max       {np.round(lim.tau_max, 4).tolist()} N m")
    reporter.out(f"  dq_max        {np.round(lim.dq_max, 4).tolist()} rad/s")
    reporter.out(f"  q range       {np.round(lim.q_lower, 4).tolist()} .. {np.round(lim.q_upper, 4).tolist()} rad")
    if lim.tau_rate_max is not None:
        reporter.out(f"  tau_rate_max  {np.round(lim.tau_rate_max, 4).tolist()} N m/s")
    reporter.out(f"  manipulability_min {lim.manipulability_min:g} (below it the operational space is regularised)")
    extra = getattr(s.backend, "check_lines", None)
    if callable(extra):
        reporter.out("# backend")
        for line in extra():
            reporter.out(line)
    reporter.out(f"# objects source\n  {s.source.describe()}")
    from ncic.reach import manipulability_warning

    warning = manipulability_warning(s.controller, s.q_start)
    if warning is not None:
        reporter.warn(warning)
    lines, ok, error = _verdicts(s)
    reporter.out("# stability verdicts (eq. 19 at worst-case inertia; measured-acceleration guard; discrete time)")
    for line in lines:
        reporter.out(line)
    if not ok:
        if s.run_settings.controller.allow_unstable:
            reporter.out("# design is unstable, but controller.allow_unstable is true")
            return 0
        reporter.err(f"ncic: {error}")
        return 2
    return 0


def add_live_arguments(parser) -> None:
    """``--live [HOST:]PORT`` and its options (``ncic run`` and ``ncic replay``)."""
    g = parser.add_argument_group("live stream (Foxglove WebSocket; see README 'Watch it live')")
    g.add_argument("--live", nargs="?", const="127.0.0.1:8765", metavar="[HOST:]PORT",
                   help="stream to Foxglove while running (default 127.0.0.1:8765; port 0 = any free port)")
    g.add_argument("--live-rate-3d", type=float, default=30.0, metavar="HZ",
                   help="rate of /tf and /scene per wall-clock second (default 30)")
    g.add_argument("--live-rate-plot", type=float, default=100.0, metavar="HZ",
                   help="rate of the plotted topics per wall-clock second (default 100)")
    g.add_argument("--live-wait", type=float, default=0.0, metavar="S",
                   help="before the drives are enabled, wait up to S s for a client to subscribe (default 0)")
    g.add_argument("--live-linger", type=float, default=1.0, metavar="S",
                   help="after the run, keep serving S s while a client is subscribed (default 1)")


def open_live(args):
    """The live stream of ``--live``, listening (a port in use: exit 2 here, before anything moves)."""
    if getattr(args, "live", None) is None:
        return None
    from ncic.live import LiveStream, parse_address

    host, port = parse_address(args.live)
    return LiveStream(host, port, rate_3d_hz=args.live_rate_3d, rate_plot_hz=args.live_rate_plot,
                      wait_s=args.live_wait, linger_s=args.live_linger)


def cmd_run(args) -> int:
    s = _session(args, out=args.out, fast=True if args.fast else None, duration=args.duration,
                 progress=not args.quiet, record=False if args.no_record else None)
    lines, ok, error = _verdicts(s)
    if not ok and not s.run_settings.controller.allow_unstable:
        for line in lines:  # the details on stdout; the one error line on stderr
            reporter.out(line)
        reporter.err(f"ncic: {error}")
        return 2
    s.live = open_live(args)
    try:
        summary = s.run()
    finally:
        if s.live is not None:
            s.live.close()
    for line in summary.lines():
        reporter.out(line)
    return summary.exit_code


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="ncic", description="Noncontact impedance control for redundant manipulators")
    p.add_argument("--version", action="version", version=f"ncic {__version__}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    def common(parser):
        parser.add_argument("config", help="YAML run configuration")
        parser.add_argument("--set", action="append", metavar="KEY.PATH=VALUE",
                        help="override a config value (YAML-parsed), e.g. controller.spheres[0].Ko=[200,200]")

    r = sub.add_parser("run", help="run a scenario (simulated or on hardware), recording to MCAP")
    common(r)
    r.add_argument("--duration", type=float, help="seconds of controller time (overrides loop.duration)")
    r.add_argument("--out", help="MCAP file to write (default record.path or runs/<name>.mcap)")
    r.add_argument("--fast", action="store_true", help="run as fast as possible (simulation), with a progress bar")
    r.add_argument("--no-record", action="store_true", help="do not write an MCAP log")
    r.add_argument("--quiet", action="store_true", help="no progress output")
    add_live_arguments(r)
    r.set_defaults(func=cmd_run)

    c = sub.add_parser("check", help="validate a config; print it resolved, the limits and stability verdicts")
    common(c)
    c.set_defaults(func=cmd_check)

    try:
        from ncic.logs.cli import register_log_commands
    except ImportError:  # pragma: no cover - the log tools are part of the package
        register_log_commands = None
    if register_log_commands is not None:
        register_log_commands(sub)
    from ncic.sensors_cli import register_sensors_commands

    register_sensors_commands(sub)
    try:
        from ncic.replay import register_replay_command
    except ImportError:
        register_replay_command = None
    if register_replay_command is not None:
        register_replay_command(sub)
    from ncic.sweep.cli import register_sweep_command  # `ncic sweep` (Dask is imported only when it runs)

    register_sweep_command(sub)
    return p


@functools.lru_cache(maxsize=1)
def _parser() -> argparse.ArgumentParser:
    return build_parser()  # built once per process (tens of ms): main() may be called many times


def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    if args.command == "run" and args.duration is not None and not 0 < args.duration <= TIME_MAX:
        why = "must be > 0" if not args.duration > 0 else f"must be a finite number <= {TIME_MAX:g} s"
        reporter.err(f"ncic: --duration: {why}")
        return 2
    if args.command == "run" and args.out is not None and not args.out.strip():
        reporter.err("ncic: --out: empty path")
        return 2
    try:
        return int(args.func(args) or 0)
    except ConfigError as e:
        reporter.err(f"ncic: {' '.join(str(e).split())}")  # always one line
        return 2
    except KeyboardInterrupt:
        reporter.err("ncic: interrupted")
        return 1


if __name__ == "__main__":
    sys.exit(main())

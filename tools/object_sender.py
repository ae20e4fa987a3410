"""Stream object datagrams to ``objects.source: {kind: udp}`` — a stand-in for any tracker.

A scripted cosine (the Fig. 21 object by default) or a recorded motion (a CSV ``t,x,y,z`` or the
``/objects`` of an ncic MCAP log), at ``--rate`` Hz, with optional latency, noise, loss and
reordering (seeded; ``hal/objects/sender.py`` states the model). Examples::

    python tools/object_sender.py --port 9870                       # Fig. 21 sweep, binary, 100 Hz
    python tools/object_sender.py --format json --latency 0.01 --noise 0.003 --loss 0.05 --reorder 0.05
    python tools/object_sender.py --csv path.csv --rate 200           # recorded motion
    python tools/object_sender.py --mcap runs/fig21.mcap              # the objects a run saw

The datagram format is ``hal/objects/udp_datagram.md``; ``ncic sensors check CONFIG`` shows
what the receiver gets.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from hal.objects.sender import ObjectSender, SenderConfig, cosine_motion, recorded_motion


def _motion(args):
    if args.csv:
        a = np.loadtxt(args.csv, delimiter=",", ndmin=2, comments="#")
        if a.shape[1] < 4 or (a.shape[1] - 1) % 3:
            raise SystemExit("object_sender: --csv needs columns t,x,y,z[,x,y,z...]")
        return recorded_motion(a[:, 0], a[:, 1:].reshape(len(a), -1, 3)), (a.shape[1] - 1) // 3
    if args.mcap:
        from ncic.logs.reader import scan
        from ncic.replay import RecordedObjects

        rec = RecordedObjects.from_scan(scan(args.mcap))
        pos = np.stack(rec.positions)
        return recorded_motion(rec.t, pos), pos.shape[1]
    return cosine_motion(args.center, args.amplitude, args.period, args.phase_deg), 1


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=9870)
    p.add_argument("--rate", type=float, default=100.0, help="frames per second")
    p.add_argument("--duration", type=float, default=float("inf"), help="seconds (default: until Ctrl-C)")
    p.add_argument("--format", choices=["binary", "json"], default="binary")
    p.add_argument("--frame", default="world", help="frame id (at most 8 ASCII characters)")
    p.add_argument("--ids", type=int, nargs="+", help="object ids (default 0, 1, ...)")
    p.add_argument("--names", nargs="+", help="object names (JSON form)")
    p.add_argument("--latency", type=float, default=0.0, help="seconds between capture and send")
    p.add_argument("--noise", type=float, default=0.0, help="uniform noise amplitude [m]")
    p.add_argument("--loss", type=float, default=0.0, help="probability that a frame is not sent")
    p.add_argument("--reorder", type=float, default=0.0, help="probability that a frame arrives after the next")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--clock-offset", type=float, default=0.0, help="receiver clock minus this sender's [s]")
    p.add_argument("--start-in", type=float, default=0.0, help="the motion's t = 0 is this many seconds from now")
    p.add_argument("--center", type=float, nargs=3, default=[0.47638037, 0.11720439, 0.0])
    p.add_argument("--amplitude", type=float, nargs=3, default=[0.3, 0.0, 0.0])
    p.add_argument("--period", type=float, default=4.0)
    p.add_argument("--phase-deg", type=float, default=0.0)
    src = p.add_mutually_exclusive_group()
    src.add_argument("--csv", help="recorded motion: rows t,x,y,z[,x,y,z...]")
    src.add_argument("--mcap", help="recorded motion: the /objects of an ncic log")
    args = p.parse_args(argv)
    motion, n = _motion(args)
    ids = tuple(args.ids) if args.ids else tuple(range(n))
    cfg = SenderConfig(host=args.host, port=args.port, rate_hz=args.rate, latency_s=args.latency, noise=args.noise,
                       loss=args.loss, reorder=args.reorder, seed=args.seed, fmt=args.format, frame=args.frame,
                       ids=ids, names=tuple(args.names) if args.names else None, clock_offset_s=args.clock_offset,
                       duration=args.duration)
    sender = ObjectSender(cfg, motion, epoch=time.time() + args.start_in)
    print(f"object_sender: {n} object(s) to {args.host}:{args.port} at {args.rate:g} Hz ({args.format})",
          file=sys.stderr)
    try:
        sender.run()
    except KeyboardInterrupt:
        pass
    finally:
        sender.stop()
    print(f"object_sender: sent {sender.sent}, dropped {sender.dropped}, reordered {sender.reordered}",
          file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Benchmark one CiA 402 control cycle over python-can's virtual bus against simulated drives.

One cycle = RPDOs out (controlword + target torque per drive) and SYNC (the backend's ``write``),
every drive's TPDOs in (its ``read``), for 3 and 7 drives, through (a) this backend's lean struct
codec and (b) canopen's PDO objects (``PdoMap`` variables, ``transmit()``, ``SyncProducer``,
decoding callbacks), in one run; and 7 drives on CAN FD (``fd: true``: one 12-byte TPDO per drive
instead of two, lean codec).

The simulated drives (and the plant step they do on SYNC) are in the same process, on their own
thread (``sim-drives``). The lean rows run the cycle as the paced control loop does: ``write``,
wait for the next 1 ms period, ``read`` (the TPDOs travel meanwhile); the ``lockstep`` row reads
at once, as ``--fast`` does, and waits for the round trip. The **master's CPU** per cycle
(``cpu_*``: the calling thread's CPU time, ``time.thread_time``, over ``write`` and ``read``: its
encoding, sends, receives, decoding and checks; not the drives' thread, nor the period's wait)
is counted without the virtual bus's ``send`` (it deep-copies each frame for every other bus on
the channel, a cost of the test transport where SocketCAN pays one system call:
``cpu_master_*``), less the clock's own cost per timed send (calibrated in the run). The master
has no receive thread in the cyclic phase (the calling thread receives); ``rx_threads`` counts
live receive threads to show it. Goal ≤ 60 µs for 7 drives, lean codec.

    python tools/bench_can.py [--cycles 2000] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import threading
import time

import numpy as np

from hal.base import TorqueCommand
from hal.can.backend import build_can_backend
from hal.can.testarm import planar_chain
from hal.sim.plant import ArmPlant


def _backend(n: int, channel: str, fd: bool = False):
    names = tuple(f"joint{k + 1}" for k in range(n))
    cfg = {"profile": "cia402", "simulate": True, "timing": {"reply_timeout": 0.1, "watchdog": 1.0},
           "buses": [{"name": "bench", "interface": "virtual", "channel": channel, "fd": fd, "drives": [
               {"joint": j, "node_id": k + 1, "counts_per_rev": 2**17, "rated_torque": 1.0}
               for k, j in enumerate(names)]}]}
    model = planar_chain(n)
    return build_can_backend(cfg, names, 0.001, lambda: ArmPlant(model, np.zeros(n)))


def _stats(samples: list[float], cpu: list[float] | None = None) -> dict:
    a = np.asarray(samples) * 1e6
    out = {"p50_us": float(np.percentile(a, 50)), "p99_us": float(np.percentile(a, 99)),
           "mean_us": float(a.mean()), "cycles": len(a)}
    if cpu is not None:
        c = np.asarray(cpu) * 1e6
        out.update(cpu_p50_us=float(np.percentile(c, 50)), cpu_p99_us=float(np.percentile(c, 99)),
                   cpu_mean_us=float(c.mean()))
    return out


class _TransportClock:
    """CPU time this thread spends inside python-can's virtual bus ``send`` (it deep-copies every
    frame for every other bus on the channel: a cost of the test transport, where SocketCAN pays
    one system call), to give the master's CPU without it. ``overhead`` is this clock's own cost
    per timed call outside what it counts (two ``thread_time`` reads, the wrapper), measured on a
    no-op at start, so that ``own = cpu - clock.cpu - clock.calls * clock.overhead``."""

    def __init__(self) -> None:
        from can.interfaces.virtual import VirtualBus

        self.cls, self.orig = VirtualBus, VirtualBus.send
        self.cpu, self.calls = 0.0, 0
        self.wrapped = self._timed(self.orig)
        self.overhead = self._calibrate()

    def _timed(self, fn):
        me, clock, tt, ident = threading.get_ident(), self, time.thread_time, threading.get_ident

        def send(bus, msg, timeout=None):
            if ident() != me:
                return fn(bus, msg, timeout)
            c0 = tt()
            try:
                return fn(bus, msg, timeout)
            finally:
                clock.cpu += tt() - c0
                clock.calls += 1
        return send

    def _calibrate(self, n: int = 20000) -> float:
        def nothing(bus, msg, timeout=None):
            return None
        timed, tt = self._timed(nothing), time.thread_time
        best = float("inf")
        for _ in range(5):
            self.cpu, self.calls = 0.0, 0
            c0 = tt()
            for _ in range(n):
                timed(None, None)
            outer = tt() - c0
            c0 = tt()
            for _ in range(n):
                nothing(None, None)
            bare = tt() - c0
            best = min(best, (outer - self.cpu - bare) / n)
        self.cpu, self.calls = 0.0, 0
        return max(best, 0.0)

    def __enter__(self):
        self.cls.send = self.wrapped
        return self

    def __exit__(self, *exc) -> None:
        self.cls.send = self.orig


def _rx_threads(be) -> int:
    """Receive threads of the master: its buses' python-can Notifiers that are not stopped."""
    return sum(1 for link in be.links if link.network.notifier is not None and not link.network.notifier.stopped)


def bench_lean(be, cycles: int, paced: bool = True, period: float = 0.001) -> dict:
    """``cycles`` control cycles: write, (paced) wait for the next period, read."""
    cmd = TorqueCommand(np.full(len(be.joint_names), 0.01))
    out, cpu, own = [], [], []
    tt, pc = time.thread_time, time.perf_counter
    with _TransportClock() as transport:
        be.read()
        rx = _rx_threads(be)
        due = pc()
        for _ in range(cycles):
            x0, n0 = transport.cpu, transport.calls
            c0 = tt()
            t0 = pc()
            be.write(cmd)
            c1 = tt()
            if paced:
                due += period
                wait = due - pc()
                if wait > 0:
                    time.sleep(wait)
                else:
                    due = pc()
            c2 = tt()
            be.read()
            t1 = pc()
            c = (c1 - c0) + (tt() - c2)
            cpu.append(c)
            own.append(c - (transport.cpu - x0) - (transport.calls - n0) * transport.overhead)
            out.append(t1 - t0)
        rx = max(rx, _rx_threads(be))
    r = _stats(out, cpu)
    o = np.asarray(own) * 1e6
    r.update(cpu_master_p50_us=float(np.percentile(o, 50)), cpu_master_p99_us=float(np.percentile(o, 99)),
             cpu_master_mean_us=float(o.mean()), rx_threads=rx, clock_overhead_us=transport.overhead * 1e6,
             paced=paced)
    return r


def bench_canopen(be, cycles: int) -> dict:
    link = be.links[0]
    net = link.network
    link.cyclic_decoders.clear()  # drop the lean decoders: canopen's PdoMap decodes instead
    link.receive_in_thread()  # canopen's path: its Notifier thread receives (and answers the SDO below)
    maps = []
    for node in link.nodes:
        node.tpdo.read()  # re-upload the mapping; subscribes canopen's PdoMap decoding
        node.rpdo.read()
        maps += [t for t in node.tpdo.map.values() if t.enabled]
    done = threading.Event()
    left = [0]
    lock = threading.Lock()

    def on_tpdo(_map):
        with lock:
            left[0] -= 1
            if left[0] == 0:
                done.set()
    for t in maps:
        t.add_callback(on_tpdo)
    out = []
    for _ in range(cycles):
        t0 = time.perf_counter()
        for node in link.nodes:
            r = node.rpdo[1]
            r["Controlword"].raw = 0x000F
            r["Target torque"].raw = 10
            r.transmit()
        with lock:
            left[0] = len(maps)
            done.clear()
        net.sync.transmit()
        if not done.wait(0.1):
            raise RuntimeError("canopen path: TPDO missing")
        samples = [m["Statusword"].raw for m in maps if "Statusword" in [v.name for v in m]]  # decoded values
        assert samples
        out.append(time.perf_counter() - t0)
    return _stats(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=2000)
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args(argv)
    rows = []
    for n in (3, 7):
        be = _backend(n, f"bench{n}")
        try:
            be.configure()
            be.activate()
            bench_lean(be, 100)  # warm-up
            rows.append({"drives": n, "path": "lean struct codec", **bench_lean(be, args.cycles)})
            if n == 7:
                rows.append({"drives": n, "path": "lean, lockstep", **bench_lean(be, args.cycles, paced=False)})
            rows.append({"drives": n, "path": "canopen PDO objects", **bench_canopen(be, args.cycles)})
        finally:
            be.close()
    # CAN FD: one 12-byte TPDO per drive (statusword, position, velocity, torque) instead of two
    be = _backend(7, "bench7fd", fd=True)
    try:
        be.configure()
        be.activate()
        bench_lean(be, 100)
        rows.append({"drives": 7, "path": "lean codec, CAN FD", **bench_lean(be, args.cycles)})
    finally:
        be.close()
    print(f"{'drives':>6}  {'path':<22} {'wall p50 µs':>11} {'p99':>6}  {'caller CPU p50':>14} {'p99':>6}"
          f"  {'master CPU p50':>14} {'p99':>6} {'mean':>6}  {'rx threads':>10}")
    for r in rows:
        cpu = (f"{r['cpu_p50_us']:>14.1f} {r['cpu_p99_us']:>6.1f}  {r['cpu_master_p50_us']:>14.1f}"
               f" {r['cpu_master_p99_us']:>6.1f} {r['cpu_master_mean_us']:>6.1f}  {r['rx_threads']:>10d}"
               if "cpu_p50_us" in r else f"{'-':>14} {'-':>6}  {'-':>14} {'-':>6} {'-':>6}  {'-':>10}")
        print(f"{r['drives']:>6}  {r['path']:<22} {r['p50_us']:>11.0f} {r['p99_us']:>6.0f}  {cpu}")
    print("(wall: write to read's return, with the paced rows' wait for the next 1 ms period, or the round trip\n"
          " with the simulated drives' thread (lockstep, canopen); caller CPU: the calling thread's CPU time in\n"
          " write and read; master CPU: less python-can's VirtualBus.send (it deep-copies each frame per\n"
          " receiver) and the timing clock's own cost per send; rx threads: live receive threads of the master)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"cycle": "RPDOs + SYNC + TPDOs, virtual bus, simulated drives", "rows": rows}, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

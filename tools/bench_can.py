"""Benchmark one CiA 402 control cycle over python-can's virtual bus against simulated drives.

One cycle = RPDOs out (controlword + target torque per drive), SYNC, every drive's TPDOs in,
for 3 and 7 drives, through (a) this backend's lean struct codec and (b) canopen's PDO objects
(``PdoMap`` variables, ``transmit()``, ``SyncProducer``, decoding callbacks), in one run; and 7
drives on CAN FD (``fd: true``: one 12-byte TPDO per drive instead of two, lean codec).
The simulated drives (and the plant step they do on SYNC) are in the same process, on their own
thread (``sim-drives``): the wall time per cycle is a round trip including the drive side; the
**master's CPU** per cycle (``cpu_*``: the calling thread's CPU time, ``time.thread_time``, over
the write and the read — its encoding, sends and checks, not the drives' thread nor the time it
waits for their replies), plus the CPU of the master's receive thread (python-can's Notifier,
which receives and decodes the TPDOs while the caller waits: ``cpu_rx_*``), is the master side
alone, ``cpu_master_*`` without the virtual bus's frame copies (goal ≤ 60 µs for 7 drives, lean codec).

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
    one system call), to give the master's CPU without it."""

    def __init__(self) -> None:
        from can.interfaces.virtual import VirtualBus

        self.cls, self.orig, self.cpu = VirtualBus, VirtualBus.send, 0.0
        me, clock = threading.get_ident(), self

        def send(bus, msg, timeout=None):
            if threading.get_ident() != me:
                return clock.orig(bus, msg, timeout)
            c0 = time.thread_time()
            try:
                return clock.orig(bus, msg, timeout)
            finally:
                clock.cpu += time.thread_time() - c0
        self.wrapped = send

    def __enter__(self):
        self.cls.send = self.wrapped
        return self

    def __exit__(self, *exc) -> None:
        self.cls.send = self.orig


def _rx_clocks(be) -> list[int]:
    """CPU clocks of the master's receive threads: python-can's Notifier of each bus, which
    decodes the TPDOs (canopen's dispatch, the lean decoders) while the calling thread waits."""
    threads = [t for link in be.links for t in getattr(link.network.notifier, "_readers", [])
               if isinstance(t, threading.Thread)]
    return [time.pthread_getcpuclockid(t.ident) for t in threads]


def bench_lean(be, cycles: int) -> dict:
    tau = np.full(len(be.joint_names), 0.01)
    out, cpu, own, rx = [], [], [], []
    tt, pc = time.thread_time, time.perf_counter
    clocks = _rx_clocks(be)

    def rx_cpu() -> float:
        return sum(time.clock_gettime(c) for c in clocks)
    with _TransportClock() as transport:
        for _ in range(cycles):
            x0 = transport.cpu
            r0 = rx_cpu()
            c0 = tt()
            t0 = pc()
            be.write(TorqueCommand(tau))
            be.read()
            t1 = pc()
            c = tt() - c0
            rx.append(rx_cpu() - r0)
            cpu.append(c)
            own.append(c - (transport.cpu - x0))
            out.append(t1 - t0)
    r = _stats(out, cpu)
    o, x = np.asarray(own) * 1e6, np.asarray(rx) * 1e6
    r.update(cpu_own_p50_us=float(np.percentile(o, 50)), cpu_own_p99_us=float(np.percentile(o, 99)),
             cpu_own_mean_us=float(o.mean()), cpu_rx_p50_us=float(np.percentile(x, 50)),
             cpu_rx_mean_us=float(x.mean()), cpu_master_p50_us=float(np.percentile(o + x, 50)),
             cpu_master_mean_us=float((o + x).mean()))
    return r


def bench_canopen(be, cycles: int) -> dict:
    link = be.links[0]
    net = link.network
    link.cyclic_decoders.clear()  # drop the lean decoders: canopen's PdoMap decodes instead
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
    print(f"{'drives':>6}  {'path':<22} {'p50 µs':>8} {'p99 µs':>8} {'mean µs':>8}  {'caller CPU p50':>14} {'p99':>6}"
          f"  {'w/o virtual bus p50':>19} {'p99':>6}  {'+ rx thread p50':>15}  {'master p50':>10}")
    for r in rows:
        cpu = (f"{r['cpu_p50_us']:>14.1f} {r['cpu_p99_us']:>6.1f}  "
               f"{r['cpu_own_p50_us']:>19.1f} {r['cpu_own_p99_us']:>6.1f}  {r['cpu_rx_p50_us']:>15.1f}"
               f"  {r['cpu_master_p50_us']:>10.1f}"
               if "cpu_p50_us" in r else f"{'-':>14} {'-':>6}  {'-':>19} {'-':>6}  {'-':>15}  {'-':>10}")
        print(f"{r['drives']:>6}  {r['path']:<22} {r['p50_us']:>8.0f} {r['p99_us']:>8.0f} {r['mean_us']:>8.0f}  {cpu}")
    print("(wall: the round trip with the simulated drives' thread; caller CPU: the calling thread's CPU time;\n"
          " w/o virtual bus: less its time in python-can's VirtualBus.send (it deep-copies each frame per receiver);\n"
          " rx thread: the master's python-can Notifier thread, which receives and decodes the TPDOs meanwhile;\n"
          " master: the two together, without the virtual bus's copies: the master side's whole CPU per cycle)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"cycle": "RPDOs + SYNC + TPDOs, virtual bus, simulated drives", "rows": rows}, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

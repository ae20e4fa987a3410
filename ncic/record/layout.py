"""The per-tick record: one flat float64 row that the compiled tick packs and the recorder ships.

Every quantity a tick logs on its per-tick topics (``/joint_state``, ``/end_effector``,
``/objects``, ``/virtual_spheres``, ``/contact``, ``/loop``, ``/robust``) has a fixed place in
one row of ``TickLayout.size`` float64 values, fixed per run by the number of joints ``m``,
spheres ``k`` and object points ``p``. The control tick writes into views of that row (no
per-topic dicts, no allocation); the recorder copies the row into its shared-memory ring in
one piece, and the writer process splits it into topics. Booleans are stored as 0.0 / 1.0.

>>> lay = TickLayout(m=4, k=8, p=1)
>>> row = lay.new_row()
>>> v = lay.views(row)
>>> v["tau"][:] = tau                     # writes into row
>>> for topic, msg in tick_messages(lay, row, names, radii): ...
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


def _fields(m: int, k: int, p: int, robust: bool) -> list[tuple[str, tuple[int, ...]]]:
    f: list[tuple[str, tuple[int, ...]]] = [
        ("t", ()),
        # /joint_state
        ("q", (m,)), ("dq", (m,)), ("qdd", (m,)), ("tau", (m,)), ("saturated", (m,)),
        # /end_effector (3-D world vectors)
        ("X", (3,)), ("Xd", (3,)), ("Xdot", (3,)),
        # /objects
        ("obj_pos", (p, 3)), ("obj_valid", (p,)), ("obj_stamp", ()), ("obj_latency", ()),
        # /virtual_spheres
        ("centres", (k, 3)), ("forces", (k, 3)), ("active", (k,)), ("distance", (k,)),
        # /contact
        ("contact", (3,)),
        # /loop
        ("period", ()), ("compute", ()), ("overrun", ()),
        # controller status (not a topic of its own: fade factor, singular-region flag)
        ("fade", ()), ("regularised", ()),
    ]
    if robust:  # /robust
        f += [("Xv", (3,)), ("e", (3,)), ("EV", (3,))]
    return f


@dataclass(frozen=True)
class TickLayout:
    """Offsets of every logged per-tick quantity in one float64 row.

    ``source``: the object source's kind (``objects.source.kind``: ``simulated``, ``udp``,
    ``camera``; "" unknown), a constant of the run written into every ``/objects`` message (it
    takes no room in the row; :meth:`with_source`)."""

    m: int
    k: int
    p: int
    robust: bool = False
    source: str = ""
    offsets: dict[str, tuple[int, tuple[int, ...]]] = field(init=False, repr=False, compare=False)
    size: int = field(init=False, compare=False)

    def __post_init__(self) -> None:
        off, o = {}, 0
        for name, shape in _fields(self.m, self.k, self.p, self.robust):
            off[name] = (o, shape)
            o += int(np.prod(shape)) if shape else 1
        object.__setattr__(self, "offsets", off)
        object.__setattr__(self, "size", o)

    def with_source(self, source: str) -> TickLayout:
        """The same row layout, with the object source's kind for ``/objects``."""
        return TickLayout(self.m, self.k, self.p, self.robust, str(source))

    def new_row(self) -> np.ndarray:
        return np.zeros(self.size)

    def view(self, row: np.ndarray, name: str) -> np.ndarray:
        """A writable view of one field (a 0-d field is a length-1 view)."""
        o, shape = self.offsets[name]
        n = int(np.prod(shape)) if shape else 1
        return row[o:o + n].reshape(shape if shape else (1,))

    def views(self, row: np.ndarray) -> dict[str, np.ndarray]:
        return {name: self.view(row, name) for name in self.offsets}

    def scalar(self, row: np.ndarray, name: str) -> float:
        return float(row[self.offsets[name][0]])


def tick_messages(lay: TickLayout, row: np.ndarray, sphere_names: list[str], radii: np.ndarray
                  ) -> list[tuple[str, dict]]:
    """The per-tick topics of one row as the JSON messages of ``ncic.record.schemas``."""
    v = lay.views(row)
    t = float(row[0])
    b = lambda a: [bool(x) for x in a]  # noqa: E731
    lat = float(v["obj_latency"][0])  # JSON has no NaN: an unknown latency is null
    msgs = [
        ("/joint_state", {"t": t, "position": v["q"].tolist(), "velocity": v["dq"].tolist(),
                          "acceleration": v["qdd"].tolist(), "torque": v["tau"].tolist(),
                          "saturated": b(v["saturated"])}),
        ("/end_effector", {"t": t, "position": v["X"].tolist(), "desired": v["Xd"].tolist(),
                           "velocity": v["Xdot"].tolist()}),
        ("/objects", {"t": t, "positions": v["obj_pos"].tolist(), "valid": b(v["obj_valid"]),
                      "stamp": float(v["obj_stamp"][0]), "source": lay.source,
                      "latency": lat if math.isfinite(lat) else None}),
        ("/virtual_spheres", {"t": t, "spheres": [
            {"name": sphere_names[i], "center": v["centres"][i].tolist(), "radius": float(radii[i]),
             "force": v["forces"][i].tolist(), "active": bool(v["active"][i])} for i in range(lay.k)]}),
        ("/contact", {"t": t, "force": v["contact"].tolist()}),
        ("/loop", {"t": t, "period": float(v["period"][0]), "compute": float(v["compute"][0]),
                   "overrun": bool(v["overrun"][0])}),
    ]
    if lay.robust:
        msgs.append(("/robust", {"t": t, "ideal": v["Xv"].tolist(), "error": v["e"].tolist(),
                                 "correction": v["EV"].tolist()}))
    return msgs


def row_from_messages(lay: TickLayout, msgs: dict[str, dict], row: np.ndarray | None = None) -> np.ndarray:
    """The inverse of :func:`tick_messages`: one row from a tick's per-topic dicts (JSON or
    decoded CDR shape; a missing topic or field leaves zeros, an unknown ``/objects`` latency
    NaN). ``distance``, ``fade`` and ``regularised`` are not on any topic and stay 0. Used to
    convert JSON logs to rows."""
    row = lay.new_row() if row is None else row
    v = lay.views(row)

    def put(name: str, value) -> None:
        if value is not None:
            a = np.ravel(np.asarray(value, dtype=float))
            dst = v[name].reshape(-1)
            dst[: min(len(a), len(dst))] = a[: len(dst)]

    joint_state, end_effector, objects = (msgs.get(topic, {})
                                          for topic in ("/joint_state", "/end_effector", "/objects"))
    spheres, contact, loop, robust = (msgs.get(topic, {})
                                      for topic in ("/virtual_spheres", "/contact", "/loop", "/robust"))
    t = next((m["t"] for m in msgs.values() if "t" in m), 0.0)
    row[0] = t
    for name, key in (("q", "position"), ("dq", "velocity"), ("qdd", "acceleration"), ("tau", "torque"),
                      ("saturated", "saturated")):
        put(name, joint_state.get(key))
    for name, key in (("X", "position"), ("Xd", "desired"), ("Xdot", "velocity")):
        put(name, end_effector.get(key))
    put("obj_pos", objects.get("positions"))
    put("obj_valid", objects.get("valid"))
    put("obj_stamp", objects.get("stamp", t if objects else None))
    lat = objects.get("latency")  # null (JSON), NaN (CDR) or absent (logs from before): unknown
    put("obj_latency", math.nan if lat is None else lat)
    sphere_list = spheres.get("spheres") or []
    if sphere_list:
        put("centres", [s["center"] for s in sphere_list])
        put("forces", [s["force"] for s in sphere_list])
        put("active", [s["active"] for s in sphere_list])
    put("contact", contact.get("force"))
    for name in ("period", "compute", "overrun"):
        put(name, loop.get(name))
    if lay.robust:
        for name, key in (("Xv", "ideal"), ("e", "error"), ("EV", "correction")):
            put(name, robust.get(key))
    return row

"""``objects.source.kind: simulated``: the backend's simulated camera (what runs did before
sources existed). The sim backend models the camera (``backend.camera``: rate, latency, noise,
dropouts, seeded) in lockstep with the plant, so the reading is taken in the tick, not in a
thread: a run stays deterministic for its seed.
"""

from __future__ import annotations

from hal.base import ObjectReading
from hal.objects.base import ObjectSource
from hal.objects.registry import SourceContext, register_source


class SimulatedSource(ObjectSource):
    kind = "simulated"
    threaded = False

    def __init__(self, backend) -> None:
        super().__init__([])
        self.backend = backend
        cam = getattr(getattr(backend, "cfg", None), "camera", None)
        self.rate_hz = getattr(cam, "rate_hz", None)
        # the simulated camera shows the world as it was latency_s ago (0: the ideal camera)
        self.latency_s = float(getattr(cam, "latency_s", 0.0) or 0.0)

    def _on_configure(self) -> None:
        pass

    def read(self, t: float) -> ObjectReading:
        return self.backend.read_objects()

    def describe(self) -> str:
        return f"simulated (the {type(self.backend).__name__}'s camera)"


@register_source("simulated")
def _make(ctx: SourceContext) -> SimulatedSource:
    return SimulatedSource(ctx.backend)

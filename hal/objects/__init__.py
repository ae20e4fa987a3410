"""Object sources (``objects.source.kind``): simulated, udp, camera. See :mod:`hal.objects.base`."""

from hal.objects.base import Frame, ObjectSource
from hal.objects.registry import SourceContext, available_sources, create_source, open_source, register_source

__all__ = ["Frame", "ObjectSource", "SourceContext", "available_sources", "create_source", "open_source",
           "register_source"]

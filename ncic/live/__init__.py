"""Watch a run live: a Foxglove WebSocket stream of the log's topics (issue 13).

>>> live = LiveStream("127.0.0.1", 0)              # binds now; prints ncic: live: ws://127.0.0.1:PORT
>>> rec, handles = live.attach(session, rec)         # the runner: fan out to recorder + stream
>>> rec.push_tick(row); rec.push(handles["/tf"], t, msg)  # throttled, never blocks
>>> rec.close()                                     # closes the recorder, then the stream

The encoding is pluggable (:mod:`ncic.live.encoding`): JSON with the log's JSON Schemas today.

Contract for the tick pipeline and a binary log encoding:

* the runner calls ``rec, handles = session.live.attach(session, rec, handles)`` once, after opening the
  recorder and before the drives are enabled (``rec`` may be None, ``handles`` the recorder's
  ``{topic: handle}`` or None); the returned :class:`Fanout` has the recorder's interface
  (``add_topic``, ``push(handle, t, msg)``, ``add_tick_layout``, ``push_tick(row)``, ``event``,
  ``close``, ``dropped``, ``topics``) and maps the recorder's int handles back to topics; a tick
  layout already registered on the recorder is picked up;
* a binary encoder is any object with ``channels(topics)``, ``encode(topic, t, msg)`` and
  ``encode_tick(layout, row, names, radii)`` (:class:`LiveEncoder`), passed as
  ``LiveStream(encoder=...)``; it runs on the stream's thread.
"""

from .encoding import ChannelSpec, JsonEncoder, LiveEncoder
from .stream import DEFAULT_HOST, DEFAULT_PORT, Fanout, LiveError, LiveStats, LiveStream, parse_address

__all__ = ["ChannelSpec", "DEFAULT_HOST", "DEFAULT_PORT", "Fanout", "JsonEncoder", "LiveEncoder", "LiveError",
           "LiveStats", "LiveStream", "parse_address"]

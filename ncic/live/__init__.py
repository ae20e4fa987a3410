"""Watch a run live: a Foxglove WebSocket stream of the log's topics (issue 13).

>>> live = LiveStream("127.0.0.1", 0)              # binds now; prints ncic: live: ws://127.0.0.1:PORT
>>> rec, h = live.attach(session, rec, h)          # the runner: fan out to recorder + stream
>>> rec.push_tick(row); rec.push(h["/tf"], t, msg)  # throttled, never blocks
>>> rec.close()                                     # closes the recorder, then the stream

The encoding is pluggable (:mod:`ncic.live.encoding`): JSON with the log's JSON Schemas today.
"""

from .encoding import ChannelSpec, JsonEncoder, LiveEncoder
from .stream import DEFAULT_HOST, DEFAULT_PORT, Fanout, LiveError, LiveStats, LiveStream, parse_address

__all__ = ["ChannelSpec", "DEFAULT_HOST", "DEFAULT_PORT", "Fanout", "JsonEncoder", "LiveEncoder", "LiveError",
           "LiveStats", "LiveStream", "parse_address"]

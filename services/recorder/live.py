"""The live view: the recorder's channels served to the Foxglove app over its WebSocket protocol (foxglove-sdk).

The same topics, schemas and bytes as the files; a client that connects late sees the messages from then
on (and the arm's geometry and URDF, re-sent once a second while anyone may be watching).
"""

from __future__ import annotations

import logging

from .schemas import Channel

log = logging.getLogger("curvvae.recorder.live")


class LiveView:
    def __init__(self, host: str, port: int) -> None:
        import foxglove

        self._foxglove = foxglove
        self.server = foxglove.start_server(name="curvvae-recorder", host=host, port=port)
        self.port = self.server.port
        self._channels: dict[str, object] = {}

    def log(self, ch: Channel, data: bytes, log_ns: int) -> None:
        c = self._channels.get(ch.topic)
        if c is None:
            fg = self._foxglove
            c = self._channels[ch.topic] = fg.Channel(
                ch.topic, message_encoding=ch.message_encoding,
                schema=fg.Schema(name=ch.schema_name, encoding=ch.schema_encoding, data=ch.schema))
        c.log(data, log_time=log_ns)

    def close(self) -> None:
        try:
            self.server.stop()
        except Exception as e:  # stopping must not hide why the recorder stops
            log.debug("live view stop: %s", e)

"""A live view: ROS topics served on a Foxglove WebSocket server.

:class:`LiveView` subscribes to the given topics on a node (raw CDR, as
the recorder takes them) and logs every message unchanged on a channel of
a ``foxglove-sdk`` server, with the ``ros2msg`` schema a bag carries (the
``.msg`` text and its dependencies, :func:`carry_follower.io.bag.msg_definition_text`)
and message encoding ``cdr``: Foxglove decodes them as it decodes a
rosbag2 MCAP, so one layout serves live runs and recorded bags.

The server binds 127.0.0.1 unless told otherwise.  It speaks the
subprotocol ``foxglove.sdk.v1``; a client offering only
``foxglove.websocket.v1`` is refused during the handshake: offer both.
"""

from __future__ import annotations

from ..io.bag import get_message_class, msg_definition_text, normalize_type_name

DEFAULT_PORT = 8765
DEFAULT_HOST = "127.0.0.1"


def _foxglove():
    try:
        import foxglove
    except ImportError as exc:  # pragma: no cover - pinned in requirements
        raise RuntimeError(
            "the live view needs the 'foxglove-sdk' package (pip install "
            "-r requirements.txt)") from exc
    return foxglove


class LiveView:
    """Serve ``topics`` (``{topic: type}``) of ``node`` on
    ``ws://host:port`` (port 0: any free port, see :attr:`port`)."""

    def __init__(self, node, topics: dict[str, str], host: str = DEFAULT_HOST,
                 port: int = DEFAULT_PORT, name: str = "carry_follower"):
        fg = _foxglove()
        self.node = node
        self.context = fg.Context()
        self.channels = {}
        self.counts = {t: 0 for t in topics}
        for topic, type_name in topics.items():
            type_name = normalize_type_name(type_name)
            schema = fg.Schema(name=type_name, encoding="ros2msg",
                               data=msg_definition_text(type_name).encode())
            ch = fg.Channel(topic, schema=schema, message_encoding="cdr",
                            context=self.context)
            self.channels[topic] = ch
            node.create_subscription(get_message_class(type_name), topic,
                                     self._forward(topic, ch), 100, raw=True)
        self.server = fg.start_server(name=name, host=host, port=port,
                                      context=self.context)
        self.host = host

    @property
    def port(self) -> int:
        return self.server.port

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def _forward(self, topic: str, channel):
        def cb(data: bytes) -> None:
            self.counts[topic] += 1
            channel.log(bytes(data),
                        log_time=self.node.get_clock().now().nanoseconds)
        return cb

    def close(self) -> None:
        self.server.stop()
        for ch in self.channels.values():
            ch.close()

"""A live Foxglove feed of the run: what ``run.mcap`` records, on the same topics,
schemas and encodings, served as it happens on Foxglove's WebSocket protocol
(``foxglove-sdk``'s server), for Foxglove Studio's "Open connection".

``[operator.foxglove] enabled = true`` (and ``bind``, ``127.0.0.1:8765`` by
default). The feed is an outlet of the run.mcap writer's process
(:mod:`operator_site.mcap_record`): the messages are built and encoded once, in
that process, and each goes to the file and to the feed, so the feed costs the
operator's loop nothing and says exactly what the file says (a message reaches
a viewer within the writer's batch period, 0.1 s).

Decisions made here: a viewer that cannot keep up loses messages (the server's
backlog per client is bounded, :data:`BACKLOG_MESSAGES`), never the file or the
run. A port that cannot be bound stops the feed with one error; the run and its
file go on.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping

import foxglove

from tp_common.ros2 import messages as m

log = logging.getLogger("tp-operator")

#: Messages kept for each client that has not read them yet (then dropped).
BACKLOG_MESSAGES = 4096


class FoxgloveFeed:
    """The feed's WebSocket server and one channel per topic.

    Parameters
    ----------
    host, port : where it listens (port 0: a free one, :attr:`port`).
    topics : each topic's ROS 2 message type, as run.mcap has them.
    metadata : each topic's channel metadata (QoS, type hash), as run.mcap has them.
    """

    def __init__(
        self,
        host: str,
        port: int,
        topics: Mapping[str, str],
        metadata: Mapping[str, dict[str, str]],
    ) -> None:
        # A context of its own: the feed's channels reach its server only.
        self._context = foxglove.Context()
        self._channels = {
            topic: foxglove.Channel(
                topic,
                message_encoding="cdr",
                schema=foxglove.Schema(
                    name=msgtype, encoding="ros2msg", data=m.msgdef(msgtype).encode()
                ),
                metadata=dict(metadata.get(topic, {})),
                context=self._context,
            )
            for topic, msgtype in topics.items()
        }
        self._server = foxglove.start_server(
            name="telepresence-delay tp-operator",
            host=host,
            port=port,
            context=self._context,
            message_backlog_size=BACKLOG_MESSAGES,
        )
        #: The port it listens on.
        self.port = self._server.port
        #: Messages logged to it, by topic.
        self.sent = dict.fromkeys(topics, 0)

    def add(self, topic: str, log_ns: int, data: bytes) -> None:
        """Send one encoded message (CDR) of ``topic``, logged at ``log_ns``."""
        self._channels[topic].log(data, log_time=log_ns)
        self.sent[topic] += 1

    def close(self) -> None:
        """Stop serving."""
        self._server.stop()


__all__ = ["BACKLOG_MESSAGES", "FoxgloveFeed"]

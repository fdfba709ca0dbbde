"""The channel between two ROS 2 domains (``[channel] interface = "ros2"``, docs/ros2.md).

The robot's side is domain ``[ros2] domain_id``, the operator's ``operator_domain_id``. Every
data key of the robot's domain (``<dom>/<topic>/<type>/<hash>``) is forwarded into the
operator's through the robot's downlink, and ``cmd_vel`` (under the robot's namespace) from
the operator's domain back through its uplink: the same :class:`~channel.node.Link` objects,
impairers and release thread as the native keys, so one delay, loss and reordering model and
one set of counters govern the robot's whole network, reconfigured by ``channel/config`` alike.
So ``ROS_DOMAIN_ID=1 ros2 topic echo /pose`` on the operator's side shows the delayed stream.

Decisions made here:

* Payloads and attachments pass through unchanged: the channel never parses them (a ROS 2
  subscriber then sees the publisher's own sequence numbers and source timestamps).
* Not forwarded down: ``cmd_vel`` (it goes up; forwarding it back down would loop) and the
  ground truth (``[ros2] truth_topic``: as in the native mode, the truth never passes through
  the channel).
* The graph is mirrored, not delayed: each liveliness token of one domain (``@ros2_lv/<dom>/...``)
  is declared again in the other with the domain replaced, so that ROS 2 tools on either side
  see the nodes and endpoints of the other (``ros2 topic echo`` needs the publisher's type),
  and the operator sees the robot's ``/cmd_vel`` subscription. Tokens the channel declared
  itself are never mirrored back. At most :data:`MAX_MIRRORED` tokens are mirrored; more are
  counted and left out.
* Tokens are declared on a thread of their own, never in Zenoh's callback.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable

import zenoh

from channel.node import Link
from tp_common.config import RunConfig
from tp_common.ros2.rmw import ADMIN_SPACE, check_namespace

log = logging.getLogger("tp-channel")

#: Most liveliness tokens mirrored (both ways together).
MAX_MIRRORED = 4096
#: The velocity command's topic (relative to the robot's namespace).
CMD_VEL = "cmd_vel"


class RosBridge:
    """Forwards one robot's ROS 2 traffic between its domain and the operator's.

    Parameters
    ----------
    session : the channel's Zenoh session.
    cfg : the run; ``[ros2]`` names the domains, the namespace and the truth topic.
    downlink, uplink : the robot's two links.
    """

    def __init__(self, session: zenoh.Session, cfg: RunConfig, downlink: Link, uplink: Link):
        ros = cfg.ros2
        self._robot_dom, self._op_dom = ros.domain_id, ros.operator_domain_id
        ns = check_namespace(ros.namespace).strip("/")
        self._ns_prefix = f"{ns}/" if ns else ""
        self._not_down = {self._ns_prefix + CMD_VEL}
        if ros.truth_topic:
            self._not_down.add(self._ns_prefix + ros.truth_topic.strip("/"))
        self._down, self._up = downlink, uplink
        self._session = session
        self._subs = [
            session.declare_subscriber(f"{self._robot_dom}/**", self._on_robot_data),
            session.declare_subscriber(
                f"{self._op_dom}/{self._ns_prefix}{CMD_VEL}/**", self._on_operator_data
            ),
        ]
        # The graph mirror: its own thread declares and undeclares tokens.
        self._mine: set[str] = set()
        self._tokens: dict[str, zenoh.LivelinessToken] = {}
        self.not_mirrored = 0
        self._jobs: queue.Queue[tuple[str, bool] | None] = queue.Queue()
        self._thread = threading.Thread(target=self._serve, name="channel-ros2-graph", daemon=True)
        self._thread.start()
        lv = session.liveliness()
        self._lv_subs = [
            lv.declare_subscriber(f"{ADMIN_SPACE}/{src}/**", self._on_token(src, dst), history=True)
            for src, dst in ((self._robot_dom, self._op_dom), (self._op_dom, self._robot_dom))
        ]
        log.info(
            "ROS 2: forwarding domain %d to %d, %s back",
            self._robot_dom,
            self._op_dom,
            self._ns_prefix + CMD_VEL,
        )

    def _link_topic(self, rest: str) -> str:
        """A key's ``<topic>/<type>/<hash>`` without the namespace: what the link's priority
        and FIFO order go by (``pose/...``, ``camera/image_raw/...``, ``cmd_vel/...``)."""
        p = self._ns_prefix
        return rest[len(p) :] if p and rest.startswith(p) else rest

    def _on_robot_data(self, sample: zenoh.Sample) -> None:
        now = time.monotonic()
        key = str(sample.key_expr)
        rest = key.partition("/")[2]
        if rest.rsplit("/", 2)[0] in self._not_down:
            return
        att = sample.attachment
        self._down.forward(
            now,
            self._link_topic(rest),
            sample.payload.to_bytes(),
            att.to_bytes() if att is not None else None,
            f"{self._op_dom}/{rest}",
        )

    def _on_operator_data(self, sample: zenoh.Sample) -> None:
        now = time.monotonic()
        rest = str(sample.key_expr).partition("/")[2]
        att = sample.attachment
        self._up.forward(
            now,
            self._link_topic(rest),
            sample.payload.to_bytes(),
            att.to_bytes() if att is not None else None,
            f"{self._robot_dom}/{rest}",
        )

    def _on_token(self, src: int, dst: int) -> Callable[[zenoh.Sample], None]:
        head = f"{ADMIN_SPACE}/{src}/"

        def on_token(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            if key in self._mine:  # one of ours, mirrored from the other side
                return
            mirror = f"{ADMIN_SPACE}/{dst}/{key[len(head) :]}"
            self._jobs.put((mirror, sample.kind == zenoh.SampleKind.PUT))

        return on_token

    def _serve(self) -> None:
        lv = self._session.liveliness()
        while (job := self._jobs.get()) is not None:
            key, alive = job
            if alive and key not in self._tokens:
                if len(self._tokens) >= MAX_MIRRORED:
                    self.not_mirrored += 1
                    continue
                self._mine.add(key)  # before declaring: its own event must find it
                try:
                    self._tokens[key] = lv.declare_token(key)
                except zenoh.ZError as exc:
                    self._mine.discard(key)
                    log.debug("cannot mirror token %s: %s", key, exc)
            elif not alive and (token := self._tokens.pop(key, None)) is not None:
                token.undeclare()

    def close(self) -> None:
        """Stop forwarding; the mirrored tokens go."""
        for sub in self._subs:
            sub.undeclare()
        for lsub in self._lv_subs:
            lsub.undeclare()
        self._jobs.put(None)
        self._thread.join(5.0)
        for token in self._tokens.values():
            token.undeclare()
        self._tokens.clear()


__all__ = ["MAX_MIRRORED", "RosBridge"]

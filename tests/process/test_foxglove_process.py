"""The live Foxglove feed (operator_site/foxglove_feed.py): the real operator, robot
and channel, and a client that speaks Foxglove's WebSocket protocol as Foxglove
Studio does (``foxglove.sdk.v1``, with the messages of ``foxglove.websocket.v1``:
serverInfo, advertise, subscribe, binary message data). Every topic run.mcap
records is advertised with run.mcap's schema and encoding, and each one's
messages arrive and decode as the ROS 2 messages they say they are."""

from __future__ import annotations

import asyncio
import json
import math
import struct
import subprocess
import time
from pathlib import Path
from typing import Any

import aiohttp
from conftest import start, write_config

from operator_site.mcap_record import CAMERA_TOPIC, read_messages
from tp_common.ros2 import messages as m
from tp_common.session import free_port

#: Foxglove's WebSocket subprotocols (the SDK's server speaks the first; its
#: messages are those of the second), and the binary opcode of a message.
SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")
MESSAGE_DATA = 0x01
#: How long the client listens (s).
LISTEN_S = 12.0


async def _listen(url: str, seconds: float) -> tuple[dict[int, dict[str, Any]], dict[str, list]]:
    """Connect as a Foxglove client, subscribe to every channel, and decode what
    comes for ``seconds``: the channels advertised, and each topic's messages."""
    channels: dict[int, dict[str, Any]] = {}
    got: dict[str, list] = {}
    async with aiohttp.ClientSession() as http:
        deadline = time.monotonic() + 120.0
        while True:  # the operator serves it once the robot has answered
            try:
                ws = await http.ws_connect(url, protocols=SUBPROTOCOLS)
                break
            except aiohttp.ClientError:
                if time.monotonic() > deadline:
                    raise
                await asyncio.sleep(0.2)
        async with ws:
            assert ws.protocol in SUBPROTOCOLS
            subs: dict[int, dict[str, Any]] = {}
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                try:
                    msg = await ws.receive(timeout=max(0.01, end - time.monotonic()))
                except TimeoutError:
                    break
                if msg.type == aiohttp.WSMsgType.TEXT:
                    body = json.loads(msg.data)
                    if body["op"] == "advertise":
                        new = []
                        for ch in body["channels"]:
                            channels[ch["id"]] = ch
                            sub_id = len(subs) + 1
                            subs[sub_id] = ch
                            new.append({"id": sub_id, "channelId": ch["id"]})
                        await ws.send_str(json.dumps({"op": "subscribe", "subscriptions": new}))
                elif msg.type == aiohttp.WSMsgType.BINARY:
                    data = msg.data
                    if data[0] != MESSAGE_DATA:
                        continue
                    sub_id, log_ns = struct.unpack_from("<IQ", data, 1)
                    ch = subs[sub_id]
                    decoded = m.decode(bytes(data[13:]), ch["schemaName"])
                    got.setdefault(ch["topic"], []).append((log_ns, time.time_ns(), decoded))
                elif msg.type in (aiohttp.WSMsgType.CLOSED, aiohttp.WSMsgType.ERROR):
                    break
    return channels, got


def test_the_foxglove_feed_serves_what_run_mcap_records_live(
    tmp_path: Path, endpoint: str, procs: list[subprocess.Popen[str]]
) -> None:
    port = free_port()
    cfg = str(
        write_config(
            tmp_path / "run.toml",
            f"""
[zenoh]
endpoint = "{endpoint}"
[operator]
out_dir = "{tmp_path / "runs"}"
[operator.raster]
legs = 2
leg_m = 0.8
step_m = 0.4
[operator.foxglove]
enabled = true
bind = "127.0.0.1:{port}"
""",
        )
    )
    procs.append(start("channel", "--config", cfg))
    procs.append(start("remote_site", "--config", cfg))
    operator = start("operator_site", "--config", cfg)
    procs.append(operator)
    try:
        channels, got = asyncio.run(_listen(f"ws://127.0.0.1:{port}", LISTEN_S))
    except aiohttp.ClientError:
        operator.kill()
        raise AssertionError(f"no feed; the operator said: {operator.communicate()}") from None
    out, err = operator.communicate(timeout=180)
    assert operator.returncode == 0, err
    assert f"foxglove feed at ws://127.0.0.1:{port}" in out

    run_dir = next((tmp_path / "runs").iterdir())
    recorded = read_messages(run_dir / "run.mcap")
    file_topics = {t for t, _, _ in recorded.messages}
    advertised = {c["topic"]: c for c in channels.values()}
    # The same topics, each with run.mcap's schema, in ROS 2's encodings.
    assert set(advertised) == file_topics, (sorted(advertised), sorted(file_topics))
    for topic, ch in advertised.items():
        assert ch["encoding"] == "cdr" and ch["schemaEncoding"] == "ros2msg", ch
        assert ch["schema"] == m.msgdef(ch["schemaName"]), topic
    print({t: len(v) for t, v in got.items()})
    # Each topic's messages arrived live and decode as what they say they are.
    for topic in file_topics:
        assert len(got.get(topic, [])) >= (3 if topic == CAMERA_TOPIC else 20), (topic, got.keys())
    for topic in ("/ground_truth/pose", "/pose", "/estimate/asekf"):
        for _, _, msg in got[topic]:
            pose = msg.pose.pose if hasattr(msg.pose, "pose") else msg.pose
            assert math.isfinite(pose.position.x) and abs(pose.position.x) < 5.0
    image = got[CAMERA_TOPIC][-1][2]
    assert image.encoding == "rgb8" and len(image.data) == 3 * image.width * image.height
    # Live: a command reaches the client well within a second of its sending (the
    # writer's batches are 0.1 s); a replay of the file at the end would not.
    lags = sorted((recv - log) * 1e-9 for log, recv, _ in got["/cmd_vel"])
    assert lags[len(lags) // 2] < 1.0, lags[len(lags) // 2]
    summary = json.loads((run_dir / "metrics.json").read_text())["foxglove"]
    assert summary["port"] == port and not summary["error"]
    assert summary["sent"]["/cmd_vel"] >= len(got["/cmd_vel"])

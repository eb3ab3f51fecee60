"""The live view speaks Foxglove's WebSocket protocol: a client sees the recorder's channels advertised with
their schemas, subscribes, and receives the messages as they are written."""

from __future__ import annotations

import asyncio
import json
import socket
import tempfile
from pathlib import Path

import aiohttp

from services.recorder.core import Recorder, RecorderConfig
from services.recorder.live import LiveView

from .helpers import Clock, execution


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def _client(port: int, live: LiveView, rec: Recorder, clock: Clock) -> tuple[dict, list[bytes]]:
    async with aiohttp.ClientSession() as http:
        async with http.ws_connect(f"ws://127.0.0.1:{port}", protocols=("foxglove.sdk.v1", "foxglove.websocket.v1")) as ws:
            advertised: dict = {}
            got: list[bytes] = []
            # the channels appear once the recorder writes to them
            await asyncio.get_running_loop().run_in_executor(None, execution, rec.handle, clock, "live-1", 100)
            deadline = asyncio.get_running_loop().time() + 20
            subscribed = False
            while asyncio.get_running_loop().time() < deadline:
                try:
                    msg = await ws.receive(timeout=1.0)
                except asyncio.TimeoutError:
                    msg = None
                if msg is not None and msg.type == aiohttp.WSMsgType.TEXT:
                    body = json.loads(msg.data)
                    if body.get("op") == "advertise":
                        for ch in body["channels"]:
                            advertised[ch["topic"]] = ch
                elif msg is not None and msg.type == aiohttp.WSMsgType.BINARY and msg.data[0] == 1:
                    got.append(msg.data[13:])  # opcode, subscription id (u32), log time (u64), payload
                if "/robot/state" in advertised and not subscribed:
                    await ws.send_str(json.dumps({"op": "subscribe", "subscriptions": [
                        {"id": 1, "channelId": advertised["/robot/state"]["id"]}]}))
                    subscribed = True
                    await asyncio.get_running_loop().run_in_executor(None, execution, rec.handle, clock, "live-2", 50)
                if len(got) >= 50:
                    break
            return advertised, got


def test_a_foxglove_client_sees_the_channels_and_their_messages():
    port = _free_port()
    live = LiveView("127.0.0.1", port)
    clock = Clock()
    with tempfile.TemporaryDirectory() as d:
        rec = Recorder(RecorderConfig(directory=Path(d)), live=live, wall_ns=clock.wall_ns, mono_s=clock.mono_s)
        try:
            advertised, got = asyncio.run(_client(port, live, rec, clock))
        finally:
            rec.close()
            live.close()
    state = advertised["/robot/state"]
    assert state["encoding"] == "json" and state["schemaName"] == "curvvae.RobotState"
    assert json.loads(state["schema"])["properties"]["q_rad"]["type"] == "array"
    assert advertised["/tf"]["schemaName"] == "foxglove.FrameTransforms"
    assert advertised["/tf"]["encoding"] == "protobuf"
    assert len(got) >= 50
    first = json.loads(got[0])
    assert set(first) >= {"q_rad", "tip_position_m", "seq", "stamp_s"}

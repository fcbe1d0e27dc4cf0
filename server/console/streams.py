"""The console's two WebSockets: ``/ws/video`` (binary header + JPEG per stream, credit-based flow control:
a slow client gets the newest frame, never a backlog) and ``/ws/telemetry`` (JSON at frame rate, a
heartbeat when no frame comes). Message formats: ``server/console/wire.py`` and docs/console.md."""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import time
from typing import Any

from fastapi import APIRouter, WebSocket
from starlette.websockets import WebSocketDisconnect, WebSocketState

from server import limits
from server.console.deps import LoopDep, StateDep
from server.console.feed import FramePacket
from server.console.loop import PerceptionLoop
from server.console.wire import STREAMS, pack_frame
from server.study.modalities import shows_overlay

log = logging.getLogger("safear.app")

VIDEO_WINDOW_FRAMES = 2
"""Frames a video client may have unacknowledged before the server waits (per stream)."""
ACK_TIMEOUT_S = 2.0
"""A client that acknowledges nothing for this long is assumed to have lost acks; its credit is reset."""
HEARTBEAT_S = 0.5

router = APIRouter()


# ---------------------------------------------------------------------------------------------- helpers
def _dumps(obj: Any) -> str:
    return json.dumps(obj, allow_nan=False, separators=(",", ":"))


async def send(ws: WebSocket, data: bytes | str) -> None:
    """Send one message; a client that has read nothing for ``limits.WS_SEND_TIMEOUT_S`` (its buffers full)
    is dropped rather than holding the stream (raises ``ConnectionError``)."""
    try:
        async with asyncio.timeout(limits.WS_SEND_TIMEOUT_S):  # no extra task per message (wait_for makes one)
            if isinstance(data, bytes):
                await ws.send_bytes(data)
            else:
                await ws.send_text(data)
    except TimeoutError:
        raise ConnectionError("client reads nothing: send timed out") from None


async def close_quietly(ws: WebSocket, code: int = 1000) -> None:
    if ws.client_state == WebSocketState.CONNECTED and ws.application_state == WebSocketState.CONNECTED:
        with contextlib.suppress(Exception):
            await ws.close(code=code)


class _Credit:
    """Credit-based flow control for one video client (asyncio side)."""

    def __init__(self, window: int) -> None:
        self.window = max(1, window)
        self.inflight = 0
        self._event = asyncio.Event()
        self._event.set()

    def take(self) -> None:
        self.inflight += 1
        if self.inflight >= self.window:
            self._event.clear()

    def release(self) -> None:
        self.inflight = max(0, self.inflight - 1)
        if self.inflight < self.window:
            self._event.set()

    async def wait(self, timeout: float) -> None:
        try:
            await asyncio.wait_for(self._event.wait(), timeout)
        except asyncio.TimeoutError:
            self.inflight = 0  # acks lost (or a client that never acks): start over
            self._event.set()


def _safe_jpeg(packet: FramePacket, stream: str) -> bytes | None:
    try:
        return packet.jpeg(stream)
    except Exception:
        return None


def _engine_brief(loop: PerceptionLoop) -> dict[str, Any]:
    st = loop.status()
    return {
        "state": st["state"], "source": st["source"], "fps": st["fps"], "dropped": st["dropped"],
        "errors": sum(st["errors"].values()), "last_error": st["last_error"],
        "source_state": st.get("source_state"),
        # [server] present = "every_frame": how often stages 2-5 finish (the registration's refresh rate)
        "perception_fps": (st.get("perception") or {}).get("fps"),
    }


def _session_json(loop: PerceptionLoop) -> dict | None:
    active = loop.sessions.active
    return active.to_json() if active is not None else None


def _hello(loop: PerceptionLoop) -> dict:
    return {
        "type": "hello", "send_ms": time.time() * 1e3, "engine": _engine_brief(loop),
        "session": _session_json(loop), "calibration": loop.calibration_info(),
    }


def _heartbeat(loop: PerceptionLoop) -> dict:
    latest = loop.latest
    now_ms = time.time() * 1e3
    return {
        "type": "heartbeat",
        "send_ms": now_ms,
        "latest": None if latest is None else {
            "seq": latest.seq, "capture_ms": latest.capture_wall_s * 1e3, "age_ms": now_ms - latest.capture_wall_s * 1e3,
        },
        "engine": _engine_brief(loop),
        "session": _session_json(loop),
    }


def _frame_text(packet: FramePacket, loop: PerceptionLoop) -> str:
    """The packet's telemetry message; serialised once per packet, only ``send_ms`` is added per client."""
    body = packet.wire_cache.get("telemetry")
    if body is None:
        body = _dumps({
            "type": "frame",
            "seq": packet.seq,
            "capture_ms": packet.capture_wall_s * 1e3,
            "processed_ms": packet.result.processed_wall_s * 1e3,
            **packet.summary,
            "timing_ms": packet.timing.json() if packet.timing is not None else None,  # latency budget
            "engine": _engine_brief(loop),
            "session": _session_json(loop),
        })
        packet.wire_cache["telemetry"] = body
    now_ms = time.time() * 1e3
    return f'{body[:-1]},"send_ms":{now_ms:.3f},"age_ms":{now_ms - packet.capture_wall_s * 1e3:.1f}}}'


# ---------------------------------------------------------------------------------------------- streams
@router.websocket("/ws/video")
async def ws_video(ws: WebSocket, loop: LoopDep, state: StateDep) -> None:
    q = ws.query_params
    view = q.get("view", "operator")
    eyes = q.get("eyes", "mono")
    if view == "surgeon":
        sides = ["left", "right"] if eyes == "stereo" else [q.get("eye", "left") if q.get("eye") in ("left", "right") else "left"]
        requested: list[str] = []
    else:
        requested = [s for s in q.get("streams", "overlay_left,overlay_right").split(",") if s]
        sides = []
    if any(s not in STREAMS for s in requested) or (view not in ("operator", "surgeon")):
        await ws.close(code=1008, reason="unknown stream or view")
        return
    use_ack = q.get("ack", "1") != "0"

    def streams_for(modality: str | None) -> frozenset[str]:
        if view != "surgeon":
            return frozenset(requested)
        kind = "overlay" if shows_overlay(modality) else "plain"
        return frozenset(f"{kind}_{side}" for side in sides)

    await ws.accept()
    state.clients["video"] += 1
    current = streams_for(loop.sessions.modality)
    sub = loop.subscribe(asyncio.get_running_loop(), current)
    n_streams = max(1, len(current))
    credit = _Credit(VIDEO_WINDOW_FRAMES * n_streams)
    closed = asyncio.Event()

    async def receive() -> None:
        gate = limits.RateGate()
        try:
            while True:
                msg = await ws.receive()
                if msg["type"] == "websocket.disconnect":
                    break
                if not gate.hit(time.monotonic()):
                    await ws.close(code=1008, reason="too many messages")
                    break
                text = msg.get("text")
                if text and '"ack"' in text:
                    credit.release()
        except Exception:
            pass
        finally:
            closed.set()
            credit.release()

    receiver = asyncio.create_task(receive())
    try:
        last = 0
        while not closed.is_set() and not state.closing.is_set():
            if use_ack:
                await credit.wait(ACK_TIMEOUT_S)
            packet = await sub.next(after_seq=last, timeout=HEARTBEAT_S)
            if packet is None or closed.is_set():
                continue
            wanted = streams_for(loop.sessions.modality)
            if wanted != sub.streams:
                sub.streams = wanted  # the engine encodes what is wanted from the next frame on
            for stream in sorted(wanted):
                jpeg = packet.jpeg(stream) if packet.has_jpeg(stream) else await asyncio.to_thread(_safe_jpeg, packet, stream)
                if jpeg is None:
                    continue
                await send(ws, pack_frame(stream, packet, jpeg, send_wall_s=time.time()))
                if use_ack:
                    credit.take()
            last = packet.seq
    except (WebSocketDisconnect, RuntimeError, ConnectionError):
        pass
    except Exception:
        log.exception("video stream failed")
    finally:
        loop.unsubscribe(sub)
        receiver.cancel()
        state.clients["video"] -= 1
        await close_quietly(ws)

@router.websocket("/ws/telemetry")
async def ws_telemetry(ws: WebSocket, loop: LoopDep, state: StateDep) -> None:
    await ws.accept()
    state.clients["telemetry"] += 1
    sub = loop.subscribe(asyncio.get_running_loop(), frozenset())
    closed = asyncio.Event()

    async def receive() -> None:
        gate = limits.RateGate()
        try:
            while (await ws.receive())["type"] != "websocket.disconnect":
                if not gate.hit(time.monotonic()):
                    await ws.close(code=1008, reason="too many messages")
                    break
        except Exception:
            pass
        finally:
            closed.set()

    receiver = asyncio.create_task(receive())
    try:
        last = 0
        await send(ws, _dumps(_hello(loop)))
        while not closed.is_set() and not state.closing.is_set():
            packet = await sub.next(after_seq=last, timeout=HEARTBEAT_S)
            if closed.is_set():
                break
            if packet is not None:
                text = _frame_text(packet, loop)
                last = packet.seq
            else:
                text = _dumps(_heartbeat(loop))
            await send(ws, text)
    except (WebSocketDisconnect, RuntimeError, ConnectionError):
        pass
    except Exception:
        log.exception("telemetry stream failed")
    finally:
        loop.unsubscribe(sub)
        receiver.cancel()
        state.clients["telemetry"] -= 1
        await close_quietly(ws)

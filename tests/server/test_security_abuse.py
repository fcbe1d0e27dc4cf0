"""Issue 16 items 9 and 10 against a live server (uvicorn with ``safear serve``'s limits, loopback only):

- bodies are refused on their headers, before they are read: an unauthenticated 200 MiB upload is answered
  at once, and four of them leave the server's memory where it was;
- a normal viewer keeps its frame rate during a 1 s burst of 400 connections opened and dropped, and with
  23 abusive sockets (never acknowledging, never reading, sending garbage) plus 20 slow-header connections,
  which the server closes.

Every figure is printed. The 20 % bar is asserted only with ``SAFEAR_QUIET_MACHINE=1`` (nothing else
running); otherwise a loose floor that still catches a server that stalls under the load.
"""

from __future__ import annotations

import asyncio
import os
import random
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import psutil
import pytest

HERE = Path(__file__).resolve().parent
LIVE = HERE / "security_live.py"
QUIET = os.environ.get("SAFEAR_QUIET_MACHINE") == "1"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(*args: str) -> tuple[subprocess.Popen, int]:
    port = _free_port()
    proc = subprocess.Popen([sys.executable, str(LIVE), "--port", str(port), *args], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    deadline = time.time() + 60
    out = []
    while time.time() < deadline:
        line = proc.stdout.readline()
        if not line:
            if proc.poll() is not None:
                break
            continue
        out.append(line)
        if line.startswith("LISTENING"):
            threading.Thread(target=proc.stdout.read, daemon=True).start()  # drain
            return proc, port
    proc.kill()
    raise AssertionError("live console did not start:\n" + "".join(out))


def _stop(proc: subprocess.Popen) -> None:
    proc.terminate()
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()


@pytest.fixture
def exposed_server():
    proc, port = _start("--exposed", "tok-abuse-1")
    yield proc, port
    _stop(proc)


@pytest.fixture
def loopback_server():
    proc, port = _start()
    yield proc, port
    _stop(proc)


def _request_head(port: int, path: str, length: int, extra: str = "") -> bytes:
    return (f"POST {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nContent-Type: application/json\r\n"
            f"Content-Length: {length}\r\n{extra}\r\n").encode()


def _answer(sock: socket.socket, timeout: float) -> bytes:
    sock.settimeout(timeout)
    data = b""
    try:
        while b"\r\n\r\n" not in data:
            chunk = sock.recv(4096)
            if not chunk:
                break
            data += chunk
    except (socket.timeout, ConnectionError):
        pass
    return data


@pytest.mark.slow
def test_unauthenticated_bodies_refused_on_headers(exposed_server):
    proc, port = exposed_server
    ps = psutil.Process(proc.pid)
    big = 200 * 1024 * 1024
    # Refused at once, before a byte of the body was sent (the old server waited for the whole body).
    with socket.create_connection(("127.0.0.1", port)) as s:
        s.sendall(_request_head(port, "/api/pause", big))
        t0 = time.perf_counter()
        head = _answer(s, 3.0)
        waited = time.perf_counter() - t0
    print(f"\nrefused 200 MiB body on headers: {head.split(b' ', 2)[1:2]} after {waited * 1e3:.0f} ms")
    assert head.startswith(b"HTTP/1.1 401"), head
    # Authenticated but over the route's cap: 413 on the declared length, equally unread.
    with socket.create_connection(("127.0.0.1", port)) as s:
        s.sendall(_request_head(port, "/api/pause", big, "Authorization: Bearer tok-abuse-1\r\n"))
        head = _answer(s, 3.0)
    assert head.startswith(b"HTTP/1.1 413"), head
    # A chunked body (no Content-Length) is counted while it streams: 413 once past the route's 64 KiB.
    with socket.create_connection(("127.0.0.1", port)) as s:
        s.sendall(f"POST /api/session/start HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nContent-Type: application/json\r\n"
                  f"Authorization: Bearer tok-abuse-1\r\nTransfer-Encoding: chunked\r\n\r\n".encode())
        piece = b"a" * 16384
        sent = 0
        try:
            for _ in range(64):  # up to 1 MiB
                s.sendall(b"%x\r\n%s\r\n" % (len(piece), piece))
                sent += len(piece)
        except OSError:
            pass
        head = _answer(s, 3.0)
    print(f"chunked body: {head.split(b' ', 2)[1:2]} after {sent // 1024} KiB pushed")
    assert head.startswith(b"HTTP/1.1 413"), head
    # Four refused 200 MiB uploads, pushed as fast as the server lets them: memory stays put.
    rss0 = ps.memory_info().rss
    chunk = b"x" * (1024 * 1024)
    sent_total = 0
    for _ in range(4):
        with socket.create_connection(("127.0.0.1", port)) as s:
            s.sendall(_request_head(port, "/api/session/start", big))
            s.settimeout(5.0)
            try:
                for _ in range(200):
                    s.sendall(chunk)
                    sent_total += len(chunk)
            except (socket.timeout, ConnectionError, OSError):
                pass
    time.sleep(0.5)
    rss1 = ps.memory_info().rss
    print(f"server RSS {rss0 / 2**20:.0f} -> {rss1 / 2**20:.0f} MiB after 4 refused 200 MiB uploads "
          f"({sent_total / 2**20:.0f} MiB pushed before the server closed)")
    assert rss1 - rss0 < 64 * 2**20


# ---------------------------------------------------------------------------------------------- abuse
def _viewer(port: int, seconds: float, out: Path) -> subprocess.Popen:
    """The normal viewer in a process of its own; returns once it has its first image."""
    url = f"ws://127.0.0.1:{port}/ws/video?streams=overlay_left"
    proc = subprocess.Popen([sys.executable, str(LIVE), "--viewer", url, "--seconds", str(seconds), "--out", str(out)],
                            stdout=subprocess.PIPE, text=True)
    line = proc.stdout.readline()
    assert line.startswith("READY"), f"viewer did not start: {line!r} (rc {proc.poll()})"
    return proc


def _rate(stamps: list[float], t0: float, t1: float) -> float:
    return sum(1 for t in stamps if t0 <= t < t1) / max(t1 - t0, 1e-6)


UPGRADE = ("GET /ws/video?streams=overlay_left HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
           "Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n")


async def _burst(port: int, n: int, seconds: float) -> dict[str, int]:
    """``n`` connections over ``seconds``: each sends a WebSocket upgrade for the video and drops at once."""
    counts = {"opened": 0, "failed": 0}

    async def one() -> None:
        try:
            _, w = await asyncio.wait_for(asyncio.open_connection("127.0.0.1", port), 2.0)
            w.write(UPGRADE.format(port=port).encode())
            await w.drain()
            w.transport.abort()
            counts["opened"] += 1
        except (OSError, asyncio.TimeoutError):
            counts["failed"] += 1

    tasks = []
    batches = 20
    t0 = time.perf_counter()
    for b in range(batches):  # paced in batches: one sleep per connection overshoots on a loaded machine
        tasks += [asyncio.create_task(one()) for _ in range(n // batches)]
        await asyncio.sleep(max(0.0, t0 + (b + 1) * seconds / batches - time.perf_counter()))
    await asyncio.gather(*tasks)
    return counts


def _abusers(port: int, stop: threading.Event, stats: dict) -> list[threading.Thread]:
    """23 abusive WebSockets (8 never acknowledging, 8 never reading, 7 sending garbage) and 20 slow-header
    connections, held until ``stop``."""
    import websockets.sync.client as wsc

    url = f"ws://127.0.0.1:{port}/ws/video?streams=overlay_left,overlay_right"

    def never_ack() -> None:
        try:
            with wsc.connect(url, max_size=None, open_timeout=5) as ws:
                stats["ws_open"] += 1
                while not stop.is_set():
                    try:
                        ws.recv(timeout=0.2)
                    except TimeoutError:
                        pass
        except Exception as exc:
            stats.setdefault("ws_refused", 0)
            stats["ws_refused"] += 1 if "429" in str(exc) else 0
            stats["ws_closed"] += 1

    def never_read() -> None:
        s = socket.socket()
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        try:
            s.connect(("127.0.0.1", port))
            s.sendall(UPGRADE.format(port=port).encode().replace(b"overlay_left", b"overlay_left,overlay_right"))
            stats["ws_open"] += 1
            stop.wait()
        except OSError:
            stats["ws_closed"] += 1
        finally:
            s.close()

    def garbage() -> None:
        rnd = random.Random(7)
        try:
            with wsc.connect(url, max_size=None, open_timeout=5) as ws:
                stats["ws_open"] += 1
                while not stop.is_set():
                    ws.send(bytes(rnd.getrandbits(8) for _ in range(256)))
                    ws.send("{not json" * 20)
        except Exception:
            stats["ws_closed"] += 1  # the server closed a flooding client

    def slow_headers() -> None:
        s = socket.socket()
        try:
            s.connect(("127.0.0.1", port))
            s.sendall(f"GET /api/state HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n".encode())
            s.settimeout(0.5)
            t0 = time.time()
            while time.time() - t0 < 12.0:  # until the server closes it (or clearly never will)
                try:
                    s.sendall(b"X-a: b\r\n")
                    if s.recv(1) == b"":
                        stats["slow_closed_after"].append(time.time() - t0)
                        return
                except socket.timeout:
                    continue
                except OSError:
                    stats["slow_closed_after"].append(time.time() - t0)
                    return
        except OSError:
            stats["slow_closed_after"].append(0.0)
        finally:
            s.close()

    # Slow-header connections first, so that they are admitted (within the per-client connection rate) and
    # their closing shows the header timeout.
    threads = [threading.Thread(target=f, daemon=True)
               for f in [slow_headers] * 20 + [never_ack] * 8 + [never_read] * 8 + [garbage] * 7]
    for i, t in enumerate(threads):
        t.start()
        if i == 19:
            time.sleep(0.3)
    return threads


@pytest.mark.slow
def test_viewer_keeps_its_frame_rate_under_abuse(loopback_server, tmp_path):
    _, port = loopback_server
    out = tmp_path / "viewer.txt"
    baseline_s, burst_s, abuse_s, settle_s = 3.0, 1.0, 4.0, 2.5
    total = 1.0 + baseline_s + burst_s + settle_s + abuse_s + 1.0
    viewer = _viewer(port, total, out)
    time.sleep(1.0)  # warm up
    b0 = time.time()
    time.sleep(baseline_s)
    burst0 = time.time()
    burst = asyncio.run(_burst(port, 400, burst_s))
    burst1 = time.time()
    time.sleep(settle_s)  # the burst used up the per-client connection budget: let it refill
    stop = threading.Event()
    stats = {"ws_open": 0, "ws_closed": 0, "slow_closed_after": []}
    abusers = _abusers(port, stop, stats)
    a0 = time.time() + 0.5  # let the abusers connect
    time.sleep(abuse_s + 0.5)
    a1 = time.time()
    stop.set()
    viewer.wait(timeout=total + 30)
    for t in abusers:
        t.join(timeout=max(0.1, a0 + 13.0 - time.time()))
    stamps = [float(x) for x in out.read_text().split()] if out.exists() else []
    base = _rate(stamps, b0, burst0)
    during_burst = _rate(stamps, burst0, burst1)
    during_abuse = _rate(stamps, a0, a1)
    slow = stats["slow_closed_after"]
    print(f"\nnormal viewer: baseline {base:.1f} fps; during the 400-connection burst ({burst1 - burst0:.2f} s, "
          f"{burst['opened']} opened, {burst['failed']} failed) {during_burst:.1f} fps; with 23 abusive sockets "
          f"+ 20 slow-header connections {during_abuse:.1f} fps (quiet machine: {QUIET}); load {os.getloadavg()[0]:.1f}")
    print(f"abusive sockets: {stats['ws_open']} opened/handshaking, {stats['ws_closed']} closed or refused; "
          f"slow-header connections closed by the server: {len(slow)}/20 "
          f"(after {min(slow, default=0):.1f}-{max(slow, default=0):.1f} s)")
    assert viewer.returncode == 0
    assert base >= 5.0, f"baseline too low to measure: {base:.1f} fps"
    bar = 0.8 if QUIET else 0.4
    assert during_burst >= bar * base, (base, during_burst)
    assert during_abuse >= bar * base, (base, during_abuse)
    # Slow-header connections are closed by the server (HEADER_TIMEOUT_S 5 s), none left open.
    timed_out = sum(1 for t in slow if t >= 4.0)
    print(f"slow-header connections closed by the header timeout: {timed_out}, at accept (connection rate): "
          f"{len(slow) - timed_out}")
    assert len(slow) == 20 and max(slow) < 5.0 + 3.0, slow
    assert timed_out >= 10, slow


@pytest.mark.slow
def test_oversized_headers_close_the_connection(loopback_server):
    _, port = loopback_server
    with socket.create_connection(("127.0.0.1", port)) as s:
        s.sendall(f"GET /api/health HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n".encode())
        closed = False
        try:
            for _ in range(256):  # 1 MiB of headers
                s.sendall(b"X-Pad: " + b"a" * 4088 + b"\r\n")
        except OSError:
            closed = True
        if not closed:
            s.settimeout(3.0)
            try:
                got = s.recv(1024)
                closed = got == b"" or got.startswith(b"HTTP/1.1 4")  # closed, or refused with an answer
            except socket.timeout:
                closed = False
            except OSError:
                closed = True
    assert closed, "1 MiB of request headers were accepted"
    # The server still answers others.
    with socket.create_connection(("127.0.0.1", port)) as s:
        s.sendall(f"GET /api/health HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n\r\n".encode())
        assert _answer(s, 3.0).startswith(b"HTTP/1.1 200")

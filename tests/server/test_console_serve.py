"""`safear serve` as a process: starts the loop, viser and uvicorn on one port, prints the token when exposed,
and stops cleanly on Ctrl-C (SIGINT)."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

ROOT = Path(__file__).resolve().parents[2]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_serve_exposed_prints_token_and_stops_on_ctrl_c(tmp_path):
    port = _free_port()
    log = tmp_path / "serve.log"
    cmd = [sys.executable, "-c", "from server.cli import main; raise SystemExit(main())",
           "serve", "--source", "sim", "--host", "0.0.0.0", "--port", str(port)]
    with open(log, "w") as fh:
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=fh, stderr=subprocess.STDOUT, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        base = f"http://127.0.0.1:{port}"
        deadline = time.time() + 60
        while True:
            try:
                if httpx.get(base + "/api/health", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert proc.poll() is None, log.read_text()
            assert time.time() < deadline, log.read_text()
            time.sleep(0.3)
        out = log.read_text()
        token = re.search(r"bearer token \(generated for this run\): (\S+)", out)
        assert token, out
        auth = {"Authorization": f"Bearer {token.group(1)}"}
        # Exposed: viewing needs a credential too (issue 16); the printed tokens open the console.
        assert httpx.get(base + "/api/state", timeout=5).status_code == 401
        viewer = re.search(r"viewer bearer token \(generated for this run\): (\S+)", out)
        assert viewer and httpx.get(base + "/api/state", timeout=5,
                                    headers={"Authorization": f"Bearer {viewer.group(1)}"}).status_code == 200
        assert "WARNING: exposed without TLS" in out
        state = httpx.get(base + "/api/state", timeout=5, headers=auth).json()
        assert state["auth_required"] is True
        # An unopenable startup source ends `serve` (tests/e2e/test_run_cli.py); this one opened.
        assert state["engine"]["state"] in ("starting", "running", "paused"), state["engine"]
        assert httpx.post(base + "/api/pause", timeout=5).status_code == 401
        r = httpx.post(base + "/api/pause", headers={"Authorization": f"Bearer {token.group(1)}"}, timeout=5)
        assert r.status_code == 200 and r.json()["paused"] is True
        page = httpx.get(base + "/", timeout=5, headers=auth)
        assert page.status_code == 200 and "/assets/" in page.text
        assert httpx.get(base + "/viser/", timeout=10, headers=auth).status_code == 200
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            rc = proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            raise AssertionError("serve did not stop on SIGINT:\n" + log.read_text())
    assert rc in (0, 130), log.read_text()

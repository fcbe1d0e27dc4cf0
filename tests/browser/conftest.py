"""Fixtures for the browser tests (helpers in console_live.py). Skipped when /usr/bin/chromium is absent."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "server"))  # console_fakes
sys.path.insert(0, str(Path(__file__).resolve().parent))  # console_live

from console_live import CHROMIUM, CHROMIUM_ARGS, STALE_MS, LiveConsole, free_port  # noqa: E402


@pytest.fixture(scope="session")
def console_cfg(cfg):
    """The configuration the browser tests' consoles run with (``server.stale_ms`` = ``STALE_MS``)."""
    return cfg.updated({"server": {"stale_ms": STALE_MS}})


@pytest.fixture(scope="session")
def browser_static(tmp_path_factory):
    from server import build_web

    out = tmp_path_factory.mktemp("static-browser")
    build_web.build(build_web.WEB_DIR, out)
    return out


@pytest.fixture(scope="module")
def browser():
    """Chromium driven from this (the console's) process: right for functional checks. Playwright's client here
    handles an event per WebSocket message in bursts that take the console's GIL, so the rate test
    (test_serve_rate.py) drives its page from a process of its own instead (page_probe.py)."""
    if not CHROMIUM.exists():
        pytest.skip("Debian chromium not installed (/usr/bin/chromium)")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.skip("playwright not installed")
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS, headless=True)
        yield b
        b.close()


@pytest.fixture
def fake_console(console_cfg, browser_static):
    from console_fakes import fake_factories

    src_f, pipe_f, made = fake_factories()
    console = LiveConsole(console_cfg, port=free_port(), static_dir=browser_static,
                          source_factory=src_f, pipeline_factory=pipe_f).start()
    console.made = made
    yield console
    console.stop()



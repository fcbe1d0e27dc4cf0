"""The console's web server, assembled from routers by concern; ``serve`` runs it.

    app = create_app(cfg, loop, sink=None, routers=())   # FastAPI; tests drive it with TestClient
    serve(cfg, source="sim", host=None, port=None)        # `safear serve`: loop + viser + uvicorn

One public port serves everything (docs/console.md):
- ``/`` operator console, ``/surgeon`` surgeon view, ``/assets/<hash>/...`` their scripts and styles
  (``pages.py``);
- ``/api/...`` REST (``control.py``); ``/login`` the login page (``/api/login`` exchanges a token for a session
  cookie, ``server/access.py``);
- every request passes ``server.access.AccessMiddleware`` first (Origin/Host, credential by role, JSON-only
  actions, body caps, WebSockets per client; docs/console.md "Access model");
- ``/ws/video`` JPEG frames, ``/ws/telemetry`` JSON at frame rate (``streams.py``);
- ``/viser/`` the loopback viser server (``viser_proxy.py``);
- clear 4xx answers for malformed requests (``errors.py``).
Routes reach the loop, the configuration and the auth policy through ``app.state`` (``deps.py``).
"""

from __future__ import annotations

import asyncio
import contextlib
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from fastapi import APIRouter, FastAPI

from pipeline.config import SafeARConfig
from server import build_web
from server import limits
from server.access import AccessMiddleware, login_router
from server.auth import AuthPolicy, make_policy
from server.console import control, pages, streams, viser_proxy
from server.console.errors import add_error_handlers
from server.console.loop import PerceptionLoop
from server.labels import router as labels_api
from server.labels.service import LabelService
from server.sessions import SessionSink


# ---------------------------------------------------------------------------------------------- app
def create_app(
    cfg: SafeARConfig,
    loop: PerceptionLoop,
    *,
    sink: SessionSink | None = None,
    routers: tuple[APIRouter, ...] | list[APIRouter] = (),
    state: Mapping[str, Any] | None = None,
    host: str | None = None,
    auth: AuthPolicy | None = None,
    viser_port: int | None = None,
    static_dir: Path | None = None,
    web_dir: Path | None = None,
) -> FastAPI:
    """The console's FastAPI app around a (started or not) ``PerceptionLoop``.

    Args:
        sink: where sessions go (default: the loop's, a ``NullSink``); e.g. ``StudyRecorder``.
        routers: extra routers (the study coordinator / SUS pages); they may guard endpoints with
            ``Depends(server.auth.require_token)``.
        state: ``app.state`` entries those routers read through their dependencies (the study's
            ``{"study": StudyContext}``, ``ConsoleStudy.state``).
        host: the bind address the auth policy is made for (default ``cfg.server.host``); or give ``auth``.
        viser_port: the loopback viser server behind ``/viser/`` (None: no 3D scene).
        static_dir / web_dir: built pages and their sources (default ``static/`` and ``web/``; rebuilt if stale).
    """
    static_dir = Path(static_dir) if static_dir is not None else build_web.STATIC_DIR
    web_dir = Path(web_dir) if web_dir is not None else build_web.WEB_DIR
    build = build_web.ensure_built(web_dir, static_dir)
    if sink is not None:
        loop.sessions.set_sink(sink)
    policy = auth if auth is not None else make_policy(cfg, host or cfg.server.host)

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        yield
        app.state.closing.set()
        if getattr(app.state, "labels", None) is not None:
            app.state.labels.close()  # a fine-tune in progress is stopped with the console
        client = app.state.viser_http
        if client is not None:
            await client.aclose()

    app = FastAPI(title="SafeAR console", version="1", lifespan=lifespan, docs_url="/api/docs", redoc_url=None)
    # What the routers reach through server/console/deps.py.
    app.state.cfg = cfg
    app.state.loop = loop
    app.state.auth = policy
    app.state.viser_port = viser_port
    app.state.viser_http = None
    app.state.viser_cache = {}
    app.state.build = build
    app.state.static_dir = static_dir
    app.state.closing = asyncio.Event()
    app.state.clients = {"video": 0, "telemetry": 0, "viser": 0}
    app.state.haptics = None  # serve() sets the HapticsPublisher when [haptics] enabled (docs/haptics.md)
    for key, value in (state or {}).items():
        setattr(app.state, key, value)
    # Outermost: nothing is routed, and no body read, before the access rule has passed (server/access.py).
    app.add_middleware(AccessMiddleware, policy=policy, max_ws_per_client=cfg.server.max_ws_per_client)
    app.include_router(login_router(policy))
    add_error_handlers(app)
    app.include_router(pages.router)
    pages.mount_assets(app, static_dir)
    app.include_router(control.router)
    app.include_router(streams.router)
    app.include_router(viser_proxy.router)
    # The label tool (server/labels/): its context is app.state.labels, its routes reach it from there.
    app.state.labels = LabelService(cfg, loop)
    app.state.labels.apply_active()
    app.include_router(labels_api.router)
    for router in routers:
        app.include_router(router)
    return app


# ---------------------------------------------------------------------------------------------- serve
def _await_startup_source(loop: PerceptionLoop, spec: str) -> None:
    """Wait until the startup source is open; raise ``SourceError`` (``safear: ...``, exit 2) when it cannot be,
    so that ``safear serve`` never serves an idle console for a source the user named."""
    from pipeline.sources import SourceError

    fut = loop.initial_open
    exc = fut.exception() if fut is not None else None
    if exc is not None:
        raise SourceError(f"cannot open the startup source {spec!r}: {exc}") from exc


def serve(
    cfg: SafeARConfig,
    *,
    source: str = "sim",
    host: str | None = None,
    port: int | None = None,
    sink: SessionSink | None = None,
    routers: tuple[APIRouter, ...] | list[APIRouter] = (),
    state: Mapping[str, Any] | None = None,
    matrix_overrides: dict[str, Any] | None = None,
    ssl_certfile: str | Path | None = None,
    ssl_keyfile: str | Path | None = None,
) -> None:
    """``safear serve``: the perception loop, viser on loopback and uvicorn on ``host:port``, until Ctrl-C.

    ``matrix_overrides`` (``--hand-eye`` / ``--hand-hand``: {"T_lcam_ecm": 4x4, "T_psm2_psm1": 4x4}) apply to
    every source's pipeline; ``[igtl] enabled = true`` also starts the OpenIGTLink server (server/igtl.py).
    ``ssl_certfile`` / ``ssl_keyfile`` (default ``[server] ssl_certfile`` / ``ssl_keyfile``): serve HTTPS and
    WSS; an exposed console without them prints a warning. uvicorn runs with the limits of
    ``server.limits.uvicorn_limits``."""
    import functools

    import uvicorn
    import viser

    from pipeline.runner import build_pipeline
    from server.haptics import attach_haptics
    from server.igtl import attach_igtl
    from server.scene3d import Scene3D

    certfile = str(ssl_certfile or cfg.server.ssl_certfile or "") or None
    keyfile = str(ssl_keyfile or cfg.server.ssl_keyfile or "") or None
    if bool(certfile) != bool(keyfile):
        raise ValueError("TLS needs both a certificate and its key (--ssl-certfile and --ssl-keyfile)")
    tls = certfile is not None
    # A pre-op model named on the command line / in the config must load: a source whose pipeline cannot be
    # built with it fails to open (the startup source ends the command, a switch keeps the current source).
    pipeline_factory = functools.partial(build_pipeline, matrix_overrides=matrix_overrides, strict_preop=True)
    loop = PerceptionLoop(cfg, source, pipeline_factory=pipeline_factory)
    loop.start()
    try:
        _await_startup_source(loop, source)  # before anything is served or bound
    except BaseException:
        loop.stop()
        raise
    host = host or cfg.server.host
    port = port or cfg.server.port
    build = build_web.ensure_built()
    policy = make_policy(cfg, host, tls=tls)
    try:
        igtl = attach_igtl(loop, cfg)  # None unless [igtl] enabled; a busy port raises IgtlError before serving
    except BaseException:
        loop.stop()
        raise
    try:
        haptics = attach_haptics(loop, cfg, source=source)  # None unless [haptics] enabled (docs/haptics.md)
    except BaseException:
        loop.stop()
        if igtl is not None:
            igtl.close()
        raise
    viser_server = viser.ViserServer(host="127.0.0.1", port=cfg.server.viser_port, label="SafeAR", verbose=False)
    try:
        # Listeners added now get the active source's context at once (add_context_listener).
        scene = Scene3D(viser_server, cfg)
        loop.add_context_listener(scene.set_context)
        loop.add_observer(scene.observe, name="scene3d")
        app = create_app(cfg, loop, sink=sink, routers=routers, state=state, auth=policy, viser_port=viser_server.get_port())
        app.state.haptics = haptics  # the Haptic modalities need it (session start)
        shown = "127.0.0.1" if host in ("0.0.0.0", "::") else host
        scheme = "https" if tls else "http"
        print(f"SafeAR console   {scheme}://{shown}:{port}/   (surgeon view: {scheme}://{shown}:{port}/surgeon)")
        print(f"  source {source!r}; pages {build.assets_url}; 3D scene on 127.0.0.1:{viser_server.get_port()} via /viser/")
        print("  every camera frame presented, perception beside it ([server] present = \"every_frame\")"
              if cfg.server.present == "every_frame" else "  every stage on each published frame ([server] present = "
              "\"perceived\")")
        if igtl is not None:
            print(f"  OpenIGTLink (3D Slicer) on {igtl.host}:{igtl.port}, coordinates {igtl.coordinates}")
        if haptics is not None:
            print(f"  haptics: forces to {', '.join(haptics.topics.values())} via {haptics.url}")
        if policy.exposed:
            print(f"  exposed on {host}: viewing needs a credential too; log in at {scheme}://{shown}:{port}/login")
            for label, tok, configured in (("operator", policy.token, cfg.server.token),
                                           ("coordinator", policy.coordinator_token, cfg.server.coordinator_token),
                                           ("viewer", policy.viewer_token, cfg.server.viewer_token)):
                how = "from [server]" if configured else "generated for this run"
                print(f"  {label} bearer token ({how}): {tok}")
            print(f"  or open {scheme}://{shown}:{port}/login#token=<token> to log in with one")
            if not tls:
                print("  WARNING: exposed without TLS: tokens, session cookies, video and study data cross the network "
                      "in clear text; use --ssl-certfile/--ssl-keyfile or --self-signed DIR", file=sys.stderr)
        elif policy.required:
            print(f"  state-changing actions need a bearer token (from [server] token): {policy.token}")
        uvicorn.run(
            app, host=host, port=port, log_level="warning", ws_per_message_deflate=False,
            timeout_graceful_shutdown=3, ssl_certfile=certfile, ssl_keyfile=keyfile,
            **limits.uvicorn_limits(cfg),
        )
    finally:
        if loop.sessions.active is not None:
            with contextlib.suppress(Exception):
                loop.sessions.stop()
        loop.stop()
        if haptics is not None:
            haptics.close()  # after the loop: the last wrench sent is zero
        if igtl is not None:
            igtl.close()
        viser_server.stop()

"""The console's gate: ``AccessMiddleware`` (pure ASGI, outermost) and the login routes.

Every HTTP request and WebSocket handshake passes ``AccessMiddleware`` before it is routed and before a byte
of its body is read (a refused 200 MiB upload costs nothing):

1. Host / Origin (``AuthPolicy.check_origin``): foreign Host on a loopback bind, foreign Origin, and
   ``Origin: null`` on actions and WebSockets -> 403;
2. credential (``AuthPolicy.authorize``): the route's role (``server.auth.route_role``) -> 401 / 403; a page
   asked for by a browser without a credential is redirected to ``/login?next=...`` instead;
3. actions with a body: ``Content-Type`` must be JSON (415), the body at most ``server.limits.body_limit``
   bytes (413, on ``Content-Length`` before reading, and counted while it streams in); the body is then handed
   to the app in one piece;
4. WebSockets: at most ``max_ws_per_client`` open per client address (429);
5. every HTTP response gets ``X-Content-Type-Options: nosniff``, ``Cross-Origin-Resource-Policy:
   same-origin`` (no other site may embed the video, plots or data) and ``Referrer-Policy: no-referrer``.

A WebSocket is refused with an HTTP response (the ASGI ``websocket.http.response`` extension; a plain close,
which servers answer with 403, where it is missing), so the browser never sees it open.

``login_router(policy)``: ``POST /api/login {"token": ...}`` -> the session cookie (``HttpOnly``,
``SameSite=Strict``, ``Secure`` over TLS, ``Max-Age`` = ``[server] session_ttl_s``), ``POST /api/logout``,
``GET /api/whoami``.
"""

from __future__ import annotations

import asyncio
import json
from typing import Annotated, Any
from urllib.parse import quote

from fastapi import APIRouter, Body, HTTPException, Request, Response
from pydantic import BaseModel, ConfigDict, StringConstraints

from server.auth import SAFE_METHODS, SESSION_COOKIE, AccessDenied, AuthPolicy, Role
from server.limits import ClientCounter, body_limit

SECURITY_HEADERS = (
    (b"x-content-type-options", b"nosniff"),
    (b"cross-origin-resource-policy", b"same-origin"),
    (b"referrer-policy", b"no-referrer"),
)
LOGIN_FAILURE_DELAY_S = 0.5
"""A wrong token at /api/login answers after this (guessing a 32-character token is hopeless anyway)."""


def _is_json(content_type: str) -> bool:
    mime = content_type.split(";", 1)[0].strip().lower()
    return mime == "application/json" or (mime.startswith("application/") and mime.endswith("+json"))


def _wants_page(path: str, headers: dict[str, str]) -> bool:
    return (path == "/" or path == "/surgeon" or path.endswith(".html")) and "text/html" in headers.get("accept", "")


class AccessMiddleware:
    """ASGI middleware applying ``policy`` to every request (see the module docstring)."""

    def __init__(self, app: Any, *, policy: AuthPolicy, max_ws_per_client: int = 16) -> None:
        self.app = app
        self.policy = policy
        self.ws_clients = ClientCounter(max_ws_per_client)
        self.refused: dict[int, int] = {}
        """Refusals by status (tests, /api/state)."""

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        kind = scope["type"]
        if kind not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", ())}
        path = scope.get("path", "")
        method = scope.get("method", "GET") if kind == "http" else "WEBSOCKET"
        try:
            role = self.policy.authorize(headers, path, method)
        except AccessDenied as exc:
            if kind == "http" and exc.status == 401 and method in SAFE_METHODS and _wants_page(path, headers):
                target = quote(path + ("?" + scope["query_string"].decode("latin-1") if scope.get("query_string") else ""), safe="")
                await self._respond(send, 303, {"detail": "log in first"}, {"location": f"/login?next={target}"})
                return
            await self._refuse(scope, receive, send, exc.status, exc.detail, exc.headers)
            return
        scope.setdefault("state", {})["role"] = role.label if role else None
        if kind == "websocket":
            await self._websocket(scope, receive, send, headers)
            return
        if method not in SAFE_METHODS or "content-length" in headers or "transfer-encoding" in headers:
            await self._with_body(scope, receive, send, headers, path, method)
            return
        await self.app(scope, receive, self._secure(send))

    # ------------------------------------------------------------------ HTTP bodies
    async def _with_body(self, scope: dict, receive: Any, send: Any, headers: dict[str, str], path: str,
                         method: str) -> None:
        limit = body_limit(path)
        declared = headers.get("content-length")
        has_body = bool(headers.get("transfer-encoding")) or (declared not in (None, "", "0"))
        if declared is not None:
            try:
                n = int(declared)
            except ValueError:
                await self._respond(send, 400, {"detail": "malformed Content-Length"})
                return
            if n > limit:
                await self._respond(send, 413, {"detail": f"request body of {n} bytes is over this route's "
                                                          f"limit of {limit} bytes"})
                return
        if has_body and method not in SAFE_METHODS and not _is_json(headers.get("content-type", "")):
            await self._respond(send, 415, {"detail": "actions take JSON only: send the body as "
                                                      "'Content-Type: application/json'"})
            return
        chunks: list[bytes] = []
        size = 0
        while True:
            message = await receive()
            if message["type"] == "http.disconnect":
                return
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > limit:
                await self._respond(send, 413, {"detail": f"request body over this route's limit of {limit} bytes"})
                return
            chunks.append(chunk)
            if not message.get("more_body", False):
                break
        body = b"".join(chunks)
        sent = False

        async def replay() -> dict:
            nonlocal sent
            if not sent:
                sent = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()  # after the body: wait for the disconnect, as the server would

        await self.app(scope, replay, self._secure(send))

    # ------------------------------------------------------------------ WebSockets
    async def _websocket(self, scope: dict, receive: Any, send: Any, headers: dict[str, str]) -> None:
        client = (scope.get("client") or ("?", 0))[0]
        if not self.ws_clients.acquire(client):
            await self._refuse(scope, receive, send, 429,
                               f"too many WebSockets from {client} (at most {self.ws_clients.limit})", {})
            return
        try:
            await self.app(scope, receive, send)
        finally:
            self.ws_clients.release(client)

    # ------------------------------------------------------------------ answers
    def _secure(self, send: Any) -> Any:
        async def wrapped(message: dict) -> None:
            if message["type"] == "http.response.start":
                have = {k.lower() for k, _ in message.get("headers", ())}
                extra = [(k, v) for k, v in SECURITY_HEADERS if k not in have]
                message = {**message, "headers": [*message.get("headers", ()), *extra]}
            await send(message)

        return wrapped

    async def _respond(self, send: Any, status: int, body: dict, headers: dict[str, str] | None = None) -> None:
        self.refused[status] = self.refused.get(status, 0) + 1
        raw = json.dumps(body).encode()
        hdrs = [(b"content-type", b"application/json"), (b"content-length", str(len(raw)).encode()),
                *SECURITY_HEADERS, *((k.lower().encode(), v.encode()) for k, v in (headers or {}).items())]
        await send({"type": "http.response.start", "status": status, "headers": hdrs})
        await send({"type": "http.response.body", "body": raw})

    async def _refuse(self, scope: dict, receive: Any, send: Any, status: int, detail: str,
                      headers: dict[str, str]) -> None:
        if scope["type"] == "http":
            await self._respond(send, status, {"detail": detail}, headers)
            return
        self.refused[status] = self.refused.get(status, 0) + 1
        message = await receive()  # websocket.connect
        if message.get("type") != "websocket.connect":
            return
        if "websocket.http.response" in scope.get("extensions", {}):
            raw = json.dumps({"detail": detail}).encode()
            hdrs = [(b"content-type", b"application/json"), (b"content-length", str(len(raw)).encode()),
                    *((k.lower().encode(), v.encode()) for k, v in headers.items())]
            await send({"type": "websocket.http.response.start", "status": status, "headers": hdrs})
            await send({"type": "websocket.http.response.body", "body": raw})
        else:
            await send({"type": "websocket.close", "code": 1008, "reason": detail[:120]})


# ---------------------------------------------------------------------------------------------- login
class Login(BaseModel):
    model_config = ConfigDict(extra="forbid")
    token: Annotated[str, StringConstraints(strip_whitespace=True, min_length=1, max_length=256)]


def login_router(policy: AuthPolicy) -> APIRouter:
    """``/api/login``, ``/api/logout``, ``/api/whoami`` for ``policy`` (the page itself is ``/login``)."""
    router = APIRouter(tags=["access"])

    def _cookie(response: Response, value: str, max_age: int) -> None:
        response.set_cookie(SESSION_COOKIE, value, max_age=max_age, httponly=True, samesite="strict",
                            secure=policy.secure_cookie, path="/")

    @router.post("/api/login")
    async def login(body: Login, response: Response) -> dict:
        """Exchange a token for a login session cookie; answers the role it grants."""
        role = policy.role_of_token(body.token)
        if role == Role.NONE:
            await asyncio.sleep(LOGIN_FAILURE_DELAY_S)
            raise HTTPException(401, "wrong token", headers={"WWW-Authenticate": "Bearer"})
        _cookie(response, policy.make_session(role), int(policy.session_ttl_s))
        return {"role": role.label, "expires_in_s": policy.session_ttl_s}

    @router.post("/api/logout")
    async def logout(response: Response, body: Annotated[dict | None, Body()] = None) -> dict:
        """End this browser's login session."""
        _cookie(response, "", 0)
        return {"role": None}

    @router.get("/api/whoami")
    async def whoami(request: Request) -> dict:
        """The caller's role (``null``: none), and whether viewing needs a credential here."""
        role, problem = policy.credential(request.headers)
        if role == Role.NONE and not policy.exposed and not problem:
            role = Role.OPERATOR if not policy.required else Role.VIEWER
        return {"role": role.label if role else None, "problem": problem, "login_required": policy.exposed,
                "actions_need_credential": policy.required}

    return router

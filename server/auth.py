"""Who may see and do what on the console (docs/console.md, "Access model").

Roles, from least to most: ``viewer`` (pages, video, telemetry, the 3D scene, ``/api/state``), ``coordinator``
(what a viewer sees, plus the study's data and pages, SUS answers and remote study logging) and ``operator``
(everything: session start/stop, pause/resume, re-register, source change, and the study). A credential is
one of the three tokens (``[server] token`` = operator, ``viewer_token``, ``coordinator_token``) sent as
``Authorization: Bearer <token>`` (scripts, WebSocket clients), or a login session cookie that ``/login``
gives in exchange for a token (browsers: ``HttpOnly``, ``SameSite=Strict``, HMAC-signed, expiring).

- Bound to loopback (the default) with no token configured: no credential is needed, as before.
- Bound to loopback with a token configured: actions need a credential (the operator's; study actions and
  exports the coordinator's or the operator's); viewing needs none.
- Bound to any other interface ("exposed"): every route but the login page, its assets and ``/api/health``
  needs a credential of the route's role (``route_role``); missing tokens are generated at start and printed.

Origin and Host (every request, WebSockets included; ``server.access.AccessMiddleware`` applies them before a
request is routed or its body read):
- on a loopback bind the ``Host`` must be a loopback name (defeats DNS rebinding);
- an ``Origin`` header, when sent, must name the same host and port as ``Host``; ``Origin: null`` (sandboxed
  frames, ``data:`` pages) is refused for actions and WebSockets;
- actions with a body take JSON only (``Content-Type: application/json``, else 415), so no request a foreign
  page can send without a CORS preflight changes state.
"""

from __future__ import annotations

import base64
import enum
import hashlib
import hmac
import ipaddress
import json
import secrets
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from urllib.parse import urlsplit

from fastapi import HTTPException, Request

from pipeline.config import SafeARConfig

LOOPBACK_NAMES = frozenset({"localhost", "127.0.0.1", "::1"})
SESSION_COOKIE = "safear_session"
SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})


class Role(enum.IntEnum):
    """A credential's rank; a route needs at least its ``route_role``."""

    NONE = 0
    VIEWER = 1
    COORDINATOR = 2
    OPERATOR = 3

    @property
    def label(self) -> str:
        return self.name.lower()


PUBLIC_PATHS = frozenset({"/login", "/login.html", "/api/login", "/api/logout", "/api/whoami", "/api/health",
                          "/favicon.ico"})
"""Answer without a credential: the login page and its API, and a liveness probe that reveals nothing."""

STUDY_PAGES = frozenset({"/study.html", "/sus.html"})


def route_role(path: str, method: str) -> Role:
    """The least role a request needs on an exposed console. Deny by default: any path not listed as public
    needs at least a viewer, so a new route cannot escape (tests enumerate ``app.routes``)."""
    if path in PUBLIC_PATHS or path.startswith("/assets/"):
        return Role.NONE
    if path.startswith("/api/study") or path in STUDY_PAGES:
        return Role.COORDINATOR
    if method.upper() not in SAFE_METHODS and method.upper() != "WEBSOCKET":
        return Role.OPERATOR
    return Role.VIEWER


def is_loopback(host: str) -> bool:
    """True for 127.0.0.0/8, ::1 and "localhost"."""
    h = host.strip().strip("[]").lower()
    if h in LOOPBACK_NAMES or h.endswith(".localhost"):
        return True
    try:
        return ipaddress.ip_address(h).is_loopback
    except ValueError:
        return False


class AccessDenied(Exception):
    """A request refused by the access rules: HTTP ``status`` with ``detail`` (and extra ``headers``)."""

    def __init__(self, status: int, detail: str, headers: Mapping[str, str] | None = None) -> None:
        super().__init__(detail)
        self.status = status
        self.detail = detail
        self.headers = dict(headers or {})


@dataclass(frozen=True)
class AuthPolicy:
    """The access rule for one bind address (see the module docstring)."""

    token: str = ""
    """Operator token; empty: none configured (loopback only)."""
    loopback: bool = True
    """The server is bound to loopback only."""
    generated: bool = False
    """Tokens were generated at start (print them)."""
    extra_hosts: frozenset[str] = field(default_factory=frozenset)
    """Host names accepted besides loopback names when bound to loopback (tests)."""
    viewer_token: str = ""
    coordinator_token: str = ""
    session_ttl_s: float = 43200.0
    secure_cookie: bool = False
    """Mark the session cookie ``Secure`` (served over TLS)."""
    session_key: bytes = field(default_factory=lambda: secrets.token_bytes(32), repr=False)
    """Signs session cookies; per process, so a restart ends every login session."""

    @property
    def required(self) -> bool:
        """Actions need a credential."""
        return bool(self.token)

    @property
    def exposed(self) -> bool:
        """Viewing needs a credential too (bound beyond loopback)."""
        return not self.loopback

    # ------------------------------------------------------------------ credentials
    def role_of_token(self, supplied: str) -> Role:
        """The role a token grants (NONE when it matches none). Compares in constant time against each."""
        found = Role.NONE
        for tok, role in ((self.token, Role.OPERATOR), (self.coordinator_token, Role.COORDINATOR),
                          (self.viewer_token, Role.VIEWER)):
            if tok and secrets.compare_digest(supplied.encode(), tok.encode()) and role > found:
                found = role
        return found

    def make_session(self, role: Role, *, now: float | None = None) -> str:
        """A signed cookie value ``payload.signature`` naming ``role`` and its expiry."""
        exp = int((time.time() if now is None else now) + self.session_ttl_s)
        payload = base64.urlsafe_b64encode(
            json.dumps({"r": role.label, "e": exp, "n": secrets.token_hex(8)}, separators=(",", ":")).encode()
        ).decode().rstrip("=")
        return f"{payload}.{self._sign(payload)}"

    def role_of_session(self, value: str, *, now: float | None = None) -> Role:
        payload, _, sig = value.partition(".")
        if not payload or not sig or not hmac.compare_digest(sig, self._sign(payload)):
            return Role.NONE
        try:
            data = json.loads(base64.urlsafe_b64decode(payload + "=" * (-len(payload) % 4)))
            role = Role[str(data["r"]).upper()]
            exp = float(data["e"])
        except (ValueError, KeyError, TypeError):
            return Role.NONE
        return role if exp > (time.time() if now is None else now) else Role.NONE

    def _sign(self, payload: str) -> str:
        return hmac.new(self.session_key, payload.encode(), hashlib.sha256).hexdigest()

    def credential(self, headers: Mapping[str, str]) -> tuple[Role, str | None]:
        """(role, problem): the role of the request's bearer token or session cookie; ``problem`` says why a
        credential that was sent is not valid ("wrong token", "session expired ...")."""
        auth = headers.get("authorization", "")
        if auth:
            supplied = _bearer(auth)
            if supplied is None:
                return Role.NONE, "malformed Authorization header (expected 'Bearer <token>')"
            role = self.role_of_token(supplied)
            return (role, None) if role else (Role.NONE, "wrong token")
        cookie = _cookie(headers.get("cookie", ""), SESSION_COOKIE)
        if cookie:
            role = self.role_of_session(cookie)
            return (role, None) if role else (Role.NONE, "login session expired or invalid; log in again at /login")
        return Role.NONE, None

    # ------------------------------------------------------------------ the rule
    def needed(self, path: str, method: str) -> Role:
        """The role this request needs under this policy (NONE: no credential)."""
        role = route_role(path, method)
        if self.exposed:
            return role
        if self.required and method.upper() not in SAFE_METHODS and method.upper() != "WEBSOCKET":
            return max(role, Role.COORDINATOR) if path.startswith("/api/study") else Role.OPERATOR
        return Role.NONE

    def check_origin(self, headers: Mapping[str, str], *, changes_state: bool) -> None:
        """Raise ``AccessDenied(403)`` for a foreign Host on a loopback bind, a foreign Origin, or
        ``Origin: null`` on an action or WebSocket (``changes_state``)."""
        host_header = headers.get("host", "")
        host = _hostname(host_header)
        if self.loopback and host and not (is_loopback(host) or host in self.extra_hosts):
            raise AccessDenied(403, f"host {host!r} is not a loopback name; this console is bound to loopback")
        origin = headers.get("origin")
        if origin is None:
            return
        if origin.strip().lower() == "null":
            if changes_state:
                raise AccessDenied(403, "requests with 'Origin: null' (sandboxed or opaque pages) are refused")
            return
        if urlsplit(origin).netloc.lower() != host_header.strip().lower():
            raise AccessDenied(403, f"cross-origin request from {origin} refused")

    def authorize(self, headers: Mapping[str, str], path: str, method: str) -> Role:
        """Apply the whole rule (origin, host, credential) to one request; returns the caller's role (OPERATOR
        where no credential is needed and none was sent). Raises ``AccessDenied`` (401/403)."""
        write = method.upper() not in SAFE_METHODS
        self.check_origin(headers, changes_state=write)
        role, problem = self.credential(headers)
        need = self.needed(path, method)
        if need == Role.NONE:
            return role if role else Role.OPERATOR if not self.exposed else Role.NONE
        if role == Role.NONE:
            what = "this action" if write and method.upper() != "WEBSOCKET" else "this console (exposed on the network)"
            raise AccessDenied(
                401, problem or f"{what} needs a credential: 'Authorization: Bearer <token>' (the token printed "
                f"at start) or a login session (/login)",
                headers={"WWW-Authenticate": "Bearer"},
            )
        if role < need:
            raise AccessDenied(403, f"the {role.label}'s credential is not enough: {path} needs the {need.label}'s"
                               + (" or the operator's" if need == Role.COORDINATOR else ""))
        return role

    def check(self, request: Request) -> None:
        """``require_token``'s rule (FastAPI side, for routes that are actions or exports): Origin/Host as for
        an action, and the operator's credential (``/api/study/...``: the coordinator's) wherever a token is
        configured. The middleware applies ``authorize`` before this."""
        path = request.url.path
        try:
            self.check_origin(request.headers, changes_state=True)
            if not (self.exposed or self.required):
                return
            need = Role.COORDINATOR if path.startswith("/api/study") else Role.OPERATOR
            role, problem = self.credential(request.headers)
            if role == Role.NONE:
                raise AccessDenied(401, problem or "this action needs 'Authorization: Bearer <token>' (the token "
                                   "printed at start) or a login session (/login)",
                                   headers={"WWW-Authenticate": "Bearer"})
            if role < need:
                raise AccessDenied(403, f"the {role.label}'s credential is not enough: {path} needs the "
                                   f"{need.label}'s")
        except AccessDenied as exc:
            raise HTTPException(exc.status, exc.detail, headers=exc.headers or None) from None


def make_policy(cfg: SafeARConfig, host: str, *, extra_hosts: frozenset[str] = frozenset(),
                tls: bool = False) -> AuthPolicy:
    """The policy for binding ``host``: the configured tokens, with missing ones generated when ``host`` is
    exposed (then every role has a credential to hand out)."""
    loopback = is_loopback(host)
    s = cfg.server
    token, viewer, coordinator = s.token, s.viewer_token, s.coordinator_token
    generated = False
    if not loopback:
        if not token:
            token, generated = secrets.token_urlsafe(24), True
        if not viewer:
            viewer, generated = secrets.token_urlsafe(24), True
        if not coordinator:
            coordinator, generated = secrets.token_urlsafe(24), True
    return AuthPolicy(token=token, loopback=loopback, generated=generated, extra_hosts=frozenset(extra_hosts),
                      viewer_token=viewer, coordinator_token=coordinator, session_ttl_s=s.session_ttl_s,
                      secure_cookie=tls)


def require_token(request: Request) -> None:
    """FastAPI dependency for actions and exports: ``dependencies=[Depends(require_token)]``: the caller needs
    the operator's credential (``/api/study/...``: the coordinator's or the operator's) wherever a token is
    configured, whatever the method.

    Uses the policy ``create_app`` stored in ``app.state.auth`` (other routers, e.g. the study export, use it
    too)."""
    policy: AuthPolicy | None = getattr(request.app.state, "auth", None)
    if policy is None:
        raise HTTPException(500, "server misconfigured: no auth policy")
    policy.check(request)


# One redaction rule for the whole product lives with the config that defines the secrets.
from pipeline.config import REDACTED, redact_secrets, redact_url  # noqa: E402,F401


def _hostname(host_header: str) -> str:
    h = host_header.strip().lower()
    if h.startswith("["):
        return h[1:].split("]", 1)[0]
    return h.rsplit(":", 1)[0] if h.count(":") == 1 else h


def _bearer(value: str) -> str | None:
    scheme, _, token = value.strip().partition(" ")
    if scheme.lower() != "bearer" or not token.strip():
        return None
    return token.strip()


def _cookie(header: str, name: str) -> str | None:
    for part in header.split(";"):
        k, _, v = part.strip().partition("=")
        if k == name and v:
            return v.strip().strip('"')
    return None

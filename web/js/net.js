// WebSockets that reconnect by themselves (exponential backoff with jitter) and the REST client.

export function wsUrl(path) {
  const proto = location.protocol === "https:" ? "wss:" : "ws:";
  return `${proto}//${location.host}${path}`;
}

/** A WebSocket that reopens after every close: 250 ms, 500 ms, ... up to 5 s (reset once a message arrives). */
export class ReconnectingSocket {
  constructor(url, { binaryType = "arraybuffer", onOpen = () => {}, onMessage = () => {}, onClose = () => {} } = {}) {
    this.url = url;
    this.binaryType = binaryType;
    this.onOpen = onOpen;
    this.onMessage = onMessage;
    this.onClose = onClose;
    this.baseDelay = 250;
    this.maxDelay = 5000;
    this.delay = this.baseDelay;
    this.connects = 0;
    this.ws = null;
    this.timer = null;
    this.stopped = false;
    this.connected = false;
  }
  start() {
    this.stopped = false;
    this.open();
    return this;
  }
  open() {
    if (this.stopped) return;
    let ws;
    try {
      ws = new WebSocket(this.url);
    } catch (err) {
      this.schedule();
      return;
    }
    ws.binaryType = this.binaryType;
    this.ws = ws;
    let gotMessage = false;
    ws.onopen = () => {
      this.connected = true;
      this.connects += 1;
      this.onOpen(ws);
    };
    ws.onmessage = (ev) => {
      if (!gotMessage) {
        gotMessage = true;
        this.delay = this.baseDelay;
      }
      this.onMessage(ev, ws);
    };
    ws.onclose = () => {
      const was = this.connected;
      this.connected = false;
      if (this.ws === ws) this.ws = null;
      this.onClose(was);
      this.schedule();
    };
    ws.onerror = () => {
      /* onclose follows */
    };
  }
  schedule() {
    if (this.stopped || this.timer) return;
    const wait = this.delay * (0.75 + 0.5 * Math.random());
    this.delay = Math.min(this.maxDelay, this.delay * 2);
    this.timer = setTimeout(() => {
      this.timer = null;
      this.open();
    }, wait);
  }
  send(data) {
    if (this.ws && this.ws.readyState === WebSocket.OPEN) this.ws.send(data);
  }
  stop() {
    this.stopped = true;
    clearTimeout(this.timer);
    this.timer = null;
    if (this.ws) this.ws.close();
  }
  reconnectNow(url = this.url) {
    this.url = url;
    this.delay = this.baseDelay;
    if (this.ws) this.ws.close();
    else {
      clearTimeout(this.timer);
      this.timer = null;
      this.open();
    }
  }
}

// --------------------------------------------------------------------------------------------- REST
const TOKEN_KEY = "safear.token";

/** Take ?token=... from the URL (once), keep it for this tab, and drop it from the address bar. */
export function adoptUrlToken() {
  const params = new URLSearchParams(location.search);
  const token = params.get("token");
  if (token) {
    sessionStorage.setItem(TOKEN_KEY, token);
    params.delete("token");
    const q = params.toString();
    history.replaceState(null, "", location.pathname + (q ? `?${q}` : "") + location.hash);
  }
}

export function getToken() {
  return sessionStorage.getItem(TOKEN_KEY) || "";
}

export function setToken(token) {
  if (token) sessionStorage.setItem(TOKEN_KEY, token);
  else sessionStorage.removeItem(TOKEN_KEY);
}

export class ApiError extends Error {
  constructor(status, message) {
    super(message);
    this.status = status;
  }
}

/** GET (no body) or POST JSON; throws ApiError with the server's message on 4xx/5xx. */
export async function api(path, body = undefined) {
  const init = { method: body === undefined ? "GET" : "POST", headers: {} };
  if (body !== undefined) {
    init.headers["Content-Type"] = "application/json";
    init.body = JSON.stringify(body);
  }
  const token = getToken();
  if (token && init.method === "POST") init.headers["Authorization"] = `Bearer ${token}`;
  let res;
  try {
    res = await fetch(path, init);
  } catch (err) {
    throw new ApiError(0, `server unreachable (${err.message})`);
  }
  let data = null;
  try {
    data = await res.json();
  } catch (err) {
    data = null;
  }
  if (res.status === 401 && init.method === "GET" && data && data.detail && /login/.test(data.detail)) {
    // An exposed console and no (or an expired) login session: log in, then come back here.
    location.href = `/login?next=${encodeURIComponent(location.pathname + location.search)}`;
  }
  if (!res.ok) {
    const msg = data && data.detail ? (typeof data.detail === "string" ? data.detail : JSON.stringify(data.detail)) : res.statusText;
    throw new ApiError(res.status, msg);
  }
  return data;
}

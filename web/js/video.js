// The overlay video: binary WebSocket messages (40-byte header + JPEG, docs/console.md), decoded off the
// main thread, drawn on the next animation frame (newest only), acknowledged after drawing so that the
// server never runs ahead of what this page can show (no backlog).
//
// Decoding uses WebCodecs' ImageDecoder straight from the message bytes where the browser has it: the
// Blob + createImageBitmap path (the fallback) sends every image through the browser process's blob
// registry first, which measured 0.15 of a core more for four pages at 15 fps on the 2-core test machine.

import { ReconnectingSocket, wsUrl } from "./net.js";
import { LatencyStats, RateMeter } from "./stats.js";
import { frameAgeMs } from "./safety.js";

export const STREAMS = ["overlay_left", "overlay_right", "plain_left", "plain_right"];
export const HEADER_BYTES = 40;
const MAGIC = [0x53, 0x41, 0x46, 0x52]; // "SAFR"

/**
 * Decode one JPEG (a view on the message, after the header) into {image, width, height, close()}, where
 * `image` is anything CanvasRenderingContext2D.drawImage accepts (a VideoFrame or an ImageBitmap).
 */
export async function decodeJpeg(bytes) {
  if (typeof ImageDecoder === "function") {
    const decoder = new ImageDecoder({ data: bytes, type: "image/jpeg" });
    try {
      const { image } = await decoder.decode();
      return { image, width: image.displayWidth, height: image.displayHeight, close: () => image.close() };
    } finally {
      decoder.close();
    }
  }
  const bitmap = await createImageBitmap(new Blob([bytes], { type: "image/jpeg" }));
  return { image: bitmap, width: bitmap.width, height: bitmap.height, close: () => bitmap.close() };
}

export function parseHeader(buf) {
  if (buf.byteLength < HEADER_BYTES) throw new Error("short frame message");
  const dv = new DataView(buf);
  for (let i = 0; i < 4; i++) if (dv.getUint8(i) !== MAGIC[i]) throw new Error("bad magic");
  const version = dv.getUint8(4);
  if (version !== 1) throw new Error(`unsupported frame version ${version}`);
  const flags = dv.getUint16(6, true);
  return {
    stream: STREAMS[dv.getUint8(5)],
    flags,
    plain: (flags & 1) === 1,
    seq: dv.getUint32(8, true),
    sourceSeq: dv.getUint32(12, true),
    captureMs: dv.getFloat64(16, true),
    sendMs: dv.getFloat64(24, true),
    processedMs: dv.getFloat64(32, true),
  };
}

function newSide() {
  return {
    frames: 0,
    rate: new RateMeter(2000),
    latency: new LatencyStats(600),
    lastSeq: 0,
    lastHeader: null,
    recvLocal: null,
    drawLocal: null,
    maxGapMs: 0,
  };
}

export class VideoStream {
  /**
   * @param {string} path  e.g. "/ws/video?streams=overlay_left,overlay_right"
   * @param {{canvasFor: (side: string, header: object) => HTMLCanvasElement|null, onDraw?: Function,
   *          onFrame?: Function}} opts
   * `onDraw(side, header, latencyMs, marks)` after each eye is drawn (`marks`: Date.now() ms when the message
   * was received, decoded and drawn: the page's legs of the latency budget, budget.js); `onFrame()` once per animation frame that
   * drew something, after the drawing: the place for DOM updates that should reach the screen together
   * with the image (one layout, paint and composite per video frame, not one per update).
   */
  constructor(path, { canvasFor, onDraw = () => {}, onFrame = () => {} }) {
    this.path = path;
    this.canvasFor = canvasFor;
    this.onDraw = onDraw;
    this.onFrame = onFrame;
    this.latency = new LatencyStats(600);
    this.sides = {};
    this.pending = new Map();
    this.rafScheduled = false;
    this.received = 0;
    this.seqErrors = 0;
    this.decodeErrors = 0;
    this.replaced = 0;
    this.lateDecodes = 0;
    this.recvWs = null;
    this.lastRecvSeq = {};
    this.socket = new ReconnectingSocket(wsUrl(path), {
      onOpen: () => {
        // A new connection (perhaps a restarted server) numbers frames afresh.
        for (const s of Object.values(this.sides)) s.lastSeq = 0;
      },
      onMessage: (ev, ws) => this.onMessage(ev, ws),
    });
  }

  start() {
    this.socket.start();
    return this;
  }

  stop() {
    this.socket.stop();
  }

  setPath(path) {
    this.path = path;
    this.socket.reconnectNow(wsUrl(path));
  }

  get connected() {
    return this.socket.connected;
  }

  side(name) {
    if (!this.sides[name]) this.sides[name] = newSide();
    return this.sides[name];
  }

  async onMessage(ev, ws) {
    if (!(ev.data instanceof ArrayBuffer)) return;
    const recvLocal = Date.now();
    let header;
    try {
      header = parseHeader(ev.data);
    } catch (err) {
      this.decodeErrors += 1;
      return;
    }
    this.received += 1;
    // The server sends each stream in increasing seq order on one connection; check on arrival (decodes
    // may finish out of order, which drawPending handles).
    if (ws !== this.recvWs) {
      this.recvWs = ws;
      this.lastRecvSeq = {};
    }
    if (header.seq <= (this.lastRecvSeq[header.stream] ?? 0)) this.seqErrors += 1;
    this.lastRecvSeq[header.stream] = header.seq;
    let bitmap;
    try {
      bitmap = await decodeJpeg(new Uint8Array(ev.data, HEADER_BYTES));
    } catch (err) {
      this.decodeErrors += 1;
      this.ack(header, ws);
      return;
    }
    const decodedLocal = Date.now();
    const side = header.stream.endsWith("left") ? "left" : "right";
    const prev = this.pending.get(side);
    if (prev) {
      // Two frames decoded before the next animation frame: draw the newest only (ack both).
      this.replaced += 1;
      const [keep, drop] = prev.header.seq > header.seq ? [prev, null] : [null, prev];
      if (keep) {
        bitmap.close();
        this.ack(header, ws);
        return;
      }
      drop.bitmap.close();
      this.ack(drop.header, drop.ws);
    }
    this.pending.set(side, { bitmap, header, recvLocal, decodedLocal, ws });
    if (!this.rafScheduled) {
      this.rafScheduled = true;
      requestAnimationFrame(() => this.drawPending());
    }
  }

  drawPending() {
    this.rafScheduled = false;
    let drew = false;
    for (const [sideName, p] of this.pending) {
      const s = this.side(sideName);
      if (p.header.seq <= s.lastSeq && p.ws === this.socket.ws) {
        this.lateDecodes += 1; // never draw an older frame over a newer one
      } else {
        const canvas = this.canvasFor(sideName, p.header);
        if (canvas) {
          if (canvas.width !== p.bitmap.width || canvas.height !== p.bitmap.height) {
            canvas.width = p.bitmap.width;
            canvas.height = p.bitmap.height;
          }
          // Opaque: the JPEG covers the canvas; a canvas without alpha composites as an opaque layer, which in
          // a software-composited browser (no GPU) measured ~0.7 ms of CPU less per frame (18.6 -> 17.8 ms).
          canvas.getContext("2d", { alpha: false }).drawImage(p.bitmap.image, 0, 0);
        }
        const now = Date.now();
        if (s.drawLocal !== null) s.maxGapMs = Math.max(s.maxGapMs, now - s.drawLocal);
        const latency = now - p.header.captureMs;
        s.latency.add(latency);
        this.latency.add(latency);
        s.frames += 1;
        s.rate.tick();
        s.lastSeq = p.header.seq;
        s.lastHeader = p.header;
        s.recvLocal = p.recvLocal;
        s.drawLocal = now;
        this.onDraw(sideName, p.header, latency, { recvLocal: p.recvLocal, decodedLocal: p.decodedLocal, drawLocal: now });
        drew = true;
      }
      p.bitmap.close();
      this.ack(p.header, p.ws);
    }
    this.pending.clear();
    if (drew) this.onFrame();
  }

  ack(header, ws) {
    if (ws && ws.readyState === WebSocket.OPEN) ws.send(`{"ack":${header.seq}}`);
  }

  /** Age (ms) of the image shown on `side`, Infinity if none. */
  ageMs(side, nowMs = Date.now()) {
    const s = this.sides[side];
    if (!s || !s.lastHeader) return Infinity;
    return frameAgeMs(s.lastHeader.captureMs, s.lastHeader.sendMs, s.recvLocal, nowMs);
  }

  fps() {
    const rates = Object.values(this.sides).map((s) => s.rate.rate());
    return rates.length ? Math.min(...rates) : 0;
  }

  resetStats() {
    this.latency.reset();
    for (const s of Object.values(this.sides)) {
      s.latency.reset();
      s.rate.reset();
      s.frames = 0;
      s.maxGapMs = 0;
    }
    this.seqErrors = 0;
    this.decodeErrors = 0;
  }

  stats() {
    const sides = {};
    for (const [name, s] of Object.entries(this.sides)) {
      sides[name] = {
        frames: s.frames,
        fps: s.rate.rate(),
        lastSeq: s.lastSeq,
        plain: s.lastHeader ? s.lastHeader.plain : null,
        stream: s.lastHeader ? s.lastHeader.stream : null,
        ageMs: this.ageMs(name),
        maxGapMs: s.maxGapMs,
        latency: s.latency.summary(),
      };
    }
    return {
      connected: this.connected,
      connects: this.socket.connects,
      received: this.received,
      seqErrors: this.seqErrors,
      decodeErrors: this.decodeErrors,
      replaced: this.replaced,
      lateDecodes: this.lateDecodes,
      fps: this.fps(),
      latency: this.latency.summary(),
      sides,
    };
  }
}

// The public API as any client speaks it: REST for the models and the reach grid, the
// WebSocket /v1/stream for everything interactive. URLs are relative to the page, so the
// viewer also works behind a proxy that mounts the service under a prefix.

export class ApiError extends Error {
  constructor(code, message) { super(message); this.code = code; }
}

async function readJson(response, what) {
  let body = null;
  try { body = await response.json(); } catch { /* not JSON: reported below */ }
  if (!response.ok) {
    const err = body && body.error;
    throw new ApiError(err ? err.code : `http_${response.status}`, err ? err.message : `${what}: HTTP ${response.status}`);
  }
  if (body === null) throw new ApiError("invalid_answer", `${what}: the answer is not JSON`);
  return body;
}

// The API key, for a server started with IIK_API_KEYS_FILE: sent as `Authorization: Bearer`
// on HTTP and as a subprotocol on the WebSocket (a browser cannot set headers on one). Kept for the
// tab's life only (sessionStorage), never in the page's address or its log.
const KEY_ITEM = "iik.apiKey";
let apiKey = sessionStorage.getItem(KEY_ITEM) || "";

export function setApiKey(key) {
  apiKey = key;
  if (key) sessionStorage.setItem(KEY_ITEM, key); else sessionStorage.removeItem(KEY_ITEM);
}

export function hasApiKey() { return apiKey !== ""; }

// The key as the server reads it from a WebSocket's subprotocols: "iik-key." and the key's
// UTF-8 bytes in unpadded base64url (a subprotocol is a plain token: no spaces, no "=").
function keyProtocol(key) {
  const bytes = new TextEncoder().encode(key);
  let binary = "";
  for (const byte of bytes) binary += String.fromCharCode(byte);
  return "iik-key." + btoa(binary).replace(/\+/g, "-").replace(/\//g, "_").replace(/=+$/, "");
}

function headers(extra = {}) {
  return apiKey ? { ...extra, Authorization: `Bearer ${apiKey}` } : extra;
}

export async function getJson(path) {
  return readJson(await fetch(new URL(path, document.baseURI), { headers: headers() }), `GET ${path}`);
}

export async function postJson(path, body) {
  const response = await fetch(new URL(path, document.baseURI), {
    method: "POST", headers: headers({ "Content-Type": "application/json" }), body: JSON.stringify(body) });
  return readJson(response, `POST ${path}`);
}

// One WebSocket; `send(request)` resolves with { answer, rtt, id, sentAt, receivedAt } where
// `answer` is the server's answer object (or array of them), `id` the id given to the request
// (its first item's, for an array), and `rtt` the milliseconds from the socket's send to the
// answer's arrival in the page (`performance.now()` times). `mostInFlight` is the largest
// number of requests that were ever out at once.
export class Stream {
  constructor(onStatus) {
    this.onStatus = onStatus;
    this.nextId = 1;
    this.waiting = new Map();
    this.sent = 0;
    this.mostInFlight = 0;
    this.opened = this._open();
  }

  // A new connection (e.g. with another API key); requests waiting on the old one fail.
  reconnect() {
    if (this.socket.readyState <= WebSocket.OPEN) this.socket.close();
    this.opened = this._open();
  }

  _open() {
    const url = new URL("v1/stream", document.baseURI);
    url.protocol = url.protocol === "https:" ? "wss:" : "ws:";
    // The key travels as a subprotocol, never in the URL (which a proxy's log would keep).
    this.socket = apiKey ? new WebSocket(url, ["iik", keyProtocol(apiKey)]) : new WebSocket(url);
    const shown = url;
    const opened = new Promise((resolve, reject) => {
      this.socket.onopen = () => { this.onStatus("connected"); resolve(); };
      this.socket.onerror = () => reject(new ApiError("ws_error", `cannot open ${shown}` +
        (apiKey ? "" : " (does the server need an API key?)")));
      this.socket.onclose = () => {
        this.onStatus("disconnected");
        for (const { reject: fail } of this.waiting.values()) fail(new ApiError("ws_closed", "the connection closed"));
        this.waiting.clear();
      };
      this.socket.onmessage = (event) => this._receive(event.data);
    });
    opened.catch(() => {});  // reported to the send() that awaits it, not as an unhandled rejection
    return opened;
  }

  async send(request) {
    if (this.socket.readyState > WebSocket.OPEN) this.opened = this._open();
    await this.opened;
    const items = Array.isArray(request) ? request : [request];
    const key = this.nextId++;
    items.forEach((item, i) => { item.id = `${key}.${i}`; });
    const text = JSON.stringify(request);
    return new Promise((resolve, reject) => {
      const id = `${key}.0`;
      this.waiting.set(id, { resolve, reject, id, sentAt: performance.now() });
      this.mostInFlight = Math.max(this.mostInFlight, this.waiting.size);
      this.socket.send(text);
      this.sent += 1;
    });
  }

  _receive(text) {
    const now = performance.now();
    const answer = JSON.parse(text);
    const first = Array.isArray(answer) ? answer[0] : answer;
    let key = first && first.id;
    if (!this.waiting.has(key)) {
      // An error the server could not tie to an id (id null): it answers the oldest request.
      if (key !== null || this.waiting.size === 0) return;
      key = this.waiting.keys().next().value;
    }
    const entry = this.waiting.get(key);
    this.waiting.delete(key);
    entry.resolve({ answer, rtt: now - entry.sentAt, id: entry.id, sentAt: entry.sentAt, receivedAt: now });
  }
}

// A request's answer, or the ApiError it carries.
export function resultOf(answer) {
  if (answer.error) throw new ApiError(answer.error.code, answer.error.message);
  return answer.result;
}

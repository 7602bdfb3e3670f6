// The daemon's REST and WebSocket API (see the contract in the daemon's docs).
//
// REST calls carry the bearer token; the WebSocket carries it in the query. Workflow
// actions go over the WebSocket when it is open: a refused action comes back as a result
// frame, not as an HTTP error the browser would log to the console.

const TOKEN_KEY = "capnav.token";

export class ApiError extends Error {
  constructor(status, detail) {
    super(`${status}: ${detail}`);
    this.status = status;
    this.detail = detail;
  }
}

export function storedToken() {
  return sessionStorage.getItem(TOKEN_KEY);
}

export function storeToken(token) {
  if (token) sessionStorage.setItem(TOKEN_KEY, token);
  else sessionStorage.removeItem(TOKEN_KEY);
}

function detailOf(body, fallback) {
  if (body && typeof body.detail === "string") return body.detail;
  if (body && Array.isArray(body.detail)) {
    return body.detail.map((d) => d.msg || JSON.stringify(d)).join("; ");
  }
  return fallback;
}

export class Api {
  constructor(token) {
    this.token = token;
  }

  async request(method, path, body) {
    const headers = { Authorization: `Bearer ${this.token}` };
    const init = { method, headers };
    if (body !== undefined) {
      headers["Content-Type"] = "application/json";
      init.body = JSON.stringify(body);
    }
    let response;
    try {
      response = await fetch(path, init);
    } catch (error) {
      throw new ApiError(0, `daemon unreachable (${error.message})`);
    }
    const text = await response.text();
    let data = null;
    if (text) {
      try {
        data = JSON.parse(text);
      } catch {
        data = { detail: text };
      }
    }
    if (!response.ok) throw new ApiError(response.status, detailOf(data, response.statusText));
    return data;
  }

  get(path) { return this.request("GET", path); }
  post(path, body) { return this.request("POST", path, body === undefined ? {} : body); }
  patch(path, body) { return this.request("PATCH", path, body); }
  put(path, body) { return this.request("PUT", path, body); }
  del(path) { return this.request("DELETE", path); }

  async download(path) {
    const response = await fetch(path, { headers: { Authorization: `Bearer ${this.token}` } });
    if (!response.ok) throw new ApiError(response.status, response.statusText);
    return response.blob();
  }
}

// The live link: telemetry in, actions / jog / e-stop out. Reconnects with back-off.
export class Live {
  constructor(token, rateHz, handlers) {
    this.token = token;
    this.rateHz = rateHz;
    this.handlers = handlers; // {telemetry, event, open, close}
    this.ws = null;
    this.nextId = 1;
    this.pending = new Map();
    this.closed = false;
    this.backoffMs = 250;
    this.connect();
  }

  get open() {
    return this.ws !== null && this.ws.readyState === WebSocket.OPEN;
  }

  connect() {
    if (this.closed) return;
    const scheme = location.protocol === "https:" ? "wss" : "ws";
    const url = `${scheme}://${location.host}/ws?token=${encodeURIComponent(this.token)}`;
    const ws = new WebSocket(url);
    this.ws = ws;
    ws.onopen = () => {
      this.backoffMs = 250;
      this.send({ type: "subscribe", rate_hz: this.rateHz });
      this.handlers.open?.();
    };
    ws.onmessage = (message) => this.receive(message.data);
    ws.onclose = (event) => {
      if (this.ws !== ws) return;
      this.ws = null;
      for (const { reject } of this.pending.values()) reject(new ApiError(0, "connection lost"));
      this.pending.clear();
      this.handlers.close?.(event);
      if (!this.closed) {
        setTimeout(() => this.connect(), this.backoffMs);
        this.backoffMs = Math.min(this.backoffMs * 2, 4000);
      }
    };
    // Errors are followed by a close event, which handles them.
    ws.onerror = () => {};
  }

  receive(text) {
    let frame;
    try {
      frame = JSON.parse(text);
    } catch {
      return;
    }
    if (frame.type === "telemetry") this.handlers.telemetry?.(frame);
    else if (frame.type === "event") this.handlers.event?.(frame);
    else if (frame.type === "result") {
      const waiter = this.pending.get(frame.id);
      if (waiter) {
        this.pending.delete(frame.id);
        waiter.resolve(frame);
      }
      this.handlers.result?.(frame);
    }
  }

  send(frame) {
    if (!this.open) return false;
    this.ws.send(JSON.stringify(frame));
    return true;
  }

  subscribe(rateHz) {
    this.rateHz = rateHz;
    this.send({ type: "subscribe", rate_hz: rateHz });
  }

  // Resolves with the result frame {ok, status, detail, data}.
  action(action, params) {
    const id = this.nextId++;
    return new Promise((resolve, reject) => {
      if (!this.send({ type: "action", id, action, params: params || {} })) {
        reject(new ApiError(0, "not connected"));
        return;
      }
      this.pending.set(id, { resolve, reject });
      setTimeout(() => {
        if (this.pending.delete(id)) reject(new ApiError(0, `no answer to ${action}`));
      }, 10000);
    });
  }

  close() {
    this.closed = true;
    if (this.ws) this.ws.close();
    this.ws = null;
  }
}

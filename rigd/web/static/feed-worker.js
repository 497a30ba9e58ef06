// One live stream (/api/events) for every tab of the page in this browser, in a SharedWorker:
// over HTTP/1.1 a browser keeps at most 6 connections to one host, so with an EventSource per
// tab the sixth tab never loaded and a STOP pressed in any of them waited for a connection
// that never came free (tests/test_web_browser.py opens six). Each tab gets every snapshot.
"use strict";
const ports = new Set();
let source = null;

function send(msg) { for (const p of ports) p.postMessage(msg); }

function open() {
  if (source) return;
  source = new EventSource("/api/events");
  source.onmessage = (m) => send({ data: m.data });
  source.onerror = () => {
    send({ error: true });
    // a refusal (the daemon starting, a new token) ends an EventSource for good: try again
    if (source.readyState === EventSource.CLOSED) {
      source = null;
      setTimeout(() => ports.size && open(), 2000);
    }
  };
}

onconnect = (e) => {
  const port = e.ports[0];
  ports.add(port);
  port.onmessage = (m) => {
    if (m.data !== "bye") return;
    ports.delete(port);
    if (!ports.size && source) { source.close(); source = null; }
  };
  port.start();
  open();
};

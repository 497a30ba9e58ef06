// Drive the daemon's page (`rigd serve --web`) in Debian's Chromium, headless, through
// playwright-core, one command at a time: the caller (tests/test_web_browser.py) sends a JSON
// line on stdin and gets one JSON line back on stdout, so it waits on what the page shows
// rather than on fixed sleeps; every command is bounded. Every request any page of the browser
// makes is recorded (the page must make none outside loopback).
//   {"wait": EXPR, "timeout_ms": N}  -> {"ok": true|false, "value": EXPR's last value}  (EXPR polled in the page until truthy)
//   {"eval": EXPR}                   -> {"value": ...}
//   {"click": SELECTOR}              -> {"clicked": SELECTOR}
//   {"select": SELECTOR, "value": V} -> {"selected": V}
//   {"upload": SELECTOR, "name": FILE, "text": TEXT}  -> {"uploaded": FILE}   (a file input given that file)
//   {"open": SELECTOR, "timeout_ms": N} -> {"url", "status", "title", "text", "reloads"}   (click a link that opens a tab; read it once it is no 202 that reloads; close it)
//   {"fresh": URL}                   -> {"status", "api_status"}   (a browser context without the cookie)
//   {"tabs": N, "timeout_ms": T}    -> {"live": [events seen by each]}   (N more tabs of the page, kept open)
//   {"close_tabs": true}            -> {"closed": N}
//   {"foreign": PAGE, "post": URL}  -> {"posted": URL, "sent": "sent" | why not}   (that page POSTs to URL as a form would)
//   {"viewport": [W, H]}            -> {"viewport": [W, H]}
//   {"requests": true}               -> {"requests": [URL, ...]}
//   {"quit": true}                   -> closes the browser
// usage: node web.mjs URL [WIDTH HEIGHT]   (ready: {"ready": true, "url": ...} once the first snapshot is shown)
import { createRequire } from "module";
import readline from "readline";
const require = createRequire(process.env.PLAYWRIGHT_CORE_DIR + "/");
const { chromium } = require("playwright-core");

const [url, width = "1200", height = "700"] = process.argv.slice(2);
const browser = await chromium.launch({
  executablePath: "/usr/bin/chromium",
  args: ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
         "--disable-sync", "--no-first-run", "--disable-quic"],
});
const say = (o) => console.log(JSON.stringify(o));
const requests = [];
const tabs = [];
const errors = [];
const watch = (context) => context.on("request", (r) => requests.push(r.url()));
try {
  const context = await browser.newContext({ viewport: { width: Number(width), height: Number(height) } });
  watch(context);
  const page = await context.newPage();
  page.on("pageerror", (e) => errors.push(String(e)));
  page.on("console", (m) => { if (m.type() === "error") errors.push(`console: ${m.text()}`); });
  await page.goto(url, { waitUntil: "load", timeout: 60000 });
  await page.waitForFunction(() => window.rigd && window.rigd.events > 0, null, { timeout: 60000 });
  say({ ready: true, url: page.url(), errors });
  const lines = readline.createInterface({ input: process.stdin });
  for await (const line of lines) {
    const cmd = JSON.parse(line);
    if (cmd.quit) break;
    try {
      if (cmd.wait) {
        // polled from here: the page's CSP refuses the string predicates of waitForFunction
        const expr = `(() => (${cmd.wait}))()`;
        const end = Date.now() + (cmd.timeout_ms ?? 20000);
        let value = await page.evaluate(expr);
        while (!value && Date.now() < end) {
          await page.waitForTimeout(50);
          value = await page.evaluate(expr);
        }
        say({ ok: !!value, value, errors });
      } else if (cmd.eval) {
        say({ value: await page.evaluate(`(() => (${cmd.eval}))()`), errors });
      } else if (cmd.click) {
        await page.click(cmd.click, { timeout: 10000 });
        say({ clicked: cmd.click });
      } else if (cmd.select) {
        await page.selectOption(cmd.select, cmd.value, { timeout: 10000 });
        say({ selected: cmd.value });
      } else if (cmd.upload) {
        await page.setInputFiles(cmd.upload, { name: cmd.name, mimeType: "text/plain", buffer: Buffer.from(cmd.text) },
                                 { timeout: 10000 });
        say({ uploaded: cmd.name });
      } else if (cmd.open) {
        const [tab] = await Promise.all([context.waitForEvent("page", { timeout: cmd.timeout_ms ?? 60000 }),
                                         page.click(cmd.open, { timeout: 10000 })]);
        const until = Date.now() + (cmd.timeout_ms ?? 60000);
        await tab.waitForLoadState("load", { timeout: cmd.timeout_ms ?? 60000 });
        let got, reloads = 0;
        for (;;) {
          got = await tab.evaluate(() => ({
            url: location.href, title: document.title, text: document.body ? document.body.innerText.slice(0, 20000) : "",
            status: performance.getEntriesByType("navigation")[0]?.responseStatus,
          }));
          // 202: "still being made; this page reloads": read it again once it has
          if (got.status !== 202 || Date.now() >= until) break;
          await tab.waitForEvent("load", { timeout: Math.max(until - Date.now(), 1) }).catch(() => {});
          reloads += 1;
        }
        got.reloads = reloads;
        await tab.close();
        say(got);
      } else if (cmd.fresh) {
        const other = await browser.newContext();
        watch(other);
        try {
          const tab = await other.newPage();
          const res = await tab.goto(cmd.fresh, { timeout: 30000 });
          const api = await tab.evaluate(async () => (await fetch("/api/status")).status);
          say({ status: res.status(), api_status: api });
        } finally {
          await other.close();
        }
      } else if (cmd.tabs) {
        for (let k = 0; k < cmd.tabs; k++) {
          const tab = await context.newPage();
          tab.on("pageerror", (e) => errors.push(`tab ${k}: ${e}`));
          await tab.goto(page.url(), { waitUntil: "load", timeout: 30000 });
          tabs.push(tab);
        }
        const end = Date.now() + (cmd.timeout_ms ?? 20000);
        let live = [];
        do {
          live = await Promise.all(tabs.map((t) => t.evaluate(() => window.rigd.events)));
          if (live.every((n) => n > 0)) break;
          await page.waitForTimeout(100);
        } while (Date.now() < end);
        say({ live });
      } else if (cmd.foreign) {
        // a page of another origin (the caller serves it) that POSTs as a form would, with no body
        const tab = await context.newPage();
        try {
          await tab.goto(cmd.foreign, { timeout: 30000 });
          const sent = await tab.evaluate(async (u) => {
            try { await fetch(u, { method: "POST", mode: "no-cors", credentials: "include" }); return "sent"; }
            catch (e) { return String(e); }
          }, cmd.post);
          say({ posted: cmd.post, sent });
        } finally {
          await tab.close();
        }
      } else if (cmd.close_tabs) {
        const n = tabs.length;
        for (const t of tabs.splice(0)) await t.close();
        say({ closed: n });
      } else if (cmd.viewport) {
        await page.setViewportSize({ width: cmd.viewport[0], height: cmd.viewport[1] });
        say({ viewport: cmd.viewport });
      } else if (cmd.requests) {
        say({ requests });
      } else {
        say({ error: `unknown command ${line}` });
      }
    } catch (e) {
      say({ error: String(e) });
    }
  }
} finally {
  await browser.close();
}

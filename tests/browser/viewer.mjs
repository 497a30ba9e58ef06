// Drive Rerun's web viewer in Debian's Chromium, headless, through playwright-core, one
// command at a time: the caller (tests/test_viewer_browser.py) sends a JSON line on stdin and
// gets one JSON line back on stdout, so it waits on what the page shows (a screenshot's
// pixels, the viewer's own URL) rather than on fixed sleeps; every command is bounded.
//   {"shot": "PATH.png"}                  -> {"shot": PATH, "url": ..., "errors": [...]}
//   {"press": "Space"}                    -> {"pressed": KEY, "url": ...}   (focus on the canvas first)
//   {"url_matches": REGEX, "timeout_ms": N} -> {"url": ..., "matched": true|false}
//   {"quit": true}                        -> closes the browser
// usage: node viewer.mjs URL   (ready: {"ready": true, "url": ...} once the page has loaded)
import { createRequire } from "module";
import readline from "readline";
const require = createRequire(process.env.PLAYWRIGHT_CORE_DIR + "/");
const { chromium } = require("playwright-core");

const [url] = process.argv.slice(2);
const browser = await chromium.launch({
  executablePath: "/usr/bin/chromium",
  args: ["--no-sandbox", "--disable-gpu-sandbox", "--use-gl=angle", "--use-angle=swiftshader",
         "--enable-unsafe-swiftshader", "--disable-background-networking", "--disable-component-update",
         "--disable-sync", "--no-first-run", "--disable-quic"],
});
const say = (o) => console.log(JSON.stringify(o));
try {
  const page = await browser.newPage({ viewport: { width: 1400, height: 900 } });
  const errors = [];
  page.on("pageerror", (e) => errors.push(String(e)));
  await page.goto(url, { waitUntil: "load", timeout: 60000 });
  say({ ready: true, url: page.url() });
  const lines = readline.createInterface({ input: process.stdin });
  for await (const line of lines) {
    const cmd = JSON.parse(line);
    if (cmd.quit) break;
    try {
      if (cmd.shot) {
        // one frame can take over 30 s (the default limit) on a software renderer
        await page.screenshot({ path: cmd.shot, timeout: 90000 });
        say({ shot: cmd.shot, url: await page.evaluate(() => location.href), errors });
      } else if (cmd.press) {
        const canvas = await page.$("canvas");
        if (canvas) await canvas.focus();
        await page.keyboard.press(cmd.press);
        say({ pressed: cmd.press, url: await page.evaluate(() => location.href) });
      } else if (cmd.url_matches) {
        // polled from the page itself: the viewer rewrites its URL with history.replaceState
        const re = new RegExp(cmd.url_matches);
        const end = Date.now() + (cmd.timeout_ms ?? 30000);
        let href = await page.evaluate(() => location.href);
        while (!re.test(href) && Date.now() < end) {
          await page.waitForTimeout(250);
          href = await page.evaluate(() => location.href);
        }
        say({ url: href, matched: re.test(href) });
      } else {
        say({ error: `unknown command ${line}` });
      }
    } catch (e) {
      say({ error: String(e), url: page.url() });
    }
  }
} finally {
  await browser.close();
}

// Open a URL in Debian's Chromium, headless, through playwright-core; after FIRST_MS, save a
// PNG every EVERY_MS, at most SHOTS of them, each announced on stdout as one JSON line with
// the page errors so far: the caller stops us once a shot shows what it waits for (on a
// software renderer sharing two cores the first frames can take a minute to arrive).
// usage: node screenshot.mjs URL OUT_PREFIX FIRST_MS EVERY_MS SHOTS
import { createRequire } from "module";
const require = createRequire(process.env.PLAYWRIGHT_CORE_DIR + "/");
const { chromium } = require("playwright-core");

const [url, prefix, firstMs, everyMs, shots] = process.argv.slice(2);
const browser = await chromium.launch({
  executablePath: "/usr/bin/chromium",
  args: ["--no-sandbox", "--disable-gpu-sandbox", "--use-gl=angle", "--use-angle=swiftshader",
         "--enable-unsafe-swiftshader", "--disable-background-networking", "--disable-component-update",
         "--disable-sync", "--no-first-run", "--disable-quic"],
});
const page = await browser.newPage({ viewport: { width: 1400, height: 900 } });
const errors = [];
page.on("pageerror", (e) => errors.push(String(e)));
await page.goto(url, { waitUntil: "load", timeout: 60000 });
await page.waitForTimeout(Number(firstMs));
for (let k = 0; k < Number(shots); k++) {
  if (k > 0) await page.waitForTimeout(Number(everyMs));
  const out = `${prefix}-${k}.png`;
  // one frame can take over 30 s (the default limit) here
  await page.screenshot({ path: out, timeout: 90000 });
  console.log(JSON.stringify({ shot: out, errors }));
}
await browser.close();

// Open a URL in Debian's Chromium, headless, through playwright-core; wait; save a PNG.
// usage: node screenshot.mjs URL OUT.png WAIT_MS
import { createRequire } from "module";
const require = createRequire(process.env.PLAYWRIGHT_CORE_DIR + "/");
const { chromium } = require("playwright-core");

const [url, out, waitMs] = process.argv.slice(2);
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
await page.waitForTimeout(Number(waitMs));
// a frame on a software renderer sharing two cores can take over 30 s (the default limit)
await page.screenshot({ path: out, timeout: 90000 });
console.log(JSON.stringify({ errors }));
await browser.close();

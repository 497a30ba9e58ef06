// Open a `rigd report` page in Debian's Chromium, headless, through playwright-core, and say
// whether it stands on its own: every request it makes (there must be none but file: and
// data:), failed requests, page errors, whether each <img> decoded, and how many segment
// rows the segments table has; one JSON line on stdout, and a full-page screenshot.
// usage: node report_check.mjs FILE_URL SHOT.png [TABLE_SELECTOR]
import { createRequire } from "module";
const require = createRequire(process.env.PLAYWRIGHT_CORE_DIR + "/");
const { chromium } = require("playwright-core");

const [url, shot, table = "#segments"] = process.argv.slice(2);
const browser = await chromium.launch({
  executablePath: "/usr/bin/chromium",
  args: ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
         "--disable-sync", "--no-first-run", "--disable-quic"],
});
try {
  const page = await browser.newPage({ viewport: { width: 1280, height: 900 } });
  const failed = [], network = [], errors = [];
  page.on("requestfailed", (r) => failed.push(`${r.url().slice(0, 120)}: ${r.failure()?.errorText}`));
  page.on("request", (r) => {
    const u = r.url();
    if (!u.startsWith("file:") && !u.startsWith("data:")) network.push(u.slice(0, 120));
  });
  page.on("pageerror", (e) => errors.push(String(e)));
  page.on("console", (m) => { if (m.type() === "error") errors.push(`console: ${m.text()}`); });
  await page.goto(url, { waitUntil: "load", timeout: 60000 });
  const images = await page.$$eval("img", (imgs) => imgs.map((i) => ({
    src: i.currentSrc.slice(0, 30), complete: i.complete, naturalWidth: i.naturalWidth, naturalHeight: i.naturalHeight,
  })));
  const rows = await page.$$eval(`${table} tbody tr.segment`, (trs) => trs.length);
  await page.screenshot({ path: shot, fullPage: true, timeout: 90000 });
  console.log(JSON.stringify({ failed, network, errors, images, rows, shot }));
} finally {
  await browser.close();
}

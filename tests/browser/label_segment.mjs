// Labels every pair of a segment project in Debian's headless Chromium:
//   node tests/browser/label_segment.mjs BASE_URL INVITE_PATH [SCREENSHOT]
// For each pair it reads what the page says about the shown steps and both clips' durations,
// presses '1' or '2' in turn, and prints JSON for the Rust test to compare with the export.
import { launch } from "./chromium.mjs";

const [base, invite, shot] = process.argv.slice(2);
const browser = await launch();
const fail = (msg) => { throw new Error(msg); };
try {
  const page = await browser.newPage({ viewport: { width: 1200, height: 720 } });
  const errors = [];
  page.on("pageerror", (e) => errors.push(String(e)));
  page.on("console", (m) => { if (m.type() === "error") errors.push(m.text()); });
  await page.goto(base + invite);
  if (!page.url().endsWith("/label")) fail(`invite did not land on /label: ${page.url()}`);
  const waitReady = async (prev) => {
    await page.waitForFunction(
      (p) => window.pairlab && window.pairlab.ready() && !window.pairlab.busy() && window.pairlab.current() !== p,
      prev, { timeout: 20000 });
    return page.evaluate(() => window.pairlab.current());
  };
  const shown = [];
  let id = await waitReady(null);
  for (let k = 0; id; k++) {
    const seen = await page.evaluate(() => {
      const s = document.getElementById("segment");
      const l = document.getElementById("left"), r = document.getElementById("right");
      return { text: s.textContent, hidden: s.hidden, durations: [l.duration, r.duration] };
    });
    if (k === 0 && shot) await page.screenshot({ path: shot });
    const key = k % 2 === 0 ? "1" : "2";
    shown.push({ assignment: id, key, ...seen });
    await page.keyboard.press(key);
    // The next pair, or the end of the queue.
    await page.waitForFunction(
      (p) => window.pairlab && !window.pairlab.busy() && window.pairlab.current() !== p,
      id, { timeout: 20000 });
    id = await page.evaluate(() => window.pairlab.current());
    if (id) id = await waitReady(shown[shown.length - 1].assignment);
  }
  const progress = await page.textContent("#progress");
  console.log(JSON.stringify({ shown, progress, errors }));
} finally {
  await browser.close();
}

// The labeling page's help, frame stepping, saved state, narrow layout and dark mode, in
// Debian's headless Chromium on a running pairlab server:
//   node tests/browser/label_ux.mjs BASE_URL INVITE_PATH [SCREENSHOT_DIR]
// Prints JSON for the Rust test (tests/it/browser_label.rs) to check.
import { launch } from "./chromium.mjs";

const [base, invite, shots] = process.argv.slice(2);
const browser = await launch();
try {
  const page = await browser.newPage({ viewport: { width: 1200, height: 720 } });
  const errors = [];
  page.on("pageerror", (e) => errors.push(String(e)));
  page.on("console", (m) => { if (m.type() === "error") errors.push(m.text()); });
  await page.goto(base + invite);
  const ready = () => page.waitForFunction(() => window.pairlab && window.pairlab.ready() && !window.pairlab.busy(), null, { timeout: 20000 });
  await ready();
  // Let the clips play a second so the page learns the frame duration.
  await page.waitForTimeout(1200);

  // `?` opens the shortcut overlay (a modal dialog, focus inside it); Escape closes it.
  await page.keyboard.press("?");
  const help = await page.evaluate(() => ({
    open: document.getElementById("help").open,
    focusInside: document.getElementById("help").contains(document.activeElement),
    text: document.getElementById("help").textContent,
  }));
  if (shots) await page.screenshot({ path: `${shots}/label-help.png` });
  await page.keyboard.press("Escape");
  const helpClosed = await page.evaluate(() => !document.getElementById("help").open);

  // `.` pauses and moves both clips one frame on; `,` one back.
  const at = () => page.evaluate(() => ({
    left: document.getElementById("left").currentTime,
    right: document.getElementById("right").currentTime,
    paused: document.getElementById("left").paused && document.getElementById("right").paused,
  }));
  await page.keyboard.press(" "); // pause
  await page.waitForTimeout(200);
  const t0 = await at();
  await page.keyboard.press(".");
  await page.waitForTimeout(300);
  const t1 = await at();
  await page.keyboard.press(".");
  await page.waitForTimeout(300);
  const t2 = await at();
  await page.keyboard.press(",");
  await page.waitForTimeout(300);
  const t3 = await at();
  const frame = await page.evaluate(() => window.pairlab.frame());

  // An answer shows that it was saved.
  await page.keyboard.press("1");
  await page.waitForFunction(() => document.getElementById("status").className === "saved", null, { timeout: 10000 });
  const saved = await page.evaluate(() => document.getElementById("status").textContent);
  await ready();

  // Narrow (a tablet upright): the clips stack, left above right, each as wide as the page.
  await page.setViewportSize({ width: 600, height: 1000 });
  await page.waitForTimeout(300);
  const box = async (id) => page.evaluate((i) => { const r = document.getElementById(i).getBoundingClientRect(); return { x: r.x, y: r.y, w: r.width, h: r.height }; }, id);
  const narrow = { left: await box("left"), right: await box("right"), scrollX: await page.evaluate(() => document.documentElement.scrollWidth > window.innerWidth) };
  if (shots) await page.screenshot({ path: `${shots}/label-narrow.png`, fullPage: true });
  await page.setViewportSize({ width: 1200, height: 720 });
  await page.waitForTimeout(300);
  const wide = { left: await box("left"), right: await box("right") };

  // Dark mode follows the system setting.
  const colours = () => page.evaluate(() => ({ body: getComputedStyle(document.body).backgroundColor, text: getComputedStyle(document.body).color }));
  const light = await colours();
  await page.emulateMedia({ colorScheme: "dark" });
  const dark = await colours();
  if (shots) await page.screenshot({ path: `${shots}/label-dark.png` });

  // Accessible names for the controls a screen reader announces.
  const a11y = await page.evaluate(() => ({
    status: document.getElementById("status").getAttribute("aria-live"),
    progress: document.getElementById("progress").getAttribute("aria-live"),
    stepLabels: [document.getElementById("step-back").getAttribute("aria-label"), document.getElementById("step-forward").getAttribute("aria-label")],
    scrub: document.getElementById("scrub").getAttribute("aria-label"),
  }));
  console.log(JSON.stringify({ errors, help: { ...help, closed: helpClosed }, steps: [t0, t1, t2, t3], frame, saved, narrow, wide, light, dark, a11y }));
} finally {
  await browser.close();
}

// A labeler of a project with instructions and an example clip, in Debian's headless Chromium:
//   node tests/browser/label_project.mjs BASE_URL INVITE_PATH [SCREENSHOT]
// Checks the instructions open by themselves on the first visit (the example clip playing),
// keys do not answer while they are open, `i` closes and reopens them, Esc closes them, and a
// second visit does not open them again. Prints JSON for the Rust test.
import { launch } from "./chromium.mjs";

const [base, invite, shot] = process.argv.slice(2);
const browser = await launch();
const fail = (msg) => { throw new Error(msg); };
try {
  const page = await browser.newPage({ viewport: { width: 1200, height: 800 } });
  const errors = [];
  page.on("pageerror", (e) => errors.push(String(e)));
  page.on("console", (m) => { if (m.type() === "error") errors.push(m.text()); });
  await page.goto(base + invite);
  if (!page.url().endsWith("/label")) fail(`invite did not land on /label: ${page.url()}`);
  await page.waitForFunction(() => window.pairlab && window.pairlab.ready(), null, { timeout: 20000 });
  const open = () => page.evaluate(() => document.getElementById("instructions").open);
  const first = await open();
  // The example clip plays inside the dialog.
  await page.waitForFunction(() => {
    const v = document.querySelector("#instructions video");
    return v && v.readyState >= 2 && v.currentTime > 0.2;
  }, null, { timeout: 10000 });
  if (shot) await page.screenshot({ path: shot });
  const dialog = await page.evaluate(() => {
    const d = document.getElementById("instructions");
    return { text: d.innerText, focusInside: d.contains(document.activeElement),
             examples: [...d.querySelectorAll("figure.example")].map((f) => f.className) };
  });
  const question = await page.textContent("#question");
  await page.keyboard.press("1");
  await new Promise((ok) => setTimeout(ok, 300));
  const answeredWhileOpen = await page.evaluate(() => window.pairlab.answered.length);
  await page.keyboard.press("i");
  const closedByI = !(await open());
  await page.keyboard.press("1");
  await page.waitForFunction(() => window.pairlab.answered.length === 1, null, { timeout: 10000 });
  await page.keyboard.press("i");
  const reopened = await open();
  await page.keyboard.press("Escape");
  const closedByEsc = !(await open());
  await page.reload();
  await page.waitForFunction(() => window.pairlab && window.pairlab.current() !== undefined, null, { timeout: 20000 });
  await new Promise((ok) => setTimeout(ok, 300));
  const openOnSecondVisit = await open();
  console.log(JSON.stringify({ first, dialog, question, answeredWhileOpen, closedByI, reopened,
                               closedByEsc, openOnSecondVisit, errors }));
} finally {
  await browser.close();
}

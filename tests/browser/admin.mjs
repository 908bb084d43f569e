// The admin page in Debian's headless Chromium on a running pairlab server:
//   node tests/browser/admin.mjs BASE_URL ADMIN_TOKEN [SCREENSHOT.png]
// Signs in with the token, launches a PPO job from the form, watches its progress bar move
// without reloading, cancels it, and prints what it saw as JSON.
import { chromium } from "playwright-core";

const [base, token, shot] = process.argv.slice(2);
const browser = await chromium.launch({
  executablePath: process.env.CHROMIUM || "/usr/bin/chromium",
  args: ["--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-background-networking", "--disable-component-update", "--disable-sync"],
});
try {
  const page = await browser.newPage({ viewport: { width: 1200, height: 900 } });
  const errors = [];
  page.on("pageerror", (e) => errors.push(String(e)));
  page.on("console", (m) => { if (m.type() === "error") errors.push(m.text()); });
  await page.goto(`${base}/admin`);
  await page.fill("#token", token);
  await page.click("#login button");
  await page.waitForSelector("#app:not([hidden])");
  await page.selectOption("#kind", "train_ppo");
  await page.fill('#fields input[name="steps"]', "3000000");
  await page.click("#launch-button");
  const row = page.locator("#jobs tbody tr").first();
  await row.locator("td.state", { hasText: "running" }).waitFor({ timeout: 30000 });
  const read = async () => Number(await row.locator("progress").getAttribute("value"));
  await page.waitForFunction(() => Number(document.querySelector("#jobs tbody tr progress").getAttribute("value")) > 0, null, { timeout: 30000 });
  const first = await read();
  await page.waitForFunction((v) => Number(document.querySelector("#jobs tbody tr progress").getAttribute("value")) > v, first, { timeout: 30000 });
  const second = await read();
  if (shot) { await row.locator("button[data-view]").click(); await page.waitForTimeout(1500); await page.screenshot({ path: shot, fullPage: true }); }
  await row.locator("button[data-cancel]").click();
  await row.locator("td.state", { hasText: "cancelled" }).waitFor({ timeout: 30000 });
  console.log(JSON.stringify({ first, second, errors }));
} finally {
  await browser.close();
}

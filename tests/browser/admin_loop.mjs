// The admin page's loop section in Debian's headless Chromium on a running pairlab server:
//   node tests/browser/admin_loop.mjs BASE_URL ADMIN_TOKEN POLICY [SCREENSHOT.png]
// Signs in, sees the launch form open on train_dpo, starts a loop from the form, pauses,
// resumes and stops it with its buttons, reads its rounds, and sees the loop's current policy
// offered as the base of a DPO job; prints what it saw as JSON.
import { launch } from "./chromium.mjs";

const [base, token, policy, shot] = process.argv.slice(2);
const browser = await launch();
try {
  const page = await browser.newPage({ viewport: { width: 1200, height: 900 } });
  const errors = [];
  page.on("pageerror", (e) => errors.push(String(e)));
  // The refusal below is a 422 the browser reports on its console; any other error counts.
  page.on("console", (m) => { if (m.type() === "error" && !m.text().includes("status of 422")) errors.push(m.text()); });
  page.on("dialog", (d) => d.accept());
  await page.goto(`${base}/admin`);
  await page.fill("#token", token);
  await page.click("#login button");
  await page.waitForSelector("#app:not([hidden])");
  const kind = await page.inputValue("#kind");
  const empty = await page.locator("#loops tbody").textContent();
  // A refusal is said in the status line.
  await page.fill("#loop-policy", "/no/such/policy");
  await page.click("#loop-start");
  await page.locator("#status.error", { hasText: "/no/such/policy" }).waitFor({ timeout: 10000 });
  const refused = await page.locator("#status").textContent();
  await page.fill("#loop-policy", policy);
  await page.fill("#loop-labels", "4");
  await page.fill("#loop-rounds", "2");
  await page.selectOption("#loop-strategy", "gap");
  await page.click("#loop-start");
  await page.locator("#status", { hasText: /^loop \d+ started on project default$/ }).waitFor({ timeout: 10000 });
  const row = page.locator("#loops tbody tr").first();
  await row.locator("td.state", { hasText: "running" }).waitFor({ timeout: 10000 });
  const state = {};
  state.started = await row.textContent();
  await page.locator("#rounds tbody tr").first().waitFor({ timeout: 10000 });
  const rounds = await page.locator("#rounds tbody tr").count();
  const firstRound = await page.locator("#rounds tbody tr").first().textContent();
  if (shot) await page.screenshot({ path: shot, fullPage: true });
  for (const [button, want] of [["pause", "paused"], ["resume", "running"]]) {
    await row.locator(`button[data-loop-action="${button}"]`).click();
    await row.locator("td.state", { hasText: want }).waitFor({ timeout: 10000 });
    state[button] = await page.locator("#status").textContent();
  }
  // The loop's current policy is offered as a DPO job's base.
  await page.selectOption("#kind", "evaluate");
  await page.selectOption("#kind", "train_dpo");
  const offeredBase = await page.inputValue('#fields input[name="base"]');
  await row.locator('button[data-loop-action="stop"]').click();
  await row.locator("td.state", { hasText: "stopped" }).waitFor({ timeout: 10000 });
  state.stop = await page.locator("#status").textContent();
  const buttonsLeft = await row.locator("button[data-loop-action]").count();
  console.log(JSON.stringify({ errors, kind, empty, refused, state, rounds, firstRound, offeredBase, buttonsLeft }));
} finally {
  await browser.close();
}

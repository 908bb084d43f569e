// The admin page in Debian's headless Chromium on a running pairlab server:
//   node tests/browser/admin.mjs BASE_URL ADMIN_TOKEN BASE_POLICY [SCREENSHOT.png]
// Signs in with the token, launches a PPO job from the form, watches its progress bar move
// without reloading, cancels it; then launches an iterative active-learning job from the form
// (list fields included), opens it when it is done and reads its curve, and downloads the
// results table as Markdown and CSV; prints what it saw as JSON.
import { readFileSync } from "node:fs";
import { launch } from "./chromium.mjs";

const [base, token, policy, shot] = process.argv.slice(2);
const browser = await launch();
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
  // The header's status line says what the table says.
  await page.locator("#status", { hasText: /^job \d+ running$/ }).waitFor({ timeout: 10000 });
  const status = { running: await page.locator("#status").textContent() };
  if (shot) { await row.locator("button[data-view]").click(); await page.waitForTimeout(1500); await page.screenshot({ path: shot, fullPage: true }); }
  await row.locator("button[data-cancel]").click();
  await row.locator("td.state", { hasText: "cancelled" }).waitFor({ timeout: 30000 });
  await page.locator("#status", { hasText: /^job \d+ cancelled/ }).waitFor({ timeout: 10000 });
  status.cancelled = await page.locator("#status").textContent();
  // An iterative active-learning job from the form, and its curve with CI bars.
  await page.selectOption("#kind", "active_learning");
  const fill = async (name, value) => page.fill(`#fields input[name="${name}"]`, value);
  await fill("base", policy);
  await fill("mode", "iterative");
  await fill("strategies", "random, uncertainty");
  for (const [k, v] of [["seed_pairs", "2"], ["rounds", "1"], ["batch", "1"], ["epochs", "1"], ["eval_episodes", "2"], ["final_eval_episodes", "2"]]) await fill(k, v);
  await page.click("#launch-button");
  const al = page.locator("#jobs tbody tr").first();
  await al.locator("td", { hasText: "active_learning" }).waitFor({ timeout: 30000 });
  await al.locator("td.state", { hasText: "succeeded" }).waitFor({ timeout: 120000 });
  await al.locator("button[data-view]").click();
  const curve = page.locator('#plots svg[aria-label="paired difference vs base"]');
  await curve.waitFor({ timeout: 10000 });
  const points = await curve.locator("circle").count();
  const bars = await curve.locator("line.ci").count();
  const legend = await curve.locator("text").allTextContents();
  const hover = await curve.locator("circle title").first().textContent();
  if (shot) await page.screenshot({ path: shot.replace(/\.png$/, "-curve.png"), fullPage: true });
  // The results table (the job's evaluations), downloaded as Markdown and CSV from its links.
  const download = async (id) => {
    const [d] = await Promise.all([page.waitForEvent("download"), page.click(`#${id}`)]);
    return { name: d.suggestedFilename(), text: readFileSync(await d.path(), "utf8") };
  };
  const table = { md: await download("table-md"), csv: await download("table-csv") };
  // A rendered batch from the form; its contact sheet opens from the artifacts table.
  await page.selectOption("#kind", "generate_pairs");
  await fill("policy", "random");
  await fill("pairs", "2");
  await page.click("#launch-button");
  const gp = page.locator("#jobs tbody tr").first();
  await gp.locator("td", { hasText: "generate_pairs" }).waitFor({ timeout: 30000 });
  await gp.locator("td.state", { hasText: "succeeded" }).waitFor({ timeout: 180000 });
  const show = page.locator("#artifacts a[data-show]").first();
  await show.waitFor({ timeout: 30000 });
  await show.click();
  await page.waitForFunction(() => { const i = document.getElementById("preview"); return i.complete && i.naturalWidth > 0; }, null, { timeout: 10000 });
  const sheet = await page.evaluate(() => { const i = document.getElementById("preview"); return { width: i.naturalWidth, height: i.naturalHeight, caption: document.getElementById("preview-caption").textContent, visible: !document.getElementById("preview-box").hidden }; });
  if (shot) { await page.locator("#preview-box").scrollIntoViewIfNeeded(); await page.screenshot({ path: shot.replace(/\.png$/, "-sheet.png") }); }
  // Access: a labeler added from the form gets an invite link, then is disabled by its button.
  page.on("dialog", (d) => d.accept());
  await page.fill("#labeler-name", "zed");
  await page.click('#new-labeler button[type="submit"]');
  await page.locator("#invite", { hasText: "/join/" }).waitFor({ timeout: 10000 });
  const invite = (await page.locator("#invite").textContent()).includes(`${base}/join/`);
  await page.locator('button[data-disable="zed"]').click();
  await page.locator("#people tr", { hasText: "disabled" }).waitFor({ timeout: 10000 });
  console.log(JSON.stringify({ first, second, status, errors, curve: { points, bars, legend, hover }, table, sheet, access: { invite } }));
} finally {
  await browser.close();
}

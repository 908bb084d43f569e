// The admin page's projects and pair browser in Debian's headless Chromium:
//   node tests/browser/admin_pairs.mjs BASE_URL ADMIN_TOKEN [SCREENSHOT.png]
// Creates a project from the form and a labeler in it, filters the pairs to the labeled ones,
// previews one (both clips play) with its labels; registers a MuJoCo model from the upload form
// and makes a project for it; prints what it saw as JSON.
import { launch } from "./chromium.mjs";

const [base, token, shot] = process.argv.slice(2);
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
  // A model from the upload form (a self-contained MJCF), then a project for it.
  const swing = `<mujoco><worldbody><body><joint name="j" type="hinge" axis="0 1 0"/>
    <geom type="capsule" fromto="0 0 0 0 0 -1" size=".05"/></body></worldbody>
    <actuator><motor joint="j" ctrlrange="-1 1" ctrllimited="true"/></actuator></mujoco>`;
  await page.setInputFiles("#model-file", { name: "swing.xml", mimeType: "application/xml", buffer: Buffer.from(swing) });
  await page.fill("#model-name", "swing");
  await page.fill("#model-max-steps", "40");
  await page.click("#upload-model button");
  await page.locator("#models tbody tr", { hasText: "swing" }).waitFor({ timeout: 10000 });
  const modelRow = await page.locator("#models tbody tr", { hasText: "swing" }).textContent();
  await page.waitForFunction(() => [...document.querySelectorAll("#project-env option")].some((o) => o.value === "swing"), null, { timeout: 10000 });
  await page.fill("#project-name", "swinging");
  await page.selectOption("#project-env", "swing");
  await page.click("#new-project button");
  await page.locator("#projects tbody tr", { hasText: "swinging" }).waitFor({ timeout: 10000 });
  const modelProject = await page.locator("#projects tbody tr", { hasText: "swinging" }).textContent();
  // A project from the form, then a labeler in it.
  await page.fill("#project-name", "reach");
  await page.selectOption("#project-env", "Pusher-v5");
  await page.fill("#project-question", "Which arm gets the puck near?");
  await page.fill("#project-instructions", "Push the puck onto the goal.");
  await page.click("#new-project button");
  await page.locator("#projects tbody tr", { hasText: "reach" }).waitFor({ timeout: 10000 });
  // Edited from the form: a new question.
  await page.locator('#edit-project-name option[value="reach"]').waitFor({ state: "attached", timeout: 10000 });
  await page.selectOption("#edit-project-name", "reach");
  await page.fill("#edit-question", "Which arm gets the puck closer?");
  await page.click("#edit-project button");
  await page.locator("#projects tbody tr", { hasText: "Which arm gets the puck closer?" }).waitFor({ timeout: 10000 });
  const projects = await page.locator("#projects tbody tr").allTextContents();
  await page.locator('#labeler-project option[value="reach"]').waitFor({ state: "attached", timeout: 10000 });
  await page.fill("#labeler-name", "eve");
  await page.selectOption("#labeler-project", "reach");
  await page.click("#new-labeler button");
  await page.locator("#invite", { hasText: "eve" }).waitFor({ timeout: 10000 });
  await page.locator("#people tbody tr", { hasText: "eve" }).waitFor({ timeout: 10000 });
  const eve = await page.locator("#people tbody tr", { hasText: "eve" }).textContent();
  // The pair browser: all pairs, then the labeled ones, then one previewed.
  await page.locator("#pairs tbody tr").first().waitFor({ timeout: 10000 });
  const all = await page.locator("#pairs tbody tr").count();
  await page.selectOption("#pair-labeled", "true");
  await page.waitForFunction(() => document.querySelectorAll("#pairs tbody tr").length === 1, null, { timeout: 10000 });
  const labeledRow = await page.locator("#pairs tbody tr").first().textContent();
  await page.locator("#pairs tbody tr button[data-pair]").first().click();
  await page.waitForSelector("#pair-view:not([hidden])");
  await page.waitForFunction(() => ["pair-a", "pair-b"].every((id) => {
    const v = document.getElementById(id);
    return v.readyState >= 2 && v.currentTime > 0.2;
  }), null, { timeout: 15000 });
  const view = await page.evaluate(() => ({
    title: document.getElementById("pair-id").textContent,
    captions: [document.getElementById("pair-a-cap").textContent, document.getElementById("pair-b-cap").textContent],
    labels: [...document.querySelectorAll("#pair-labels tbody tr")].map((r) => r.textContent),
  }));
  if (shot) { await page.locator("#pair-view").scrollIntoViewIfNeeded(); await page.screenshot({ path: shot }); }
  console.log(JSON.stringify({ projects, eve, all, labeledRow, view, modelRow, modelProject, errors }));
} finally {
  await browser.close();
}

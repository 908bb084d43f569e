// Labels three pairs in Debian's headless Chromium on a running pairlab server:
//   node tests/browser/label.mjs BASE_URL INVITE_PATH
// Checks the shared controls (both clips play, stay frame-locked, scrub and speed act on
// both), records what each side showed (SHA-256 of the video bytes the page got), presses
// 1, 2, 1 + undo + 2, and prints JSON for the Rust test to compare with the API and export.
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

  const waitReady = async (notId) => {
    await page.waitForFunction(
      (prev) => window.pairlab && window.pairlab.ready() && !window.pairlab.busy() && window.pairlab.current() !== prev,
      notId, { timeout: 20000 });
    return page.evaluate(() => window.pairlab.current());
  };
  const sides = async () => page.evaluate(async () => {
    // The stored object's digest: the server pads each assignment's video with a trailing
    // MP4 `free` box (src/web/media.rs), so that is dropped before hashing.
    const hash = async (url) => {
      let buf = await (await fetch(url, { credentials: "same-origin" })).arrayBuffer();
      const view = new DataView(buf);
      let at = 0, last = 0;
      while (at + 8 <= buf.byteLength) { last = at; at += view.getUint32(at); }
      const type = String.fromCharCode(...new Uint8Array(buf, last + 4, 4));
      if (at === buf.byteLength && type === "free") buf = buf.slice(0, last);
      const d = await crypto.subtle.digest("SHA-256", buf);
      return [...new Uint8Array(d)].map((b) => b.toString(16).padStart(2, "0")).join("");
    };
    const v = window.pairlab.videos();
    return { left: await hash(v.left), right: await hash(v.right) };
  });

  const shown = [];
  let id = await waitReady(null);

  // Both play, locked together. Sampled every 50 ms for 1.2 s: a short clip (a 2 s model clip)
  // may loop back to the start in that time, so the playback is the sum of the forward steps,
  // and the drift is the median over the samples (not the one taken as a loop restarts).
  const play = await page.evaluate(async () => {
    const l = document.getElementById("left"), r = document.getElementById("right");
    const advanced = [0, 0], drifts = [];
    let prev = [l.currentTime, r.currentTime];
    const t0 = performance.now();
    while (performance.now() - t0 < 1200) {
      await new Promise((ok) => setTimeout(ok, 50));
      const now = [l.currentTime, r.currentTime];
      for (const i of [0, 1]) if (now[i] > prev[i]) advanced[i] += now[i] - prev[i];
      drifts.push(window.pairlab.drift());
      prev = now;
    }
    drifts.sort((a, b) => a - b);
    return { advanced, drift: drifts[Math.floor(drifts.length / 2)], paused: [l.paused, r.paused],
             duration: l.duration };
  });
  if (!(play.advanced[0] > 0.3 && play.advanced[1] > 0.3)) fail(`videos did not both play: ${JSON.stringify(play)}`);
  if (!(play.drift < 0.1)) fail(`clips drifted apart: ${JSON.stringify(play)}`);

  // Scrub to the middle: both follow. Speed 2x: both.
  const scrub = await page.evaluate(async () => {
    const s = document.getElementById("scrub");
    s.value = "500";
    s.dispatchEvent(new Event("input"));
    await new Promise((ok) => setTimeout(ok, 400));
    const l = document.getElementById("left"), r = document.getElementById("right");
    const sel = document.getElementById("speed");
    sel.value = "2";
    sel.dispatchEvent(new Event("change"));
    return { left: l.currentTime, right: r.currentTime, duration: l.duration,
             rates: [l.playbackRate, r.playbackRate], paused: l.paused && r.paused };
  });
  if (Math.abs(scrub.left - scrub.duration / 2) > 0.2 || Math.abs(scrub.right - scrub.left) > 0.06) {
    fail(`scrub did not move both clips to the middle: ${JSON.stringify(scrub)}`);
  }
  if (scrub.rates[0] !== 2 || scrub.rates[1] !== 2) fail(`speed: ${JSON.stringify(scrub)}`);
  await page.keyboard.press(" "); // play again (scrubbing paused)
  if (shot) await page.screenshot({ path: shot });

  // Pair 1: '1' (left). Pair 2: '2' (right). Pair 3: '1', undo, then '2'.
  shown.push({ assignment: id, ...(await sides()), key: "1" });
  await page.keyboard.press("1");
  id = await waitReady(id);
  shown.push({ assignment: id, ...(await sides()), key: "2" });
  await page.keyboard.press("2");
  id = await waitReady(id);
  const third = { assignment: id, ...(await sides()) };
  await page.keyboard.press("1");
  await waitReady(id);
  await page.keyboard.press("u");
  await page.waitForFunction((want) => window.pairlab.current() === want && window.pairlab.ready() && !window.pairlab.busy(),
    third.assignment, { timeout: 20000 });
  const again = await sides();
  if (again.left !== third.left) fail("after undo the pair came back with other sides");
  shown.push({ ...third, key: "2" });
  await page.keyboard.press("2");
  await page.waitForFunction(() => window.pairlab.answered.length === 3 && !window.pairlab.busy(), null, { timeout: 20000 });
  const progress = await page.textContent("#progress");
  console.log(JSON.stringify({ shown, play, scrub, progress, errors }));
} finally {
  await browser.close();
}

// Plays a video in Debian's headless Chromium and reports what the browser saw, as JSON:
//   node tests/browser/play_video.mjs VIDEO.mp4
// Loads it in a <video> element, plays ~1 s, seeks to the middle, and counts presented frames.
import { launch } from "./chromium.mjs";
import { mkdtempSync, writeFileSync } from "node:fs";
import { tmpdir } from "node:os";
import { join, resolve } from "node:path";
import { pathToFileURL } from "node:url";

const video = resolve(process.argv[2]);
const dir = mkdtempSync(join(tmpdir(), "pairlab-play-"));
const page_path = join(dir, "page.html");
writeFileSync(
  page_path,
  `<!doctype html><video id="v" muted playsinline preload="auto" src="${pathToFileURL(video)}"></video>`,
);

const browser = await launch();
try {
  const page = await browser.newPage();
  await page.goto(pathToFileURL(page_path).href);
  const result = await page.evaluate(async () => {
    const v = document.getElementById("v");
    const once = (name, ms) => new Promise((ok, fail) => {
      const t = setTimeout(() => fail(new Error(`no ${name} within ${ms} ms`)), ms);
      v.addEventListener(name, () => { clearTimeout(t); ok(); }, { once: true });
    });
    if (v.readyState < 1) await once("loadedmetadata", 10000);
    const meta = { duration: v.duration, width: v.videoWidth, height: v.videoHeight };
    let presented = 0;
    const count = () => { presented += 1; v.requestVideoFrameCallback(count); };
    v.requestVideoFrameCallback(count);
    await v.play();
    const t0 = performance.now();
    while (v.currentTime < Math.min(1.0, meta.duration * 0.8) && performance.now() - t0 < 10000) {
      await new Promise((r) => setTimeout(r, 50));
    }
    const played_to = v.currentTime;
    v.pause();
    const target = meta.duration / 2;
    const seeked = once("seeked", 10000);
    v.currentTime = target;
    await seeked;
    return {
      ...meta, played_to, presented, seek_target: target, after_seek: v.currentTime,
      error: v.error ? v.error.code : null,
    };
  });
  console.log(JSON.stringify(result));
} finally {
  await browser.close();
}

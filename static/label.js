// pairlab labeling page: two clips under one shared control, frame-locked; keys 1/2 answer.
// The page knows assignments only by opaque ids; it never sees which trajectory is which.
"use strict";
(() => {
  const csrf = document.querySelector('meta[name="csrf-token"]').content;
  const $ = (id) => document.getElementById(id);
  const status = $("status");
  let queue = [];          // assignments held, current first
  let current = null;      // {a, left, right, readyAt, shownAt}
  let preloaded = null;    // {id, left, right} video elements loading in the background
  let busy = false;
  let loop = true;
  let rate = 1;
  const rates = [0.25, 0.5, 1, 2, 4];

  function say(msg, error) {
    status.textContent = msg || "";
    status.className = error ? "error" : "";
  }

  async function post(path, body) {
    const r = await fetch(path, {
      method: "POST",
      headers: { "Content-Type": "application/json", "X-CSRF-Token": csrf },
      body: JSON.stringify(body || {}),
      credentials: "same-origin",
    });
    const json = await r.json().catch(() => ({}));
    if (!r.ok) {
      const e = new Error((json.error && json.error.message) || r.statusText);
      e.code = json.error && json.error.code;
      e.status = r.status;
      throw e;
    }
    return json;
  }

  function makeVideo(src, poster) {
    const v = document.createElement("video");
    v.muted = true;
    v.playsInline = true;
    v.preload = "auto";
    v.poster = poster;
    v.src = src;
    return v;
  }

  function elementsFor(a) {
    if (preloaded && preloaded.id === a.id) {
      const p = preloaded;
      preloaded = null;
      return p;
    }
    return { id: a.id, left: makeVideo(a.left.video, a.left.poster), right: makeVideo(a.right.video, a.right.poster) };
  }

  function preloadNext() {
    const next = queue[1];
    const box = $("preload");
    if (!next) return;
    if (preloaded && preloaded.id === next.id) return;
    box.replaceChildren();
    preloaded = { id: next.id, left: makeVideo(next.left.video, next.left.poster), right: makeVideo(next.right.video, next.right.poster) };
    box.append(preloaded.left, preloaded.right);
  }

  function showProgress(p) {
    if (!p) return;
    $("progress").textContent = `${p.done} done · ${p.remaining} to go`;
    $("progress-bar").max = Math.max(1, p.done + p.remaining);
    $("progress-bar").value = p.done;
  }

  // The longer clip leads; the other follows it (and holds its last frame when shorter).
  function lead() {
    const { left, right } = current;
    return (right.duration || 0) > (left.duration || 0) ? [right, left] : [left, right];
  }

  function both(f) {
    if (current) { f(current.left); f(current.right); }
  }

  function show(a) {
    const els = elementsFor(a);
    els.left.id = "left";
    els.right.id = "right";
    $("left").replaceWith(els.left);
    $("right").replaceWith(els.right);
    current = { a, left: els.left, right: els.right, readyAt: null, shownAt: performance.now() };
    // A segment pair: both clips show the same steps of their episodes.
    const seg = $("segment");
    seg.hidden = !a.segment;
    seg.textContent = a.segment
      ? `Clips of steps ${a.segment[0]}–${a.segment[1]} of both episodes (a clip ends early where its episode did).`
      : "";
    both((v) => { v.playbackRate = rate; v.loop = false; });
    watchFrames(els.left);
    const ready = () => {
      if (current && current.left.readyState >= 3 && current.right.readyState >= 3 && current.readyAt === null) {
        current.readyAt = performance.now();
        play();
      }
    };
    both((v) => { v.addEventListener("canplay", ready); v.addEventListener("loadeddata", ready); });
    ready();
    preloadNext();
    say("");
  }

  function play() { both((v) => { v.play().catch(() => {}); }); $("play").textContent = "Pause"; }
  function pause() { both((v) => v.pause()); $("play").textContent = "Play"; }
  function playing() { return current && !lead()[0].paused; }
  function seek(t) {
    both((v) => { v.currentTime = Math.min(t, v.duration || t); });
  }

  // One frame's duration: 1/20 s until the clips have played, then the smallest gap between
  // two frames the browser presented (the videos run at the env's real-time rate).
  let frame = 0.05;
  function watchFrames(v) {
    if (!v.requestVideoFrameCallback) return;
    let last = null;
    const cb = (_, m) => {
      if (last !== null) {
        const d = m.mediaTime - last;
        if (d > 0.001 && d < frame + 1e-6) frame = d;
      }
      last = m.mediaTime;
      v.requestVideoFrameCallback(cb);
    };
    v.requestVideoFrameCallback(cb);
  }
  function step(n) {
    if (!current) return;
    pause();
    const m = lead()[0];
    seek(Math.max(0, Math.min((m.duration || 0), m.currentTime + n * frame)));
  }

  function tick() {
    if (current) {
      const [m, s] = lead();
      if (m.duration) {
        if (!m.paused) {
          const want = Math.min(m.currentTime, s.duration || m.currentTime);
          // Frame-lock: more than half a frame (at 20 fps) apart, the follower jumps.
          if (Math.abs(s.currentTime - want) > 0.025) s.currentTime = want;
          if (s.paused && !s.ended && s.currentTime < (s.duration || 0)) s.play().catch(() => {});
        }
        if (m.ended) {
          if (loop) { seek(0); play(); } else { pause(); }
        }
        $("scrub").value = Math.round((m.currentTime / m.duration) * 1000);
        $("time").textContent = `${m.currentTime.toFixed(1)} s`;
      }
    }
    requestAnimationFrame(tick);
  }

  async function refill() {
    const r = await post("/label/queue");
    const shownId = current && current.a.id;
    queue = r.assignments;
    // Keep what is on screen first if the server still holds it for us.
    const i = queue.findIndex((a) => a.id === shownId);
    if (i > 0) queue.unshift(...queue.splice(i, 1));
    showProgress(r.progress);
    if (!queue.length) {
      current = null;
      pause();
      say("All done: no pairs left to label. Thank you!");
      return;
    }
    if (!current || current.a.id !== queue[0].id) show(queue[0]);
    else preloadNext();
  }

  function saved(msg) { say(msg); $("status").className = "saved"; }

  // An answer that could not reach the server is sent again (the server takes a repeat of
  // the same answer once: it replies as it did the first time), every 2 s for a minute.
  async function retrying(f) {
    for (let i = 1; ; i++) {
      try { return await f(); } catch (e) {
        if (!(e instanceof TypeError) || i >= 30) {
          if (e instanceof TypeError) e.message = "the server cannot be reached; your answer was not recorded, press the key again";
          throw e;
        }
        say(`The server cannot be reached; trying again (${i})…`, true);
        await new Promise((ok) => setTimeout(ok, 2000));
      }
    }
  }

  async function answer(choice, key) {
    if (busy || !current) return;
    busy = true;
    const started = current.readyAt ?? current.shownAt;
    const body = { assignment: current.a.id, choice, key, decision_ms: Math.max(0, Math.round(performance.now() - started)) };
    try {
      const r = await retrying(() => post("/label/answer", body));
      window.pairlab.answered.push({ assignment: body.assignment, choice, key });
      // The answer comes back with the topped-up queue: the next pair is already loading.
      queue = r.assignments.filter((a) => a.id !== body.assignment);
      showProgress(r.progress);
      if (queue.length) { show(queue[0]); saved(`Saved (${r.progress.done} done).`); }
      else { current = null; pause(); saved("Saved. All done: no pairs left to label. Thank you!"); }
    } catch (e) {
      if (e.code === "lease_expired") { say("That pair's time ran out; here is another."); current = null; await refill().catch(() => {}); }
      else say(`Not recorded: ${e.message}`, true);
    } finally {
      busy = false;
    }
  }

  async function undo() {
    if (busy) return;
    busy = true;
    try {
      const r = await post("/label/undo");
      showProgress(r.progress);
      queue = [r.assignment, ...queue.filter((a) => a.id !== r.assignment.id)];
      window.pairlab.answered.pop();
      show(queue[0]);
      say("Undone: answer this pair again.");
    } catch (e) {
      say(e.message, true);
    } finally {
      busy = false;
    }
  }

  const keys = { "1": ["left", "1"], "2": ["right", "2"], "3": ["equal", "3"], "=": ["equal", "="], "0": ["cant_tell", "0"], "x": ["cant_tell", "x"] };
  document.addEventListener("keydown", (ev) => {
    if (ev.ctrlKey || ev.metaKey || ev.altKey || ev.repeat) return;
    const k = ev.key;
    // While the shortcut overlay or the instructions are open, keys do not answer (Esc closes
    // them, as do `?` and `i`).
    if ($("help").open) { if (k === "?") { ev.preventDefault(); toggleHelp(); } return; }
    if (instructions && instructions.open) { if (k === "i") { ev.preventDefault(); toggleInstructions(); } return; }
    if (k === "i" && instructions) { ev.preventDefault(); toggleInstructions(); return; }
    if (keys[k]) { ev.preventDefault(); answer(keys[k][0], keys[k][1]); }
    else if (k === "u" || k === "Backspace") { ev.preventDefault(); undo(); }
    else if (k === " ") { ev.preventDefault(); playing() ? pause() : play(); }
    else if (k === "r") { seek(0); play(); }
    else if (k === "," || k === ".") { ev.preventDefault(); step(k === "." ? 1 : -1); }
    else if (k === "?") { ev.preventDefault(); toggleHelp(); }
    else if (k === "l") { loop = !loop; $("loop").checked = loop; }
    else if (k === "[" || k === "]") {
      const i = Math.max(0, Math.min(rates.length - 1, rates.indexOf(rate) + (k === "]" ? 1 : -1)));
      setRate(rates[i]);
    }
  });

  function toggleHelp() {
    const d = $("help");
    if (d.open) d.close(); else { d.showModal(); $("help-close").focus(); }
  }
  $("help-button").onclick = () => toggleHelp();

  // The project's instructions and example clips: shown on a labeler's first visit (per
  // project, remembered in this browser) and on `i`.
  const instructions = $("instructions");
  function toggleInstructions() {
    if (instructions.open) { instructions.close(); return; }
    instructions.showModal();
    instructions.querySelectorAll("video").forEach((v) => { v.play().catch(() => {}); });
    $("instructions-close").focus();
  }
  if (instructions) {
    $("instructions-button").onclick = () => toggleInstructions();
    instructions.addEventListener("close", () => instructions.querySelectorAll("video").forEach((v) => v.pause()));
    const seen = `pairlab.instructions-seen.${document.querySelector('meta[name="project"]').content}`;
    let first = true;
    try { first = !localStorage.getItem(seen); localStorage.setItem(seen, "1"); } catch (e) { /* storage off: show each visit */ }
    if (first) toggleInstructions();
  }
  $("step-back").onclick = () => step(-1);
  $("step-forward").onclick = () => step(1);

  function setRate(r) { rate = r; $("speed").value = String(r); both((v) => { v.playbackRate = r; }); }
  $("play").onclick = () => (playing() ? pause() : play());
  $("restart").onclick = () => { seek(0); play(); };
  $("loop").onchange = (e) => { loop = e.target.checked; };
  $("speed").onchange = (e) => setRate(Number(e.target.value));
  $("scrub").oninput = (e) => { if (!current) return; pause(); seek((Number(e.target.value) / 1000) * (lead()[0].duration || 0)); };
  document.querySelectorAll(".answers button[data-choice]").forEach((b) => {
    b.onclick = () => answer(b.dataset.choice, "click");
  });
  $("undo").onclick = () => undo();

  // For tests and for the curious: what is on screen (opaque ids only).
  window.pairlab = {
    answered: [],
    current: () => current && current.a.id,
    ready: () => !!(current && current.readyAt !== null),
    busy: () => busy,
    videos: () => current && { left: current.left.src, right: current.right.src },
    drift: () => current ? Math.abs(current.left.currentTime - current.right.currentTime) : null,
    frame: () => frame,
  };
  refill().catch((e) => say(`Could not load pairs: ${e.message}`, true));
  requestAnimationFrame(tick);
})();

// pairlab admin page: a client of the API with the admin token (kept in this tab only).
"use strict";
(() => {
  const $ = (id) => document.getElementById(id);
  let token = sessionStorage.getItem("pairlab-admin-token");
  let defaults = {};
  let selected = null;
  let logsAfter = 0;
  let excluded = { labelers: new Set(), labels: new Set() };
  // The loop shown (its rounds), and the policy a form needing a base is offered: the current
  // policy of the newest live loop, else the newest checkpoint.
  let loopShown = null;
  let currentPolicy = "";

  async function api(path, opts = {}) {
    const r = await fetch(path, { ...opts, headers: { Authorization: `Bearer ${token}`, "Content-Type": "application/json", ...(opts.headers || {}) } });
    if (r.status === 401) { signOut(); throw new Error("the token was refused"); }
    const ct = r.headers.get("content-type") || "";
    const body = ct.includes("json") ? await r.json() : await r.blob();
    if (!r.ok) throw new Error((body.error && body.error.message) || r.statusText);
    return body;
  }
  // The header's status line. After a launch it follows that job's state in the jobs table
  // (queued, running, succeeded...) until the job ends or something else is said.
  let watching = null;
  const say = (m, err, keep) => { $("status").textContent = m || ""; $("status").className = err ? "error" : ""; if (!keep) watching = null; };
  const esc = (s) => String(s ?? "").replace(/[&<>"]/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;" }[c]));
  const num = (v, d = 3) => (v === null || v === undefined ? "–" : Number(v).toFixed(d));

  function signOut() { sessionStorage.removeItem("pairlab-admin-token"); token = null; $("app").hidden = true; $("login").hidden = false; }

  $("login").onsubmit = async (e) => {
    e.preventDefault();
    token = $("token").value.trim();
    try { await start(); sessionStorage.setItem("pairlab-admin-token", token); }
    catch (err) { say(err.message, true); }
  };

  function renderFields() {
    const kind = $("kind").value;
    const d = defaults[kind] || {};
    $("fields").replaceChildren(...Object.entries(d).map(([k, v]) => {
      const l = document.createElement("label");
      l.textContent = k + " ";
      const i = document.createElement("input");
      i.name = k;
      i.dataset.type = v === null ? "nullable" : Array.isArray(v) ? "array" : typeof v;
      if (typeof v === "boolean") { i.type = "checkbox"; i.checked = v; }
      else { i.value = v === null ? "" : String(v); i.size = typeof v === "string" ? 40 : 10; }
      if (v === "" && ["base", "checkpoint"].includes(k) && currentPolicy) i.value = currentPolicy;
      l.append(i);
      return l;
    }));
  }

  $("launch").onsubmit = async (e) => {
    e.preventDefault();
    const params = {};
    for (const i of $("fields").querySelectorAll("input")) {
      const t = i.dataset.type;
      if (t === "boolean") params[i.name] = i.checked;
      else if (t === "number") params[i.name] = Number(i.value);
      else if (t === "array") params[i.name] = i.value.split(",").map((x) => x.trim()).filter((x) => x).map((x) => (isNaN(Number(x)) ? x : Number(x)));
      else if (t === "nullable") { if (i.value !== "") params[i.name] = isNaN(Number(i.value)) ? i.value : Number(i.value); }
      else params[i.name] = i.value;
    }
    try {
      const job = await api("/api/v1/jobs", { method: "POST", body: JSON.stringify({ kind: $("kind").value, params }) });
      say(`job ${job.id} ${job.state}`);
      watching = job.id;
      select(job.id);
      await refresh();
    } catch (err) { say(err.message, true); }
  };

  // A curve: one line per series, optional 95% CI bars ([x, y, ci] points), axes with their
  // labels and extreme values, a zero line when zero is in range, hover values on the points.
  const COLORS = ["#1a6", "#c50", "#36c", "#a3a", "#888"];
  function chart(title, series, xLabel = "", yLabel = "") {
    const names = Object.keys(series).filter((k) => series[k].length);
    if (!names.length) return "";
    const w = 380, h = 200, l = 52, r = 10, t = 22, b = 34;
    const all = names.flatMap((k) => series[k]);
    const lo = (q) => q[1] - (q[2] || 0), hi = (q) => q[1] + (q[2] || 0);
    const xs = all.map((q) => q[0]);
    let [x0, x1] = [Math.min(...xs), Math.max(...xs)];
    let [y0, y1] = [Math.min(...all.map(lo)), Math.max(...all.map(hi))];
    if (y0 === y1) { y0 -= 1; y1 += 1; }
    const sx = (x) => l + ((x - x0) / (x1 - x0 || 1)) * (w - l - r);
    const sy = (y) => h - b - ((y - y0) / (y1 - y0)) * (h - t - b);
    let svg = `<svg width="${w}" height="${h}" role="img" aria-label="${esc(title)}"><text x="${l}" y="14" font-size="12">${esc(title)}</text>`;
    svg += `<line x1="${l}" y1="${h - b}" x2="${w - r}" y2="${h - b}" stroke="currentColor" stroke-width="0.5"/><line x1="${l}" y1="${t}" x2="${l}" y2="${h - b}" stroke="currentColor" stroke-width="0.5"/>`;
    svg += `<text x="${l - 4}" y="${sy(y1) + 4}" font-size="10" text-anchor="end">${num(y1, 2)}</text><text x="${l - 4}" y="${sy(y0)}" font-size="10" text-anchor="end">${num(y0, 2)}</text>`;
    svg += `<text x="${l}" y="${h - b + 12}" font-size="10">${num(x0, 0)}</text><text x="${w - r}" y="${h - b + 12}" font-size="10" text-anchor="end">${num(x1, 0)}</text>`;
    svg += `<text x="${(l + w - r) / 2}" y="${h - 4}" font-size="10" text-anchor="middle">${esc(xLabel)}</text>`;
    svg += `<text x="10" y="${(t + h - b) / 2}" font-size="10" text-anchor="middle" transform="rotate(-90 10 ${(t + h - b) / 2})">${esc(yLabel)}</text>`;
    if (y0 < 0 && y1 > 0) svg += `<line class="zero" x1="${l}" y1="${sy(0)}" x2="${w - r}" y2="${sy(0)}" stroke="currentColor" stroke-dasharray="3 3" stroke-width="0.5"/>`;
    names.forEach((k, n) => {
      const c = COLORS[n % COLORS.length], pts = series[k];
      const d = pts.map((q, i) => `${i ? "L" : "M"}${sx(q[0]).toFixed(1)},${sy(q[1]).toFixed(1)}`).join("");
      svg += `<path d="${d}" fill="none" stroke="${c}" stroke-width="2"/>`;
      for (const q of pts) {
        const X = sx(q[0]).toFixed(1);
        if (q.length > 2) svg += `<line class="ci" x1="${X}" y1="${sy(lo(q)).toFixed(1)}" x2="${X}" y2="${sy(hi(q)).toFixed(1)}" stroke="${c}"/>`;
        svg += `<circle cx="${X}" cy="${sy(q[1]).toFixed(1)}" r="3" fill="${c}"><title>${esc(k)}: ${num(q[0], 0)}, ${num(q[1])}${q.length > 2 ? " ± " + num(q[2]) : ""}</title></circle>`;
      }
      if (names.length > 1) svg += `<text x="${w - r}" y="${t + 12 * n + 10}" font-size="10" fill="${c}" text-anchor="end">${esc(k)}</text>`;
    });
    return svg + "</svg>";
  }
  const plot = (name, points) => chart(name, { [name]: points }, "epoch / step", name.replace(/_/g, " "));

  function select(id) { selected = id; logsAfter = 0; $("logs").textContent = ""; $("detail").hidden = false; $("detail-id").textContent = id; }

  async function refreshDetail() {
    if (selected === null) return;
    const r = await api(`/api/v1/jobs/${selected}?logs_after=${logsAfter}`);
    for (const l of r.logs) { $("logs").textContent += `${new Date(l.at).toLocaleTimeString()}  ${l.line}\n`; logsAfter = l.id; }
    const series = (r.job.metrics && r.job.metrics.series) || {};
    const curves = (r.job.metrics && r.job.metrics.curves) || {};
    $("plots").innerHTML = Object.entries(curves).map(([k, c]) => chart(k, c.series || {}, c.x, c.y)).join("") +
      Object.entries(series).map(([k, v]) => plot(k, v)).join("");
  }

  // A paired difference: mean ± CI, the win rate, and whether the CI excludes zero.
  function paired(p) {
    if (!p) return "";
    const sign = p.mean_diff >= 0 ? "+" : "";
    const verdict = Math.abs(p.mean_diff) > p.ci95 ? (p.mean_diff > 0 ? "better" : "worse") : "within noise";
    return `${sign}${num(p.mean_diff)} ± ${num(p.ci95)} (${sign}${p.change_pct.toFixed(1)}%), wins ${(100 * p.win_rate).toFixed(0)}%: ${verdict}`;
  }

  // Projects: the table, and the project choices of the forms (rebuilt only when they change,
  // so a choice is not reset by the refresh).
  let projectNames = "";
  function renderProjects(projects) {
    $("projects").tBodies[0].innerHTML = projects.map((p) => `<tr><td>${esc(p.name)}</td><td>${esc(p.env_id ?? "any")}</td><td>${esc(p.question)}</td>` +
      `<td>${p.pairs}</td><td>${p.labelers}</td><td>${p.labels}</td><td>${p.examples}</td></tr>`).join("");
    const names = projects.map((p) => p.name);
    if (names.join("\n") === projectNames) return;
    projectNames = names.join("\n");
    for (const [id, any] of [["pair-project", true], ["labeler-project", false], ["edit-project-name", false], ["loop-project", false]]) {
      const s = $(id), keep = s.value;
      s.innerHTML = (any ? `<option value="">all</option>` : "") + names.map((n) => `<option value="${esc(n)}">${esc(n)}</option>`).join("");
      if ([...s.options].some((o) => o.value === keep)) s.value = keep;
    }
  }

  // The pair browser: pairs by project, labeled or not, gold; a pair's two clips (storage
  // order a, b) and its labels.
  async function loadPairs() {
    const q = new URLSearchParams({ limit: "200" });
    if ($("pair-project").value) q.set("project", $("pair-project").value);
    if ($("pair-labeled").value) q.set("labeled", $("pair-labeled").value);
    if ($("pair-gold").checked) q.set("gold", "true");
    const r = await api(`/api/v1/pairs?${q}`);
    const pick = (p) => (p.synthetic_chosen === null ? "tie" : p.synthetic_chosen === p.traj_a ? "a" : "b");
    $("pairs").tBodies[0].innerHTML = r.items.map((p) => `<tr><td>${p.id}${p.repeat_of ? ` (repeat of ${p.repeat_of})` : ""}</td><td>${p.batch_id}</td>` +
      `<td>${p.segment_start === null || p.segment_start === undefined ? "all" : `${p.segment_start}–${p.segment_end}`}</td><td>${num(p.return_a, 1)} / ${num(p.return_b, 1)}</td>` +
      `<td>${pick(p)}${p.gold ? " (gold)" : ""}</td><td>${p.labels} of ${p.wanted}</td><td>${p.agreement === null ? "–" : (100 * p.agreement).toFixed(0) + "%"}</td>` +
      `<td>${p.ready ? `<button data-pair="${p.id}">preview</button>` : "not rendered"}</td></tr>`).join("");
  }
  async function showPair(id) {
    const [p, labels] = await Promise.all([api(`/api/v1/pairs/${id}`), api(`/api/v1/labels?pair=${id}&limit=1000`)]);
    for (const [side, t, ret] of [["a", p.traj_a, p.return_a], ["b", p.traj_b, p.return_b]]) {
      const v = $(`pair-${side}`);
      if (v.src) URL.revokeObjectURL(v.src);
      v.src = URL.createObjectURL(await api(`/api/v1/trajectories/${t}/video.mp4`));
      $(`pair-${side}-cap`).textContent = `${side}: trajectory ${t}, return ${num(ret, 2)}${p.synthetic_chosen === t ? " (the synthetic pick)" : ""}`;
      v.play().catch(() => {});
    }
    const side = (t) => (t === p.traj_a ? "a" : t === p.traj_b ? "b" : "");
    $("pair-labels").tBodies[0].innerHTML = labels.items.map((l) => `<tr><td>${esc(l.labeler)}</td><td>${l.chosen_traj === null ? esc(l.choice) : side(l.chosen_traj)}</td>` +
      `<td>${esc(l.left_is)}</td><td>${esc(l.key)}</td><td>${(l.decision_ms / 1000).toFixed(1)} s</td><td>${trainingCell("label", l.id, excluded.labels.has(l.id))}</td></tr>`).join("") || `<tr><td colspan="6">no labels yet</td></tr>`;
    $("pair-id").textContent = `${id}${p.agreement === null ? "" : `: ${(100 * p.agreement).toFixed(0)}% agree`}`;
    $("pair-view").hidden = false;
  }
  $("pair-filter").onsubmit = (e) => { e.preventDefault(); loadPairs().catch((err) => say(err.message, true)); };
  for (const id of ["pair-project", "pair-labeled", "pair-gold"]) $(id).onchange = () => loadPairs().catch((err) => say(err.message, true));

  $("new-project").onsubmit = async (e) => {
    e.preventDefault();
    const body = { name: $("project-name").value, env: $("project-env").value, instructions: $("project-instructions").value };
    if ($("project-question").value.trim()) body.question = $("project-question").value;
    try {
      const p = await api("/api/v1/projects", { method: "POST", body: JSON.stringify(body) });
      say(`project ${p.name} created`);
      $("project-name").value = ""; $("project-question").value = ""; $("project-instructions").value = "";
      await refresh();
    } catch (err) { say(err.message, true); }
  };

  // Only the fields filled in change; a project's env does not (its batches hold it).
  $("edit-project").onsubmit = async (e) => {
    e.preventDefault();
    const body = {};
    if ($("edit-question").value.trim()) body.question = $("edit-question").value;
    if ($("edit-instructions").value.trim()) body.instructions = $("edit-instructions").value;
    if ($("edit-labels").value !== "") body.labels_per_pair = Number($("edit-labels").value);
    if (!Object.keys(body).length) return say("nothing to change: fill in a field", true);
    const name = $("edit-project-name").value;
    try {
      const p = await api(`/api/v1/projects/${encodeURIComponent(name)}`, { method: "PATCH", body: JSON.stringify(body) });
      say(`project ${p.name} saved`);
      $("edit-question").value = ""; $("edit-instructions").value = ""; $("edit-labels").value = "";
      await refresh();
    } catch (err) { say(err.message, true); }
  };

  // The loops: one row each with its buttons; the shown loop's rounds (the lineage: a promoted
  // round's checkpoint is the next round's parent) and its curve of the paired gain of each
  // round's policy over its parent against the labels it was trained on.
  const short = (p) => String(p ?? "").split("/").slice(-3).join("/");
  function renderLoops(loops, artifacts) {
    const live = loops.find((l) => l.state === "running" || l.state === "paused");
    const ckpt = artifacts.find((x) => x.kind === "checkpoint");
    currentPolicy = live ? live.current : ckpt ? ckpt.path : "";
    if (!$("loop-policy").value && currentPolicy) $("loop-policy").value = currentPolicy;
    const paths = artifacts.filter((x) => x.kind === "checkpoint").map((x) => x.path);
    const options = [...new Set([...loops.map((l) => l.current), ...paths])];
    $("checkpoints").innerHTML = options.map((p) => `<option value="${esc(p)}"></option>`).join("");
    $("loops").tBodies[0].innerHTML = loops.map((l) => {
      const r = l.rounds[l.rounds.length - 1] || {};
      const labels = r.new_labels === null || r.new_labels === undefined ? "" : `${r.new_labels} of ${l.config.labels_per_round} new`;
      const buttons = (l.state === "running" ? `<button data-loop-action="pause" data-loop="${l.id}">pause</button> ` : "") +
        (l.state === "paused" ? `<button data-loop-action="resume" data-loop="${l.id}">resume</button> ` : "") +
        (l.state === "running" || l.state === "paused" ? `<button data-loop-action="stop" data-loop="${l.id}">stop</button> ` : "") +
        `<button data-loop-show="${l.id}">rounds</button>`;
      return `<tr class="loop-${l.state}"><td>${l.id}</td><td>${esc(l.project)}</td><td class="state">${esc(l.state)}${l.reason ? ": " + esc(l.reason) : ""}</td>` +
        `<td>${r.round ?? ""} of ${l.config.rounds}: ${esc(r.stage ?? "")}</td><td>${labels}</td><td title="${esc(l.current)}">${esc(short(l.current))}</td><td>${buttons}</td></tr>`;
    }).join("") || `<tr><td colspan="7">no loop yet: start one below</td></tr>`;
    if (loopShown === null && loops.length) loopShown = loops[0].id;
    const shown = loops.find((l) => l.id === loopShown);
    $("loop-view").hidden = !shown;
    if (!shown) return;
    $("loop-id").textContent = `${shown.id} (${shown.project}, ${shown.state})`;
    $("rounds").tBodies[0].innerHTML = shown.rounds.map((r) => `<tr class="round-${r.outcome ?? r.stage}"><td>${r.round}</td><td title="${esc(r.parent)}">${esc(short(r.parent))}</td><td>${esc(r.stage)}${r.new_labels === null || r.new_labels === undefined ? "" : ` (${r.new_labels} of ${shown.config.labels_per_round} labels)`}</td>` +
      `<td>${r.labels_used ?? ""}</td><td class="paired">${paired(r.paired)}</td><td class="paired-base">${paired(r.paired_base)}</td><td class="outcome">${esc(r.outcome ?? "")}</td><td>${esc(r.reason ?? "")}</td></tr>`).join("");
    const curve = (key) => shown.rounds.filter((r) => r[key] && r.labels_used !== null).map((r) => [r.labels_used, r[key].mean_diff, r[key].ci95]);
    $("loop-curve").innerHTML = chart("each round's policy, paired on held-out seeds", { "vs the base": curve("paired_base"), "vs its parent": curve("paired") }, "labels trained on", "return gain (95% CI)");
  }

  $("new-loop").onsubmit = async (e) => {
    e.preventDefault();
    const body = { project: $("loop-project").value, policy: $("loop-policy").value.trim(), labels_per_round: Number($("loop-labels").value),
      rounds: Number($("loop-rounds").value), strategy: $("loop-strategy").value, eval_episodes: Number($("loop-episodes").value) };
    try {
      const l = await api("/api/v1/loops", { method: "POST", body: JSON.stringify(body) });
      say(`loop ${l.id} started on project ${l.project}`);
      loopShown = l.id;
      await refresh();
    } catch (err) { say(err.message, true); }
  };

  // The jobs table, and the header's status line while it follows a launched job.
  function renderJobs(jobs) {
    $("jobs").tBodies[0].innerHTML = jobs.map((j) => `<tr class="state-${j.state}" data-id="${j.id}"><td>${j.id}</td><td>${esc(j.kind)}</td><td class="state">${esc(j.state)}${j.error ? ": " + esc(j.error) : ""}</td>` +
      `<td><progress max="1" value="${j.progress}"></progress> ${Math.round(j.progress * 100)}%</td><td>${esc(j.stage)}</td><td>${j.state === "running" && j.eta_s ? Math.round(j.eta_s) + " s" : ""}</td>` +
      `<td><button data-view="${j.id}">view</button>${j.state === "queued" || j.state === "running" ? ` <button data-cancel="${j.id}">cancel</button>` : ""}</td></tr>`).join("");
    const w = watching !== null && jobs.find((j) => j.id === watching);
    if (w) {
      say(`job ${w.id} ${w.state}${w.error ? ": " + w.error : ""}`, w.state === "failed", true);
      if (w.state !== "queued" && w.state !== "running") watching = null;
    }
  }
  async function refreshJobs() {
    renderJobs(await api("/api/v1/jobs"));
    await refreshDetail();
  }

  // The event stream (/api/v1/events, docs/api.md): the page reloads what changed when it
  // changes instead of everything every second. A job's event reloads the jobs table and the
  // shown job (at most once a second); a round's or loop's the rest (once a second), a label's
  // the rest at most every 5 s (the label statistics are the costly part, and labels come
  // often). If the stream ends (the server restarted), the page reconnects after 2 s and
  // reloads.
  const timers = new Map(), lastRun = new Map();
  function soon(fn, gap = 1000) {
    if (timers.has(fn)) return;
    const wait = Math.max(0, gap - (Date.now() - (lastRun.get(fn) || 0)));
    timers.set(fn, setTimeout(() => { timers.delete(fn); lastRun.set(fn, Date.now()); fn().catch((err) => say(err.message, true)); }, wait));
  }
  async function listen() {
    while (token) {
      try {
        const r = await fetch("/api/v1/events", { headers: { Authorization: `Bearer ${token}` } });
        if (r.status === 401) { signOut(); return; }
        const reader = r.body.getReader(), dec = new TextDecoder();
        let buf = "";
        for (;;) {
          const { value, done } = await reader.read();
          if (done) break;
          buf += dec.decode(value, { stream: true });
          let i;
          while ((i = buf.indexOf("\n\n")) >= 0) {
            const name = (buf.slice(0, i).match(/^event: (.*)$/m) || [])[1];
            buf = buf.slice(i + 2);
            if (name === "job") soon(refreshJobs);
            else if (name === "labels") soon(refresh, 5000);
            else if (name) soon(refresh);
          }
        }
      } catch (err) { /* reconnect below */ }
      await new Promise((res) => setTimeout(res, 2000));
      if (token) soon(refresh);
    }
  }

  // An exclude / include button for a labeler or a label (kind, its name or id).
  function trainingCell(kind, key, out) {
    return `${out ? "excluded " : ""}<button data-training="${kind}" data-key="${esc(key)}" data-out="${out ? 1 : 0}">${out ? "include" : "exclude"}</button>`;
  }
  async function refresh() {
    const [jobs, results, artifacts, people, tokens, projects, exclusions, loops] = await Promise.all([api("/api/v1/jobs"), api("/api/v1/results"), api("/api/v1/artifacts"), api("/api/v1/labelers"), api("/api/v1/tokens"), api("/api/v1/projects"), api("/api/v1/exclusions"), api("/api/v1/loops")]);
    renderProjects(projects);
    renderLoops(loops, artifacts);
    renderJobs(jobs);
    const when = (ms) => (ms ? new Date(ms).toLocaleString() : "");
    const projectName = (id) => (projects.find((x) => x.id === id) || {}).name ?? id;
    excluded = { labelers: new Set(exclusions.filter((x) => x.kind === "labeler").map((x) => x.labeler)), labels: new Set(exclusions.filter((x) => x.kind === "label").map((x) => x.label_id)) };
    $("exclusions").tBodies[0].innerHTML = exclusions.map((x) => `<tr><td>${x.id}</td><td>${x.kind === "labeler" ? "all labels" : "label " + x.label_id}</td><td>${esc(x.labeler)}</td><td>${esc(x.reason)}</td><td>${esc(x.excluded_by)}</td><td>${when(x.excluded_at)}</td>` +
      `<td>${trainingCell(x.kind, x.kind === "labeler" ? x.labeler : x.label_id, true)}</td></tr>`).join("") || `<tr><td colspan="7">nothing excluded</td></tr>`;
    // A disabled labeler's labels: kept in training unless the admin chose to exclude them.
    $("people").tBodies[0].innerHTML = people.map((p) => `<tr><td>${esc(p.name)}</td><td>${esc(projectName(p.project_id))}</td><td>${p.disabled ? "disabled" : "active"}; labels ${p.labels_excluded ? "excluded from" : "kept in"} training</td>` +
      `<td>${p.disabled ? "" : `<button data-disable="${esc(p.name)}">disable (keep labels)</button> <button data-disable-exclude="${esc(p.name)}">disable and exclude labels</button> `}<button data-invite="${esc(p.name)}">new invite link</button></td></tr>`).join("");
    $("tokens").tBodies[0].innerHTML = tokens.map((t) => `<tr><td>${esc(t.name)}</td><td>${esc(t.role)}</td><td>${when(t.expires_at)}</td>` +
      `<td>${t.revoked_at ? "revoked " + when(t.revoked_at) : t.expires_at && t.expires_at < Date.now() ? "expired" : "live"}</td>` +
      `<td>${t.revoked_at ? "" : `<button data-revoke="${esc(t.name)}">revoke</button>`}</td></tr>`).join("");
    $("results").tBodies[0].innerHTML = results.evaluations.map((e) => `<tr><td>${esc(e.name)}</td><td>${esc(e.env_id)}</td><td>${e.episodes}</td><td>${num(e.mean_return)}</td><td>± ${num(e.ci95)}</td>` +
      `<td>${e.base_mean_return === null ? "" : num(e.base_mean_return) + " ± " + num(e.base_ci95)}</td><td>${e.change === null ? "" : (e.change >= 0 ? "+" : "") + num(e.change)}</td><td class="paired">${paired(e.paired)}</td></tr>`).join("");
    const a = results.human_vs_synthetic;
    $("agreement").textContent = a.n ? `Human labels agreeing with synthetic (higher return): ${(100 * a.rate).toFixed(1)}% of ${a.n} (the paper: 95%)` : "No human labels on pairs with unequal returns yet.";
    const c = results.counts;
    $("counts").textContent = `${c.labels} labels (${c.labels_undone} undone) from ${c.labelers} labelers on ${c.pairs} pairs (${c.pairs_ready} with videos); ${c.open_assignments} pairs on screen now.`;
    const share = (s) => (s.rate === null || s.rate === undefined ? "–" : `${(100 * s.rate).toFixed(0)}% of ${s.n}`);
    $("labelers").tBodies[0].innerHTML = results.labelers.map((l) => `<tr><td>${esc(l.labeler)}</td><td>${l.labels}</td><td>${l.median_decision_ms === null ? "–" : (l.median_decision_ms / 1000).toFixed(1) + " s"}</td>` +
      `<td>${l.left_rate === null ? "–" : (100 * l.left_rate).toFixed(0) + "%"}</td><td>${share(l.synthetic_agreement)}</td><td>${share(l.gold_accuracy)}</td><td>${share(l.self_consistency)}</td><td>${trainingCell("labeler", l.labeler, excluded.labelers.has(l.labeler))}</td></tr>`).join("");
    $("artifacts").tBodies[0].innerHTML = artifacts.map((x) => `<tr><td>${x.id}</td><td>${x.job_id ?? ""}</td><td>${esc(x.kind)}</td><td>${esc(x.description)}<br><small>${esc(x.path)}</small></td>` +
      `<td>${x.kind === "checkpoint" ? ["config.json", "model.safetensors"].map((f) => `<a href="#" data-artifact="${x.id}" data-file="${f}">${f}</a>`).join(" ") : `<a href="#" data-artifact="${x.id}" data-file="${esc(x.path.split("/").pop())}">download</a>`}` +
      `${x.kind === "image" ? ` <a href="#" data-show="${x.id}" data-file="${esc(x.path.split("/").pop())}" data-what="${esc(x.description)}">show</a>` : ""}</td></tr>`).join("");
    await refreshDetail();
  }

  document.addEventListener("click", async (e) => {
    const t = e.target;
    try {
      if (t.dataset.view) { select(Number(t.dataset.view)); await refreshDetail(); }
      if (t.dataset.loopShow) { loopShown = Number(t.dataset.loopShow); await refresh(); }
      if (t.dataset.loopAction && (t.dataset.loopAction !== "stop" || confirm(`Stop loop ${t.dataset.loop}? Its job in flight is cancelled.`))) {
        const l = await api(`/api/v1/loops/${t.dataset.loop}/${t.dataset.loopAction}`, { method: "POST" });
        say(`loop ${l.id} ${l.state}`); await refresh();
      }
      if (t.dataset.pair) await showPair(Number(t.dataset.pair));
      if (t.dataset.cancel) { await api(`/api/v1/jobs/${t.dataset.cancel}/cancel`, { method: "POST" }); await refresh(); }
      const disable = t.dataset.disable || t.dataset.disableExclude;
      const labels = t.dataset.disableExclude ? "exclude" : "keep";
      if (disable && confirm(`Disable ${disable}? Their sessions end now; their labels are ${labels === "exclude" ? "excluded from" : "kept in"} training.`)) {
        const r = await api("/api/v1/labelers/disable", { method: "POST", body: JSON.stringify({ name: disable, labels }) });
        say(`${r.name} disabled; labels ${r.labels_excluded ? "excluded from" : "kept in"} training`); await refresh();
      }
      if (t.dataset.training) {
        const include = t.dataset.out === "1";
        const what = t.dataset.training === "labeler" ? { labeler: t.dataset.key } : { label: Number(t.dataset.key) };
        const reason = prompt(`${include ? "Include" : "Exclude"} ${t.dataset.training} ${t.dataset.key} ${include ? "in" : "from"} training. Why?`, "");
        if (reason !== null) {
          await api(include ? "/api/v1/exclusions/include" : "/api/v1/exclusions", { method: "POST", body: JSON.stringify({ ...what, reason }) });
          say(`${t.dataset.training} ${t.dataset.key} ${include ? "included again" : "excluded"}`); await refresh();
          if (!$("pair-view").hidden) await showPair(Number($("pair-id").textContent.split(":")[0]));
        }
      }
      if (t.dataset.invite) {
        const r = await api("/api/v1/labelers/invite", { method: "POST", body: JSON.stringify({ name: t.dataset.invite }) });
        $("invite").textContent = `New invite link for ${r.name} (the old one no longer works): ${location.origin}${r.invite_path}`;
        await refresh();
      }
      if (t.dataset.revoke && confirm(`Revoke every live token named ${t.dataset.revoke}?`)) {
        const r = await api("/api/v1/tokens/revoke", { method: "POST", body: JSON.stringify({ name: t.dataset.revoke }) });
        say(`revoked ${r.revoked} token(s) named ${r.name}`); await refresh();
      }
      if (t.dataset.show) {
        e.preventDefault();
        const blob = await api(`/api/v1/artifacts/${t.dataset.show}/files/${t.dataset.file}`);
        const img = $("preview");
        if (img.src) URL.revokeObjectURL(img.src);
        img.src = URL.createObjectURL(new Blob([blob], { type: "image/png" }));
        img.alt = t.dataset.what;
        $("preview-caption").textContent = `artifact ${t.dataset.show}: ${t.dataset.what}`;
        $("preview-box").hidden = false;
      }
      if (t.dataset.table) {
        e.preventDefault();
        const blob = await api(`/api/v1/results/table?format=${t.dataset.table}`);
        const a = document.createElement("a");
        a.href = URL.createObjectURL(blob);
        a.download = t.dataset.table === "csv" ? "results.csv" : "results.md";
        a.click();
      }
      if (t.dataset.artifact) {
        e.preventDefault();
        const blob = await api(`/api/v1/artifacts/${t.dataset.artifact}/files/${t.dataset.file}`);
        const a = document.createElement("a");
        a.href = URL.createObjectURL(blob);
        a.download = t.dataset.file;
        a.click();
      }
    } catch (err) { say(err.message, true); }
  });

  $("new-labeler").onsubmit = async (e) => {
    e.preventDefault();
    try {
      const r = await api("/api/v1/labelers", { method: "POST", body: JSON.stringify({ name: $("labeler-name").value, invite_hours: Number($("invite-hours").value), project: $("labeler-project").value }) });
      $("invite").textContent = `Invite link for ${r.labeler.name} (shown once): ${location.origin}${r.invite_path}`;
      $("labeler-name").value = "";
      await refresh();
    } catch (err) { say(err.message, true); }
  };

  const safeName = (n) => n.replace(/[^A-Za-z0-9._-]/g, "_").replace(/^\.+/, "") || "upload";
  $("upload-traj").onsubmit = async (e) => {
    e.preventDefault();
    const f = $("traj-file").files[0];
    if (!f) return say("choose a file first", true);
    try {
      const r = await api(`/api/v1/uploads/trajectories?name=${encodeURIComponent(safeName(f.name))}`, { method: "POST", body: f, headers: { "Content-Type": "application/octet-stream" } });
      say(`uploaded: artifact ${r.artifact}, ${r.trajectories} trajectories at ${r.path}`);
      await refresh();
    } catch (err) { say(err.message, true); }
  };
  $("upload-ckpt").onsubmit = async (e) => {
    e.preventDefault();
    const [c, w] = [$("ckpt-config").files[0], $("ckpt-weights").files[0]];
    if (!c || !w) return say("choose config.json and model.safetensors", true);
    try {
      const bytes = new Uint8Array(await w.arrayBuffer());
      let bin = "";
      for (let i = 0; i < bytes.length; i += 0x8000) bin += String.fromCharCode(...bytes.subarray(i, i + 0x8000));
      const body = JSON.stringify({ config: JSON.parse(await c.text()), weights: btoa(bin) });
      const r = await api(`/api/v1/uploads/checkpoint?name=${encodeURIComponent(safeName($("ckpt-name").value))}`, { method: "POST", body });
      say(`uploaded: artifact ${r.artifact} (${r.env_id}) at ${r.path}`);
      await refresh();
    } catch (err) { say(err.message, true); }
  };

  $("upload-model").onsubmit = async (e) => {
    e.preventDefault();
    const f = $("model-file").files[0];
    if (!f) return say("choose an MJCF file first", true);
    const q = new URLSearchParams({ name: $("model-name").value, frame_skip: $("model-frame-skip").value, max_steps: $("model-max-steps").value });
    try {
      const m = await api(`/api/v1/models?${q}`, { method: "POST", body: await f.text(), headers: { "Content-Type": "application/xml" } });
      say(`registered model ${m.name}: nq ${m.nq}, nv ${m.nv}, ${m.nu} actuators`);
      await loadModels();
    } catch (err) { say(err.message, true); }
  };
  // The models a project can be for: the native envs and Gymnasium's and the data dir's models.
  async function loadModels() {
    const models = await api("/api/v1/models");
    $("models").querySelector("tbody").innerHTML = models.map((m) =>
      `<tr><td>${esc(m.name)}</td><td>${esc(m.source)}</td><td>${m.nq}</td><td>${m.nv}</td><td>${m.nu}</td><td>${m.max_steps}</td></tr>`).join("");
    const keep = $("project-env").value;
    $("project-env").innerHTML = ["Pusher-v5", "Humanoid-v5", ...models.map((m) => m.name)]
      .map((n) => `<option${n === keep ? " selected" : ""}>${esc(n)}</option>`).join("");
  }

  async function start() {
    defaults = await api("/api/v1/jobs/defaults");
    $("kind").innerHTML = Object.keys(defaults).map((k) => `<option>${k}</option>`).join("");
    $("kind").onchange = renderFields;
    $("login").hidden = true;
    $("app").hidden = false;
    await refresh();
    // The launch form opens on DPO (the job a project's labels are for), its base offered.
    if (defaults.train_dpo) $("kind").value = "train_dpo";
    renderFields();
    await loadPairs();
    await loadModels();
    listen();
    // A slow reload besides the stream: times shown as "expired" and the like move on their own.
    setInterval(() => soon(refresh), 30000);
  }

  if (token) start().catch(() => signOut()); else signOut();
})();

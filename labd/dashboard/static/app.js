// labd dashboard: a front panel over the labd REST API (docs/dashboard.md).
// No build step: plain browser JavaScript, uPlot (vendored) for the scope. Everything rig- or
// run-kind-specific comes from the API: GET /rig (model, scope panels) and /openapi.json (run forms).
"use strict";

(function () {
  const TOKEN_KEY = "labd.token";
  const RIG_POLL_MS = 500;
  const LIVE_RETRY_MS = 1000;

  const $ = (sel) => document.querySelector(sel);
  const el = (tag, attrs, ...kids) => {
    const node = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs || {})) {
      if (k === "class") node.className = v;
      else if (k === "text") node.textContent = v;
      else if (v !== undefined && v !== null && v !== false) node.setAttribute(k, v === true ? "" : v);
    }
    for (const kid of kids) if (kid !== null && kid !== undefined) node.append(kid);
    return node;
  };

  // state shared by the pages (and read by the browser test through window.labd)
  const state = {
    rig: null,
    openapi: null,
    kinds: {},
    connected: false,
    scope: { panels: [], plots: [], t: [], series: {}, samples: 0, lastT: null, paused: false,
             runId: null, rateHz: 0, windowS: 10, streamState: "idle", reconnects: 0 },
    selectedRun: null,
  };
  window.labd = state;

  // --- the token and the API -------------------------------------------------------------------
  const token = () => sessionStorage.getItem(TOKEN_KEY) || "";

  function showLogin(why) {
    $("#login-why").textContent = why;
    $("#login").hidden = false;
    $("#login-token").focus();
  }

  class ApiError extends Error {
    constructor(status, body) {
      super((body && body.message) || `HTTP ${status}`);
      this.status = status;
      this.body = body;
    }
  }

  async function api(method, path, body, { raw = false } = {}) {
    if (!token()) {  // signed out (or the key was refused): ask for a key instead of sending none
      const msg = "This daemon needs a bearer token.";
      if ($("#login").hidden) showLogin(msg);  // else it already says why (a refused key, say)
      throw new ApiError(401, { message: msg });
    }
    const headers = { Authorization: `Bearer ${token()}` };
    if (body !== undefined) headers["Content-Type"] = "application/json";
    let resp;
    try {
      resp = await fetch(path, { method, headers, body: body === undefined ? undefined : JSON.stringify(body) });
    } catch (err) {
      setConnected(false, "the daemon does not answer");
      throw new ApiError(0, { message: "the daemon does not answer (network error); retrying" });
    }
    setConnected(true);
    if (resp.status === 403) {  // a role too low is not a wrong token: say what is needed, stay signed in
      const refused = await resp.clone().json().catch(() => null);
      if (refused && /needs the \w+ role/.test(refused.message || "")) {
        banner(refused.message, "warn", 8000);
        throw new ApiError(403, refused);
      }
    }
    if (resp.status === 401 || resp.status === 403) {
      let msg = resp.status === 401 ? "This daemon needs a bearer token." : "The token was refused (HTTP 403): it is not this daemon's token.";
      sessionStorage.removeItem(TOKEN_KEY);  // a refused key is not sent again by the polls
      showLogin(msg);
      throw new ApiError(resp.status, { message: msg });
    }
    if (raw && resp.ok) return resp;
    const text = await resp.text();
    let data = null;
    try { data = text ? JSON.parse(text) : null; } catch (e) { data = { message: text }; }
    if (!resp.ok) throw new ApiError(resp.status, data);
    return data;
  }

  function setConnected(ok, why) {
    const conn = $("#conn");
    if (ok && !state.connected) {
      conn.textContent = "connected";
      conn.dataset.conn = "ok";
      if (state.wasDown) banner("reconnected to the daemon", "ok", 3000);
    } else if (!ok && state.connected !== false) {
      conn.textContent = "connection lost — retrying";
      conn.dataset.conn = "lost";
      const badge = $("#state-badge");  // never show a stale state as if it were current
      badge.textContent = "LINK LOST";
      badge.className = "badge unknown";
      badge.dataset.state = "unknown";
      banner(`${why || "connection lost"} — reconnecting…`, "warn");
      state.wasDown = true;
    }
    state.connected = ok;
  }

  let bannerTimer = null;
  function banner(text, level, ms) {
    const b = $("#banner");
    b.textContent = text;
    b.dataset.level = level || "info";
    b.hidden = false;
    clearTimeout(bannerTimer);
    if (ms) bannerTimer = setTimeout(() => { b.hidden = true; }, ms);
  }

  // --- navigation --------------------------------------------------------------------------------
  function showPage() {
    const page = (location.hash || "#rig").slice(1);
    for (const sec of document.querySelectorAll(".page")) sec.hidden = sec.id !== `page-${page}`;
    for (const a of document.querySelectorAll("#tabs a")) a.classList.toggle("active", a.dataset.page === page);
    if (page === "runs") loadRuns();
    if (page === "queue") loadQueue();
    if (page === "audit") loadAudit();
    if (page === "scope") resizeScope();
  }

  // --- rig state (header badge and the Rig page) -------------------------------------------------
  function rigState(rig) {
    if (!rig.loop_alive) return ["dead", "LOOP DOWN"];
    if (rig.fault_latched) return ["faulted", "FAULTED"];
    if (rig.armed) return ["armed", "ARMED"];
    return ["disarmed", "DISARMED"];
  }

  const fmt = (v, digits = 6) => (typeof v === "number" ? (Number.isInteger(v) ? String(v) : v.toPrecision(digits)) : v === null || v === undefined ? "—" : String(v));

  function kvRows(table, rows) {
    table.replaceChildren(...rows.map(([k, v, cls]) => el("tr", {}, el("th", { text: k }), el("td", { text: fmt(v), class: cls || "" }))));
  }

  async function pollRig() {
    try {
      const rig = await api("GET", "/rig");
      state.rig = rig;
      renderRig(rig);
      if (!state.scope.panels.length && rig.scope) buildScope(rig.scope);
    } catch (err) {
      if (err.status === 0) $("#state-badge").dataset.state = "unknown";
    }
  }

  function renderRig(rig) {
    const [key, label] = rigState(rig);
    const badge = $("#state-badge");
    badge.textContent = rig.active_run && rig.run_state !== "idle" ? `${label} · ${rig.run_state.toUpperCase()}` : label;
    badge.dataset.state = key;
    badge.className = `badge ${key}`;
    $("#reset").disabled = !rig.fault_latched && rig.loop_alive;
    const m = rig.model || {};
    $("#rig-name").textContent = m.name || rig.backend;
    kvRows($("#rig-table"), [
      ["name", m.name], ["model", m.title], ["backend", rig.backend], ["clock", rig.clock],
      ["input", m.input], ["parameter set", m.parameter_set], ["simulator's set", m.sim_parameter_set],
      ["travel (m)", m.travel_m], ["max rate (Hz)", rig.max_rate_hz],
    ]);
    const big = $("#rig-state");
    big.textContent = label;
    big.dataset.state = key;
    const faults = $("#rig-faults");
    faults.replaceChildren(...(rig.faults || []).map((f) => el("div", { class: "fault", text: f })));
    if (rig.fault_latched) faults.append(el("div", { class: "muted", text: "RESET clears the latched fault once the rig is at rest and no run is active." }));
    kvRows($("#rig-loop"), [
      ["loop process", `${rig.lifecycle} (pid ${fmt(rig.loop_pid)})`], ["armed", rig.armed ? "yes" : "no"],
      ["run", rig.active_run ? `${rig.active_run} (${rig.run_state})` : rig.run_state],
      ["ticks", rig.ticks], ["late ticks", rig.lateness.late_ticks],
      ["lateness p50 / p99 (µs)", `${fmt(rig.lateness.p50_us, 3)} / ${fmt(rig.lateness.p99_us, 3)}`],
    ]);
    const s = rig.latest || {};
    kvRows($("#rig-sample"), Object.entries(s).map(([k, v]) => [k, v]));
    kvRows($("#rig-params"), [["source", m.plant_source], ...(m.parameters || []).map((p) => [p.name, p.value])]);
    renderActiveRun(rig);
  }

  // --- e-stop and reset --------------------------------------------------------------------------
  async function estop() {
    const btn = $("#estop");
    btn.classList.add("pressed");
    try {
      const ack = await api("POST", "/estop");
      banner(`E-STOP: ${ack.message}${ack.latency_ms != null ? ` (0 V confirmed in ${ack.latency_ms.toFixed(2)} ms)` : ""}`, "danger");
    } catch (err) {
      banner(`E-STOP request failed: ${err.message}`, "danger");
    } finally {
      btn.classList.remove("pressed");
      pollRig();
    }
  }

  async function reset() {
    try {
      const ack = await api("POST", "/reset");
      banner(ack.ok ? "faults cleared: the rig is ready" : `faults remain: ${ack.faults.join("; ")}`, ack.ok ? "ok" : "warn", 5000);
    } catch (err) {
      banner(`reset refused: ${err.message}`, "warn", 8000);
    }
    pollRig();
  }

  // --- run forms from the API's own OpenAPI schema ---------------------------------------------
  function resolveRef(ref) {
    return ref.split("/").slice(1).reduce((node, part) => node[part], state.openapi);
  }

  function unwrap(schema) {
    // {anyOf: [X, {type: null}]} -> [X, nullable]; $ref resolved
    let nullable = false;
    let s = schema;
    if (s.anyOf) {
      const others = s.anyOf.filter((x) => x.type !== "null");
      nullable = others.length < s.anyOf.length;
      s = others.length === 1 ? others[0] : { anyOf: others };
    }
    if (s.$ref) s = resolveRef(s.$ref);
    return [s, nullable];
  }

  function rangeText(s) {
    const bits = [];
    if (s.exclusiveMinimum !== undefined) bits.push(`> ${s.exclusiveMinimum}`);
    if (s.minimum !== undefined) bits.push(`≥ ${s.minimum}`);
    if (s.exclusiveMaximum !== undefined) bits.push(`< ${s.exclusiveMaximum}`);
    if (s.maximum !== undefined) bits.push(`≤ ${s.maximum}`);
    return bits.join(", ");
  }

  function fieldFor(name, path, schema, parentDefault) {
    const [s, nullable] = unwrap(schema);
    const id = `f-${path.replace(/\./g, "-")}`;
    const doc = schema.description || s.description || "";
    const wrap = el("div", { class: "field", "data-path": path });
    const err = el("div", { class: "field-error", "data-error-for": path });
    if (s.type === "object" && s.properties) {
      const fs = el("fieldset", { "data-path": path }, el("legend", { text: name }));
      if (doc) fs.append(el("div", { class: "muted", text: doc }));
      for (const [k, sub] of Object.entries(s.properties)) fs.append(fieldFor(k, `${path}.${k}`, sub));
      fs.append(err);
      return fs;
    }
    const label = el("label", { for: id, text: name });
    let input;
    let kind;
    const def = schema.default !== undefined ? schema.default : s.default;
    // the controller is any name GET /controllers lists (built-ins and installed plugins): offer those
    const choices = path === "controller" && state.controllers ? state.controllers.map((c) => c.name) : null;
    if (choices || s.enum || s.const !== undefined) {
      kind = "enum";
      input = el("select", { id });
      input.append(el("option", { value: "", text: nullable ? "(the daemon's default)" : "—" }));
      for (const v of choices || s.enum || [s.const]) input.append(el("option", { value: v, text: v }));
    } else if (s.type === "boolean") {
      kind = "bool";
      input = el("select", { id });
      if (nullable || def === undefined) input.append(el("option", { value: "", text: "(the daemon's default)" }));
      input.append(el("option", { value: "true", text: "on" }), el("option", { value: "false", text: "off" }));
      if (def !== undefined && def !== null) input.value = String(def);
    } else if (s.type === "number" || s.type === "integer") {
      kind = s.type;
      input = el("input", { id, type: "text", inputmode: "decimal", placeholder: def != null ? String(def) : "default" });
    } else if (s.type === "array") {
      kind = "array";
      input = el("input", { id, type: "text", placeholder: "comma-separated numbers (default)" });
    } else if (s.type === "object") {
      kind = "map";
      input = el("textarea", { id, rows: 2, spellcheck: "false", placeholder: "section.key = value, one a line" });
    } else {
      kind = "string";
      input = el("input", { id, type: "text", placeholder: def ? String(def) : "" });
      if (def) input.value = def;
    }
    input.dataset.kind = kind;
    input.dataset.path = path;
    input.classList.add("form-input");
    const range = rangeText(s);
    wrap.append(label, input, el("span", { class: "hint", text: [doc, range && `(${range})`].filter(Boolean).join(" ") }), err);
    return wrap;
  }

  function parseMap(text) {
    const out = {};
    for (const line of text.split("\n")) {
      if (!line.trim()) continue;
      const i = line.indexOf("=");
      if (i < 0) throw new Error(`"${line.trim()}" is not section.key = value`);
      const key = line.slice(0, i).trim();
      const rawValue = line.slice(i + 1).trim();
      let value;
      try { value = JSON.parse(rawValue); } catch (e) { value = rawValue; }
      out[key] = value;
    }
    return out;
  }

  function collect(form, kindName) {
    const body = { kind: kindName };
    for (const input of form.querySelectorAll(".form-input")) {
      const text = input.value.trim();
      if (text === "") continue;
      let value;
      switch (input.dataset.kind) {
        case "number": case "integer": value = Number(text); if (Number.isNaN(value)) value = text; break;
        case "bool": value = text === "true"; break;
        case "array": value = text.split(/[ ,;]+/).filter(Boolean).map((x) => (Number.isNaN(Number(x)) ? x : Number(x))); break;
        case "map": value = parseMap(text); break;
        default: value = text;
      }
      const parts = input.dataset.path.split(".");
      let node = body;
      for (const p of parts.slice(0, -1)) node = node[p] = node[p] || {};
      node[parts[parts.length - 1]] = value;
    }
    return body;
  }

  function buildKinds() {
    const post = state.openapi.paths["/runs"].post;
    const schema = post.requestBody.content["application/json"].schema;
    const refs = schema.oneOf ? schema.oneOf.map((x) => x.$ref) : [schema.$ref];
    const select = $("#run-kind");
    select.replaceChildren();
    for (const ref of refs) {
      const s = resolveRef(ref);
      const name = s.properties.kind.const || (s.properties.kind.enum || [])[0];
      state.kinds[name] = s;
      select.append(el("option", { value: name, text: name }));
    }
    buildForm();
  }

  function buildForm() {
    const kindName = $("#run-kind").value;
    const s = state.kinds[kindName];
    $("#run-kind-doc").textContent = s.description || "";
    const form = $("#run-form");
    form.replaceChildren();
    for (const [k, sub] of Object.entries(s.properties)) if (k !== "kind") form.append(fieldFor(k, k, sub));
    clearErrors();
  }

  function clearErrors() {
    for (const e of document.querySelectorAll("#run-form .field-error")) e.textContent = "";
    for (const e of document.querySelectorAll("#run-form .invalid")) e.classList.remove("invalid");
    $("#run-form-error").hidden = true;
  }

  function markField(path, message) {
    const target = document.querySelector(`#run-form [data-error-for="${CSS.escape(path)}"]`);
    if (!target) return false;
    target.textContent = message;
    const input = document.querySelector(`#run-form .form-input[data-path="${CSS.escape(path)}"]`);
    if (input) input.classList.add("invalid");
    return true;
  }

  function showRunErrors(err, kindName) {
    const body = err.body || {};
    let placed = false;
    const detail = Array.isArray(body.detail) ? body.detail : [];
    for (const d of detail) {
      let loc = (d.loc || []).filter((p) => p !== "body").map(String);
      if (loc.length > 1 && loc[0] === kindName) loc = loc.slice(1);  // the union's tag in the path
      if (loc.length) {
        const got = d.input !== undefined && typeof d.input !== "object" ? ` (got ${JSON.stringify(d.input)})` : "";
        placed = markField(loc.join("."), `${d.msg}${got}`) || placed;
      } else if (d.msg) {
        // a ConfigError: "overrides.trajectory.amplitude_m: … " or "rate_hz: …" names the field first
        const key = d.msg.split(":")[0].trim();
        const candidates = [key, key.replace(/^overrides\./, ""), key.split(".").slice(-1)[0]];
        for (const c of candidates) if (markField(c, d.msg)) { placed = true; break; }
      }
    }
    const top = $("#run-form-error");
    top.textContent = `${err.status ? `HTTP ${err.status}: ` : ""}${body.message || err.message}`;
    top.hidden = false;
    return placed;
  }

  async function startRun() {
    const kindName = $("#run-kind").value;
    clearErrors();
    let body;
    try {
      body = collect($("#run-form"), kindName);
    } catch (e) {
      const top = $("#run-form-error");
      top.textContent = e.message;
      top.hidden = false;
      return;
    }
    const btn = $("#run-start");
    btn.disabled = true;
    try {
      const created = await api("POST", "/runs", body);
      banner(`run ${created.run_id} started`, "ok", 4000);
      state.scope.runId = null;
      location.hash = "#scope";
    } catch (err) {
      if (err.status !== 401 && err.status !== 403) showRunErrors(err, kindName);
    } finally {
      btn.disabled = false;
      pollRig();
    }
  }

  function renderActiveRun(rig) {
    const active = rig.active_run && !["idle", "done", "failed", "aborted"].includes(rig.run_state);
    $("#run-stop").disabled = !active;
    $("#run-start").disabled = !!active;
    if (!active) {
      $("#run-active").textContent = "no run is active";
      $("#run-progress").style.width = "0%";
      $("#run-progress-text").textContent = "";
      return;
    }
    $("#run-active").textContent = `${rig.active_run} — ${rig.run_state}`;
    const dur = state.activeDuration;
    const t = state.scope.lastT;
    if (dur && t != null) {
      const pct = Math.min(100, (100 * t) / dur);
      $("#run-progress").style.width = `${pct}%`;
      $("#run-progress-text").textContent = `${t.toFixed(1)} s of ${dur.toFixed(1)} s`;
    }
  }

  async function stopRun() {
    const id = state.rig && state.rig.active_run;
    if (!id) return;
    try {
      await api("POST", `/runs/${encodeURIComponent(id)}/stop`);
      banner(`run ${id}: ramping to 0 V`, "info", 4000);
    } catch (err) {
      banner(`stop refused: ${err.message}`, "warn", 6000);
    }
    pollRig();
  }

  // --- the live scope ------------------------------------------------------------------------------
  const PLOT_HEIGHT = 230;
  const COLORS = ["#1f6fd1", "#8a8f98", "#2a9d4b", "#d9822b", "#7b3fc4", "#c0392b"];

  function display(unit) {
    // SI on the wire; the lab reads millimetres and degrees
    if (unit === "m") return { unit: "mm", k: 1e3 };
    if (unit === "rad") return { unit: "deg", k: 180 / Math.PI };
    return { unit, k: 1 };
  }

  function buildScope(scope) {
    const host = $("#scope-panels");
    host.replaceChildren();
    state.scope.panels = scope.panels;
    state.scope.plots = [];
    state.scope.t = [];
    state.scope.series = {};
    for (const f of scope.fields) state.scope.series[f] = [];
    for (const [i, panel] of scope.panels.entries()) {
      const d = display(panel.unit);
      const box = el("div", { class: "scope-panel", "data-panel": i });
      host.append(box);
      const opts = {
        title: `${panel.title} [${d.unit}]`,
        width: Math.max(300, host.clientWidth - 24),
        height: PLOT_HEIGHT,
        scales: { x: { time: false }, y: panel.log ? { distr: 3, log: 10 } : {} },
        cursor: { drag: { x: true, y: false } },
        axes: [{ label: "t [s]", labelSize: 18, size: 36 }, { size: 70, space: 22 }],
        series: [{ label: "t [s]" }, ...panel.fields.map((f, j) => ({
          label: (scope.labels && scope.labels[f]) || f,
          stroke: COLORS[(j + 2 * i) % COLORS.length],
          width: j === 0 ? 1.6 : 1.2,
          dash: j === 1 ? [6, 4] : undefined,
          value: (u, v) => (v == null ? "—" : v.toPrecision(4)),
        }))],
        hooks: { setSelect: [() => { state.scope.paused = true; syncPauseButton(); }] },
      };
      const plot = new uPlot(opts, [[], ...panel.fields.map(() => [])], box);
      state.scope.plots.push({ plot, panel, k: d.k });
    }
  }

  function resizeScope() {
    const host = $("#scope-panels");
    for (const { plot } of state.scope.plots) plot.setSize({ width: Math.max(300, host.clientWidth - 24), height: PLOT_HEIGHT });
  }

  function addSample(s) {
    const sc = state.scope;
    sc.t.push(s.t_s);
    for (const f of Object.keys(sc.series)) sc.series[f].push(s[f] === undefined ? null : s[f]);
    const keepS = 30;  // the longest history the window selector offers
    while (sc.t.length && sc.t[0] < s.t_s - keepS) {
      sc.t.shift();
      for (const f of Object.keys(sc.series)) sc.series[f].shift();
    }
    sc.samples += 1;
    sc.lastT = s.t_s;
  }

  function redrawScope() {
    const sc = state.scope;
    if (sc.paused || !sc.t.length || $("#page-scope").hidden) return;
    const t1 = sc.t[sc.t.length - 1];
    const t0 = t1 - sc.windowS;
    let start = 0;
    while (start < sc.t.length && sc.t[start] < t0) start++;
    const ts = sc.t.slice(start);
    for (const { plot, panel, k } of sc.plots) {
      // a log axis has no place for 0 (a controller without the sliding vector): those points are gaps
      const cols = panel.fields.map((f) => sc.series[f].slice(start).map((v) => (v == null || (panel.log && v <= 0) ? null : v * k)));
      plot.setData([ts, ...cols], false);
      plot.setScale("x", { min: Math.max(0, t0), max: Math.max(t1, t0 + sc.windowS) });
    }
  }

  function syncPauseButton() {
    $("#scope-pause").textContent = state.scope.paused ? "Resume" : "Pause";
    $("#scope-pause").classList.toggle("active", state.scope.paused);
  }

  // SSE over fetch: EventSource cannot send the Authorization header
  async function liveLoop() {
    const sc = state.scope;
    for (;;) {
      const rig = state.rig;
      if (!token() || !rig || !rig.active_run || ["done", "failed", "aborted", "idle"].includes(rig.run_state)) {
        await sleep(250);
        continue;
      }
      let resp;
      try {
        resp = await fetch("/live", { headers: { Authorization: `Bearer ${token()}` } });
      } catch (e) {
        setStream("lost", "live stream dropped — reconnecting…");
        await sleep(LIVE_RETRY_MS);
        continue;
      }
      if (!resp.ok) {
        if (resp.status === 401 || resp.status === 403) showLogin("The live stream needs a valid token.");
        await sleep(LIVE_RETRY_MS);
        continue;
      }
      if (sc.streamState === "lost") { sc.reconnects += 1; banner("live stream reconnected", "ok", 3000); }
      setStream("live", "");
      let ended = false;
      try {
        ended = await readEvents(resp.body.getReader());
      } catch (e) {
        ended = false;
      }
      if (!ended) {
        setStream("lost", "live stream dropped — reconnecting…");
        await sleep(LIVE_RETRY_MS);
      } else {
        setStream("ended", "");
        await sleep(500);
      }
    }
  }

  function setStream(s, msg) {
    const sc = state.scope;
    if (s === "lost" && sc.streamState !== "lost") banner(msg, "warn");
    sc.streamState = s;
    $("#scope-run").dataset.stream = s;
  }

  async function readEvents(reader) {
    const decoder = new TextDecoder();
    let buf = "";
    for (;;) {
      const { value, done } = await reader.read();
      if (done) return false;
      buf += decoder.decode(value, { stream: true });
      let i;
      while ((i = buf.indexOf("\n\n")) >= 0) {
        const chunk = buf.slice(0, i);
        buf = buf.slice(i + 2);
        let ev = "message";
        let data = "";
        for (const line of chunk.split("\n")) {
          if (line.startsWith("event:")) ev = line.slice(6).trim();
          else if (line.startsWith("data:")) data += line.slice(5).trim();
        }
        if (!data) continue;
        const msg = JSON.parse(data);
        if (ev === "run") onRunEvent(msg);
        else if (ev === "sample") addSample(msg);
        else if (ev === "end") { onEndEvent(msg); return true; }
      }
    }
  }

  function onRunEvent(msg) {
    const sc = state.scope;
    if (sc.runId !== msg.run_id) {
      sc.t = [];
      for (const f of Object.keys(sc.series)) sc.series[f] = [];
      sc.samples = 0;
      sc.lastT = null;
      sc.paused = false;
      syncPauseButton();
    }
    sc.runId = msg.run_id;
    sc.rateHz = msg.rate_hz;
    $("#scope-run").textContent = `run ${msg.run_id} (${msg.kind}, ${msg.rate_hz} Hz loop)`;
    api("GET", `/runs/${encodeURIComponent(msg.run_id)}`).then((r) => { state.activeDuration = r.duration_s; }).catch(() => {});
  }

  function onEndEvent(msg) {
    $("#scope-run").textContent = `run ${msg.run_id} ended: ${msg.state}${msg.error ? ` — ${msg.error}` : ""}`;
    pollRig();
  }

  let rateCount = 0;
  function scopeRate() {
    const sc = state.scope;
    const n = sc.samples - rateCount;
    rateCount = sc.samples;
    $("#scope-rate").textContent = sc.streamState === "live" ? `${n} samples/s` : sc.streamState === "lost" ? "live stream lost — reconnecting" : "";
  }

  const sleep = (ms) => new Promise((r) => setTimeout(r, ms));

  // --- runs history ------------------------------------------------------------------------------
  const STATE_CLASS = { done: "ok", running: "armed", stopping: "warn", starting: "warn", failed: "faulted", aborted: "faulted" };

  async function loadRuns() {
    let list;
    try {
      list = await api("GET", "/runs");
    } catch (err) {
      return;
    }
    const body = $("#runs-table tbody");
    body.replaceChildren(...list.runs.map((r) => {
      const s = r.summary || {};
      const tr = el("tr", { "data-run": r.run_id, class: state.selectedRun === r.run_id ? "selected" : "" },
        el("td", { text: r.run_id }), el("td", { text: r.kind }),
        el("td", {}, el("span", { class: `pill ${STATE_CLASS[r.state] || ""}`, text: r.state })),
        el("td", { text: new Date(r.created_at * 1000).toLocaleString() }),
        el("td", { text: `${fmt(s.duration_s ?? r.duration_s, 3)} s` }),
        el("td", { text: s.rms_tracking_error_m != null ? `${(s.rms_tracking_error_m * 1e3).toPrecision(3)} mm` : "—" }),
        el("td", { text: s.max_abs_volts != null ? `${s.max_abs_volts.toPrecision(3)} V` : "—" }),
        el("td", { text: r.error || r.request.label || "" }));
      tr.addEventListener("click", () => openRun(r.run_id));
      return tr;
    }));
  }

  // --- the run queue (live while its page is shown) and the audit trail ---------------------------
  async function loadQueue() {
    let q;
    try {
      q = await api("GET", "/queue");
    } catch (err) {
      $("#queue-state").textContent = err.status === 503 ? err.message : "";
      return;
    }
    state.queue = q;
    $("#queue-state").textContent = q.paused ? `paused: ${q.reason || ""}` : "running";
    $("#queue-state").dataset.paused = String(q.paused);
    const items = [...(q.running ? [q.running] : []), ...q.pending, ...q.history];
    $("#queue-table tbody").replaceChildren(...items.map((i) => {
      const actions = el("td", { class: "needs-operator" });
      if (i.state === "pending") {
        const up = el("button", { type: "button", class: "small", text: "first" });
        up.addEventListener("click", () => queueEdit("POST", `/queue/${i.id}/move`, { index: 0 }));
        const rm = el("button", { type: "button", class: "small", text: "remove" });
        rm.addEventListener("click", () => queueEdit("DELETE", `/queue/${i.id}`));
        actions.append(up, rm);
      }
      return el("tr", { "data-item": String(i.id) },
        el("td", { text: String(i.id) }),
        el("td", {}, el("span", { class: `pill ${STATE_CLASS[i.state] || ""}`, text: i.state })),
        el("td", { text: i.request.kind || "" }), el("td", { text: i.request.label || "" }),
        el("td", { text: i.queued_by }), el("td", { text: new Date(i.queued_at * 1000).toLocaleString() }),
        el("td", { text: i.run_id || "" }), el("td", { text: i.error || "" }), actions);
    }));
  }

  async function queueEdit(method, path, body) {
    try {
      await api(method, path, body);
    } catch (err) {
      banner(`queue: ${err.message}`, "warn", 8000);
    }
    loadQueue();
  }

  async function loadAudit() {
    let list;
    try {
      list = await api("GET", "/audit", undefined);
    } catch (err) {
      return;
    }
    $("#audit-table tbody").replaceChildren(...list.entries.map((e) => el("tr", {},
      el("td", { text: new Date(e.at * 1000).toLocaleString() }), el("td", { text: e.user }),
      el("td", { text: e.address }), el("td", { text: e.action }),
      el("td", {}, el("span", { class: `pill ${e.outcome === "ok" ? "ok" : "faulted"}`, text: String(e.status) })),
      el("td", { text: e.detail }))));
  }

  async function pngURL(path) {
    const resp = await api("GET", path, undefined, { raw: true });
    return URL.createObjectURL(await resp.blob());
  }

  async function openRun(id) {
    state.selectedRun = id;
    for (const tr of document.querySelectorAll("#runs-table tbody tr")) tr.classList.toggle("selected", tr.dataset.run === id);
    const r = await api("GET", `/runs/${encodeURIComponent(id)}`);
    $("#run-detail").hidden = false;
    $("#detail-title").textContent = `Run ${r.run_id} — ${r.kind}, ${r.state}`;
    $("#detail-log").disabled = !r.log_available;
    $("#detail-log-status").textContent = r.log_available ? "" : "the log is not finished yet";
    const s = r.summary || {};
    const keys = ["status", "stop_reason", "duration_s", "ticks", "rate_hz", "controller", "rms_tracking_error_m",
      "max_abs_tracking_error_m", "max_abs_pendulum_rad", "max_abs_volts", "late_ticks", "lateness_p99_us"];
    const rows = keys.filter((k) => s[k] !== undefined).map((k) => [k, s[k]]);
    if (r.error) rows.unshift(["error", r.error, "bad"]);
    if (r.analysis) for (const [k, v] of Object.entries(r.analysis)) if (typeof v !== "object") rows.push([`fit: ${k}`, v]);
    kvRows($("#detail-summary"), rows);
    $("#replay-result").replaceChildren();
    $("#replay-error").hidden = true;
    const plots = $("#detail-plots");
    plots.replaceChildren(el("div", { class: "muted", text: r.log_available ? "drawing the plots…" : "plots appear when the log is finished" }));
    if (!r.log_available) return;
    try {
      const list = await api("GET", `/runs/${encodeURIComponent(id)}/plots`);
      const imgs = await Promise.all(list.plots.map(async (name) => el("figure", {},
        el("img", { src: await pngURL(`/runs/${encodeURIComponent(id)}/plots/${encodeURIComponent(name)}`), alt: name, "data-plot": name }),
        el("figcaption", { text: name }))));
      plots.replaceChildren(...imgs);
    } catch (err) {
      plots.replaceChildren(el("div", { class: "form-error", text: `plots: ${err.message}` }));
    }
  }

  async function downloadLog() {
    const id = state.selectedRun;
    const status = $("#detail-log-status");
    status.textContent = "downloading…";
    try {
      const resp = await api("GET", `/runs/${encodeURIComponent(id)}/log`, undefined, { raw: true });
      const blob = await resp.blob();
      const a = el("a", { href: URL.createObjectURL(blob), download: `${id}.mcap` });
      document.body.append(a);
      a.click();
      a.remove();
      status.textContent = `${id}.mcap (${(blob.size / 1024).toFixed(0)} KiB)`;
    } catch (err) {
      status.textContent = `download failed: ${err.message}`;
    }
  }

  async function replayRun() {
    const id = state.selectedRun;
    const errBox = $("#replay-error");
    errBox.hidden = true;
    let changes;
    try {
      changes = parseMap($("#replay-set").value);
    } catch (e) {
      errBox.textContent = e.message;
      errBox.hidden = false;
      return;
    }
    $("#replay-status").textContent = "replaying…";
    $("#replay-result").replaceChildren();
    $("#replay-go").disabled = true;
    try {
      const res = await api("POST", `/runs/${encodeURIComponent(id)}/replay`, { set: changes });
      const ch = res.volts_cmd_change;
      $("#replay-status").textContent = "";
      $("#replay-result").replaceChildren(
        el("p", { text: `With ${res.overrides.join(", ")} the law would have commanded up to ${ch.max_abs_v.toPrecision(4)} V different (RMS ${ch.rms_v.toPrecision(4)} V) on the same measurements; ${res.rerun.ticks} ticks replayed.` }),
        el("img", { src: await pngURL(`/runs/${encodeURIComponent(id)}/plots/${encodeURIComponent(res.plot)}`), alt: "difference plot", "data-plot": res.plot }));
    } catch (err) {
      $("#replay-status").textContent = "";
      errBox.textContent = `${err.status ? `HTTP ${err.status}: ` : ""}${err.message}`;
      errBox.hidden = false;
    } finally {
      $("#replay-go").disabled = false;
    }
  }

  // --- start ---------------------------------------------------------------------------------------
  // --- who is signed in: the header names them, and the page hides what their role may not do ---
  async function whoami() {
    try {
      const me = await api("GET", "/whoami");
      state.me = me;
      $("#who").textContent = `${me.name} · ${me.role}`;
      document.body.dataset.role = me.role;
      // the state database not as it was left: said at sign-in, until it is read and dismissed
      const db = ((await api("GET", "/health").catch(() => null)) || {}).state_database;
      if (db && !db.ok) {
        banner(db.recovered_from
          ? `the state database was damaged and moved aside to ${db.recovered_from}` +
            (db.users_recreated ? ": its users are lost, an admin must add them again" : "")
          : `no state database (nothing but the e-stop changes state): ${db.error}`, "danger");
      }
    } catch (err) {
      $("#who").textContent = "";
      delete document.body.dataset.role;
    }
  }

  async function loadSchema() {
    if (state.openapi || !token()) return;
    try {
      state.controllers = await api("GET", "/controllers").catch(() => null);
      state.openapi = await api("GET", "/openapi.json");
      buildKinds();
    } catch (err) {
      if (err.status !== 401 && err.status !== 403) banner(`cannot read the API's schema: ${err.message}`, "danger");
    }
  }

  async function start() {
    state.started = true;
    await whoami();
    await loadSchema();
    await pollRig();
    setInterval(pollRig, RIG_POLL_MS);
    setInterval(redrawScope, 50);  // 20 frames a second
    setInterval(scopeRate, 1000);
    liveLoop();
  }

  window.addEventListener("hashchange", showPage);
  window.addEventListener("resize", resizeScope);
  $("#estop").addEventListener("click", estop);
  $("#reset").addEventListener("click", reset);
  $("#run-kind").addEventListener("change", buildForm);
  $("#run-start").addEventListener("click", startRun);
  $("#run-stop").addEventListener("click", stopRun);
  $("#scope-pause").addEventListener("click", () => { state.scope.paused = !state.scope.paused; syncPauseButton(); });
  $("#scope-follow").addEventListener("click", () => { state.scope.paused = false; syncPauseButton(); redrawScope(); });
  $("#scope-window").addEventListener("change", (e) => { state.scope.windowS = Number(e.target.value); redrawScope(); });
  $("#runs-refresh").addEventListener("click", loadRuns);
  $("#queue-pause").addEventListener("click", () => queueEdit("POST", "/queue/pause"));
  $("#queue-resume").addEventListener("click", () => queueEdit("POST", "/queue/resume"));
  $("#audit-refresh").addEventListener("click", loadAudit);
  // the queue page follows the queue live: one GET a second while it is shown
  setInterval(() => { if (token() && (location.hash || "").slice(1) === "queue") loadQueue(); }, 1000);
  $("#detail-log").addEventListener("click", downloadLog);
  $("#replay-go").addEventListener("click", replayRun);
  $("#login-form").addEventListener("submit", async (e) => {
    e.preventDefault();
    const t = $("#login-token").value.trim();
    if (!t) { $("#login-why").textContent = "Enter the token first."; return; }
    sessionStorage.setItem(TOKEN_KEY, t);
    $("#login").hidden = true;
    $("#login-token").value = "";
    if (!state.started) start();
    else whoami().then(loadSchema).then(pollRig);
  });

  showPage();
  if (!token()) showLogin("No token yet: the dashboard shows nothing until you sign in.");
  else start();
})();

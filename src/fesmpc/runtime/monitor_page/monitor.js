// fesmpc live monitor: shows a session (or a replay) streamed over one websocket, and can ask it to stop.
// Nothing here can start a session, change a reference or raise a current: the only message it sends is
// {"type": "stop"}. Everything from the server is shown with textContent (never as HTML).
(function () {
  "use strict";

  const $ = (id) => document.getElementById(id);
  const DEG = 180 / Math.PI;
  const token = new URLSearchParams(location.search).get("token");
  const wsUrl = (location.protocol === "https:" ? "wss://" : "ws://") + location.host + "/ws" +
    (token ? "?token=" + encodeURIComponent(token) : "");

  // what the tests (and a curious user, in the console) can read
  const stats = (window.fesmpcMonitor = {
    connected: false, updates: 0, samples: 0, messages: 0, events: 0, connects: 0,
    lastMessageAt: null, disconnectedAt: null, stopClickedAt: null, status: "CONNECTING",
  });

  const S = {
    ws: null, connected: false, firstTry: true, motor: false, lastMessage: 0, staleAfterMs: 500, historyS: 30, mode: "live",
    state: "waiting", speed: 1, columns: [], index: {}, ended: null, stopSent: false, stopAcked: false,
    latest: null, missed: 0, dropped: 0, dirty: false, plots: [], t: [], raw: {}, rateLog: [],
  };

  // ------------------------------------------------------------------ plots (uPlot, last history_s seconds)
  const PLOTS = [
    { id: "plot-angle", title: "Knee angle [deg]", series: [
      { col: "theta", label: "measured", scale: DEG, stroke: "#1f5fbf", width: 2 },
      { col: "theta_ref", label: "reference", scale: DEG, stroke: "#c0392b", dash: [8, 5], width: 2 },
      { col: "theta_true", label: "true (simulated leg)", scale: DEG, stroke: "#9aa5b1", width: 1 },
    ] },
    { id: "plot-current", title: "Stimulation current [mA]", series: [
      { col: "current_mA", label: "delivered (acknowledged)", scale: 1, stroke: "#d35400", width: 2 },
      { col: "current_req_mA", label: "requested", scale: 1, stroke: "#e59866", width: 1, dash: [6, 4] },
    ] },
    { id: "plot-motor", title: "Knee motor torque [N m]", motor: true, series: [
      { col: "motor_Nm", label: "applied (after the motor guard)", scale: 1, stroke: "#2e86c1", width: 2 },
      { col: "motor_cmd_Nm", label: "commanded", scale: 1, stroke: "#85c1e9", width: 1, dash: [6, 4] },
    ] },
    { id: "plot-states", title: "Estimated states", series: [
      { col: "a_est", label: "activation (estimated)", scale: 1, stroke: "#27ae60", width: 2 },
      { col: "a_true", label: "activation (simulated leg)", scale: 1, stroke: "#9aa5b1", width: 1, dash: [4, 4] },
      { col: "mu_true", label: "fitness (simulated leg)", scale: 1, stroke: "#8e44ad", width: 1, dash: [2, 3] },
    ] },
    { id: "plot-solver", title: "Controller", axes2: true, series: [
      { col: "iterations", label: "iterations", scale: 1, stroke: "#2c3e50", width: 1.5, y: "it" },
      { col: "step_time", label: "step time [ms]", scale: 1e3, stroke: "#16a085", width: 1.5, y: "ms" },
    ] },
  ];

  // the table of current values: [column, label, scale, digits]; columns not named here are listed too
  const VALUES = [
    ["theta", "angle [deg]", DEG, 1], ["theta_ref", "reference [deg]", DEG, 1],
    ["current_mA", "current delivered [mA]", 1, 1], ["current_req_mA", "current requested [mA]", 1, 1],
    ["u", "stimulation [-]", 1, 3], ["a_est", "activation est. [-]", 1, 3],
    ["omega_est", "velocity est. [deg/s]", DEG, 1], ["torque", "torque [N m]", 1, 2],
    ["iterations", "solver iterations", 1, 0], ["step_time", "step time [ms]", 1e3, 3],
    ["lateness", "lateness [ms]", 1e3, 3], ["t", "session time [s]", 1, 2], ["k", "sample", 1, 0],
  ];
  const SKIP_EXTRA = new Set(["theta_true", "a_true", "mu_true", "u_cmd", "cost", "latency", "motor_Nm",
    "motor_cmd_Nm"]);
  const MOTOR_VALUES = [["motor_Nm", "motor torque applied [N m]", 1, 2], ["motor_cmd_Nm", "motor torque commanded [N m]", 1, 2]];

  // which actuator acts now, from the stimulation and the motor torque sent with the newest sample
  function activeActuator(row) {
    const u = row[S.index["u"]], tau = S.motor ? row[S.index["motor_Nm"]] : 0;
    const stim = u != null && u > 0, motor = tau != null && Math.abs(tau) > 1e-9;
    return stim && motor ? "stimulation + motor" : stim ? "stimulation" : motor ? "motor" : "none";
  }

  function buildPlots() {
    for (const p of S.plots) p.u.destroy();
    S.plots = [];
    // observers' states: every estimated column (name ending in _est) that has no panel of its own
    const known = new Set(PLOTS.flatMap((p) => p.series.map((s) => s.col)).concat(["omega_est"]));
    const extra = S.columns.filter((c) => c.endsWith("_est") && !known.has(c));
    for (const def of PLOTS) {
      $(def.id).hidden = Boolean(def.motor) && !S.motor;  // the motor's panel only on a machine with one
      if ($(def.id).hidden) continue;
      let series = def.series.filter((s) => s.col in S.index);
      if (def.id === "plot-states") {
        series = series.concat(extra.map((c, i) => ({ col: c, label: c, scale: 1, width: 1.5,
          stroke: ["#e67e22", "#2980b9", "#c0392b", "#7f8c8d"][i % 4] })));
      }
      const el = $(def.id);
      el.textContent = "";
      const opts = {
        title: def.title, width: Math.max(300, el.clientWidth), height: 210,
        scales: { x: { time: false, range: () => xRange() } },
        legend: { live: false },
        cursor: { drag: { x: false, y: false } },
        series: [{ label: "t [s]" }].concat(series.map((s) => ({
          label: s.label, stroke: s.stroke, width: s.width, dash: s.dash, scale: s.y || "y", spanGaps: false,
          points: { show: false },
        }))),
        axes: [{ label: "session time [s]" }, { scale: def.axes2 ? "it" : "y" }]
          .concat(def.axes2 ? [{ scale: "ms", side: 1, grid: { show: false } }] : []),
      };
      const ys = series.map(() => []);
      const u = new uPlot(opts, [S.t, ...ys], el);
      S.plots.push({ def, series, ys, u });
    }
  }

  function xRange() {
    const hi = S.t.length ? S.t[S.t.length - 1] : 0;
    return [hi - S.historyS, hi];
  }

  function resetData() {
    S.t = [];
    S.raw = {};
    for (const c of S.columns) S.raw[c] = [];
    S.latest = null;
    buildPlots();
  }

  function ingest(rows) {
    const it = S.index.t;
    for (const row of rows) {
      const t = row[it];
      if (t == null) continue;
      S.t.push(t);
      for (let i = 0; i < S.columns.length; i++) S.raw[S.columns[i]].push(row[i]);
      for (const p of S.plots) {
        for (let j = 0; j < p.series.length; j++) {
          const v = row[S.index[p.series[j].col]];
          p.ys[j].push(v == null ? null : v * p.series[j].scale);
        }
      }
      S.latest = row;
    }
    stats.samples += rows.length;
    // keep the last history_s seconds (trimmed in bulk, not one sample at a time)
    const cutoff = S.t.length ? S.t[S.t.length - 1] - S.historyS - 1 : 0;
    let n = 0;
    while (n < S.t.length && S.t[n] < cutoff) n++;
    if (n > 50 || (n > 0 && S.t.length > 4000)) {
      S.t.splice(0, n);
      for (const c of S.columns) S.raw[c].splice(0, n);
      for (const p of S.plots) for (const y of p.ys) y.splice(0, n);
    }
    S.dirty = true;
  }

  function render() {
    if (S.dirty) {
      S.dirty = false;
      for (const p of S.plots) p.u.setData([S.t, ...p.ys]);
      showValues();
    }
    requestAnimationFrame(render);
  }

  // ------------------------------------------------------------------ what the page says
  function fmt(v, scale, digits) {
    return v == null ? "–" : (v * scale).toFixed(digits);
  }

  function showValues() {
    const body = $("values").tBodies[0];
    body.textContent = "";
    const live = S.connected && S.latest;
    const add = (label, text) => {
      const tr = body.insertRow();
      tr.insertCell().textContent = label;
      const td = tr.insertCell();
      td.textContent = text;
      td.className = "num";
    };
    if (S.motor) add("active actuator", live ? activeActuator(S.latest) : "–");
    for (const [col, label, scale, digits] of VALUES.concat(S.motor ? MOTOR_VALUES : [])) {
      if (col in S.index) add(label, live ? fmt(S.latest[S.index[col]], scale, digits) : "–");
    }
    add("missed deadlines", S.connected ? String(S.missed) : "–");
    add("samples not shown (monitor behind)", S.connected ? String(S.dropped) : "–");
    const named = new Set(VALUES.map((v) => v[0]));
    for (const c of S.columns) {  // anything else the session records (observers' states, ...)
      if (!named.has(c) && !SKIP_EXTRA.has(c)) add(c, live ? fmt(S.latest[S.index[c]], 1, 4) : "–");
    }
  }

  function setStatus(text, cls) {
    const el = $("status");
    el.textContent = text;
    el.className = "badge " + cls;
    stats.status = text;
  }

  function banner(text, cls) {
    const el = $("banner");
    el.hidden = !text;
    el.textContent = text || "";
    el.className = "banner " + (cls || "");
  }

  function showState() {
    const stop = $("stop");
    const over = Boolean(S.ended) || S.state === "ended";
    const canStop = S.mode === "live" && !over;
    stop.disabled = !canStop;
    stop.classList.toggle("unavailable", canStop && !S.connected);
    stop.title = S.mode === "replay" ? "a replay has nothing to stop" :
      over ? "the session has ended" : "Stop the session: stimulation off";
    $("main").classList.toggle("stale", !S.connected);
    if (!S.connected && S.firstTry) {
      setStatus("CONNECTING", "connecting");
      return;
    }
    if (!S.connected) {
      setStatus("DISCONNECTED", "disconnected");
      banner(S.ended ? "DISCONNECTED from the monitor (the session had ended: " + S.ended.reason + ")"
        : "DISCONNECTED: these plots are not live, and STOP cannot reach the session. Use the stimulator's own " +
          "emergency stop if needed. Reconnecting…", "danger");
      showValues();
      return;
    }
    if (over) {  // the session's loop has ended (the reason and the result folder follow with "end")
      setStatus(S.mode === "replay" ? "REPLAY ENDED" : "ENDED", "ended");
      banner(S.ended ? (S.mode === "replay" ? "Replay ended: " : "Session ended: ") + S.ended.reason
        : (S.mode === "replay" ? "Replay ended." : "Session ended; its result folder is being prepared…"), "info");
    } else if (S.mode === "replay") {
      setStatus("REPLAY " + S.speed + "x", "replay");
      banner("Replay of a session log: nothing here is live.", "info");
    } else if (S.stopAcked || S.stopSent) {
      setStatus("STOPPING", "stopping");
      banner(S.stopAcked ? "STOP received by the session: stimulation is being set to zero…" : "STOP sent…", "warn");
    } else if (S.state === "waiting") {
      setStatus("WAITING", "waiting");
      banner("Connected: waiting for the session to start.", "info");
    } else {
      setStatus("LIVE", "live");
      banner("", "");
    }
    const box = $("download-box");
    box.hidden = !(S.ended && S.ended.download);
    if (S.ended && S.ended.download) {
      $("download").href = S.ended.download;
      $("download").setAttribute("download", S.ended.filename || "fesmpc-result.zip");
    }
  }

  function addEvents(events) {
    const list = $("events");
    for (const e of events) {
      const li = document.createElement("li");
      li.className = "ev " + (/^(emergency_stop|abort|controller_failure|error|device_|rig_fault)/.test(e.kind)
        ? "bad" : /^monitor_stop/.test(e.kind) ? "warn" : "");
      const t = document.createElement("span");
      t.className = "t";
      t.textContent = e.t == null ? "" : e.t.toFixed(2) + " s";
      const k = document.createElement("b");
      k.textContent = e.kind;
      const d = document.createElement("span");
      d.textContent = " " + e.detail;
      li.append(t, " ", k, d);
      list.prepend(li);
      stats.events++;
    }
    while (list.children.length > 200) list.lastChild.remove();
  }

  // ------------------------------------------------------------------ the connection
  function onMessage(ev) {
    S.lastMessage = performance.now();
    stats.lastMessageAt = S.lastMessage;
    stats.messages++;
    let m;
    try { m = JSON.parse(ev.data); } catch (err) { return; }
    if (m.type === "hello") {
      S.mode = m.mode; S.state = m.state; S.speed = m.speed; S.historyS = m.history_s;
      S.staleAfterMs = 1000 * m.stale_after_s;
      S.columns = m.columns; S.index = {};
      m.columns.forEach((c, i) => { S.index[c] = i; });
      S.ended = null; S.stopAcked = m.stop_requested; S.stopSent = false; S.missed = 0; S.dropped = 0;
      const meta = m.meta || {};
      S.motor = meta.actuators === "stim, motor_Nm";
      $("session").textContent = ["participant", "protocol", "controller", "plant", "rig"]
        .filter((k) => meta[k]).map((k) => k + " " + meta[k]).join(" · ") || "fesmpc monitor";
      $("events").textContent = "";
      resetData();
    } else if (m.type === "history") {
      ingest(m.rows);
      addEvents(m.events);
    } else if (m.type === "update") {
      S.state = m.state;
      if (m.rows.length) { ingest(m.rows); stats.updates++; S.rateLog.push([performance.now(), m.rows.length]); }
      addEvents(m.events);
      S.missed = m.stats.missed; S.dropped = m.stats.dropped;
    } else if (m.type === "stop_ack") {
      if (m.accepted) S.stopAcked = true;
    } else if (m.type === "end") {
      S.ended = m;
      S.dirty = true;
    }
    showState();
  }

  function disconnected() {
    if (!S.connected && S.ws === null) return;
    S.connected = false;
    S.firstTry = false;
    stats.connected = false;
    stats.disconnectedAt = performance.now();
    const ws = S.ws;
    S.ws = null;
    if (ws) { ws.onclose = ws.onmessage = ws.onerror = null; try { ws.close(); } catch (err) { /* gone */ } }
    showState();
    setTimeout(connect, 1000);
  }

  function connect() {
    if (S.ws) return;
    let ws;
    try { ws = new WebSocket(wsUrl); } catch (err) { setTimeout(connect, 1000); return; }
    S.ws = ws;
    ws.onopen = () => {
      S.connected = true; stats.connected = true; stats.connects++;
      S.lastMessage = performance.now();
      showState();
    };
    ws.onmessage = onMessage;
    ws.onclose = disconnected;
    ws.onerror = disconnected;
  }

  // a silent connection is a lost one: the server sends an update every 1/update_hz s, even an empty one
  setInterval(() => {
    if (S.connected && performance.now() - S.lastMessage > S.staleAfterMs) disconnected();
    const now = performance.now();
    S.rateLog = S.rateLog.filter((r) => now - r[0] < 1000);
    $("rate").textContent = S.connected
      ? S.rateLog.length + " updates/s · " + S.rateLog.reduce((a, r) => a + r[1], 0) + " samples/s"
      : "not connected";
  }, 100);

  $("stop").addEventListener("click", () => {
    stats.stopClickedAt = performance.timeOrigin + performance.now();
    if (S.ws && S.connected && S.ws.readyState === WebSocket.OPEN) {
      S.ws.send(JSON.stringify({ type: "stop" }));
      S.stopSent = true;
      showState();
    } else {
      banner("NOT CONNECTED: STOP cannot reach the session. Use the stimulator's own emergency stop.", "danger");
    }
  });

  window.addEventListener("resize", () => {
    for (const p of S.plots) p.u.setSize({ width: Math.max(300, $(p.def.id).clientWidth), height: 210 });
  });

  showState();
  connect();
  requestAnimationFrame(render);
})();

// The operator console's page: draws what the operator process sends over the
// WebSocket (the state at the display rate, the images at the view rate) and
// sends what the operator holds (keys, the on-screen stick, a gamepad).
//
// Deadman rules, on this side: the page sends the drive axes whenever they
// change, and again every heartbeat while they are not zero (the operator
// stops the robot when it hears nothing for deadman_timeout_s); releasing
// everything sends zero at once; so do losing the focus and hiding the page
// (a key released elsewhere is never seen). The operator decides the rest
// (operator_site/sources.py, WebSource).
"use strict";

(() => {
  // Each pose's label and colour come from the server (its hello: the
  // operator's registries), so the page keeps no copy of them.
  const colorOf = (name) => (hello && hello.poses[name] ? hello.poses[name].color : "#ccc");
  const labelOf = (name) => (hello && hello.poses[name] ? hello.poses[name].label : name);
  // Drawn back to front: the estimate of now on top, the delayed pose above the
  // EKF (which sits on it: it takes each late pose for a current one).
  const ORDER = ["truth", "ekf", "measured", "landing", "asekf"];
  // Drive keys: [linear, angular] directions (angular counter-clockwise: left).
  const KEYS = {
    ArrowUp: [1, 0], KeyW: [1, 0], ArrowDown: [-1, 0], KeyS: [-1, 0],
    ArrowLeft: [0, 1], KeyA: [0, 1], ArrowRight: [0, -1], KeyD: [0, -1],
  };
  const TOP_MARGIN_M = 0.3;
  const TRAIL_POINTS = 3000;
  const TRAIL_STEP_M = 0.005;
  const STICK_DEADZONE = 0.12;
  const PAD_DEADMAN_BUTTONS = [4, 5, 6, 7];  // the shoulder buttons of the standard mapping

  const $ = (id) => document.getElementById(id);
  const token = new URLSearchParams(location.search).get("token");
  // The token is now in a cookie (HttpOnly, this console only): out of the
  // address bar, the history and anything copied from it.
  if (token) history.replaceState(null, "", location.pathname);

  let ws = null;
  let hello = null;
  let state = null;
  let driving = false;
  let lastStateAt = 0;
  let lastSent = [0, 0];
  let lastSentAt = 0;
  const trails = {};
  const held = new Set();
  let stickAxes = null;  // [linear, angular] while the on-screen stick is held
  let padAxes = null;    // the same for a gamepad with its deadman held
  const lastPlots = {};
  let layers = null;  // the top view's layers (makeLayers), rebuilt on a new hello

  // -- the connection -----------------------------------------------------------------

  function connect() {
    const scheme = location.protocol === "https:" ? "wss" : "ws";
    const q = token ? `?token=${encodeURIComponent(token)}` : "";
    ws = new WebSocket(`${scheme}://${location.host}/ws${q}`);
    ws.binaryType = "arraybuffer";
    setBadge("conn", "connecting…", "warn");
    ws.onopen = () => setBadge("conn", "connected", "ok");
    ws.onmessage = (ev) => {
      if (typeof ev.data === "string") onText(JSON.parse(ev.data));
      else onImage(ev.data);
    };
    ws.onclose = (ev) => {
      driving = false;
      lastSent = [0, 0];
      const why = ev.code === 1001 ? "the operator stopped" : "disconnected";
      setBadge("conn", `${why}: retrying`, "bad");
      setBadge("role", "", "");
      $("take").hidden = true;
      setTimeout(connect, 1000);
    };
  }

  function send(msg) {
    if (ws && ws.readyState === WebSocket.OPEN) ws.send(JSON.stringify(msg));
  }

  function onText(m) {
    if (m.type === "hello") {
      hello = m;
      $("source").textContent = `(source: ${m.source})`;
      // The top view takes the room's shape.
      const [sx, sy] = m.room.size_m;
      const top = $("top");
      top.height = Math.round((top.width * (sy + 2 * TOP_MARGIN_M)) / (sx + 2 * TOP_MARGIN_M));
      layers = null;
      const r = m.robot;
      $("limits").textContent =
        `Robot's limits: ${r.max_linear_mps.toFixed(2)} m/s, ${r.max_angular_radps.toFixed(2)} rad/s`;
    } else if (m.type === "role") {
      driving = m.driving;
      setBadge("role", driving ? "you drive" : `view only: ${m.driver} drives`, driving ? "ok" : "warn");
      $("take").hidden = driving;
      // A new driver says what it holds (zero, usually): the operator waits for
      // it before it takes any press.
      if (driving) sendAxes(true);
    } else if (m.type === "state") {
      state = m;
      lastStateAt = performance.now();
      for (const n of Object.keys(m.poses)) if (m.poses[n].every((v) => v !== null)) addTrail(n, m.poses[n]);
      requestDraw();
    } else if (m.type === "event") {
      addEvent(m.text, m.level);
    }
  }

  // -- images -------------------------------------------------------------------------

  const imageData = {};
  const pendingImages = {};
  function onImage(buf) {
    pendingImages[new DataView(buf, 0, 1).getUint8(0)] = buf;
    requestDraw();
  }

  function drawImage(buf) {
    const head = new DataView(buf, 0, 5);
    const kind = head.getUint8(0);
    const w = head.getUint16(1, true);
    const h = head.getUint16(3, true);
    const canvas = kind === 1 ? $("camera") : $("predicted");
    const ctx = canvas.getContext("2d");
    if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
    const body = new Uint8Array(buf, 5);
    if (hello && hello.image_format === "jpeg") {
      createImageBitmap(new Blob([body], { type: "image/jpeg" })).then((bmp) => ctx.drawImage(bmp, 0, 0));
      return;
    }
    let img = imageData[kind];
    if (!img || img.width !== w || img.height !== h) img = imageData[kind] = ctx.createImageData(w, h);
    const px = img.data;
    for (let i = 0, j = 0; i < body.length; i += 3, j += 4) {
      px[j] = body[i]; px[j + 1] = body[i + 1]; px[j + 2] = body[i + 2]; px[j + 3] = 255;
    }
    ctx.putImageData(img, 0, 0);
  }

  // -- the state ------------------------------------------------------------------------

  const fmt = (v, digits, unit) => (v === null || v === undefined ? "–" : `${v.toFixed(digits)} ${unit}`);

  function plot(name) {
    const v = state.plots[name];
    if (v !== undefined && v !== null) lastPlots[name] = v;
    return lastPlots[name] ?? null;
  }

  // Drawing waits for the browser's next frame, and draws only the newest of
  // everything: the keys' events are never queued behind a backlog of frames.
  let drawPending = false;
  let stateDrawn = null;
  function requestDraw() {
    if (!drawPending) {
      drawPending = true;
      requestAnimationFrame(drawFrame);
    }
  }

  function drawFrame() {
    drawPending = false;
    for (const kind of Object.keys(pendingImages)) {
      drawImage(pendingImages[kind]);
      delete pendingImages[kind];
    }
    if (state && state !== stateDrawn) {
      stateDrawn = state;
      drawState();
    }
  }

  // The DOM is touched only where something changed (a change costs a layout).
  function setText(id, text, cls) {
    const el = $(id);
    if (el.textContent !== text) el.textContent = text;
    if (cls !== undefined && el.className !== cls) el.className = cls;
  }

  function setHidden(id, hidden) {
    const el = $(id);
    if (el.hidden !== hidden) el.hidden = hidden;
  }

  function drawState() {
    const s = state;
    const link = s.link;
    setText("robot-status", link.alive ? "alive" : "GONE: commands stopped", link.alive ? "ok" : "bad");
    setText("feedback", link.feedback_lost
      ? `FEEDBACK LOST: no pose for ${link.feedback_age_ms.toFixed(0)} ms; predicting`
      : `newest pose arrived ${link.feedback_age_ms.toFixed(0)} ms ago`, link.feedback_lost ? "bad" : "ok");
    setText("pose-age", fmt(plot("delays/feedback_age"), 0, "ms"));
    setText("uplink", fmt(plot("delays/uplink"), 0, "ms"));
    setText("downlink", fmt(plot("delays/downlink"), 0, "ms"));
    setText("loss", fmt(plot("loss/downlink"), 1, "%"));
    setText("nis", fmt(plot("nis/asekf"), 2, ""));
    if (s.robot) {
      setText("robot-estop", `${s.robot.estop_latched ? "LATCHED" : "released"} (reported ` +
        `${s.robot.age_s.toFixed(1)} s ago; ${s.robot.watchdog_trips} watchdog trips)`,
      s.robot.estop_latched ? "bad" : "");
    }
    const alarms = [];
    if (s.drive.hold === "engaged") alarms.push("E-STOP ENGAGED");
    if (!link.alive) alarms.push("ROBOT GONE");
    if (link.feedback_lost) alarms.push("FEEDBACK LOST: predicting");
    setHidden("banner", alarms.length === 0);
    setText("banner", alarms.join(" · "));
    drawErrors(s);
    drawDrive(s);
    const url = s.viewer_url;
    setHidden("viewer", !url);
    if (url && $("viewer-link").href !== url) $("viewer-link").href = url;
    drawTop(s);
  }

  let errorRows = "";
  function drawErrors(s) {
    const rows = Object.keys(s.plots).filter((k) => k.startsWith("errors/"));
    setHidden("errors-box", rows.length === 0);
    if (rows.join() !== errorRows) {
      errorRows = rows.join();
      $("errors").replaceChildren();
      for (const k of rows) {
        const name = k.slice("errors/".length);
        const tr = document.createElement("tr");
        const sw = document.createElement("td");
        const swatch = document.createElement("span");
        swatch.className = "sw";
        swatch.style.background = colorOf(name);  // CSSOM: allowed by the page's CSP
        sw.append(swatch);
        const label = document.createElement("td");
        label.textContent = labelOf(name);
        const value = document.createElement("td");
        value.id = `error-${name}`;
        tr.append(sw, label, value);
        $("errors").append(tr);
      }
    }
    for (const k of rows) setText(`error-${k.slice("errors/".length)}`, fmt(s.plots[k], 1, "mm"));
  }

  function drawDrive(s) {
    const d = s.drive;
    setText("cmd", `command: ${s.cmd[0].toFixed(2)} m/s, ${s.cmd[1].toFixed(2)} rad/s`);
    const web = d.source === "web";
    setText("hold", { engaged: "E-STOP ENGAGED", cleared: "e-stop cleared: path paused", running: "" }[d.hold] ?? "",
      d.hold === "engaged" ? "badge bad" : "badge warn");
    setHidden("resume", !(driving && d.hold === "cleared"));
    $("clear").disabled = !driving;
    for (const id of ["faster", "slower"]) $(id).disabled = !(driving && web);
    const stickClass = driving && web ? "" : "off";
    if ($("stick").className !== stickClass) $("stick").className = stickClass;
    let note = "";
    if (!web) note = `The robot follows the ${d.source} source; the e-stop still works.`;
    else if (!driving) note = "View only: take control to drive.";
    else if (d.hold === "engaged") note = "E-stop engaged: clear it, then press a key to drive.";
    else if (d.waiting_release) note = "Release every key and the stick to drive again.";
    setText("drive-note", note);
    if (web && hello) {
      const n = hello.speed_steps.length;
      setText("speed", `speed ${d.step + 1} of ${n}: ${d.linear_mps.toFixed(2)} m/s, ${d.angular_radps.toFixed(2)} rad/s`);
    } else {
      setText("speed", "–");
    }
  }

  // -- the top view -------------------------------------------------------------------------

  // The top view in three layers: the room (drawn once), the trails (each new
  // segment drawn once) and, every frame, the robots on top of them.

  function makeLayers() {
    const canvas = $("top");
    const W = canvas.width;
    const H = canvas.height;
    const room = hello.room;
    const [ox, oy] = room.origin_m;
    const [sx, sy] = room.size_m;
    const scale = Math.min(W / (sx + 2 * TOP_MARGIN_M), H / (sy + 2 * TOP_MARGIN_M));
    const cx = (W - sx * scale) / 2 - ox * scale;
    const cy = (H + sy * scale) / 2 + oy * scale;
    const layer = () => { const c = document.createElement("canvas"); c.width = W; c.height = H; return c; };
    const l = { room: layer(), trails: layer(), scale, X: (x) => cx + x * scale, Y: (y) => cy - y * scale };
    drawRoom(l.room.getContext("2d"), l, room);
    layers = l;
    for (const n of Object.keys(trails)) drawTrail(n, 0);
  }

  function drawRoom(ctx, l, room) {
    const { X, Y, scale } = l;
    const [ox, oy] = room.origin_m;
    const [sx, sy] = room.size_m;
    ctx.fillStyle = "#1a1f27";  // the floor, a 0.5 m grid, the walls, the furniture
    ctx.fillRect(X(ox), Y(oy + sy), sx * scale, sy * scale);
    ctx.strokeStyle = "#252c36";
    ctx.lineWidth = 1;
    ctx.beginPath();
    for (let x = Math.ceil(ox / 0.5) * 0.5; x <= ox + sx; x += 0.5) { ctx.moveTo(X(x), Y(oy)); ctx.lineTo(X(x), Y(oy + sy)); }
    for (let y = Math.ceil(oy / 0.5) * 0.5; y <= oy + sy; y += 0.5) { ctx.moveTo(X(ox), Y(y)); ctx.lineTo(X(ox + sx), Y(y)); }
    ctx.stroke();
    ctx.strokeStyle = "#8d96a3";
    ctx.lineWidth = Math.max(2, room.wall_thickness_m * scale);
    ctx.strokeRect(X(ox), Y(oy + sy), sx * scale, sy * scale);
    for (const b of room.boxes) {
      const [r, g, bl] = b.color_rgb.map((c) => Math.round(255 * c));
      ctx.save();
      ctx.translate(X(b.center_m[0]), Y(b.center_m[1]));
      ctx.rotate(-b.yaw_rad);
      ctx.fillStyle = `rgb(${r},${g},${bl})`;
      ctx.fillRect((-b.size_m[0] / 2) * scale, (-b.size_m[1] / 2) * scale, b.size_m[0] * scale, b.size_m[1] * scale);
      ctx.restore();
    }
  }

  function drawTrail(name, from) {
    // The trail of ``name`` from its point ``from`` on, onto the trails layer.
    const t = trails[name];
    if (!layers || t.length - from < 2) return;
    const { X, Y } = layers;
    const ctx = layers.trails.getContext("2d");
    ctx.strokeStyle = colorOf(name);
    ctx.globalAlpha = 0.55;
    ctx.lineWidth = 1.5;
    ctx.beginPath();
    ctx.moveTo(X(t[from][0]), Y(t[from][1]));
    for (let i = from + 1; i < t.length; i++) ctx.lineTo(X(t[i][0]), Y(t[i][1]));
    ctx.stroke();
  }

  function addTrail(name, p) {
    const t = trails[name] || (trails[name] = []);
    const last = t[t.length - 1];
    if (last && Math.abs(p[0] - last[0]) + Math.abs(p[1] - last[1]) < TRAIL_STEP_M) return;
    t.push([p[0], p[1]]);
    if (t.length > TRAIL_POINTS * 1.1) {  // forget the oldest tenth, and redraw what is left
      t.splice(0, t.length - TRAIL_POINTS);
      if (layers) {
        layers.trails.getContext("2d").clearRect(0, 0, layers.trails.width, layers.trails.height);
        for (const n of Object.keys(trails)) drawTrail(n, 0);
      }
    } else {
      drawTrail(name, t.length - 2);
    }
  }

  function drawTop(s) {
    const canvas = $("top");
    const ctx = canvas.getContext("2d");
    if (!hello) return;
    if (!layers) makeLayers();
    const { X, Y, scale } = layers;
    ctx.clearRect(0, 0, canvas.width, canvas.height);
    ctx.drawImage(layers.room, 0, 0);
    ctx.drawImage(layers.trails, 0, 0);
    ctx.fillStyle = "rgba(200,60,160,0.85)";
    for (const [x, y] of s.people) {
      ctx.beginPath();
      ctx.arc(X(x), Y(y), 0.2 * scale, 0, 2 * Math.PI);
      ctx.fill();
    }
    const rank = (n) => (ORDER.includes(n) ? ORDER.indexOf(n) : ORDER.length);
    const names = Object.keys(s.poses).filter((n) => s.poses[n].every((v) => v !== null));
    names.sort((a, b) => rank(a) - rank(b));
    if (s.cov && s.poses.asekf) drawEllipse(ctx, s.poses.asekf, s.cov, X, Y, scale);
    const L = hello.robot.base_length_m * scale;
    const Wd = hello.robot.base_width_m * scale;
    for (const n of names) {
      const [x, y, yaw] = s.poses[n];
      ctx.save();
      ctx.translate(X(x), Y(y));
      ctx.rotate(-yaw);
      ctx.strokeStyle = colorOf(n);
      ctx.fillStyle = colorOf(n);
      ctx.lineWidth = 2;
      if (n === "asekf") {
        ctx.globalAlpha = 0.5;
        ctx.fillRect(-L / 2, -Wd / 2, L, Wd);
        ctx.globalAlpha = 1;
      }
      ctx.strokeRect(-L / 2, -Wd / 2, L, Wd);
      ctx.beginPath();
      ctx.moveTo(0, 0);
      ctx.lineTo(L * 0.75, 0);
      ctx.stroke();
      ctx.restore();
    }
  }

  function drawEllipse(ctx, p, cov, X, Y, scale) {
    // 3-sigma ellipse of the 2x2 covariance [a b; b c], from its eigenvalues.
    const [a, b, c] = cov;
    if (a === null || b === null || c === null) return;
    const tr = (a + c) / 2;
    const d = Math.sqrt(Math.max(0, ((a - c) / 2) ** 2 + b * b));
    const l1 = Math.max(0, tr + d);
    const l2 = Math.max(0, tr - d);
    const angle = Math.atan2(l1 - a, b || 1e-12);
    ctx.save();
    ctx.translate(X(p[0]), Y(p[1]));
    ctx.rotate(-angle);
    ctx.strokeStyle = colorOf("asekf");
    ctx.lineWidth = 1.5;
    ctx.beginPath();
    ctx.ellipse(0, 0, Math.max(1, 3 * Math.sqrt(l1) * scale), Math.max(1, 3 * Math.sqrt(l2) * scale), 0, 0, 2 * Math.PI);
    ctx.stroke();
    ctx.restore();
  }

  // -- events ----------------------------------------------------------------------------

  function addEvent(text, level) {
    const li = document.createElement("li");
    li.className = level;
    li.textContent = `${new Date().toLocaleTimeString()} ${text}`;
    const list = $("events");
    list.prepend(li);
    while (list.children.length > 100) list.lastChild.remove();
  }

  function setBadge(id, text, cls) {
    const el = $(id);
    el.textContent = text;
    el.className = `badge ${cls}`;
  }

  // -- driving --------------------------------------------------------------------------

  function axes() {
    if (stickAxes) return stickAxes;
    if (padAxes) return padAxes;
    let v = 0;
    let w = 0;
    for (const code of held) { v += KEYS[code][0]; w += KEYS[code][1]; }
    return [Math.max(-1, Math.min(1, v)), Math.max(-1, Math.min(1, w))];
  }

  function sendAxes(force) {
    if (!driving || !hello || hello.source !== "web") return;  // the robot follows a path
    const [v, w] = axes();
    if (!force && v === lastSent[0] && w === lastSent[1]) return;
    send({ type: "drive", linear: v, angular: w });
    lastSent = [v, w];
    lastSentAt = performance.now();
  }

  function releaseAll() {
    held.clear();
    stickAxes = null;
    padAxes = null;
    centerKnob();
    sendAxes(false);
  }

  // The heartbeat: a held command is repeated, so the operator knows the page is there.
  setInterval(() => {
    if (!hello) return;
    const [v, w] = lastSent;
    if ((v !== 0 || w !== 0) && performance.now() - lastSentAt >= hello.heartbeat_s * 1000 * 0.9) sendAxes(true);
  }, 10);

  document.addEventListener("keydown", (e) => {
    if (e.altKey || e.ctrlKey || e.metaKey) return;
    if (e.code in KEYS) {
      e.preventDefault();
      if (!e.repeat) held.add(e.code);  // a key still held after a stop counts only once pressed again
      sendAxes(false);
    } else if (e.code === "Space") {
      e.preventDefault();
      releaseAll();
      sendAxes(true);
    } else if (e.key === "+" || e.code === "NumpadAdd") {
      speed(1);
    } else if (e.key === "-" || e.code === "NumpadSubtract") {
      speed(-1);
    }
  });
  document.addEventListener("keyup", (e) => {
    if (held.delete(e.code)) sendAxes(false);
  });
  window.addEventListener("blur", releaseAll);
  document.addEventListener("visibilitychange", () => { if (document.hidden) releaseAll(); });

  function speed(delta) {
    if (driving) send({ type: "speed", delta });
  }
  $("faster").addEventListener("click", () => speed(1));
  $("slower").addEventListener("click", () => speed(-1));
  $("estop").addEventListener("click", () => { releaseAll(); send({ type: "estop", engage: true }); });
  $("clear").addEventListener("click", () => send({ type: "estop", engage: false }));
  $("resume").addEventListener("click", () => send({ type: "resume" }));
  $("take").addEventListener("click", () => send({ type: "take" }));
  // Buttons must not keep the focus: the arrow keys and space are the robot's.
  for (const b of document.querySelectorAll("button")) b.addEventListener("mouseup", () => b.blur());

  // The on-screen stick (touch, pen or mouse): up is forward, left turns left.
  const stick = $("stick");
  const knob = $("knob");
  function centerKnob() { knob.style.transform = ""; }
  function stickAt(e) {
    const r = stick.getBoundingClientRect();
    const R = r.width / 2;
    let dx = (e.clientX - r.left - R) / R;
    let dy = (e.clientY - r.top - R) / R;
    const n = Math.hypot(dx, dy);
    if (n > 1) { dx /= n; dy /= n; }
    knob.style.transform = `translate(${dx * R}px, ${dy * R}px)`;
    const dead = (v) => (Math.abs(v) < STICK_DEADZONE ? 0 : (v - Math.sign(v) * STICK_DEADZONE) / (1 - STICK_DEADZONE));
    stickAxes = [dead(-dy), dead(-dx)];
    sendAxes(false);
  }
  stick.addEventListener("pointerdown", (e) => {
    if (!driving) return;
    stick.setPointerCapture(e.pointerId);
    stickAt(e);
  });
  stick.addEventListener("pointermove", (e) => { if (stickAxes) stickAt(e); });
  for (const ev of ["pointerup", "pointercancel", "lostpointercapture"]) {
    stick.addEventListener(ev, () => {
      if (!stickAxes) return;
      stickAxes = null;
      centerKnob();
      sendAxes(false);
    });
  }

  // A gamepad (the Gamepad API's standard mapping): the left stick drives while
  // a shoulder button, the deadman, is held; letting go of it stops.
  function pollPad() {
    const pads = navigator.getGamepads ? Array.from(navigator.getGamepads()).filter(Boolean) : [];
    const pad = pads[0];
    $("pad").textContent = pad ? `Gamepad: ${pad.id}.` : "";
    let next = null;
    if (pad && PAD_DEADMAN_BUTTONS.some((i) => pad.buttons[i] && pad.buttons[i].pressed)) {
      const dead = (v) => (Math.abs(v) < STICK_DEADZONE ? 0 : (v - Math.sign(v) * STICK_DEADZONE) / (1 - STICK_DEADZONE));
      next = [dead(-(pad.axes[1] || 0)), dead(-(pad.axes[0] || 0))].map((v) => Math.round(v * 100) / 100);
    }
    const changed = JSON.stringify(next) !== JSON.stringify(padAxes);
    padAxes = next;
    if (changed) sendAxes(false);
    if (pads.length) requestAnimationFrame(pollPad);
  }
  window.addEventListener("gamepadconnected", () => requestAnimationFrame(pollPad));
  window.addEventListener("gamepaddisconnected", () => { padAxes = null; sendAxes(false); });

  // No state for a while: say so (the operator is stalled or the socket is).
  setInterval(() => {
    if (ws && ws.readyState === WebSocket.OPEN && state && performance.now() - lastStateAt > 1000) {
      setBadge("conn", "connected, no data for a second", "warn");
    } else if (ws && ws.readyState === WebSocket.OPEN && state) {
      setBadge("conn", "connected", "ok");
    }
  }, 500);

  connect();
})();

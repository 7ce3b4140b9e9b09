// suture-strain view: the page's script (no library). Receives server-sent events from /events, draws on canvases.
// Strain arrives as a fraction (records keep fractions); this page shows percent.
"use strict";

const STALE_MS = 1000;          // no sample for this long: stale
const WINDOW_S = 20;            // seconds of strain-vs-time shown
const KEEP = 4000;              // samples kept per rig for the plot
const STATUS_COLOURS = {
  ok: "#34d27b", tare: "#4fa8ff", lost: "#ff5252", slack: "#ffb02e", one_view: "#ffb02e", mismatch: "#ff8a3d",
  error: "#ff5252", none: "#8b96a3",
};

const view = {                   // read by the browser tests
  rigs: new Map(), latencies: [], feed: null, connected: false, helloCount: 0, rigFilter: "*",
};
window.sutureView = view;

const $ = (root, sel) => root.querySelector(sel);
const pct = (v, digits = 3, sign = true) => (v === null || v === undefined || !Number.isFinite(v)) ? "—"
  : (sign && v >= 0 ? "+" : "") + (100 * v).toFixed(digits);
const num = (v, digits) => (v === null || v === undefined || !Number.isFinite(v)) ? "—" : v.toFixed(digits);
const esc = (s) => String(s).replace(/[&<>"]/g, (c) => ({"&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;"}[c]));

function percentile(values, p) {
  if (!values.length) return null;
  const s = [...values].sort((a, b) => a - b);
  return s[Math.min(s.length - 1, Math.max(0, Math.ceil(p / 100 * s.length) - 1))];
}

// ---------------------------------------------------------------------------------------------- one rig
class RigView {
  constructor(rigId) {
    this.id = rigId;
    const node = document.getElementById("rig-template").content.firstElementChild.cloneNode(true);
    node.dataset.rig = rigId;
    this.el = node;
    $(node, ".rig-id").textContent = rigId;
    $(node, ".zero").addEventListener("click", () => confirmTare(this));
    this.plot = $(node, "canvas.plot");
    this.bars = $(node, "canvas.bars");
    this.img = $(node, ".preview img");
    this.img.addEventListener("load", () => this.previewLoaded(true));
    this.img.addEventListener("error", () => this.previewLoaded(false));
    this.previewBusy = false; this.previewNext = null; this.previewMeta = null; this.previewError = null;
    this.t = []; this.y = []; this.sig = []; this.vis = []; this.st = [];
    this.tares = []; this.events = [];
    this.last = null; this.lastRecvMs = null; this.alive = null; this.missing = 0; this.serviceDropped = 0;
    this.latencies = [];
    this.dirty = true;
    const main = document.getElementById("rigs");
    const after = [...main.children].find((c) => c.dataset.rig > rigId);
    main.insertBefore(node, after || null);
    document.getElementById("empty").hidden = true;
  }

  reset() {
    this.t = []; this.y = []; this.sig = []; this.vis = []; this.st = []; this.tares = []; this.missing = 0;
    this.dirty = true;
  }

  push(s) {
    if (this.t.length && s.t_s < this.t[this.t.length - 1]) this.reset();  // a new run of the source
    this.t.push(s.t_s); this.st.push(s.status);
    this.y.push(s.status === "ok" ? s.strain : null);
    this.sig.push(s.status === "ok" ? s.strain_sigma : null);
    this.vis.push(s.visible_strain ?? null);
    if (this.t.length > KEEP) {
      const n = this.t.length - KEEP;
      for (const a of [this.t, this.y, this.sig, this.vis, this.st]) a.splice(0, n);
    }
  }

  loadHistory(fields, rows) {
    const ix = Object.fromEntries(fields.map((f, i) => [f, i]));
    for (const r of rows) {
      this.push({t_s: r[ix.t_s], status: r[ix.status], strain: r[ix.strain], strain_sigma: r[ix.strain_sigma],
                 visible_strain: r[ix.visible_strain]});
    }
  }

  sample(s, {missing, recvMs, live}) {
    this.last = s;
    this.lastRecvMs = recvMs;
    if (missing !== undefined) this.missing = missing;
    this.push(s);
    this.renderText();
    this.dirty = true;
    if (live && Number.isFinite(s.t_publish_ns)) {
      const tPublishMs = s.t_publish_ns / 1e6;
      requestAnimationFrame(() => {       // the frame in which the new value is painted
        const lat = Date.now() - tPublishMs;
        this.latencies.push(lat); view.latencies.push({rig: this.id, seq: s.seq, ms: lat});
        if (this.latencies.length > 600) this.latencies.shift();
        if (view.latencies.length > 20000) view.latencies.shift();
      });
    }
  }

  renderText() {
    const s = this.last;
    if (!s) return;
    const el = this.el, ok = s.status === "ok";
    el.dataset.status = s.status;
    el.dataset.seq = s.seq ?? "";
    const mono = !s.markers_mm && !!s.markers_px;
    $(el, ".readout .label").textContent = mono ? "visible strain (single camera)" : "total strain";
    const v = $(el, ".strain-value");
    v.textContent = ok ? pct(s.strain) : s.status.replace("_", " ").toUpperCase();
    v.dataset.seq = s.seq ?? "";
    $(el, ".strain .unit").hidden = !ok;
    $(el, ".sigma-value").textContent = ok ? pct(s.strain_sigma, 3, false) : "—";
    $(el, ".status-pill").textContent = s.status.replace("_", " ");
    $(el, ".reason").textContent = s.reason || (ok ? "" : s.status);
    $(el, ".angle").textContent = num(s.angle_deg, 1);
    $(el, ".residual").textContent = num(s.residual_px, 3);
    $(el, ".length").textContent = `${num(s.length_mm, 3)} / ${num(s.reference_length_mm, 3)}`;
    $(el, ".visible").textContent = pct(s.visible_strain_left ?? s.visible_strain);
    const m = $(el, ".missing");
    m.textContent = String(this.missing); m.classList.toggle("warn", this.missing > 0);
    const d = $(el, ".dropped");
    d.textContent = String(this.serviceDropped); d.classList.toggle("warn", this.serviceDropped > 0);
    $(el, ".frame").textContent = `${s.frame} · ${num(s.t_s, 2)}`;
    const p95 = percentile(this.latencies, 95);
    const lastLat = this.latencies.length ? this.latencies[this.latencies.length - 1] : null;
    $(el, ".latency").textContent = lastLat === null ? "—" : `${lastLat.toFixed(0)} (p95 ${p95.toFixed(0)})`;
  }

  status(ev, tare, serviceDropped) {
    this.events.unshift(ev);
    this.events.length = Math.min(this.events.length, 8);
    if (tare) { this.tares.push(tare); this.dirty = true; }
    if (Number.isInteger(serviceDropped)) this.serviceDropped = serviceDropped;
    if (ev.event === "started") $(this.el, ".source").textContent = ev.source || "";
    if (ev.event === "tare_done" && this.tarePending) {
      this.tarePending = false;
      this.showTare(`Zeroed: reference ${num(ev.reference_length_mm, 3)} mm (frame ${ev.frame}, tare_done)`, "done");
    }
    this.renderEvents();
    this.renderText();
  }

  renderEvents() {
    const ol = $(this.el, ".events");
    ol.innerHTML = this.events.map((e) => {
      const t = e.t_ns ? new Date(e.t_ns / 1e6).toLocaleTimeString([], {hour12: false}) : "";
      const extra = e.reason ? ` — ${esc(e.reason)}` : (e.frame !== undefined ? ` frame ${e.frame}` : "");
      return `<li data-event="${esc(e.event)}">${t} <b>${esc(e.event)}</b>${extra}</li>`;
    }).join("");
  }

  setAlive(alive) { this.alive = alive; }

  calibration(cal, error) {
    const dl = $(this.el, ".cal");
    if (!cal) { dl.innerHTML = `<dd class="note">${esc(error || "no calibration summary yet")}</dd>`; return; }
    const rows = [];
    const add = (k, v) => { if (v !== undefined && v !== null && v !== "") rows.push([k, v]); };
    add("baseline", cal.baseline_mm !== undefined ? `${num(cal.baseline_mm, 3)} mm` : null);
    add("rotation", cal.rotation_deg !== undefined ? `${num(cal.rotation_deg, 3)} deg` : null);
    add("imager", Array.isArray(cal.imagersize) && cal.imagersize.length ? cal.imagersize.join(" × ") + " px" : null);
    add("lens model", cal.lensmodel);
    add("RMS per point", cal.rms_per_point_px !== undefined ? `${num(cal.rms_per_point_px, 3)} px` : null);
    if (cal.pairs) add("pairs used / rejected", `${cal.pairs.n_used} / ${cal.pairs.n_rejected}`);
    add("depth σ at WD", cal.depth_sigma_mm !== undefined && cal.working_distance_mm !== undefined
      ? `${num(cal.depth_sigma_mm, 3)} mm @ ${num(cal.working_distance_mm, 0)} mm` : null);
    add("calibrated", cal.created_utc);
    let html = rows.map(([k, v]) => `<dt>${esc(k)}</dt><dd>${esc(v)}</dd>`).join("");
    if (cal.rms_per_point_px === undefined) html += `<dd class="note">no calibration report (calibration.json) in the rig directory</dd>`;
    dl.innerHTML = html;
  }

  preview(meta, error) {
    this.previewError = error || null;
    if (meta && (!this.previewMeta || meta.seq !== this.previewMeta.seq || meta.t_receive_ns !== this.previewMeta.t_receive_ns)) {
      this.previewNext = meta;
      if (!this.previewBusy) this.loadPreview();
    }
    this.renderPreviewCaption();
  }

  loadPreview() {
    const meta = this.previewNext;
    if (!meta) return;
    this.previewNext = null; this.previewBusy = true; this.previewLoading = meta;
    this.img.src = `/api/preview/${encodeURIComponent(this.id)}.jpg?t=${meta.t_receive_ns}`;
  }

  previewLoaded(ok) {
    this.previewBusy = false;
    $(this.el, ".preview").classList.toggle("has-image", ok);
    if (ok) { this.previewMeta = this.previewLoading; this.previewDecodeError = null; }
    else this.previewDecodeError = "the preview image could not be decoded by the browser";
    this.renderPreviewCaption();
    if (this.previewNext) this.loadPreview();
  }

  renderPreviewCaption() {
    const c = $(this.el, ".preview-caption");
    const err = this.previewError || this.previewDecodeError;
    c.classList.toggle("error", !!err);
    const m = this.previewMeta;
    if (err) c.textContent = `preview: ${err}`;
    else if (m) c.textContent = `left view · frame ${m.frame} · ${m.status} · ${m.width_px}×${m.height_px} px · ` +
      `${(m.markers_px || []).length} markers`;
  }

  showTare(text, kind) {
    const r = $(this.el, ".tare-reply");
    r.hidden = false; r.textContent = text; r.className = `tare-reply ${kind}`;
  }

  // stale: no sample for STALE_MS or the liveliness token is gone
  tick(nowMs) {
    const el = this.el;
    let stale = false, text = "", state = "live";
    const age = this.lastRecvMs === null ? null : nowMs - this.lastRecvMs;
    if (this.alive === false) {
      stale = true; state = "stale";
      text = `STALE — the service of rig ${this.id} is gone (its liveliness token dropped)` +
        (age !== null ? `; last sample ${(age / 1000).toFixed(1)} s ago` : "");
    } else if (age === null) {
      stale = true; state = "waiting";
      text = this.alive ? `rig ${this.id} is up but has sent no sample yet`
        : `waiting for rig ${this.id}: no liveliness token and no sample yet` +
          (view.feed && view.feed.state !== "connected" ? " (not connected to Zenoh: see above)" : "");
    } else if (age > STALE_MS) {
      stale = true; state = "stale";
      text = `STALE — no sample for ${(age / 1000).toFixed(1)} s`;
    }
    if (!view.connected) { stale = true; state = "stale"; text = "STALE — the connection to the view server is lost; reconnecting"; }
    el.dataset.stale = String(stale);
    $(el, ".zero").disabled = this.tareBusy || (this.alive !== true && state !== "live");
    el.dataset.live = state;
    $(el, ".live-state").textContent = state;
    const b = $(el, ".stale-banner");
    b.hidden = !stale; b.textContent = text;
  }

  // ------------------------------------------------------------------------------------------ drawing
  draw() {
    if (!this.dirty) return;
    this.dirty = false;
    drawPlot(this.plot, this);
    drawBars(this.bars, this.last);
  }
}

function fitCanvas(c) {
  const dpr = window.devicePixelRatio || 1, w = c.clientWidth, h = c.clientHeight;
  if (c.width !== Math.round(w * dpr) || c.height !== Math.round(h * dpr)) {
    c.width = Math.round(w * dpr); c.height = Math.round(h * dpr);
  }
  const g = c.getContext("2d");
  g.setTransform(dpr, 0, 0, dpr, 0, 0);
  g.clearRect(0, 0, w, h);
  return [g, w, h];
}

function niceStep(span, n, steps = [1, 2, 2.5, 5, 10]) {
  const raw = span / Math.max(1, n), p = Math.pow(10, Math.floor(Math.log10(raw)));
  for (const m of steps) if (m * p >= raw) return m * p;
  return 10 * p;
}

function drawPlot(c, r) {
  const [g, w, h] = fitCanvas(c);
  const L = 58, R = 12, T = 10, B = 34;
  const showVis = document.getElementById("show-visible").checked;
  const n = r.t.length;
  g.font = "11px 'DejaVu Sans', sans-serif";
  if (!n) { g.fillStyle = "#8b96a3"; g.fillText("no samples yet", L + 10, T + 20); return; }
  const tMin = Math.max(r.t[0], r.t[n - 1] - WINDOW_S), tMax = tMin + WINDOW_S;  // scrolls once full
  let i0 = n - 1; while (i0 > 0 && r.t[i0 - 1] >= tMin) i0--;
  let lo = Infinity, hi = -Infinity;
  for (let i = i0; i < n; i++) {
    if (r.y[i] !== null) {
      const s2 = 2 * (r.sig[i] || 0);
      lo = Math.min(lo, r.y[i] - s2); hi = Math.max(hi, r.y[i] + s2);
    }
    if (showVis && r.vis[i] !== null) { lo = Math.min(lo, r.vis[i]); hi = Math.max(hi, r.vis[i]); }
  }
  if (!Number.isFinite(lo)) { lo = -0.0005; hi = 0.0005; }
  lo = Math.min(lo, 0); hi = Math.max(hi, 0);
  const minSpan = 0.0005, span0 = hi - lo;
  if (span0 < minSpan) { const m = (hi + lo) / 2; lo = m - minSpan / 2; hi = m + minSpan / 2; }
  const pad = 0.08 * (hi - lo); lo -= pad; hi += pad;
  const X = (t) => L + (w - L - R) * (t - tMin) / WINDOW_S;
  const Y = (v) => T + (h - T - B) * (1 - (v - lo) / (hi - lo));
  // grid and axes
  g.strokeStyle = "#2a313c"; g.fillStyle = "#8b96a3"; g.lineWidth = 1;
  const ys = niceStep(100 * (hi - lo), 5) / 100;
  g.textAlign = "right"; g.textBaseline = "middle";
  for (let v = Math.ceil(lo / ys) * ys; v <= hi; v += ys) {
    const y = Math.round(Y(v)) + 0.5;
    g.beginPath(); g.moveTo(L, y); g.lineTo(w - R, y); g.stroke();
    g.fillText((100 * v).toFixed(ys * 100 < 0.01 ? 3 : 2), L - 6, y);
  }
  g.strokeStyle = "#4a5361"; g.beginPath(); g.moveTo(L, Math.round(Y(0)) + 0.5); g.lineTo(w - R, Math.round(Y(0)) + 0.5); g.stroke();
  g.textAlign = "center"; g.textBaseline = "top"; g.strokeStyle = "#2a313c";
  const xs = niceStep(WINDOW_S, 8, [1, 2, 5, 10]);
  for (let t = Math.ceil(tMin / xs) * xs; t <= tMax + 1e-9; t += xs) {
    const x = Math.round(X(t)) + 0.5;
    g.beginPath(); g.moveTo(x, T); g.lineTo(x, h - B); g.stroke();
    g.fillText(t.toFixed(xs < 1 ? 1 : 0), x, h - B + 12);
  }
  g.save(); g.translate(12, T + (h - T - B) / 2); g.rotate(-Math.PI / 2); g.textBaseline = "middle";
  g.fillText("strain (%)", 0, 0); g.restore();
  g.textAlign = "right"; g.fillText("t (s)", w - R, h - 12);
  g.save(); g.beginPath(); g.rect(L, T, w - L - R, h - T - B); g.clip();
  // +-2 sigma band, in runs of ok samples
  g.fillStyle = "rgba(52, 210, 123, 0.18)";
  let run = [];
  const flush = () => {
    if (run.length) {
      g.beginPath();
      run.forEach((i, k) => { const x = X(r.t[i]), y = Y(r.y[i] + 2 * r.sig[i]); k ? g.lineTo(x, y) : g.moveTo(x, y); });
      for (let k = run.length - 1; k >= 0; k--) { const i = run[k]; g.lineTo(X(r.t[i]), Y(r.y[i] - 2 * r.sig[i])); }
      g.closePath(); g.fill();
    }
    run = [];
  };
  for (let i = i0; i < n; i++) { if (r.y[i] !== null && r.sig[i] !== null) run.push(i); else flush(); }
  flush();
  // visible strain (optional)
  if (showVis) {
    g.strokeStyle = "#c9a3ff"; g.setLineDash([5, 4]); g.lineWidth = 1.2; g.beginPath();
    let pen = false;
    for (let i = i0; i < n; i++) {
      if (r.vis[i] === null) { pen = false; continue; }
      pen ? g.lineTo(X(r.t[i]), Y(r.vis[i])) : g.moveTo(X(r.t[i]), Y(r.vis[i])); pen = true;
    }
    g.stroke(); g.setLineDash([]);
  }
  // strain
  g.strokeStyle = "#34d27b"; g.lineWidth = 1.8; g.beginPath();
  let pen = false;
  for (let i = i0; i < n; i++) {
    if (r.y[i] === null) { pen = false; continue; }
    pen ? g.lineTo(X(r.t[i]), Y(r.y[i])) : g.moveTo(X(r.t[i]), Y(r.y[i])); pen = true;
  }
  g.stroke();
  // frames without a strain: ticks along the bottom, by status
  for (let i = i0; i < n; i++) {
    if (r.st[i] === "ok") continue;
    g.fillStyle = STATUS_COLOURS[r.st[i]] || STATUS_COLOURS.none;
    const x = X(r.t[i]);
    g.fillRect(x - 1, h - B - 7, 2.5, 7);
  }
  // tare moments
  g.strokeStyle = "#c9a3ff"; g.fillStyle = "#c9a3ff"; g.setLineDash([3, 3]); g.lineWidth = 1.2;
  g.textAlign = "left"; g.textBaseline = "top";
  for (const tr of r.tares) {
    if (tr.t_s === null || tr.t_s === undefined || tr.t_s < tMin || tr.t_s > tMax) continue;
    const x = Math.round(X(tr.t_s)) + 0.5;
    g.beginPath(); g.moveTo(x, T); g.lineTo(x, h - B); g.stroke();
    g.fillText("zero", x + 3, T + 2);
  }
  g.setLineDash([]);
  g.restore();
  if (showVis) { g.fillStyle = "#c9a3ff"; g.textAlign = "left"; g.textBaseline = "top"; g.fillText("- - visible strain", L + 8, T + 4); }
}

function drawBars(c, s) {
  const [g, w, h] = fitCanvas(c);
  g.font = "11px 'DejaVu Sans', sans-serif";
  const seg = s && s.status === "ok" ? s.segment_strains : null;
  if (!seg || !seg.length) {
    g.fillStyle = "#8b96a3"; g.textBaseline = "middle";
    g.fillText(s ? `no segment strains (status ${s.status})` : "no samples yet", 12, h / 2);
    return;
  }
  const L = 58, R = 12, T = 16, B = 20;
  const vals = seg.map((v) => (v === null ? 0 : v));
  let m = Math.max(0.0005, ...vals.map(Math.abs)) * 1.15;
  const Y = (v) => T + (h - T - B) * (1 - (v + m) / (2 * m));
  g.strokeStyle = "#4a5361"; g.beginPath(); g.moveTo(L, Math.round(Y(0)) + 0.5); g.lineTo(w - R, Math.round(Y(0)) + 0.5); g.stroke();
  g.fillStyle = "#8b96a3"; g.textAlign = "right"; g.textBaseline = "middle";
  for (const v of [-m / 1.15, 0, m / 1.15]) g.fillText((100 * v).toFixed(2), L - 6, Y(v));
  const bw = (w - L - R) / seg.length;
  seg.forEach((v, i) => {
    const x = L + i * bw + bw * 0.18, bwi = bw * 0.64;
    g.textAlign = "center";
    if (v === null) { g.fillStyle = "#8b96a3"; g.fillText("n/a", x + bwi / 2, Y(0) - 8); }
    else {
      g.fillStyle = v >= 0 ? "#4fa8ff" : "#ff8a3d";
      const y0 = Y(0), y1 = Y(v);
      g.fillRect(x, Math.min(y0, y1), bwi, Math.max(1, Math.abs(y1 - y0)));
      g.fillStyle = "#d8dee6"; g.textBaseline = v >= 0 ? "bottom" : "top";
      g.fillText(pct(v, 2), x + bwi / 2, v >= 0 ? y1 - 2 : y1 + 2);
    }
    g.fillStyle = "#8b96a3"; g.textBaseline = "top";
    g.fillText(`${i + 1}–${i + 2}`, x + bwi / 2, h - B + 4);
  });
}

// ---------------------------------------------------------------------------------------------- tare
let tareTarget = null;
function confirmTare(rig) {
  tareTarget = rig;
  const d = document.getElementById("confirm");
  $(d, ".confirm-rig").textContent = rig.id;
  d.showModal();
}

document.getElementById("confirm").addEventListener("close", async (e) => {
  const d = e.target;
  if (d.returnValue !== "ok" || !tareTarget) return;
  const rig = tareTarget; tareTarget = null;
  rig.tareBusy = true;
  rig.showTare("Zeroing…", "pending");
  try {
    const resp = await fetch(`/api/tare/${encodeURIComponent(rig.id)}`, {method: "POST", headers: {"X-Suture-Strain": "tare"}});
    const body = await resp.json();
    if (body.ok) {
      const rep = body.reply || {};
      rig.tarePending = true;
      if (rep.state === "collecting") rig.showTare("Zero accepted: collecting the reference from the next ok frames…", "pending");
      else rig.showTare(`Zero accepted: reference ${num(rep.reference_length_mm, 3)} mm`, "done");
    } else {
      rig.showTare(`Zero failed: ${body.error}`, "error");
    }
  } catch (err) {
    rig.showTare(`Zero failed: the view server did not answer (${err})`, "error");
  } finally {
    rig.tareBusy = false;
  }
});

// ---------------------------------------------------------------------------------------------- stream
function rig(id) {
  let r = view.rigs.get(id);
  if (!r) { r = new RigView(id); view.rigs.set(id, r); }
  return r;
}

function setFeed(feed) {
  view.feed = feed;
  const el = document.getElementById("feed");
  el.dataset.state = feed.state;
  document.getElementById("feed-text").textContent = feed.state === "error" ? "Zenoh: not connected (see below)"
    : `Zenoh: ${feed.message}`;
  const banner = document.getElementById("banner");
  banner.hidden = feed.state !== "error";
  if (feed.state === "error") banner.textContent = feed.message;
}

function hello(snap) {
  view.helloCount++;
  view.rigFilter = snap.rig_id;
  const now = Date.now();
  setFeed(snap.feed);
  for (const [id, st] of Object.entries(snap.rigs)) {
    const r = rig(id);
    r.reset();
    r.loadHistory(st.history_fields, st.history);
    r.missing = st.missing; r.serviceDropped = st.service_dropped;
    r.tares = st.tares.slice();
    r.alive = st.alive;
    r.events = st.events.slice().reverse().slice(0, 8);
    r.renderEvents();
    if (st.last) {
      const ageMs = Math.max(0, (snap.t_ns - st.last.t_receive_ns) / 1e6);
      r.last = st.last; r.lastRecvMs = now - ageMs; r.renderText();
      const started = st.events.filter((e) => e.event === "started").pop();
      if (started) $(r.el, ".source").textContent = started.source || "";
    }
    r.calibration(st.calibration, st.calibration_error);
    r.preview(st.preview, st.preview_error);
    r.dirty = true;
  }
  if (snap.rig_id !== "*") rig(snap.rig_id);
  document.getElementById("empty").textContent = snap.rig_id === "*"
    ? "Waiting for a rig: none has appeared under suture_strain/*/v1 yet." : "";
}

function connect() {
  const es = new EventSource("/events");
  es.addEventListener("open", () => { view.connected = true; });
  es.addEventListener("error", () => {
    view.connected = false;
    setFeed({state: "offline", message: "the view server does not answer; reconnecting"});
  });
  es.addEventListener("hello", (e) => { view.connected = true; hello(JSON.parse(e.data)); });
  es.addEventListener("feed", (e) => setFeed(JSON.parse(e.data)));
  es.addEventListener("sample", (e) => {
    const m = JSON.parse(e.data), r = rig(m.rig_id);
    if (m.reset) r.reset();
    r.sample(m.sample, {missing: m.missing, recvMs: Date.now(), live: true});
  });
  es.addEventListener("status", (e) => {
    const m = JSON.parse(e.data), r = rig(m.rig_id);
    r.status(m.event, m.tare, m.service_dropped);
    if (m.preview_error) r.preview(null, m.preview_error);
  });
  es.addEventListener("alive", (e) => { const m = JSON.parse(e.data); rig(m.rig_id).setAlive(m.alive); });
  es.addEventListener("calibration", (e) => { const m = JSON.parse(e.data); rig(m.rig_id).calibration(m.calibration, m.error); });
  es.addEventListener("preview", (e) => { const m = JSON.parse(e.data); rig(m.rig_id).preview(m.meta, m.error); });
}

document.getElementById("show-visible").addEventListener("change", () => { for (const r of view.rigs.values()) r.dirty = true; });
window.addEventListener("resize", () => { for (const r of view.rigs.values()) r.dirty = true; });

function frame() {
  const now = Date.now();
  for (const r of view.rigs.values()) { r.tick(now); r.draw(); }
  requestAnimationFrame(frame);
}
setInterval(() => { const now = Date.now(); for (const r of view.rigs.values()) r.tick(now); }, 200);  // also when hidden
connect();
requestAnimationFrame(frame);

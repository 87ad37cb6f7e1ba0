"""The diagnostics page: one static HTML document that polls ``/status`` at 2 Hz.

Every number on it is an element with ``data-key="section.field"`` filled from
the same ``/status`` object, written as JSON gives it (``—`` for null), so what
a person reads is what a script reads; the browser test compares the two. The
picture is swapped only when ``/status`` names a new ``picture_frame``. No
scripts or fonts from elsewhere: the vehicle has no internet.
"""

PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>palletd diagnostics</title>
<meta name="viewport" content="width=device-width, initial-scale=1">
<style>
body{font:14px/1.35 system-ui,sans-serif;margin:0;background:#f3f4f6;color:#111}
header{background:#1f2937;color:#fff;padding:8px 16px;display:flex;gap:24px;align-items:baseline}
header h1{font-size:18px;margin:0}
main{display:grid;grid-template-columns:minmax(0,3fr) minmax(320px,2fr);gap:12px;padding:12px}
section{background:#fff;border-radius:6px;padding:8px 12px;box-shadow:0 1px 2px #0002}
h2{font-size:14px;margin:4px 0 6px;color:#374151}
img{width:100%;height:auto;display:block;background:#000;min-height:120px}
table{border-collapse:collapse;width:100%}
td,th{padding:2px 6px;text-align:right;font-variant-numeric:tabular-nums}
th{color:#6b7280;font-weight:normal}
td:first-child,th:first-child{text-align:left}
.flag{display:inline-block;margin:2px;padding:2px 8px;border-radius:10px;background:#e5e7eb}
.flag.true{background:#bbf7d0}.flag.false{background:#fecaca}  /* green = good (fault: when clear) */
.bar{background:#60a5fa;height:10px;display:inline-block}
#config td{font-family:ui-monospace,monospace;font-size:12px;text-align:left}
#config{max-height:420px;overflow:auto;display:block}
.muted{color:#6b7280}
</style></head><body>
<header><h1>palletd</h1><span>frame <b data-key="frame">—</b></span><span>reason <b data-key="reason">—</b></span>
<span><b data-key="fps">—</b> fps</span><span class="muted" id="conn">connecting…</span></header>
<main>
<div>
<section><h2>Depth and the estimator's overlay (frame <span data-key="picture_frame">—</span>)</h2>
<img id="picture" alt="waiting for the first picture"></section>
<section><h2>Effective config (<span data-key="config_file">—</span>)</h2>
<table id="config"><thead><tr><th>key</th><th>value</th><th>from</th></tr></thead><tbody></tbody></table></section>
</div>
<div>
<section><h2>Flags</h2><div id="flags"></div>
<div>result age <b data-key="result_age">—</b> · quality <b data-key="quality">—</b>
· pallets seen <b data-key="pallets_seen">—</b> · sequence <b data-key="sequence">—</b>
· type <b data-key="pallet_type">—</b> (unclear <b data-key="type_unclear">—</b>)</div></section>
<section><h2>Misalignment</h2><table>
<tr><td>α (deg)</td><td data-key="misalignment.alpha_deg">—</td></tr>
<tr><td>β (deg)</td><td data-key="misalignment.beta_deg">—</td></tr>
<tr><td>distance (mm)</td><td data-key="vehicle.distance_mm">—</td></tr></table></section>
<section><h2>Pose</h2><table>
<tr><th></th><th>vehicle (tracked)</th><th>camera (tracked)</th><th>camera (frame <span data-key="camera.frame">—</span>)</th></tr>
<tr><td>x (mm)</td><td data-key="vehicle.x_mm">—</td><td data-key="camera.tracked.x_mm">—</td><td data-key="camera.measured.x_mm">—</td></tr>
<tr><td>y (mm)</td><td data-key="vehicle.y_mm">—</td><td data-key="camera.tracked.y_mm">—</td><td data-key="camera.measured.y_mm">—</td></tr>
<tr><td>z (mm)</td><td data-key="vehicle.z_mm">—</td><td data-key="camera.tracked.z_mm">—</td><td data-key="camera.measured.z_mm">—</td></tr>
<tr><td>yaw (deg)</td><td data-key="vehicle.yaw_deg">—</td><td data-key="camera.tracked.yaw_deg">—</td><td data-key="camera.measured.yaw_deg">—</td></tr>
</table>
<div class="muted">pockets (vehicle): left <span data-key="vehicle.left_pocket_x_mm">—</span>, <span data-key="vehicle.left_pocket_y_mm">—</span>
· right <span data-key="vehicle.right_pocket_x_mm">—</span>, <span data-key="vehicle.right_pocket_y_mm">—</span> mm</div></section>
<section><h2>Latency (ms, last <span data-key="latency_ms.frames">—</span> frames)</h2><table>
<tr><th>last</th><th>p50</th><th>p90</th><th>p99</th><th>max</th></tr>
<tr><td data-key="latency_ms.last">—</td><td data-key="latency_ms.p50">—</td><td data-key="latency_ms.p90">—</td>
<td data-key="latency_ms.p99">—</td><td data-key="latency_ms.max">—</td></tr></table></section>
<section><h2>Reasons of the last frames</h2><table id="reasons"><tbody></tbody></table></section>
<section><h2>Loop</h2>frames <b data-key="loop.frames">—</b> · dropped <b data-key="loop.dropped">—</b>
· errors <b data-key="loop.frame_errors">—</b> · reconnects <b data-key="loop.reconnects">—</b>
<div class="muted" data-key="loop.last_error"></div></section>
</div></main>
<script>
"use strict";
const FLAGS = ["pallet_found","pose_valid","tracked_valid","alpha_valid","beta_valid","camera_ok","fault"];
function get(obj, path) { return path.split(".").reduce((o, k) => (o == null ? undefined : o[k]), obj); }
function show(v) { return v === null || v === undefined ? "—" : String(v); }
function esc(s) { const d = document.createElement("span"); d.textContent = s; return d.innerHTML; }
let configShown = "";
function fill(s) {
  document.querySelectorAll("[data-key]").forEach(el => {
    if (!el.dataset.key.startsWith("reasons.")) el.textContent = show(get(s, el.dataset.key));
  });
  document.getElementById("flags").innerHTML = FLAGS.map(f =>
    `<span class="flag ${f === "fault" ? !s.flags[f] : s.flags[f]}">${f} <b data-flag="${f}">${s.flags[f]}</b></span>`
  ).join("");
  const total = Object.values(s.reasons).reduce((a, b) => a + b, 0) || 1;
  document.querySelector("#reasons tbody").innerHTML = Object.entries(s.reasons).map(([r, n]) =>
    `<tr><td>${esc(r)}</td><td data-key="reasons.${esc(r)}">${n}</td>` +
    `<td style="width:50%;text-align:left"><span class="bar" style="width:${(100 * n / total).toFixed(1)}%"></span></td></tr>`
  ).join("");
  const config = JSON.stringify(s.config);
  if (config !== configShown) {
    document.querySelector("#config tbody").innerHTML = s.config.map(row =>
      `<tr data-config="${esc(row.key)}"><td>${esc(row.key)}</td><td>${esc(row.value)}</td><td>${esc(row.origin)}</td></tr>`
    ).join("");
    configShown = config;
  }
  const img = document.getElementById("picture");
  if (s.picture_frame >= 0 && img.dataset.frame !== String(s.picture_frame)) {
    img.src = "picture.jpg?frame=" + s.picture_frame;
    img.dataset.frame = String(s.picture_frame);
  }
  document.body.dataset.sequence = String(s.sequence);
}
async function poll() {
  try {
    const r = await fetch("status", {cache: "no-store"});
    fill(await r.json());
    document.getElementById("conn").textContent = "live";
  } catch (e) {
    document.getElementById("conn").textContent = "no connection: " + e;
  }
  setTimeout(poll, 500);
}
poll();
</script></body></html>
"""

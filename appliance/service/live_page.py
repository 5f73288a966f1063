"""The live view's page (``GET /``): plain HTML and a little JavaScript, nothing loaded from elsewhere.

It asks ``/live.json`` once a second and draws the status and faults, rates and latency, and one card per
target, newest first: the recognition picture, the sorting crop with the outline found (green) and the
grasp rectangle (orange), the pose on the belt, and the reason of a target not located.
"""

from __future__ import annotations

POLL_MS = 1000  # how often the page asks for the state: live to a second, a few kilobytes each time

PAGE = (
    """<!doctype html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>gangue live view</title>
<style>
body { font: 14px system-ui, sans-serif; margin: 0; background: #15181c; color: #e8e8e8; }
header { padding: 8px 14px; background: #22272e; display: flex; flex-wrap: wrap; gap: 18px; align-items: center; }
#status { font-weight: bold; padding: 3px 10px; border-radius: 4px; background: #555; }
#status.ok { background: #1f7a3a; } #status.degraded { background: #a66a00; } #status.hung { background: #a11; }
#status.down { background: #a11; }
.faults { color: #ffb347; }
main { display: grid; grid-template-columns: repeat(auto-fill, minmax(330px, 1fr)); gap: 10px; padding: 10px; }
.target { background: #22272e; border-radius: 6px; padding: 8px; border-left: 5px solid #555; }
.target.located, .target.written, .target.acked { border-left-color: #2ea44f; }
.target.not_found, .target.failed, .target.dropped { border-left-color: #d73a49; }
.pics { display: flex; gap: 6px; align-items: flex-start; }
.pics img { max-width: 160px; max-height: 160px; background: #000; }
.meta { margin-top: 4px; font-size: 12px; color: #b8c0c8; }
.reason { color: #ff8080; }
</style>
</head>
<body>
<header>
<span id="status">connecting</span>
<span id="degraded" class="faults"></span>
<span id="rates"></span>
<span id="latency"></span>
<span id="counters"></span>
</header>
<main id="targets"></main>
<script>
"use strict";
const POLL_MS = """
    + str(POLL_MS)
    + """;
const cards = new Map();
function text(el, value) { if (el.textContent !== value) el.textContent = value; }
function fmt(v, unit) { return v === null || v === undefined ? "-" : v + unit; }
function card(t) {
  let c = cards.get(t.id);
  if (!c) {
    c = document.createElement("div");
    c.dataset.targetId = t.id;
    c.innerHTML = '<div class="head"></div><div class="pics"></div><div class="meta"></div>' +
      '<div class="meta reason"></div>';
    cards.set(t.id, c);
  }
  c.className = "target " + t.state;
  c.dataset.state = t.state;
  text(c.querySelector(".head"), t.id + "  " + t.state + (t["class"] ? "  (" + t["class"] + ")" : ""));
  const pics = c.querySelector(".pics");
  for (const which of ["recognition", "crop"]) {
    const url = t.pictures[which];
    let img = pics.querySelector('img[data-which="' + which + '"]');
    if (!url) { if (img) img.remove(); continue; }
    if (!img) {
      img = document.createElement("img");
      img.dataset.which = which;
      img.alt = which;
      img.title = which === "crop" ? "sorting crop: outline found (green), grasp (orange)" : "recognition image";
      pics.appendChild(img);
    }
    if (img.getAttribute("src") !== url) img.src = url;
  }
  const p = t.pose;
  const pose = p ? "x " + p.x_mm + " mm, y " + p.y_mm + " mm, " + p.angle_deg + "\\u00b0, " +
    p.length_mm + " \\u00d7 " + p.width_mm + " mm" : "";
  const extra = [pose, t.inliers !== null ? t.inliers + " inliers" : "",
    t.match_ms !== null ? "match " + t.match_ms + " ms" : "",
    t.latency_ms !== null ? "latency " + t.latency_ms + " ms" : ""].filter(Boolean).join(" \\u00b7 ");
  text(c.querySelectorAll(".meta")[0], extra);
  text(c.querySelectorAll(".meta")[1], t.reason ? "reason: " + t.reason + (t.detail ? " (" + t.detail + ")" : "") : "");
  return c;
}
function draw(doc) {
  const h = doc.health || {};
  const st = document.getElementById("status");
  text(st, h.status || "no service");
  st.className = h.status || "";
  const faults = (h.degraded || []).concat((h.fault_bits || []).map(b => "fault: " + b));
  text(document.getElementById("degraded"), faults.join("; "));
  const r = doc.rates;
  text(document.getElementById("rates"), "located " + r.located_per_s + "/s, acked " + r.acked_per_s +
    "/s, not found " + r.not_found_per_s + "/s, failed " + r.failed_per_s + "/s");
  text(document.getElementById("latency"), "latency p50 " + fmt(doc.latency_ms.p50, " ms") + ", p95 " +
    fmt(doc.latency_ms.p95, " ms") + "; match p50 " + fmt(doc.match_ms.p50, " ms"));
  const c = h.counters || {};
  text(document.getElementById("counters"), (c.claimed || 0) + " claimed, " + (c.located || 0) + " located, " +
    (c.acked || 0) + " acked");
  const main = document.getElementById("targets");
  const seen = new Set();
  doc.targets.forEach((t, i) => {
    seen.add(t.id);
    const el = card(t);
    if (main.children[i] !== el) main.insertBefore(el, main.children[i] || null);
  });
  for (const [id, el] of cards) if (!seen.has(id)) { el.remove(); cards.delete(id); }
}
async function poll() {
  try {
    const res = await fetch("live.json", {cache: "no-store", credentials: "same-origin"});
    if (res.ok) draw(await res.json());
    else { text(document.getElementById("status"), "HTTP " + res.status); }
  } catch (e) {
    const st = document.getElementById("status");
    text(st, "service not answering"); st.className = "down";
  }
  setTimeout(poll, POLL_MS);
}
poll();
</script>
</body>
</html>
"""
)

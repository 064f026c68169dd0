// The page's script: every call below is one of the server's own routes (/v1, /metrics).
"use strict";

const $ = (id) => document.getElementById(id);
const state = { model: null, models: [], lastMetrics: null, views: {} };

function showError(message) {
  $("error").textContent = message || "";
}

function headers(json) {
  const h = {};
  if (json) h["Content-Type"] = "application/json";
  const token = $("token").value.trim();
  if (token) h["Authorization"] = "Bearer " + token;
  return h;
}

// POST (or GET) a /v1 route; an error answer throws the server's own message.
async function call(path, body, asBlob) {
  const response = await fetch(path, {
    method: body === undefined ? "GET" : "POST",
    headers: headers(body !== undefined),
    body: body === undefined ? undefined : JSON.stringify(body),
  });
  if (!response.ok) {
    let message = response.status + " " + response.statusText;
    try {
      const answer = await response.json();
      if (answer.error && answer.error.message) message = answer.error.message;
    } catch (_) { /* not JSON */ }
    throw new Error(message);
  }
  return asBlob ? response.blob() : response.json();
}

const png = (base64) => "data:image/png;base64," + base64;

function viewpoint(which) {
  return {
    azimuth: Number($(which + "-azimuth").value),
    elevation: Number($(which + "-elevation").value),
    radius: Number($(which + "-radius").value),
  };
}

// The angle between the viewing directions of two viewpoints, in degrees.
function angularError(a, b) {
  const dir = (v) => {
    const az = v.azimuth * Math.PI / 180, el = v.elevation * Math.PI / 180;
    return [Math.cos(el) * Math.cos(az), Math.cos(el) * Math.sin(az), Math.sin(el)];
  };
  const [p, q] = [dir(a), dir(b)];
  const dot = Math.max(-1, Math.min(1, p[0] * q[0] + p[1] * q[1] + p[2] * q[2]));
  return Math.acos(dot) * 180 / Math.PI;
}

async function loadModels() {
  const list = await call("/v1/models");
  state.models = list.models || [];
  const body = $("models").querySelector("tbody");
  body.replaceChildren();
  state.models.forEach((m, i) => {
    const row = document.createElement("tr");
    const id = "model-" + i;
    row.innerHTML = `<td><input type="radio" name="model" id="${id}" value="${m.category}/${m.model}"></td>` +
      `<td><label for="${id}">${m.category}</label></td><td>${m.model}</td><td>${m.step}</td>` +
      `<td>${Number(m.parameters).toLocaleString("en")}</td>`;
    body.appendChild(row);
    row.querySelector("input").addEventListener("change", () => selectModel(m));
  });
}

function selectModel(m) {
  state.model = m;
  const radio = [...document.querySelectorAll("input[name=model]")]
    .find((r) => r.value === `${m.category}/${m.model}`);
  if (radio) radio.checked = true;
  $("swap").disabled = m.model !== "vaesp";
  renderViews();
}

let renderTimer = null;
function renderViews() {
  for (const which of ["start", "preferred"]) {
    for (const part of ["azimuth", "elevation", "radius"]) {
      $(`${which}-${part}-out`).textContent = $(`${which}-${part}`).value;
    }
  }
  clearTimeout(renderTimer);
  renderTimer = setTimeout(renderNow, 150);
}

// Renders the start and preferred views through /v1/render.
async function renderNow() {
  if (!state.model) return;
  try {
    for (const which of ["start", "preferred"]) {
      const blob = await call("/v1/render", {
        category: state.model.category,
        instance: Number($("instance").value),
        ...viewpoint(which),
      }, true);
      state.views[which] = blob;
      $(which + "-view").src = URL.createObjectURL(blob);
    }
  } catch (e) {
    showError(e.message);
  }
}

// A blob or file as base64 (what the JSON routes take for an image).
function base64Of(blob) {
  return new Promise((resolve, reject) => {
    const reader = new FileReader();
    reader.onload = () => resolve(String(reader.result).split(",")[1]);
    reader.onerror = () => reject(new Error("cannot read the image"));
    reader.readAsDataURL(blob);
  });
}

// The last rendered start or preferred view as base64 PNG.
async function viewBase64(which) {
  if (!state.views[which]) await renderNow();
  return base64Of(state.views[which]);
}

function drawChart(steps, preferred) {
  const svg = $("chart");
  [...svg.querySelectorAll("polyline, text.tick")].forEach((n) => n.remove());
  if (!steps.length) return;
  const errors = steps.map((s) => angularError(s.viewpoint, preferred));
  const efes = steps.map((s) => s.efe);
  const line = (values, colour, label) => {
    const lo = Math.min(...values), hi = Math.max(...values), span = hi - lo || 1;
    const points = values.map((v, i) => {
      const x = 30 + (values.length === 1 ? 180 : (i * 360) / (values.length - 1));
      const y = 140 - ((v - lo) / span) * 110;
      return `${x.toFixed(1)},${y.toFixed(1)}`;
    });
    const poly = document.createElementNS("http://www.w3.org/2000/svg", "polyline");
    poly.setAttribute("points", points.join(" "));
    poly.setAttribute("fill", "none");
    poly.setAttribute("stroke", colour);
    poly.setAttribute("stroke-width", "2");
    svg.appendChild(poly);
    const text = document.createElementNS("http://www.w3.org/2000/svg", "text");
    text.setAttribute("class", "tick");
    text.setAttribute("x", "30");
    text.setAttribute("y", label === "EFE" ? "156" : "14");
    text.setAttribute("fill", colour);
    text.setAttribute("font-size", "11");
    text.textContent = `${label}: ${lo.toFixed(1)} to ${hi.toFixed(1)}`;
    svg.appendChild(text);
  };
  line(errors, "#c03030", "angular error (°)");
  line(efes, "#2a6df4", "EFE");
}

async function runReach() {
  if (!state.model) { showError("choose a model first"); return; }
  const preferred = viewpoint("preferred");
  const request = {
    category: state.model.category,
    model: state.model.model,
    instance: Number($("instance").value),
    start: viewpoint("start"),
    preferred,
    steps: Number($("steps").value),
    candidates: Number($("candidates").value),
  };
  showError("");
  $("reach-status").textContent = "planning…";
  $("trajectory").replaceChildren();
  drawChart([], preferred);
  try {
    const started = performance.now();
    const answer = await call("/v1/reach", request);
    const strip = $("trajectory");
    answer.steps.forEach((step, i) => {
      const error = angularError(step.viewpoint, preferred);
      const item = document.createElement("li");
      item.innerHTML = `<figure data-step="${i + 1}">
        <div class="triple">
          <img class="rendered" width="120" height="120" src="${png(step.image)}" alt="Step ${i + 1}: the rendered view">
          <img class="imagined" width="120" height="120" src="${png(step.imaginedImage || "")}" alt="Step ${i + 1}: the view the model imagined">
          <img class="goal" width="120" height="120" src="${png(answer.preferredImage)}" alt="The preferred view">
        </div>
        <figcaption>Step ${i + 1}: EFE <span class="efe">${step.efe.toFixed(2)}</span>,
          angular error <span class="angular-error">${error.toFixed(1)}°</span>,
          MSE ${step.mse.toFixed(4)}, <span class="seconds">${((step.seconds || 0) * 1000).toFixed(0)} ms</span></figcaption>
      </figure>`;
      strip.appendChild(item);
    });
    drawChart(answer.steps, preferred);
    $("reach-status").textContent = `${answer.steps.length} steps in ${((performance.now() - started) / 1000).toFixed(2)} s ` +
      `(rendered, imagined, preferred view per step); start MSE ${answer.startMse.toFixed(4)}`;
  } catch (e) {
    $("reach-status").textContent = "the reach failed";
    showError(e.message);
  }
}

async function planUpload() {
  const file = $("preferred-file").files[0];
  if (!file || !state.model) { showError("choose a model and an image first"); return; }
  const image = await viewBase64("start");
  const preferredImage = await base64Of(file);
  $("uploaded-view").src = png(preferredImage);
  showError("");
  try {
    const path = `/v1/models/${state.model.category}/${state.model.model}/plan`;
    const plan = await call(path, { image, preferredImage, candidates: Number($("candidates").value) });
    const v = plan.chosen.viewpoint;
    $("upload-result").textContent = `move to azimuth ${v.azimuth.toFixed(1)}°, elevation ${v.elevation.toFixed(1)}° ` +
      `(EFE ${plan.chosen.efe.toFixed(2)}, ${(plan.seconds * 1000).toFixed(0)} ms)`;
  } catch (e) {
    showError(e.message);
  }
}

async function swap() {
  if (!state.model) return;
  showError("");
  try {
    const base = `/v1/models/${state.model.category}/${state.model.model}`;
    const codes = [];
    for (const which of ["start", "preferred"]) {
      codes.push(await call(base + "/encode", { image: await viewBase64(which) }));
    }
    for (const [s, shape] of codes.entries()) {
      for (const [p, pose] of codes.entries()) {
        const drawn = await call(base + "/decode", { shape: shape.shape.mean, pose: pose.pose.mean });
        $(`swap-${s}${p}`).src = png(drawn.image);
      }
    }
  } catch (e) {
    showError(e.message);
  }
}

function sample(text, prefix) {
  let total = 0, seen = false;
  for (const line of text.split("\n")) {
    if (line.startsWith(prefix)) {
      const value = Number(line.slice(line.lastIndexOf(" ") + 1));
      if (!Number.isNaN(value)) { total += value; seen = true; }
    }
  }
  return seen ? total : null;
}

async function refreshHealth() {
  try {
    const text = await (await fetch("/metrics")).text();
    const requests = sample(text, "shapepose_http_requests_total{");
    const now = performance.now();
    $("health-models").textContent = String(sample(text, "shapepose_models_loaded ") ?? "–");
    $("health-requests").textContent = requests === null ? "–" : requests.toLocaleString("en");
    if (state.lastMetrics && requests !== null) {
      const rate = (requests - state.lastMetrics.requests) / ((now - state.lastMetrics.at) / 1000);
      $("health-rate").textContent = `${rate.toFixed(1)} requests/s`;
    }
    state.lastMetrics = { requests, at: now };
    const route = 'route="/v1/models/{category}/{model}/plan"';
    const sum = sample(text, `shapepose_http_request_duration_seconds_sum{${route}`);
    const count = sample(text, `shapepose_http_request_duration_seconds_count{${route}`);
    $("health-plan").textContent = count ? `${((sum / count) * 1000).toFixed(1)} ms over ${count} plans` : "no plan yet";
  } catch (_) { /* the next refresh tries again */ }
}

// A URL such as /?model=can/vaesp&instance=1003&start=0,10&preferred=90,30&steps=3&run=1 fills the
// form and (with run=1) starts the reach; swap=1 also draws the shape and pose swap.
function prefill(params) {
  const setView = (which, text) => {
    if (!text) return;
    const [az, el, r] = text.split(",").map(Number);
    if (!Number.isNaN(az)) $(which + "-azimuth").value = az;
    if (!Number.isNaN(el)) $(which + "-elevation").value = el;
    if (r !== undefined && !Number.isNaN(r)) $(which + "-radius").value = r;
  };
  for (const field of ["instance", "steps", "candidates"]) {
    if (params.has(field)) $(field).value = params.get(field);
  }
  setView("start", params.get("start"));
  setView("preferred", params.get("preferred"));
  if (params.has("token")) $("token").value = params.get("token");
}

async function main() {
  const params = new URLSearchParams(location.search);
  prefill(params);
  $("token").value = $("token").value || sessionStorage.getItem("shapepose-token") || "";
  $("token").addEventListener("change", () => {
    sessionStorage.setItem("shapepose-token", $("token").value);
    start();
  });
  for (const input of document.querySelectorAll("#start input, #preferred input, #instance")) {
    input.addEventListener("input", renderViews);
  }
  $("run").addEventListener("click", runReach);
  $("plan-upload").addEventListener("click", planUpload);
  $("swap").addEventListener("click", swap);
  await start();
  refreshHealth();
  setInterval(refreshHealth, 5000);
  if (params.get("run") === "1") await runReach();
  if (params.get("swap") === "1") {
    clearTimeout(renderTimer);
    await renderNow();
    await swap();
  }
}

async function start() {
  try {
    await loadModels();
    const params = new URLSearchParams(location.search);
    const wanted = params.get("model");
    const chosen = state.models.find((m) => `${m.category}/${m.model}` === wanted) || state.models[0];
    if (chosen) selectModel(chosen);
    else showError("the server serves no model yet");
  } catch (e) {
    showError(e.message);
  }
}

main();

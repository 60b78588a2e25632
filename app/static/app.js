// SILICA web demo: plain ES modules, no build step. Posts to the JSON API (POST /v1/predict) and draws
// what came back next to what was sent: the sensor's depth against the fused depth on one colour scale,
// what fusion did to each pixel (worked out here from the returned mask and depth, checked against the
// response's counts), the model's own maps, values in metres under the pointer, and the point clouds in 3D.
import { b64ToBytes, decodeGreyPng, decodeNpy, isNpy, isPng, isZstd, pngHeader } from "./decode.js";
import { depthScale, drawColourBar, drawColourMap, sizeCanvas } from "./colour.js";
import { classify, drawClasses, CLASS_NAMES } from "./fusion.js";
import { intrinsicsField, parseIntrinsics } from "./intrinsics.js";
import { plyBytes } from "./ply.js";

const $ = (id) => document.getElementById(id);
const state = window.silicaDemo = { // (on window for the console and bench/web_demo_3d.py)
  image: null, depth: null, urls: [], hasMask: true, depthKind: "disparity", running: false,
  frame: null, // the drawn frame: sizes, decoded arrays, what the hover readout reads
  cloud: null, // the 3D view (cloud.js, loaded when first needed)
};

// ---------------------------------------------------------------------------------------------
// inputs

async function sniff(file) {
  const head = new Uint8Array(await file.slice(0, 64).arrayBuffer());
  if (isNpy(head) || isZstd(head)) return "depth";
  if (isPng(head)) {
    const h = pngHeader(head);
    return h && h.colour === 0 && h.depth === 16 ? "depth" : "image";
  }
  if (head[0] === 0xff && head[1] === 0xd8) return "image";
  if (String.fromCharCode(...head.subarray(0, 4)) === "RIFF" && String.fromCharCode(...head.subarray(8, 12)) === "WEBP") {
    return "image";
  }
  if (/\.(ya?ml|json|txt)$/i.test(file.name) || /^(text\/|application\/json)/.test(file.type)) return "intrinsics";
  return null;
}

/** The sensor depth as the service reads it: units / depth_scale for integer PNG and .npy, metres for a
 *  float .npy; NaN where there is no reading. */
async function readSensor(file, scale) {
  const bytes = new Uint8Array(await file.arrayBuffer());
  if (isZstd(bytes)) {
    throw new Error("this page shows plain .npy and 16-bit PNG depth; a zstd-compressed .npy is for the API " +
                    "(curl, the SDK): decompress it first");
  }
  let w, h, data, metres = false;
  if (isNpy(bytes)) {
    const a = decodeNpy(bytes);
    ({ width: w, height: h, data } = a);
    metres = a.dtype[0] === "f";
  } else if (isPng(bytes)) {
    ({ width: w, height: h, data } = await decodeGreyPng(bytes));
  } else {
    throw new Error("sensor depth must be a 16-bit PNG or a .npy");
  }
  if (!metres && !(scale > 0)) throw new Error("depth units per metre must be a positive number");
  const out = new Float32Array(w * h);
  for (let i = 0; i < w * h; i++) {
    const v = metres ? data[i] : data[i] / scale;
    out[i] = v > 0 && Number.isFinite(v) ? v : NaN;
  }
  return { width: w, height: h, metres: out, units: metres ? "metres (float .npy)" : `units / ${scale}` };
}

function setImage(file) {
  if (!file) return;
  state.image = file;
  $("image-name").textContent = `photo: ${file.name} (${(file.size / 1024).toFixed(0)} KiB)`;
  $("run").disabled = false;
  $("example-credit").textContent = "";
  setStatus("Ready: press Run (add the sensor's depth for the repair, and intrinsics for 3D).");
}

function setDepth(file) {
  state.depth = file || null;
  $("depth-name").textContent = file ? `depth: ${file.name} (${(file.size / 1024).toFixed(0)} KiB)` : "no depth";
}

async function dropFiles(files) {
  const unknown = [];
  for (const f of files) {
    const kind = await sniff(f);
    if (kind === "image") setImage(f);
    else if (kind === "depth") setDepth(f);
    else if (kind === "intrinsics") { $("intrinsics").value = await f.text(); showIntrinsics(); }
    else unknown.push(f.name);
  }
  if (unknown.length) setStatus(`Not a photo, a depth map or a CameraInfo: ${unknown.join(", ")}`, true);
}

async function photoSize() {
  if (!state.image) return null;
  if (state.imageSizeOf !== state.image) {
    const bmp = await createImageBitmap(state.image, { imageOrientation: "from-image" });
    state.imageSize = [bmp.width, bmp.height];
    state.imageSizeOf = state.image;
    bmp.close();
  }
  return state.imageSize;
}

async function showIntrinsics() {
  const el = $("intrinsics-parsed");
  el.classList.remove("error");
  try {
    const cam = parseIntrinsics($("intrinsics").value, await photoSize().catch(() => null));
    el.textContent = cam ? `fx ${cam.fx.toFixed(1)}, fy ${cam.fy.toFixed(1)}, cx ${cam.cx.toFixed(1)}, ` +
      `cy ${cam.cy.toFixed(1)} (from ${cam.from}${cam.note ? `; ${cam.note}` : ""})` : "";
    return cam;
  } catch (err) {
    el.textContent = err.message;
    el.classList.add("error");
    throw err;
  }
}

// ---------------------------------------------------------------------------------------------
// the request

function setStatus(text, isError = false) {
  const s = $("status");
  s.textContent = text;
  s.classList.toggle("error", isError);
}

function headers() {
  const key = $("api-key").value.trim();
  localStorage.setItem("silica-api-key", key);
  const h = { Accept: "application/json" };
  if (key) h.Authorization = `Bearer ${key}`;
  return h;
}

function fusionMode() {
  return document.querySelector("input[name=fusion]:checked").value;
}

function hideResults() {
  for (const id of ["repair", "model-views", "cloud-card", "cloud-missing", "details", "readout"]) $(id).hidden = true;
  $("downloads").replaceChildren();
  state.urls.forEach(URL.revokeObjectURL);
  state.urls = [];
  state.frame = null;
}

async function run() {
  if (!state.image) return;
  if (state.running) { state.again = true; return; } // e.g. the fusion toggle flipped while a run is on
  state.running = true;
  document.body.dataset.state = "running";
  $("run").disabled = true;
  const mode = fusionMode();
  setStatus(state.frame ? `Running again with fusion = ${mode}…` : "Running…");
  try {
    const cam = await showIntrinsics();
    const sensor = state.depth ? await readSensor(state.depth, Number($("depth-scale").value)) : null;
    const hasDepth = !!sensor;
    // what the model has (from /v1/info): a depth-only checkpoint has no mask, and a depth model's map is depth_map
    const mapName = state.depthKind === "depth" ? "depth_map" : "disparity";
    const outputs = (state.hasMask ? ["mask", "glass_prob"] : []).concat([mapName],
      hasDepth ? ["aligned_depth", "fused_depth"] : []);
    const formats = { mask: "png1", glass_prob: "png8", [mapName]: "png8", aligned_depth: "png16", fused_depth: "png16" };
    const form = new FormData();
    form.append("image", state.image, state.image.name || "image");
    if (hasDepth) {
      form.append("depth", state.depth, state.depth.name || "depth");
      form.append("depth_scale", $("depth-scale").value || "1000");
      form.append("fusion", mode);
    }
    if (cam) form.append("intrinsics", intrinsicsField(cam));
    form.append("outputs", outputs.join(","));
    form.append("formats", outputs.map((o) => `${o}:${formats[o]}`).join(","));
    const t0 = performance.now();
    const resp = await fetch("/v1/predict", { method: "POST", body: form, headers: headers() });
    const doc = await resp.json().catch(() => ({ error: { message: `not a JSON answer (${resp.statusText})` } }));
    if (!resp.ok) {
      const e = doc.error || {};
      throw new Error(`${resp.status} ${e.code || ""}: ${e.message || "request failed"} (request ${e.request_id || "?"})`);
    }
    const roundTrip = performance.now() - t0;
    await render(doc, { sensor, cam, mapName, roundTrip });
    document.body.dataset.state = "done";
    setStatus(`Done in ${roundTrip.toFixed(0)} ms (request ${doc.request_id}` +
              `${doc.fusion ? `, fusion = ${doc.fusion.mode}` : ""}).`);
  } catch (err) {
    document.body.dataset.state = "error";
    hideResults(); // the previous run's pictures and figures must not stay on screen under this error
    setStatus(String(err.message || err), true);
  } finally {
    state.running = false;
    $("run").disabled = false;
  }
  if (state.again) {
    state.again = false;
    if (state.frame && state.frame.doc.fusion && state.frame.doc.fusion.mode !== fusionMode()) await run();
  }
}

// ---------------------------------------------------------------------------------------------
// decoding what came back

async function decodeOutputs(doc) {
  const out = doc.outputs, got = {};
  const grey = async (name) => (out[name] ? (await decodeGreyPng(b64ToBytes(out[name].data))).data : null);
  got.mask = await grey("mask");
  const prob = await grey("glass_prob");
  got.glassProb = prob && Float32Array.from(prob, (v) => v / 255);
  const mapName = out.disparity ? "disparity" : "depth_map";
  got.mapName = mapName;
  got.map = Float32Array.from(await grey(mapName), (v) => v / 255);
  got.fusedMm = await grey("fused_depth");
  const mm = (a) => a && Float32Array.from(a, (v) => (v ? v / 1000 : NaN));
  got.fusedM = mm(got.fusedMm);
  got.alignedM = mm(await grey("aligned_depth"));
  return got;
}

// ---------------------------------------------------------------------------------------------
// drawing

function drawPhoto(bmp, w, h) {
  const ctx = sizeCanvas($("c-input"), w, h);
  ctx.drawImage(bmp, 0, 0, w, h);
  return ctx.getImageData(0, 0, w, h);
}

function drawOverlay(photo, mask, w, h) {
  const ctx = sizeCanvas($("c-overlay"), w, h);
  const img = new ImageData(new Uint8ClampedArray(photo.data), w, h);
  const d = img.data;
  if (mask) {
    for (let i = 0; i < w * h; i++) {
      if (!mask[i]) continue;
      d[4 * i] = d[4 * i] * 0.45;
      d[4 * i + 1] = d[4 * i + 1] * 0.45 + 200 * 0.55;
      d[4 * i + 2] = d[4 * i + 2] * 0.45 + 255 * 0.55;
    }
  }
  ctx.putImageData(img, 0, 0);
}

const fmtM = (v) => (v === v && v !== undefined ? `${v.toFixed(3)} m` : "no reading");
const count = (n) => n.toLocaleString("en-US");

async function render(doc, { sensor, cam, mapName, roundTrip }) {
  const { height: h, width: w } = doc.image;
  const got = await decodeOutputs(doc);
  const bmp = await createImageBitmap(state.image, { imageOrientation: "from-image" });
  hideResults();
  const photo = drawPhoto(bmp, w, h);
  bmp.close();
  const frame = { w, h, doc, got, photo, sensor: null, cls: null, cam };
  drawOverlay(photo, got.mask, w, h);
  $("overlay-caption").textContent = got.mask
    ? `glass mask, tinted cyan (${(100 * doc.glass_fraction).toFixed(1)} % of the pixels)`
    : "no glass head: a depth-only model gives no mask";
  const al = doc.alignment;
  let scale = null;
  if (sensor) {
    if (sensor.width !== w || sensor.height !== h) {
      throw new Error(`the sensor depth is ${sensor.width}x${sensor.height}, the outputs ${w}x${h}`);
    }
    frame.sensor = sensor.metres;
    scale = depthScale([sensor.metres, got.fusedM]);
    const bar = { lo: scale.lo, hi: scale.hi, unit: "m", label: "depth (m) · near = warm · black = no depth" };
    drawColourMap($("c-sensor"), sensor.metres, w, h, scale);
    drawColourMap($("c-fused"), got.fusedM, w, h, scale);
    drawColourBar($("cb-sensor"), bar);
    drawColourBar($("cb-fused"), bar);
    $("scale-note").textContent = `one colour scale for both depths: ${scale.lo.toFixed(2)} to ${scale.hi.toFixed(2)} m ` +
      "(their 2nd to 98th percentiles); hover any picture for the values in metres";
    $("fused-caption").textContent = `fused depth (fusion = ${doc.fusion.mode})`;
    const { cls, counts } = classify(sensor.metres, got.fusedMm, got.mask, doc.fusion.mode);
    frame.cls = cls;
    drawClasses(sizeCanvas($("c-fusion"), w, h), cls, photo, w, h);
    showLegend(doc.fusion, counts, w * h);
    $("repair").hidden = false;
  }
  // the model's own depth: aligned to the sensor when the fit held, else its relative map
  const modelCanvas = $("c-model");
  if (sensor && al && al.ok) {
    drawColourMap(modelCanvas, got.alignedM, w, h, scale);
    drawColourBar($("cb-model"), { lo: scale.lo, hi: scale.hi, unit: "m", label: "depth (m), the fused views' scale" });
    $("model-caption").textContent = "model depth, aligned to the sensor (scale and shift fitted off the glass)";
  } else {
    const nearIsWarm = mapName === "depth_map" && doc.depth_kind === "depth";
    drawColourMap(modelCanvas, got.map, w, h, { lo: 0, hi: 1, nearIsWarm });
    drawColourBar($("cb-model"), { lo: 0, hi: 1, nearIsWarm, unit: "", digits: 2,
      label: `relative ${doc.depth_kind} (no units) · near = warm` });
    $("model-caption").textContent = sensor
      ? `model ${doc.depth_kind}, relative: no metric depth (the fit was refused: ${al.reason})`
      : `model ${doc.depth_kind}, relative (send the sensor's depth for metres)`;
  }
  $("model-note").textContent = describeModel(doc);
  $("model-views").hidden = false;
  state.frame = frame;
  fillDetails(doc, roundTrip, mapName);
  addDownloads(doc, frame, mapName);
  $("details").hidden = false;
  await drawCloud(frame);
}

function describeModel(doc) {
  const a = doc.alignment;
  if (!a) return "photo only: the mask and the model's relative depth";
  if (!a.ok) return `alignment refused (${a.reason}): inside the mask, replace then leaves no depth`;
  return `aligned over ${count(a.points_used)} sensor readings off the glass: scale ${a.scale.toFixed(4)}, ` +
    `shift ${a.shift.toFixed(4)}, residual ${a.residual_rms.toFixed(4)} ${a.space === "depth" ? "m" : "1/m"}`;
}

function showLegend(fusion, drawn, total) {
  for (const li of $("legend").children) {
    const key = li.dataset.class;
    li.querySelector(".n").textContent = `${count(fusion[key])} (${((100 * fusion[key]) / total).toFixed(1)} %)`;
    li.dataset.count = String(fusion[key]);
    li.dataset.drawn = String(drawn[key]);
    li.classList.toggle("zero", fusion[key] === 0);
  }
  const diff = Object.keys(drawn).reduce((s, k) => s + Math.abs(drawn[k] - fusion[k]), 0);
  const el = $("legend-check");
  el.dataset.agrees = String(diff === 0);
  el.textContent = diff === 0
    ? "the service's counts; the picture, worked out here from the returned mask and depth, agrees pixel for pixel"
    : `the service's counts; the picture differs from them at ${count(diff)} pixels (depths that a 16-bit ` +
      "millimetre PNG cannot hold, or a model depth equal to the reading)";
}

function fillTable(table, rows) {
  table.replaceChildren(...rows.map(([k, v]) => {
    const tr = document.createElement("tr");
    const a = document.createElement("td"); a.textContent = k;
    const b = document.createElement("td"); b.className = "v"; b.textContent = v;
    tr.append(a, b);
    return tr;
  }));
}

function fillDetails(doc, roundTripMs, mapName) {
  const t = doc.timings_ms;
  fillTable($("timings"), [["decode", t.decode], ["queue", t.queue], ["compute", t.compute],
    ["postprocess", t.postprocess], ["encode", t.encode], ["total (server)", t.total],
    ["round trip (browser)", roundTripMs]].map(([k, v]) => [k, Number(v).toFixed(1)]));
  const glass = doc.glass_fraction === null ? "no glass head (depth-only model)" : `${(100 * doc.glass_fraction).toFixed(1)} %`;
  const a = doc.alignment, fu = doc.fusion;
  const depthFacts = !a ? [] : (a.ok
    ? [["alignment", "ok"], ["scale", a.scale.toFixed(4)], ["shift", a.shift.toFixed(4)],
       ["points used", a.points_used], [`residual (${a.space === "depth" ? "m" : "1/m"})`, a.residual_rms.toFixed(4)]]
    : [["alignment", `refused: ${a.reason}`], ["points used", a.points_used]]).concat(fu ? [["fusion", fu.mode],
      ["sensor kept", fu.kept], ["replaced by model", fu.replaced], ["filled by model", fu.filled],
      ["sensor dropped", fu.invalidated]] : []);
  fillTable($("facts"), [["image", `${doc.image.width} × ${doc.image.height}`], ["glass", glass],
    ["map", mapName], ["batch size", doc.batch_size], ["model", doc.model], ...depthFacts]);
}

function addDownload(name, make, type) {
  // make: bytes, or a function making them on the first click (the point clouds: megabytes)
  const li = document.createElement("li");
  const a = document.createElement("a");
  a.download = name; a.textContent = name; a.href = "#";
  const set = (bytes) => {
    const url = URL.createObjectURL(new Blob([bytes], { type }));
    state.urls.push(url);
    a.href = url;
  };
  if (typeof make === "function") {
    a.addEventListener("click", (e) => {
      if (a.href.startsWith("blob:")) return;
      e.preventDefault();
      set(make());
      a.click();
    });
  } else set(make);
  li.append(a);
  $("downloads").append(li);
}

function addDownloads(doc, frame, mapName) {
  const out = doc.outputs;
  const blob = (name) => b64ToBytes(out[name].data);
  if (out.fused_depth) addDownload("fused_depth_mm.png", blob("fused_depth"), "image/png");
  if (out.aligned_depth) addDownload("aligned_depth_mm.png", blob("aligned_depth"), "image/png");
  if (frame.cam && frame.sensor) {
    const { w, h, cam, photo } = frame;
    addDownload("fused_points.ply", () => plyBytes(frame.got.fusedM, w, h, cam, photo), "application/octet-stream");
    addDownload("sensor_points.ply", () => plyBytes(frame.sensor, w, h, cam, photo), "application/octet-stream");
  }
  if (out.mask) addDownload("mask.png", blob("mask"), "image/png");
  if (out.glass_prob) addDownload("glass_prob.png", blob("glass_prob"), "image/png");
  addDownload(`${mapName}.png`, blob(mapName), "image/png");
  addDownload("response.json", JSON.stringify(doc), "application/json");
}

// ---------------------------------------------------------------------------------------------
// the 3D view

function cloudOptions() {
  return { which: document.querySelector("input[name=cloud]:checked").value,
           colour: document.querySelector("input[name=cloud-colour]:checked").value,
           size: Number($("point-size").value) };
}

async function drawCloud(frame) {
  const missing = $("cloud-missing");
  if (!frame.sensor || !frame.cam) {
    missing.textContent = frame.sensor ? "3D view: add the intrinsics (fx,fy,cx,cy or a CameraInfo) and run again."
      : "3D view: needs the sensor's depth (for metres) and the intrinsics.";
    missing.hidden = false;
    return;
  }
  $("cloud-card").hidden = false;
  try {
    if (!state.cloud) {
      const { CloudView } = await import("./cloud.js");
      state.cloud = new CloudView($("c-3d"), { maxPoints: Number(new URLSearchParams(location.search).get("max_points")) });
    }
  } catch (err) {
    $("cloud-note").textContent = `3D view unavailable in this browser (${err.message || err}).`;
    return;
  }
  const { w, h, cam, photo, got, cls } = frame;
  state.cloud.setFrame({ w, h, cam, fusedM: got.fusedM, sensorM: frame.sensor, photo, mask: got.mask, cls, key: state.image });
  state.cloud.show(cloudOptions());
  const c = state.cloud;
  const every = c.stride === 1 ? "every pixel" : `every ${c.stride === 2 ? "2nd" : c.stride === 3 ? "3rd" : `${c.stride}th`} row and column`;
  $("cloud-note").textContent = `${count(c.fused.count)} fused points and ${count(c.sensor.count)} sensor points drawn ` +
    `(${every} of ${w}×${h}); the PLY downloads hold every pixel. Camera optical frame, metres.`;
}

// ---------------------------------------------------------------------------------------------
// values under the pointer

function hover(e) {
  const f = state.frame;
  if (!f) return;
  const r = e.currentTarget.getBoundingClientRect();
  const u = Math.floor(((e.clientX - r.left) / r.width) * f.w), v = Math.floor(((e.clientY - r.top) / r.height) * f.h);
  if (u < 0 || v < 0 || u >= f.w || v >= f.h) return;
  const i = v * f.w + u;
  const ro = $("readout");
  $("ro-px").textContent = `pixel (${u}, ${v})`;
  ro.dataset.u = String(u); ro.dataset.v = String(v);
  const depth = !!f.sensor;
  for (const tr of ro.querySelectorAll(".ro-depth")) tr.hidden = !depth;
  if (depth) {
    $("ro-sensor").textContent = fmtM(f.sensor[i]);
    $("ro-aligned").textContent = f.doc.alignment.ok ? fmtM(f.got.alignedM[i]) : "none (fit refused)";
    $("ro-fused").textContent = fmtM(f.got.fusedM[i]);
    $("ro-class").textContent = CLASS_NAMES[f.cls[i]] === "invalidated" ? "dropped" : (CLASS_NAMES[f.cls[i]] || "no depth");
  }
  ro.querySelector(".ro-glass").hidden = !f.got.glassProb;
  if (f.got.glassProb) $("ro-glass").textContent = f.got.glassProb[i].toFixed(2) + (f.got.mask[i] ? " (glass)" : "");
  ro.querySelector(".ro-map").hidden = depth && f.doc.alignment.ok;
  $("ro-map-name").textContent = `${f.got.mapName === "disparity" ? "disparity" : f.doc.depth_kind} (relative)`;
  $("ro-map").textContent = f.got.map[i].toFixed(3);
  ro.hidden = false;
  const x = Math.min(e.clientX + 16, window.innerWidth - ro.offsetWidth - 8);
  const y = e.clientY + 16 + ro.offsetHeight > window.innerHeight ? e.clientY - ro.offsetHeight - 12 : e.clientY + 16;
  ro.style.left = `${x}px`; ro.style.top = `${y}px`;
  for (const cross of document.querySelectorAll(".cross")) {
    cross.hidden = false;
    cross.style.setProperty("--x", `${(100 * (u + 0.5)) / f.w}%`);
    cross.style.setProperty("--y", `${(100 * (v + 0.5)) / f.h}%`);
  }
}

function unhover() {
  $("readout").hidden = true;
  for (const cross of document.querySelectorAll(".cross")) cross.hidden = true;
}

// ---------------------------------------------------------------------------------------------
// examples shipped with the service (app/static/examples/)

async function loadExamples() {
  const box = $("examples");
  try {
    const resp = await fetch("/static/examples/examples.json");
    if (!resp.ok) throw new Error(String(resp.status));
    const { examples } = await resp.json();
    box.replaceChildren(...examples.map((ex) => {
      const b = document.createElement("button");
      b.type = "button"; b.className = "example"; b.dataset.example = ex.id;
      b.title = ex.what;
      b.textContent = ex.title;
      b.addEventListener("click", () => runExample(ex));
      return b;
    }));
  } catch (err) {
    box.textContent = `(no examples: ${err.message || err})`;
  }
}

async function runExample(ex) {
  if (state.running) return;
  setStatus(`Loading ${ex.title}…`);
  const get = async (name) => {
    const r = await fetch(`/static/examples/${name}`);
    if (!r.ok) throw new Error(`${name}: ${r.status}`);
    return new File([await r.blob()], name, { type: r.headers.get("content-type") || "" });
  };
  try {
    const [image, depth] = await Promise.all([get(ex.image), get(ex.depth)]);
    setImage(image);
    setDepth(depth);
    $("depth-scale").value = String(ex.depth_scale);
    $("intrinsics").value = ex.intrinsics;
    $("example-credit").textContent = `${ex.title}: ${ex.what}. ${ex.credit}.`;
  } catch (err) {
    setStatus(`Could not load the example: ${err.message || err}`, true);
    return;
  }
  await run();
}

// ---------------------------------------------------------------------------------------------
// model facts

async function loadInfo() {
  try {
    const resp = await fetch("/v1/info", { headers: headers() });
    if (!resp.ok) { $("model").textContent = `model: (${resp.status}: enter the API key)`; return; }
    const info = await resp.json();
    const m = info.model;
    if (!m) { $("model").textContent = `model: not ready (${info.service.phase})`; return; }
    state.hasMask = "mask" in info.outputs;
    state.depthKind = m.depth_kind || "disparity";
    const kind = state.hasMask ? "" : `, depth only (${m.family}: no glass mask)`;
    $("model").textContent = `model: ${m.name} on ${m.device} (${m.dtype}), processing at ${m.processing_resolution} px${kind}`;
    $("model-warning").hidden = !(m.source === "default" || /random/i.test(m.name));
    if (!state.hasMask) {
      for (const r of document.querySelectorAll("input[name=fusion]")) r.disabled = true;
      $("fusion-mode").querySelector("legend").textContent = "Fusion: no glass mask, so only the sensor's holes are filled";
    }
  } catch (err) {
    $("model").textContent = `model: unknown (${err})`;
  }
}

// ---------------------------------------------------------------------------------------------
// wiring

$("api-key").value = localStorage.getItem("silica-api-key") || "";
$("image").addEventListener("change", (e) => setImage(e.target.files[0]));
$("depth").addEventListener("change", (e) => setDepth(e.target.files[0]));
$("run").addEventListener("click", run);
$("api-key").addEventListener("change", loadInfo);
$("intrinsics").addEventListener("input", () => showIntrinsics().catch(() => {}));
for (const r of document.querySelectorAll("input[name=fusion]")) {
  r.addEventListener("change", () => { if (state.frame && state.frame.sensor) run(); });
}
for (const el of document.querySelectorAll("input[name=cloud], input[name=cloud-colour], #point-size")) {
  el.addEventListener("input", () => state.cloud && state.cloud.show(cloudOptions()));
}
$("view-oblique").addEventListener("click", () => state.cloud && state.cloud.view("oblique"));
$("view-camera").addEventListener("click", () => state.cloud && state.cloud.view("camera"));
for (const pane of document.querySelectorAll(".pane")) {
  pane.addEventListener("pointermove", hover);
  pane.addEventListener("pointerleave", unhover);
}
const drop = $("drop");
// a file dropped anywhere else must not make the browser navigate away to it
["dragover", "drop"].forEach((ev) => window.addEventListener(ev, (e) => e.preventDefault()));
["dragenter", "dragover"].forEach((ev) => drop.addEventListener(ev, (e) => { e.preventDefault(); drop.classList.add("over"); }));
["dragleave", "drop"].forEach((ev) => drop.addEventListener(ev, (e) => { e.preventDefault(); drop.classList.remove("over"); }));
drop.addEventListener("drop", (e) => dropFiles([...e.dataTransfer.files]));
unhover();
loadInfo();
loadExamples();

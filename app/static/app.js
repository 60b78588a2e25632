// SILICA web demo: vanilla JS, no build step. Talks to the JSON API (POST /v1/predict) and renders
// the outputs client-side: mask (png1) as an overlay, disparity (png8) and fused depth (png16, decoded
// here with DecompressionStream) through a colour map.
"use strict";

const $ = (id) => document.getElementById(id);
const state = { image: null, depth: null, urls: [], hasMask: true, depthKind: "disparity" };

// ---------------------------------------------------------------------------------------------
// colour map: Google's Turbo, polynomial approximation (0 = blue/far ... 1 = red/near)

const TURBO = (() => {
  const lut = new Uint8ClampedArray(256 * 3);
  for (let i = 0; i < 256; i++) {
    const t = i / 255;
    const r = 34.61 + t * (1172.33 + t * (-10793.56 + t * (33300.12 + t * (-38394.49 + t * 14825.05))));
    const g = 23.31 + t * (557.33 + t * (1225.33 + t * (-3574.96 + t * (1073.77 + t * 707.56))));
    const b = 27.2 + t * (3211.1 + t * (-15327.97 + t * (27814 + t * (-22569.18 + t * 6838.66))));
    lut[3 * i] = r; lut[3 * i + 1] = g; lut[3 * i + 2] = b;
  }
  return lut;
})();

function b64ToBytes(b64) {
  const bin = atob(b64);
  const out = new Uint8Array(bin.length);
  for (let i = 0; i < bin.length; i++) out[i] = bin.charCodeAt(i);
  return out;
}

// ---------------------------------------------------------------------------------------------
// a small PNG decoder for 8/16-bit greyscale (browsers flatten 16-bit PNGs to 8 bits on canvases)

async function decodeGreyPng(bytes) {
  const dv = new DataView(bytes.buffer, bytes.byteOffset, bytes.byteLength);
  const sig = [137, 80, 78, 71, 13, 10, 26, 10];
  if (!sig.every((v, i) => bytes[i] === v)) throw new Error("not a PNG");
  let off = 8, width = 0, height = 0, depth = 0, colour = 0, interlace = 0;
  const idat = [];
  while (off + 8 <= bytes.length) {
    const len = dv.getUint32(off);
    const type = String.fromCharCode(bytes[off + 4], bytes[off + 5], bytes[off + 6], bytes[off + 7]);
    if (type === "IHDR") {
      width = dv.getUint32(off + 8); height = dv.getUint32(off + 12);
      depth = bytes[off + 16]; colour = bytes[off + 17]; interlace = bytes[off + 20];
    } else if (type === "IDAT") {
      idat.push(bytes.subarray(off + 8, off + 8 + len));
    } else if (type === "IEND") break;
    off += 12 + len;
  }
  if (colour !== 0 || interlace !== 0 || (depth !== 8 && depth !== 16)) {
    throw new Error(`unsupported PNG (colour type ${colour}, bit depth ${depth}, interlace ${interlace})`);
  }
  const stream = new Blob(idat).stream().pipeThrough(new DecompressionStream("deflate"));
  const raw = new Uint8Array(await new Response(stream).arrayBuffer());
  const bpp = depth / 8, stride = width * bpp;
  const out = new Uint16Array(width * height);
  let prev = new Uint8Array(stride), cur = new Uint8Array(stride), pos = 0;
  for (let y = 0; y < height; y++) {
    const filter = raw[pos++];
    for (let i = 0; i < stride; i++) {
      const a = i >= bpp ? cur[i - bpp] : 0, b = prev[i], c = i >= bpp ? prev[i - bpp] : 0;
      let x = raw[pos + i];
      if (filter === 1) x += a;
      else if (filter === 2) x += b;
      else if (filter === 3) x += (a + b) >> 1;
      else if (filter === 4) {
        const p = a + b - c, pa = Math.abs(p - a), pb = Math.abs(p - b), pc = Math.abs(p - c);
        x += pa <= pb && pa <= pc ? a : pb <= pc ? b : c;
      }
      cur[i] = x & 255;
    }
    pos += stride;
    const row = y * width;
    if (bpp === 2) for (let x = 0; x < width; x++) out[row + x] = (cur[2 * x] << 8) | cur[2 * x + 1];
    else for (let x = 0; x < width; x++) out[row + x] = cur[x];
    [prev, cur] = [cur, prev];
  }
  return { width, height, data: out };
}

// ---------------------------------------------------------------------------------------------
// rendering

function sizeCanvas(canvas, w, h) {
  canvas.width = w; canvas.height = h;
  return canvas.getContext("2d", { willReadFrequently: true });
}

async function bitmapFromBytes(bytes, type) {
  return createImageBitmap(new Blob([bytes], { type }));
}

function greyFromBitmap(bmp) {
  const c = document.createElement("canvas");
  const ctx = sizeCanvas(c, bmp.width, bmp.height);
  ctx.drawImage(bmp, 0, 0);
  const px = ctx.getImageData(0, 0, bmp.width, bmp.height).data;
  const out = new Uint8Array(bmp.width * bmp.height);
  for (let i = 0; i < out.length; i++) out[i] = px[4 * i];
  return out;
}

function drawInput(bmp) {
  const ctx = sizeCanvas($("c-input"), bmp.width, bmp.height);
  ctx.drawImage(bmp, 0, 0);
  return ctx.getImageData(0, 0, bmp.width, bmp.height);
}

function drawOverlay(inputPixels, mask, w, h) {
  const ctx = sizeCanvas($("c-overlay"), w, h);
  const img = new ImageData(new Uint8ClampedArray(inputPixels.data), w, h);
  const d = img.data;
  for (let i = 0; i < w * h; i++) {
    if (!mask[i]) continue;
    d[4 * i] = d[4 * i] * 0.45;
    d[4 * i + 1] = d[4 * i + 1] * 0.45 + 200 * 0.55;
    d[4 * i + 2] = d[4 * i + 2] * 0.45 + 255 * 0.55;
  }
  ctx.putImageData(img, 0, 0);
}

function drawColourMap(canvas, values, w, h, { lo, hi, invert = false, invalid = () => false }) {
  const ctx = sizeCanvas(canvas, w, h);
  const img = ctx.createImageData(w, h);
  const d = img.data, span = Math.max(hi - lo, 1e-9);
  for (let i = 0; i < w * h; i++) {
    d[4 * i + 3] = 255;
    const v = values[i];
    if (invalid(v)) continue; // black
    let t = (v - lo) / span;
    t = Math.min(1, Math.max(0, invert ? 1 - t : t));
    const k = 3 * Math.round(t * 255);
    d[4 * i] = TURBO[k]; d[4 * i + 1] = TURBO[k + 1]; d[4 * i + 2] = TURBO[k + 2];
  }
  ctx.putImageData(img, 0, 0);
}

function percentiles(values, skip, p0, p1) {
  const xs = [];
  const step = Math.max(1, Math.floor(values.length / 200000));
  for (let i = 0; i < values.length; i += step) if (!skip(values[i])) xs.push(values[i]);
  if (!xs.length) return [0, 1];
  xs.sort((a, b) => a - b);
  return [xs[Math.floor(p0 * (xs.length - 1))], xs[Math.floor(p1 * (xs.length - 1))]];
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

function addDownload(name, bytes, type) {
  const url = URL.createObjectURL(new Blob([bytes], { type }));
  state.urls.push(url);
  const li = document.createElement("li");
  const a = document.createElement("a");
  a.href = url; a.download = name; a.textContent = name;
  li.append(a);
  $("downloads").append(li);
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

async function run() {
  if (!state.image) return;
  document.body.dataset.state = "running";
  $("run").disabled = true;
  setStatus("Running…");
  state.urls.forEach(URL.revokeObjectURL);
  state.urls = [];
  $("downloads").replaceChildren();
  const hasDepth = !!state.depth;
  // what the model has (from /v1/info): a depth-only checkpoint has no mask, and a depth model's map is depth_map
  const mapName = state.depthKind === "depth" ? "depth_map" : "disparity";
  const outputs = (state.hasMask ? ["mask", "glass_prob"] : []).concat([mapName], hasDepth ? ["fused_depth"] : []);
  const form = new FormData();
  form.append("image", state.image, state.image.name || "image");
  if (hasDepth) {
    form.append("depth", state.depth, state.depth.name || "depth.png");
    form.append("depth_scale", $("depth-scale").value || "1000");
  }
  const intr = $("intrinsics").value.trim();
  if (intr) form.append("intrinsics", intr);
  form.append("outputs", outputs.join(","));
  const formats = { mask: "png1", glass_prob: "png8", [mapName]: "png8", fused_depth: "png16" };
  form.append("formats", outputs.map((o) => `${o}:${formats[o]}`).join(","));
  const t0 = performance.now();
  try {
    const resp = await fetch("/v1/predict", { method: "POST", body: form, headers: headers() });
    const doc = await resp.json();
    if (!resp.ok) {
      const e = doc.error || {};
      throw new Error(`${resp.status} ${e.code || ""}: ${e.message || "request failed"} (request ${e.request_id || "?"})`);
    }
    await render(doc, hasDepth, performance.now() - t0);
    document.body.dataset.state = "done";
    setStatus(`Done in ${(performance.now() - t0).toFixed(0)} ms (request ${doc.request_id}).`);
  } catch (err) {
    document.body.dataset.state = "error";
    // the previous run's pictures and figures must not stay on screen under this error
    $("results").hidden = true;
    $("details").hidden = true;
    $("downloads").replaceChildren();
    setStatus(String(err.message || err), true);
  } finally {
    $("run").disabled = false;
  }
}

async function render(doc, hasDepth, roundTripMs) {
  const { height: h, width: w } = doc.image;
  const out = doc.outputs;
  $("results").hidden = false;
  $("details").hidden = false;
  const inputBmp = await createImageBitmap(state.image, { imageOrientation: "from-image" });
  const inputPixels = drawInput(inputBmp);
  if (inputPixels.width !== w || inputPixels.height !== h) throw new Error("the output size differs from the input");
  const maskBytes = out.mask ? b64ToBytes(out.mask.data) : null;
  const mask = maskBytes ? greyFromBitmap(await bitmapFromBytes(maskBytes, "image/png")) : new Uint8Array(w * h);
  drawOverlay(inputPixels, mask, w, h);
  const mapName = out.disparity ? "disparity" : "depth_map";
  const dispBytes = b64ToBytes(out[mapName].data);
  const disp = greyFromBitmap(await bitmapFromBytes(dispBytes, "image/png"));
  // near is warm: disparity is larger when near, a depth map smaller
  drawColourMap($("c-disparity"), disp, w, h, { lo: 0, hi: 255, invert: mapName === "depth_map" });
  $("fig-depth").hidden = !hasDepth;
  let depthFacts = [];
  if (hasDepth) {
    const depthBytes = b64ToBytes(out.fused_depth.data);
    const mm = (await decodeGreyPng(depthBytes)).data;
    const invalid = (v) => v === 0;
    const [lo, hi] = percentiles(mm, invalid, 0.02, 0.98);
    drawColourMap($("c-depth"), mm, w, h, { lo, hi, invert: true, invalid });
    $("depth-caption").textContent = `fused depth ${(lo / 1000).toFixed(2)}–${(hi / 1000).toFixed(2)} m (near = warm, invalid = black)`;
    addDownload("fused_depth_mm.png", depthBytes, "image/png");
    const a = doc.alignment || {};
    const fu = doc.fusion;
    const fusionFacts = fu ? [["fusion", fu.mode], ["sensor kept", fu.kept], ["replaced by model", fu.replaced],
      ["filled by model", fu.filled], ["sensor dropped", fu.invalidated]] : [];
    depthFacts = (a.ok
      ? [["alignment", "ok"], ["scale", a.scale.toFixed(4)], ["shift", a.shift.toFixed(4)],
         ["points used", a.points_used], ["residual (1/m)", a.residual_rms.toFixed(4)]]
      : [["alignment", `refused: ${a.reason}`], ["points used", a.points_used]]).concat(fusionFacts);
  }
  const t = doc.timings_ms;
  fillTable($("timings"), [["decode", t.decode], ["queue", t.queue], ["compute", t.compute],
    ["postprocess", t.postprocess], ["encode", t.encode], ["total (server)", t.total],
    ["round trip (browser)", roundTripMs]].map(([k, v]) => [k, Number(v).toFixed(1)]));
  const glass = doc.glass_fraction === null ? "no glass head (depth-only model)" : `${(100 * doc.glass_fraction).toFixed(1)} %`;
  fillTable($("facts"), [["image", `${w} × ${h}`], ["glass", glass],
    ["batch size", doc.batch_size], ["model", doc.model], ...depthFacts]);
  if (maskBytes) {
    addDownload("mask.png", maskBytes, "image/png");
    addDownload("glass_prob.png", b64ToBytes(out.glass_prob.data), "image/png");
  }
  addDownload(`${mapName}.png`, dispBytes, "image/png");
  addDownload("response.json", JSON.stringify(doc), "application/json");
}

// ---------------------------------------------------------------------------------------------
// wiring

function setImage(file) {
  if (!file) return;
  state.image = file;
  $("image-name").textContent = `${file.name} (${(file.size / 1024).toFixed(0)} KiB)`;
  $("run").disabled = false;
  setStatus("Ready: press Run (add a 16-bit depth PNG first for fused depth).");
}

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
  } catch (err) {
    $("model").textContent = `model: unknown (${err})`;
  }
}

$("api-key").value = localStorage.getItem("silica-api-key") || "";
$("image").addEventListener("change", (e) => setImage(e.target.files[0]));
$("depth").addEventListener("change", (e) => { state.depth = e.target.files[0] || null; });
$("run").addEventListener("click", run);
$("api-key").addEventListener("change", loadInfo);
const drop = $("drop");
["dragenter", "dragover"].forEach((ev) => drop.addEventListener(ev, (e) => { e.preventDefault(); drop.classList.add("over"); }));
["dragleave", "drop"].forEach((ev) => drop.addEventListener(ev, (e) => { e.preventDefault(); drop.classList.remove("over"); }));
drop.addEventListener("drop", (e) => {
  const files = [...e.dataTransfer.files];
  const img = files.find((f) => /image\/(jpeg|png|webp)/.test(f.type) && f !== state.depth);
  if (img) setImage(img);
});
loadInfo();

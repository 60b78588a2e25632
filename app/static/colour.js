// Colour maps and colour bars. Depth uses Google's Turbo (polynomial approximation), near = warm: a value v
// on the scale [lo, hi] takes entry round(255 * (hi - v) / (hi - lo)) of the table (clamped); no reading is
// black. The page's browser test recomputes these colours from the service's arrays.

export const TURBO = (() => {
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

export function sizeCanvas(canvas, w, h) {
  if (canvas.width !== w) canvas.width = w;
  if (canvas.height !== h) canvas.height = h;
  return canvas.getContext("2d", { willReadFrequently: true });
}

/** The Turbo entry of v on [lo, hi]; nearIsWarm: small values red (depth), else large ones (disparity). */
export function turboIndex(v, lo, hi, nearIsWarm = true) {
  const t = (v - lo) / Math.max(hi - lo, 1e-9);
  const u = Math.min(1, Math.max(0, nearIsWarm ? 1 - t : t));
  return Math.round(u * 255);
}

/** Draws values (any typed array, NaN = no reading) on a canvas through Turbo. */
export function drawColourMap(canvas, values, w, h, { lo, hi, nearIsWarm = true }) {
  const ctx = sizeCanvas(canvas, w, h);
  const img = ctx.createImageData(w, h);
  const d = img.data, span = Math.max(hi - lo, 1e-9);
  for (let i = 0; i < w * h; i++) {
    d[4 * i + 3] = 255;
    const v = values[i];
    if (!(v === v)) continue; // NaN: black
    let t = (v - lo) / span;
    t = Math.min(1, Math.max(0, nearIsWarm ? 1 - t : t));
    const k = 3 * Math.round(t * 255);
    d[4 * i] = TURBO[k]; d[4 * i + 1] = TURBO[k + 1]; d[4 * i + 2] = TURBO[k + 2];
  }
  ctx.putImageData(img, 0, 0);
}

/** The p0 and p1 quantiles of the valid (non-NaN) values of one or more arrays, sampled. */
export function quantiles(arrays, p0, p1) {
  const xs = [];
  for (const values of arrays) {
    const step = Math.max(1, Math.floor(values.length / 150000));
    for (let i = 0; i < values.length; i += step) if (values[i] === values[i]) xs.push(values[i]);
  }
  if (!xs.length) return null;
  xs.sort((a, b) => a - b);
  return [xs[Math.floor(p0 * (xs.length - 1))], xs[Math.floor(p1 * (xs.length - 1))]];
}

/** A depth scale from data: the 2nd..98th percentiles, widened to at least 5 cm. */
export function depthScale(arrays) {
  const q = quantiles(arrays, 0.02, 0.98);
  if (!q) return { lo: 0, hi: 1 };
  let [lo, hi] = q;
  if (hi - lo < 0.05) { const m = (lo + hi) / 2; lo = m - 0.025; hi = m + 0.025; }
  return { lo: Math.max(0, lo), hi };
}

function niceStep(span, n) {
  const raw = span / n, mag = 10 ** Math.floor(Math.log10(raw)), f = raw / mag;
  return (f < 1.5 ? 1 : f < 3.5 ? 2 : f < 7.5 ? 5 : 10) * mag;
}

/** Fills a .colourbar element: a gradient canvas from lo (left) to hi (right) and tick labels with units. */
export function drawColourBar(el, { lo, hi, nearIsWarm = true, unit = "m", label = "", digits = null }) {
  const canvas = el.querySelector("canvas");
  const ctx = sizeCanvas(canvas, 256, 1);
  const img = ctx.createImageData(256, 1);
  for (let x = 0; x < 256; x++) {
    const k = 3 * turboIndex(lo + ((hi - lo) * x) / 255, lo, hi, nearIsWarm);
    img.data[4 * x] = TURBO[k]; img.data[4 * x + 1] = TURBO[k + 1]; img.data[4 * x + 2] = TURBO[k + 2];
    img.data[4 * x + 3] = 255;
  }
  ctx.putImageData(img, 0, 0);
  el.dataset.lo = String(lo); el.dataset.hi = String(hi); el.dataset.unit = unit;
  const ticks = el.querySelector(".ticks");
  const step = niceStep(hi - lo, 4);
  const dec = digits ?? Math.max(0, -Math.floor(Math.log10(step) + 1e-9));
  const labels = [];
  for (let v = Math.ceil(lo / step) * step; v <= hi + 1e-9; v += step) {
    const span = document.createElement("span");
    span.style.left = `${(100 * (v - lo)) / Math.max(hi - lo, 1e-9)}%`;
    span.textContent = v.toFixed(dec);
    labels.push(span);
  }
  ticks.replaceChildren(...labels);
  el.querySelector(".unit").textContent = label || unit;
}

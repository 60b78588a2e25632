// What fusion did to each pixel, worked out in the page from what it sent (the sensor depth) and what came
// back (the glass mask, the fused depth, the fusion mode). It is the service's own rule (docs/api.md,
// "fusion"; silica_core.maths.geometry): the pixels fusion writes are the mask's (replace), the mask's
// without a reading (fill), or the sensor's holes (no mask); a written pixel that had a reading was
// replaced (or dropped, where the model has no depth there), one that had none was filled. The page then
// checks its counts against the response's `fusion` counts and says so where they differ.

export const NONE = 0, KEPT = 1, REPLACED = 2, FILLED = 3, DROPPED = 4;

// the drawn colours: kept pixels show the photo in grey, the others one flat colour each
export const CLASS_COLOURS = { [REPLACED]: [255, 140, 0], [FILLED]: [30, 144, 255], [DROPPED]: [230, 0, 126] };
export const CLASS_NAMES = { [KEPT]: "kept", [REPLACED]: "replaced", [FILLED]: "filled", [DROPPED]: "invalidated" };

/** Uint8Array of classes per pixel and their counts ({kept, replaced, filled, invalidated}).
 *  sensor: Float32Array metres (NaN = no reading); fusedMm: Uint16Array (0 = no depth); mask: Uint16Array
 *  0/1 or null (a model without a glass head); mode: the response's fusion mode. */
export function classify(sensor, fusedMm, mask, mode) {
  const n = fusedMm.length;
  const cls = new Uint8Array(n);
  const counts = { kept: 0, replaced: 0, filled: 0, invalidated: 0 };
  const fill = mode === "fill";
  for (let i = 0; i < n; i++) {
    const had = sensor[i] === sensor[i] && sensor[i] > 0;
    const written = mask ? mask[i] !== 0 && !(fill && had) : !had;
    const got = fusedMm[i] !== 0;
    let c = NONE;
    if (!written) c = had ? KEPT : NONE;
    else if (had) c = got ? REPLACED : DROPPED;
    else if (got) c = FILLED;
    cls[i] = c;
    if (c !== NONE) counts[CLASS_NAMES[c]]++;
  }
  return { cls, counts };
}

/** Draws the classes: kept = the photo in grey (dimmed), replaced / filled / dropped = flat colours,
 *  neither a reading nor a depth = black. photo: the input's RGBA ImageData at the same size. */
export function drawClasses(ctx, cls, photo, w, h) {
  const img = ctx.createImageData(w, h);
  const d = img.data, p = photo.data;
  for (let i = 0; i < w * h; i++) {
    const c = cls[i];
    d[4 * i + 3] = 255;
    if (c === KEPT) {
      const g = Math.round(40 + 0.45 * (0.299 * p[4 * i] + 0.587 * p[4 * i + 1] + 0.114 * p[4 * i + 2]));
      d[4 * i] = g; d[4 * i + 1] = g; d[4 * i + 2] = g;
    } else if (c !== NONE) {
      const rgb = CLASS_COLOURS[c];
      d[4 * i] = rgb[0]; d[4 * i + 1] = rgb[1]; d[4 * i + 2] = rgb[2];
    }
  }
  ctx.putImageData(img, 0, 0);
}

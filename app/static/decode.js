// Decoders the page needs for exact values: greyscale PNGs at 1, 8 and 16 bits (a canvas flattens 16-bit
// PNGs to 8 bits and may colour-manage the rest) and NumPy .npy files. Inflate is the browser's own
// DecompressionStream; the PNG unfilter is written out here.

export function b64ToBytes(b64) {
  const bin = atob(b64);
  const out = new Uint8Array(bin.length);
  for (let i = 0; i < bin.length; i++) out[i] = bin.charCodeAt(i);
  return out;
}

const PNG_SIGNATURE = [137, 80, 78, 71, 13, 10, 26, 10];

export function isPng(bytes) {
  return bytes.length >= 8 && PNG_SIGNATURE.every((v, i) => bytes[i] === v);
}

/** The PNG's IHDR: {width, height, depth, colour, interlace} (null if the bytes are no PNG). */
export function pngHeader(bytes) {
  if (!isPng(bytes) || bytes.length < 29) return null;
  const dv = new DataView(bytes.buffer, bytes.byteOffset, bytes.byteLength);
  return { width: dv.getUint32(16), height: dv.getUint32(20), depth: bytes[24], colour: bytes[25], interlace: bytes[28] };
}

/** A greyscale PNG (colour type 0, bit depth 1, 2, 4, 8 or 16, not interlaced) -> {width, height, data}:
 *  data is a Uint16Array of the samples as stored (0/1 for a 1-bit mask, 0..65535 for 16 bits). */
export async function decodeGreyPng(bytes) {
  const head = pngHeader(bytes);
  if (!head) throw new Error("not a PNG");
  const { width, height, depth, colour, interlace } = head;
  if (colour !== 0 || interlace !== 0 || ![1, 2, 4, 8, 16].includes(depth)) {
    throw new Error(`unsupported PNG (colour type ${colour}, bit depth ${depth}, interlace ${interlace}): ` +
                    "depth must be a single-channel 16-bit PNG");
  }
  const dv = new DataView(bytes.buffer, bytes.byteOffset, bytes.byteLength);
  const idat = [];
  for (let off = 8; off + 8 <= bytes.length;) {
    const len = dv.getUint32(off);
    const type = String.fromCharCode(bytes[off + 4], bytes[off + 5], bytes[off + 6], bytes[off + 7]);
    if (type === "IDAT") idat.push(bytes.subarray(off + 8, off + 8 + len));
    else if (type === "IEND") break;
    off += 12 + len;
  }
  const stream = new Blob(idat).stream().pipeThrough(new DecompressionStream("deflate"));
  const raw = new Uint8Array(await new Response(stream).arrayBuffer());
  const bpp = Math.max(1, depth / 8); // bytes per pixel for the filters (1 below 8 bits)
  const stride = Math.ceil((width * depth) / 8);
  if (raw.length < height * (stride + 1)) throw new Error("truncated PNG");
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
    if (depth === 16) for (let x = 0; x < width; x++) out[row + x] = (cur[2 * x] << 8) | cur[2 * x + 1];
    else if (depth === 8) for (let x = 0; x < width; x++) out[row + x] = cur[x];
    else {
      const per = 8 / depth, top = (1 << depth) - 1;
      for (let x = 0; x < width; x++) {
        out[row + x] = (cur[(x / per) | 0] >> (8 - depth * (1 + (x % per)))) & top;
      }
    }
    [prev, cur] = [cur, prev];
  }
  return { width, height, data: out };
}

export function isNpy(bytes) {
  return bytes.length >= 10 && bytes[0] === 0x93 && String.fromCharCode(...bytes.subarray(1, 6)) === "NUMPY";
}

export function isZstd(bytes) {
  return bytes.length >= 4 && bytes[0] === 0x28 && bytes[1] === 0xb5 && bytes[2] === 0x2f && bytes[3] === 0xfd;
}

const NPY_TYPES = { u1: "getUint8", u2: "getUint16", u4: "getUint32", i1: "getInt8", i2: "getInt16", i4: "getInt32",
                    f2: "getFloat16", f4: "getFloat32", f8: "getFloat64" };

/** A 2-D .npy ([H, W] or [H, W, 1]; 8 to 32-bit integers or float16/32/64, either byte order, C or Fortran
 *  order: what the service reads) -> {width, height, dtype, data} with data a Float64Array of the values. */
export function decodeNpy(bytes) {
  if (!isNpy(bytes)) throw new Error("not a .npy file");
  const major = bytes[6];
  const dv = new DataView(bytes.buffer, bytes.byteOffset, bytes.byteLength);
  const hlen = major === 1 ? dv.getUint16(8, true) : dv.getUint32(8, true);
  const start = major === 1 ? 10 : 12;
  const header = new TextDecoder("latin1").decode(bytes.subarray(start, start + hlen));
  const descr = /'descr'\s*:\s*'([<>|=])([a-z])(\d+)'/.exec(header);
  const fortran = /'fortran_order'\s*:\s*(True|False)/.exec(header);
  const shape = /'shape'\s*:\s*\(([^)]*)\)/.exec(header);
  if (!descr || !fortran || !shape) throw new Error("malformed .npy header");
  const dims = shape[1].split(",").map((s) => s.trim()).filter(Boolean).map(Number);
  if (!(dims.length === 2 || (dims.length === 3 && dims[2] === 1))) {
    throw new Error(`.npy depth must be 2-D [H, W], got shape (${dims.join(", ")})`);
  }
  const dtype = descr[2] + descr[3], getter = NPY_TYPES[dtype], size = Number(descr[3]);
  if (!getter || !dv[getter]) throw new Error(`.npy dtype ${dtype} is not an 8 to 32-bit integer or a float`);
  const [height, width] = dims, n = width * height, off = start + hlen;
  if (bytes.length - off < n * size) throw new Error(".npy data is shorter than its header says");
  const data = new Float64Array(n);
  const little = descr[1] !== ">", f = fortran[1] === "True";
  for (let k = 0; k < n; k++) {
    const i = f ? (k % height) * width + Math.floor(k / height) : k; // Fortran order: column by column
    data[i] = dv[getter](off + k * size, little);
  }
  return { width, height, dtype, data };
}

// The point cloud as a binary little-endian PLY with colours, in the layout of the service's own writer
// (silica_core.maths.geometry.ply_bytes: float x, y, z in metres in the camera optical frame, uchar red,
// green, blue), every valid pixel of a depth map in row-major order, as backproject() orders them.

export function plyBytes(depthM, w, h, cam, photo) {
  let n = 0;
  for (let i = 0; i < w * h; i++) if (depthM[i] > 0) n++;
  const header = new TextEncoder().encode(["ply", "format binary_little_endian 1.0", `element vertex ${n}`,
    "property float x", "property float y", "property float z",
    "property uchar red", "property uchar green", "property uchar blue", "end_header", ""].join("\n"));
  const out = new Uint8Array(header.length + 15 * n);
  out.set(header);
  const dv = new DataView(out.buffer);
  const p = photo.data;
  let o = header.length;
  for (let v = 0; v < h; v++) {
    for (let u = 0; u < w; u++) {
      const i = v * w + u, z = depthM[i];
      if (!(z > 0)) continue;
      dv.setFloat32(o, ((u - cam.cx) * z) / cam.fx, true);
      dv.setFloat32(o + 4, ((v - cam.cy) * z) / cam.fy, true);
      dv.setFloat32(o + 8, z, true);
      out[o + 12] = p[4 * i]; out[o + 13] = p[4 * i + 1]; out[o + 14] = p[4 * i + 2];
      o += 15;
    }
  }
  return out;
}

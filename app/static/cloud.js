// The 3D view: the fused depth (and the sensor's, for comparison) back-projected with the intrinsics into
// point clouds, drawn with three.js (vendored, see vendor/README.md) and orbited with OrbitControls.
// Back-projection is the service's (silica_core.maths.geometry.backproject): x = (u - cx) z / fx,
// y = (v - cy) z / fy in the camera's optical frame (+x right, +y down, +z forward); three.js looks down -z
// with +y up, so points are drawn at (x, -y, -z). Every s-th row and column is drawn, s chosen so that a
// cloud has at most MAX_POINTS points (1280x720: every 2nd, 230,400 pixels; 640x480 is drawn whole): enough
// to see the glass. While the view moves (a drag, the wheel) only every other of those rows and columns is
// drawn, a quarter of the points, stored first: the view follows the pointer also under software GL, and
// the whole cloud is drawn again when it stops (bench/web_demo_3d.py measures both).
import * as THREE from "three";
import { OrbitControls } from "three/addons/OrbitControls.js";
import { CLASS_COLOURS, KEPT } from "./fusion.js";

export const MAX_POINTS = 310000;
const GLASS_TINT = [0, 200, 255];
const SENSOR_FLAT = [255, 214, 0]; // the sensor's cloud beside the fused one

export function strideFor(w, h, maxPoints = MAX_POINTS) {
  if (!(maxPoints > 0)) maxPoints = MAX_POINTS;
  return Math.max(1, Math.ceil(Math.sqrt((w * h) / maxPoints)));
}

function buildCloud(depth, f) {
  // depth: metres per pixel (NaN / 0 = none) -> positions and three colourings of the drawn pixels
  const { w, h, cam, photo, mask, cls, stride } = f;
  const most = Math.ceil(w / stride) * Math.ceil(h / stride);
  const pos = new Float32Array(3 * most);
  const cols = { photo: new Uint8Array(3 * most), fusion: new Uint8Array(3 * most), flat: new Uint8Array(3 * most) };
  const p = photo.data;
  let n = 0, coarse = 0;
  // pass 0: the pixels on every other row and column of the grid (drawn alone while moving); pass 1: the rest
  for (let pass = 0; pass < 2; pass++) {
    for (let v = 0; v < h; v += stride) {
      for (let u = 0; u < w; u += stride) {
        if (((v / stride) % 2 === 0 && (u / stride) % 2 === 0) !== (pass === 0)) continue;
        const i = v * w + u, z = depth[i];
        if (!(z > 0)) continue;
        const o = 3 * n++;
        pos[o] = ((u - cam.cx) * z) / cam.fx; pos[o + 1] = -((v - cam.cy) * z) / cam.fy; pos[o + 2] = -z;
        const rgb = [p[4 * i], p[4 * i + 1], p[4 * i + 2]];
        const cc = cls && cls[i] !== KEPT ? CLASS_COLOURS[cls[i]] : null;
        const glass = mask && mask[i];
        for (let k = 0; k < 3; k++) {
          cols.photo[o + k] = glass ? Math.round(0.45 * rgb[k] + 0.55 * GLASS_TINT[k]) : rgb[k];
          cols.fusion[o + k] = cc ? cc[k] : rgb[k];
          cols.flat[o + k] = SENSOR_FLAT[k];
        }
      }
    }
    if (pass === 0) coarse = n;
  }
  const geo = new THREE.BufferGeometry();
  geo.setAttribute("position", new THREE.BufferAttribute(pos.subarray(0, 3 * n), 3));
  const attrs = {};
  for (const [name, c] of Object.entries(cols)) attrs[name] = new THREE.BufferAttribute(c.subarray(0, 3 * n), 3, true);
  return { geo, cols: attrs, count: n, coarse };
}

export class CloudView {
  /** maxPoints: the most points a cloud may have (the page's ?max_points=N, for a slow machine or a test). */
  constructor(canvas, { maxPoints = MAX_POINTS } = {}) {
    this.canvas = canvas;
    this.maxPoints = maxPoints;
    THREE.ColorManagement.enabled = false; // the photo's colours as they are, no sRGB round trip
    this.renderer = new THREE.WebGLRenderer({ canvas, antialias: false, preserveDrawingBuffer: true });
    this.renderer.outputColorSpace = THREE.LinearSRGBColorSpace;
    this.renderer.setPixelRatio(1);
    this.renderer.setClearColor(0x101418, 1);
    this.scene = new THREE.Scene();
    this.camera = new THREE.PerspectiveCamera(45, 16 / 9, 0.01, 200);
    this.controls = new OrbitControls(this.camera, canvas);
    this.controls.addEventListener("change", () => this.render());
    this.controls.addEventListener("start", () => { this.moving = true; });
    this.controls.addEventListener("end", () => { this.moving = false; this.render(); });
    this.material = new THREE.PointsMaterial({ size: 2, sizeAttenuation: false, vertexColors: true });
    this.sensorMaterial = this.material.clone();
    this.frames = 0;
    new ResizeObserver(() => this.resize()).observe(canvas);
  }

  /** A new frame: f = {w, h, cam, fusedM, sensorM, photo, mask, cls, key} (key: what the photo was made from). */
  setFrame(f) {
    // the same photo again (e.g. the other fusion mode): the viewer stays where the user orbited it
    const same = this.size && this.size[0] === f.w && this.size[1] === f.h && this.cam &&
      ["fx", "fy", "cx", "cy"].every((k) => this.cam[k] === f.cam[k]) && this.key === f.key;
    this.key = f.key;
    this.clear();
    const stride = strideFor(f.w, f.h, this.maxPoints);
    const g = { ...f, stride };
    this.fused = buildCloud(f.fusedM, g);
    this.sensor = f.sensorM ? buildCloud(f.sensorM, g) : null;
    this.fusedPoints = new THREE.Points(this.fused.geo, this.material);
    this.scene.add(this.fusedPoints);
    if (this.sensor) {
      this.sensorPoints = new THREE.Points(this.sensor.geo, this.sensorMaterial);
      this.scene.add(this.sensorPoints);
    }
    this.stride = stride;
    this.cam = f.cam; this.size = [f.w, f.h];
    // orbit about the median depth straight ahead
    const zs = [];
    const arr = this.fused.geo.getAttribute("position").array;
    for (let i = 2; i < arr.length; i += 3 * 97) zs.push(-arr[i]);
    zs.sort((a, b) => a - b);
    this.pivot = zs.length ? zs[zs.length >> 1] : 1;
    if (same) this.resize();
    else this.view("oblique");
  }

  clear() {
    for (const pts of [this.fusedPoints, this.sensorPoints]) {
      if (pts) { this.scene.remove(pts); pts.geometry.dispose(); }
    }
    this.fusedPoints = this.sensorPoints = null;
  }

  /** which: "fused" | "sensor" | "both"; colour: "photo" | "fusion"; size in pixels. */
  show({ which, colour, size }) {
    if (!this.fused) return;
    const both = which === "both";
    this.fusedPoints.visible = which !== "sensor";
    this.fused.geo.setAttribute("color", this.fused.cols[colour]);
    if (this.sensorPoints) {
      this.sensorPoints.visible = which !== "fused";
      this.sensor.geo.setAttribute("color", this.sensor.cols[both ? "flat" : "photo"]);
    }
    this.material.size = size; this.sensorMaterial.size = size;
    this.which = which;
    this.render();
  }

  /** "camera": from the camera's own viewpoint (looks like the photo); "oblique": from above and to the left. */
  view(kind) {
    const target = new THREE.Vector3(0, 0, -this.pivot);
    const h = this.size[1];
    this.camera.fov = (2 * Math.atan(h / (2 * this.cam.fy)) * 180) / Math.PI * 1.1;
    if (kind === "camera") {
      this.camera.position.set(0, 0, 0);
    } else {
      const yaw = (-35 * Math.PI) / 180, pitch = (25 * Math.PI) / 180, r = this.pivot;
      this.camera.position.set(r * Math.sin(yaw) * Math.cos(pitch), r * Math.sin(pitch), -this.pivot + r * Math.cos(yaw) * Math.cos(pitch));
    }
    this.controls.target.copy(target);
    this.camera.up.set(0, 1, 0);
    this.camera.lookAt(target);
    this.controls.update();
    this.resize(); // also renders
  }

  resize() {
    const { clientWidth: cw, clientHeight: ch } = this.canvas;
    if (!cw || !ch) return;
    this.renderer.setSize(cw, ch, false);
    this.camera.aspect = cw / ch;
    this.camera.updateProjectionMatrix();
    this.render();
  }

  /** Milliseconds per frame of n frames orbiting the pivot, each waited for (a one-pixel read back), as the
   *  median; the view is put back after (bench/web_demo_3d.py). */
  timeFrames(n = 20, { moving = false } = {}) {
    this.moving = moving;
    const gl = this.renderer.getContext(), px = new Uint8Array(4), times = [];
    const start = this.camera.position.clone(), target = this.controls.target.clone();
    const r = start.clone().sub(target);
    for (let k = 0; k < n; k++) {
      const a = (2 * Math.PI * (k + 1)) / n;
      this.camera.position.set(target.x + r.x * Math.cos(a) - r.z * Math.sin(a), start.y, target.z + r.x * Math.sin(a) + r.z * Math.cos(a));
      this.camera.lookAt(target);
      const t0 = performance.now();
      for (const c of [this.fused, this.sensor]) if (c) c.geo.setDrawRange(0, this.moving ? c.coarse : c.count);
      this.renderer.render(this.scene, this.camera);
      gl.readPixels(0, 0, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, px);
      times.push(performance.now() - t0);
    }
    this.camera.position.copy(start);
    this.camera.lookAt(target);
    this.moving = false;
    this.render();
    times.sort((a, b) => a - b);
    return { median_ms: times[n >> 1], min_ms: times[0], max_ms: times[n - 1], frames: n };
  }

  render() {
    if (!this.fused) return;
    for (const c of [this.fused, this.sensor]) if (c) c.geo.setDrawRange(0, this.moving ? c.coarse : c.count);
    this.renderer.render(this.scene, this.camera);
    this.frames++;
    const c = this.canvas.dataset;
    c.frames = String(this.frames);
    c.stride = String(this.stride);
    c.points = String(this.fused.count);
    c.sensorPoints = String(this.sensor ? this.sensor.count : 0);
    c.drawn = String(this.moving ? this.fused.coarse : this.fused.count);
    c.state = "drawn";
  }
}

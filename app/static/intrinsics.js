// Camera intrinsics from what people have at hand: "fx,fy,cx,cy", or a pasted ROS CameraInfo as YAML
// (`ros2 topic echo --once .../camera_info`, `rostopic echo`, camera_calibration's ost.yaml) or JSON
// (rosbridge, Foxglove), or a flat fx/fy/cx/cy (or ppx/ppy) mapping such as a RealSense or ClearGrasp file.
import yaml from "js-yaml";

const NUM = String.raw`[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?`;
const SEP = String.raw`\s*[,\s]\s*`; // "921,921,642,359" or "921 921 642 359"
const FOUR = new RegExp(String.raw`^\s*(${NUM})${SEP}(${NUM})${SEP}(${NUM})${SEP}(${NUM})\s*$`);

function numbers(v, n) {
  if (Array.isArray(v) && v.length === n && v.every((x) => typeof x === "number" && Number.isFinite(x))) return v;
  return null;
}

function pick(obj, names) {
  for (const k of names) if (obj && Object.prototype.hasOwnProperty.call(obj, k)) return obj[k];
  return undefined;
}

// the first mapping, depth first, that holds a camera matrix or flat intrinsics
function findCamera(obj, depth = 0) {
  if (!obj || typeof obj !== "object" || depth > 6) return null;
  const k = numbers(pick(obj, ["k", "K"]), 9) ?? numbers(pick(obj.camera_matrix, ["data"]), 9);
  const p = numbers(pick(obj, ["p", "P"]), 12) ?? numbers(pick(obj.projection_matrix, ["data"]), 12);
  const flat = ["fx", "fy"].every((n) => typeof obj[n] === "number") &&
    typeof pick(obj, ["cx", "ppx"]) === "number" && typeof pick(obj, ["cy", "ppy"]) === "number";
  if (k || p || flat) {
    const width = pick(obj, ["width", "image_width", "xres"]), height = pick(obj, ["height", "image_height", "yres"]);
    const size = typeof width === "number" && typeof height === "number" && width > 0 && height > 0 ? [width, height] : null;
    if (k && k.some((x) => x !== 0)) return { fx: k[0], fy: k[4], cx: k[2], cy: k[5], size, from: "CameraInfo k" };
    if (p && p.some((x) => x !== 0)) return { fx: p[0], fy: p[5], cx: p[2], cy: p[6], size, from: "CameraInfo p" };
    if (flat) {
      return { fx: obj.fx, fy: obj.fy, cx: pick(obj, ["cx", "ppx"]), cy: pick(obj, ["cy", "ppy"]), size, from: "fx, fy, cx, cy" };
    }
    throw new Error("the camera matrix is all zeros: the camera is not calibrated");
  }
  for (const v of Object.values(obj)) {
    const found = findCamera(v, depth + 1);
    if (found) return found;
  }
  return null;
}

/** text -> null (empty) or {fx, fy, cx, cy, from, note}; throws Error with a message a person can act on.
 *  imageSize [w, h] (optional): a CameraInfo for another size of the same camera is scaled to it; one for
 *  another aspect ratio is refused. */
export function parseIntrinsics(text, imageSize = null) {
  const t = (text || "").trim();
  if (!t) return null;
  let cam;
  const four = FOUR.exec(t);
  if (four) {
    cam = { fx: +four[1], fy: +four[2], cx: +four[3], cy: +four[4], size: null, from: "fx,fy,cx,cy" };
  } else {
    let doc;
    try {
      // JSON is YAML too; `ros2 topic echo` ends each message with "---": the first message is read
      doc = yaml.loadAll(t).find((d) => d !== null && d !== undefined);
    } catch (err) {
      throw new Error(`intrinsics: neither fx,fy,cx,cy nor YAML/JSON (${String(err.reason || err.message).split("\n")[0]})`);
    }
    cam = findCamera(doc);
    if (!cam) throw new Error("intrinsics: no camera matrix (k / K / camera_matrix) and no fx, fy, cx, cy found");
  }
  let note = "";
  if (cam.size && imageSize && (cam.size[0] !== imageSize[0] || cam.size[1] !== imageSize[1])) {
    const sx = imageSize[0] / cam.size[0], sy = imageSize[1] / cam.size[1];
    if (Math.abs(sx - sy) * Math.max(...cam.size) > 1) {
      throw new Error(`intrinsics are for ${cam.size[0]}x${cam.size[1]}, the photo is ${imageSize[0]}x${imageSize[1]} ` +
                      "(another aspect ratio: a crop, not a resize)");
    }
    cam = { ...cam, fx: cam.fx * sx, fy: cam.fy * sy, cx: cam.cx * sx, cy: cam.cy * sy };
    note = `scaled from ${cam.size[0]}x${cam.size[1]} to the photo's ${imageSize[0]}x${imageSize[1]}`;
  }
  if (!(cam.fx > 0 && cam.fy > 0) || ![cam.cx, cam.cy].every(Number.isFinite)) {
    throw new Error("intrinsics: fx and fy must be positive numbers");
  }
  return { fx: cam.fx, fy: cam.fy, cx: cam.cx, cy: cam.cy, from: cam.from, note };
}

/** The service's form field: "fx,fy,cx,cy" with enough digits. */
export function intrinsicsField(cam) {
  return [cam.fx, cam.fy, cam.cx, cam.cy].map((v) => String(+v.toPrecision(10))).join(",");
}

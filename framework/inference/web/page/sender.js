// Joining a call from the page (issue 30): the page's own camera -> MediaPipe's Face Landmarker
// for the web (@mediapipe/tasks-vision, vendored; the same face_landmarker.task the framework
// ships, served by the server) -> the head pose and the code of the participant's own avatar
// (pose.js: plugins/pose/landmark.py's numbers; or the 52 blendshape scores for a
// data.codes=blendshapes avatar), normalised by the avatar's statistics -> the MACed code
// packet (framework/inference/web/packets.py) over the relay's data channel.
//
// The participant proves who it is with the Ed25519 key that signed its package, which the
// user hands the page (a PKCS#8 PEM file: task=export's export.signing_key); the key stays in
// the page (WebCrypto, not extractable), as the Python sender's stays in its process.
"use strict";

const query = new URL(import.meta.url).search;
const {landmarkPose, axisAngle} = await import("./pose.js" + query);
const {hex} = await import("./package.js" + query);
const {HEAD, TAG, canonicalGrant, gatheredOffer} = await import("./codes.js" + query);

const MAGIC = 82, VERSION = 1;
const enc = new TextEncoder();

function floatToHalf(value) {  // number -> IEEE binary16 bits, round to nearest even
  const f32 = new Float32Array([value]), u = new Uint32Array(f32.buffer)[0];
  const sign = (u >>> 16) & 0x8000, e = (u >>> 23) & 0xff, m = u & 0x7fffff;
  if (e === 0xff) return sign | 0x7c00 | (m ? 0x200 : 0);
  const exp = e - 127 + 15;
  if (exp >= 0x1f) return sign | 0x7c00;
  if (exp <= 0) {
    if (exp < -10) return sign;
    const mant = (m | 0x800000) >>> 0, shift = 14 - exp;
    let half = mant >>> shift;
    const rest = mant & ((1 << shift) - 1), mid = 1 << (shift - 1);
    if (rest > mid || (rest === mid && (half & 1))) half++;
    return sign | half;
  }
  let half = sign | (exp << 10) | (m >>> 13);
  const rest = m & 0x1fff;
  if (rest > 0x1000 || (rest === 0x1000 && (half & 1))) half++;
  return half;
}

// A PKCS#8 PEM Ed25519 private key (what export.signing_key holds) as a signing CryptoKey
export async function importOwnerKey(pem) {
  const body = pem.replace(/-----[A-Z ]+-----/g, "").replace(/\s+/g, "");
  let der;
  try { der = Uint8Array.from(atob(body), c => c.charCodeAt(0)); } catch (err) {
    throw new Error("the key file is not a PEM private key");
  }
  try {
    return await crypto.subtle.importKey("pkcs8", der, {name: "Ed25519"}, false, ["sign"]);
  } catch (err) {
    throw new Error("the key file is not an Ed25519 private key (task=export's export.signing_key)");
  }
}

// The face model and statistics of the participant's own package, in the shapes pose.js takes
function faceOf(pkg) {
  const a = pkg.arrays, files = pkg.manifest.files;
  const points = (data, count) => Array.from({length: count}, (_, i) =>
    Array.from(data.subarray(3 * i, 3 * i + 3)));
  const layers = name => {  // [K][L][3]
    const [k, l] = files[name].shape;
    return Array.from({length: k}, (_, i) => points(a[name].subarray(i * l * 3), l));
  };
  return {mean: points(a.face_mean, files.face_mean.shape[0]),
          expressionBasis: layers("face_expression_basis"),
          identityBasis: files.face_identity_basis ? layers("face_identity_basis") : [],
          identity: a.face_identity ? Array.from(a.face_identity) : [],
          stable: Array.from(a.face_stable, Math.round)};
}

// K [3][3] of the camera's frames: the configured pinhole, or from the field of view
// (cameras.intrinsics_from_fov)
export function cameraMatrix(pose, width, height) {
  if (pose.intrinsics) {
    const [fx, fy, cx, cy] = pose.intrinsics;
    return [[fx, 0, cx], [0, fy, cy], [0, 0, 1]];
  }
  const f = 0.5 * width / Math.tan(pose.fov_deg * Math.PI / 360);
  return [[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]];
}

export class Sender {
  // name: who this page joins as; pkg: their own package (verified); key: importOwnerKey's;
  // pose: the server's pose.* (fov_deg, intrinsics, expression_ridge); roster: name -> key
  constructor(name, pkg, key, call, pose, roster) {
    this.name = name; this.pkg = pkg; this.key = key; this.call = call; this.pose = pose;
    this.roster = roster; this.face = faceOf(pkg); this.frame = 0;
    this.blendshapes = pkg.manifest.avatar.code_source === "blendshapes";
    this.mean = pkg.manifest.avatar.expression_mean; this.std = pkg.manifest.avatar.expression_std;
    this.stats = {sent: 0, bytes: 0, noFace: 0, landmarkerMs: [], poseMs: []};
  }

  // The relay's challenge signed with the owner's key, a fresh call key and its grant, the
  // channel opened: after this, send() reaches every other participant
  async join(base) {
    const post = async (path, body) => {
      let r;
      try {
        r = await fetch(base + path + query, {method: "POST", body: JSON.stringify(body),
                                              headers: {"Content-Type": "application/json"}});
      } catch (err) { throw new Error("the relay is unreachable (the server stopped?)"); }
      if (!r.ok) throw new Error("the relay refused to join: " + (await r.text()).trim());
      return r.json();
    };
    const sign = async bytes => hex(new Uint8Array(await crypto.subtle.sign({name: "Ed25519"}, this.key, bytes)));
    const callKey = crypto.getRandomValues(new Uint8Array(32));
    this.mac = await crypto.subtle.importKey("raw", callKey, {name: "HMAC", hash: "SHA-256"}, false, ["sign"]);
    const digest = hex(new Uint8Array(await crypto.subtle.digest("SHA-256", callKey)));
    const grant = await sign(enc.encode(canonicalGrant(this.call, this.name, digest)));
    const pc = this.pc = new RTCPeerConnection();
    const channel = this.channel = pc.createDataChannel("codes");
    const opened = new Promise(resolve => { channel.onopen = resolve; });
    await gatheredOffer(pc);
    const {nonce} = await post("join/challenge", {participant: this.name});
    const proof = await sign(enc.encode(JSON.stringify({call: this.call, join_nonce: nonce,
                                                        participant: this.name})));
    const answer = await post("join", {participant: this.name, sdp: pc.localDescription.sdp,
                                       nonce, proof, call_key: hex(callKey), grant});
    this.slot = answer.slot;
    await pc.setRemoteDescription({type: "answer", sdp: answer.sdp});
    await opened;
  }

  // One frame's estimate: {pose [6] (axis-angle, metres), code [C] normalised} or null (no
  // face): the live path's LiveStream.estimate, in the page
  estimate(result, width, height) {
    const faces = result.faceLandmarks || [];
    if (!faces.length) { this.stats.noFace++; return null; }
    const landmarks = faces[0].map(p => [p.x * width, p.y * height]);
    if (landmarks.length !== this.face.mean.length)
      throw new Error(`the landmarker gives ${landmarks.length} points; this avatar's face ` +
                      `model has ${this.face.mean.length}`);
    const t0 = performance.now();
    const K = cameraMatrix(this.pose, width, height);
    const fit = landmarkPose(this.face, landmarks, K, this.pose.expression_ridge);
    let raw = fit.code;
    if (this.blendshapes) {
      const scores = (result.faceBlendshapes || [])[0];
      if (!scores) return null;
      raw = scores.categories.map(c => c.score);
    }
    this.stats.poseMs.push(performance.now() - t0);
    const code = raw.map((v, i) => (v - this.mean[i]) / this.std[i]);
    if (![...code, ...fit.t, ...fit.rvec].every(Number.isFinite)) return null;
    return {pose: [...axisAngle(fit.R), ...fit.t], code, landmarks, K};
  }

  // The packet of one frame (packets.encode), sent; its size in bytes
  async send(timeMs, pose, code) {
    const body = new Uint8Array(HEAD + 2 * code.length), view = new DataView(body.buffer);
    body[0] = MAGIC; body[1] = VERSION; body[2] = this.slot; body[3] = code.length;
    view.setUint32(4, this.frame++, true);
    view.setFloat64(8, timeMs, true);
    pose.forEach((v, i) => view.setFloat32(16 + 4 * i, v, true));
    code.forEach((v, i) => view.setUint16(HEAD + 2 * i, floatToHalf(v), true));
    const call = enc.encode(this.call), input = new Uint8Array(call.length + 1 + body.length);
    input.set(call); input.set(body, call.length + 1);
    const tag = new Uint8Array(await crypto.subtle.sign("HMAC", this.mac, input)).subarray(0, TAG);
    const packet = new Uint8Array(body.length + TAG);
    packet.set(body); packet.set(tag, body.length);
    this.channel.send(packet);
    this.stats.sent++; this.stats.bytes += packet.length;
    return packet.length;
  }
}

// MediaPipe's Face Landmarker in VIDEO mode on the CPU (WASM), from the vendored files and
// the server's face_landmarker.task
export async function startLandmarker() {
  const vision = await import("./vendor/vision_bundle.mjs" + query);
  const base = new URL("./vendor/", import.meta.url).href;
  const fileset = {wasmLoaderPath: base + "vision_wasm_internal.js" + query,
                   wasmBinaryPath: base + "vision_wasm_internal.wasm" + query};
  return vision.FaceLandmarker.createFromOptions(fileset, {
    baseOptions: {modelAssetPath: new URL("./model/face_landmarker.task" + query, import.meta.url).href,
                  delegate: "CPU"},
    runningMode: "VIDEO", numFaces: 1, outputFaceBlendshapes: true});
}

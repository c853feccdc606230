// The receiver's renderer: a web avatar package (framework/inference/web/package.py) ray-marched
// in a WebGL2 fragment shader with framework/kernels/march.py's rule, one fragment per ray:
// clip to the occupied box, fixed steps kept where the midpoint's occupancy cell is occupied
// (an empty cell skipped in one step, the kernel's DDA),
// the frame's warp grid (trilinear on the warp lattice's vertices), the baked grid's
// trilinear lookup (sigma = exp(min(raw, 15))), front-to-back compositing with early
// termination, then deferred shading: the colour head once per ray on the composited features.
// The per-frame warp table is the deformer (dq_grid) evaluated here on the frame's code.
"use strict";

const TEX_W = 2048;  // width of the 2-D row textures (a table row r is texel r, row-major)

// ------------------------------------------------------------------ package, verified

function hex(buffer) {
  return Array.from(new Uint8Array(buffer), b => b.toString(16).padStart(2, "0")).join("");
}

const VIEWS = {uint8: Uint8Array, uint16: Uint16Array, float16: Uint16Array,
               float32: Float32Array};

export function halfToFloat(h) {  // IEEE binary16 bits -> number
  const e = (h >> 10) & 31, f = h & 1023, sign = h & 0x8000 ? -1 : 1;
  if (e === 0) return sign * f * 2 ** -24;
  if (e === 31) return f ? NaN : sign * Infinity;
  return sign * (1 + f / 1024) * 2 ** (e - 15);
}

function cellBit(bits, c) { return (bits[c >> 3] >> (c & 7)) & 1; }

// The sorted vertex ids of the cells set in a res^3 bit mask (grid.cell_vertices)
export function cellVertices(bits, res) {
  const n = res + 1, mark = new Uint8Array(n * n * n);
  for (let c = 0; c < res * res * res; c++) {
    if (!cellBit(bits, c)) continue;
    const i = Math.floor(c / (res * res)), j = Math.floor(c / res) % res, k = c % res;
    for (let o = 0; o < 8; o++)
      mark[((i + (o >> 2)) * n + j + ((o >> 1) & 1)) * n + k + (o & 1)] = 1;
  }
  let count = 0;
  for (let v = 0; v < mark.length; v++) count += mark[v];
  const out = new Uint32Array(count);
  for (let v = 0, r = 0; v < mark.length; v++) if (mark[v]) out[r++] = v;
  return out;
}

// The package at base/: the manifest, then every file it lists, each checked against its
// size and SHA-256 (``query``: the page's, on every request); returns {manifest,
// manifestBytes, arrays} or throws a one-line reason.
export async function loadPackage(base, query) {
  const get = async name => {
    const r = await fetch(base + name + query);
    if (!r.ok) throw new Error(`package file ${name}: HTTP ${r.status}`);
    return new Uint8Array(await r.arrayBuffer());
  };
  const manifestBytes = await get("manifest.json");
  const manifest = JSON.parse(new TextDecoder().decode(manifestBytes));
  if (manifest.format !== "roundtable-web-avatar")
    throw new Error(`not a Roundtable web avatar package (format ${manifest.format})`);
  if (manifest.version !== 1)
    throw new Error(`package version ${manifest.version}; this page reads version 1`);
  const arrays = {};
  for (const [name, entry] of Object.entries(manifest.files)) {
    if (!/^[a-z0-9_]{1,48}$/.test(name)) throw new Error(`package file name ${name} refused`);
    const View = VIEWS[entry.dtype];
    if (!View) throw new Error(`package file ${name}: dtype ${entry.dtype} refused`);
    const bytes = await get(name + ".bin");
    const count = entry.shape.reduce((a, b) => a * b, 1);
    if (bytes.byteLength !== entry.bytes || count * View.BYTES_PER_ELEMENT !== entry.bytes)
      throw new Error(`package file ${name}.bin has ${bytes.byteLength} bytes, the manifest ` +
                      `says ${entry.bytes}`);
    if (hex(await crypto.subtle.digest("SHA-256", bytes)) !== entry.sha256)
      throw new Error(`package file ${name}.bin does not match its SHA-256 (damaged or replaced)`);
    arrays[name] = new View(bytes.buffer, bytes.byteOffset, count);
  }
  manifest.signature = await verifySignature(manifest, manifestBytes, get);
  arrays.baked_vertices = cellVertices(arrays.baked_cells, manifest.baked.res);
  if (arrays.baked_vertices.length !== manifest.baked.rows - 1)
    throw new Error(`baked_cells stores ${arrays.baked_vertices.length} vertices, the tables ` +
                    `have ${manifest.baked.rows - 1} rows`);
  const occ = new Uint8Array(manifest.occupancy.res ** 3);
  for (let c = 0; c < occ.length; c++) occ[c] = cellBit(arrays.occupancy, c);
  arrays.occupied = occ;
  if (manifest.deformer !== null) {
    arrays.warp_vertices = cellVertices(arrays.warp_cells, manifest.warp.res);
    arrays.warp_weights = Float32Array.from(arrays.warp_weights, halfToFloat);
    for (const s of arrays.warp_slots)
      if (s >= manifest.deformer.nodes) throw new Error("warp_slots names a node outside the deformer");
  }
  return {manifest, manifestBytes, arrays};
}

// The owner's Ed25519 signature of the manifest's bytes (provenance.py): "verified", or
// "unsigned" when the package has neither a consent record nor a signature; throws otherwise
async function verifySignature(manifest, manifestBytes, get) {
  const record = manifest.consent;
  let signature = null;
  try { signature = await get("manifest.sig"); } catch (err) { signature = null; }
  if (!record && !signature) return "unsigned";
  if (!record || !signature) throw new Error("the package's consent record or signature is missing");
  const raw = Uint8Array.from(record.public_key.match(/../g) || [], h => parseInt(h, 16));
  const key = await crypto.subtle.importKey("raw", raw, {name: "Ed25519"}, false, ["verify"]);
  if (!await crypto.subtle.verify({name: "Ed25519"}, key, signature, manifestBytes))
    throw new Error(`the package's signature does not verify with the key of ${record.who} ` +
                    "(forged or altered)");
  return "verified";
}

// ------------------------------------------------------------------ the deformer, per frame

function quatMul(a, b) {
  return [a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
          a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
          a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
          a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0]];
}

function quatRotate(q, v) {  // v + 2 (w (u x v) + u x (u x v)), u = q's vector part
  const u = [q[1], q[2], q[3]];
  const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2],
                           a[0] * b[1] - a[1] * b[0]];
  const uv = cross(u, v), uuv = cross(u, uv);
  return [0, 1, 2].map(i => v[i] + 2 * (q[0] * uv[i] + uuv[i]));
}

function dense(weights, offset, inDim, outDim, x, relu) {  // W [out, in] row-major, then b
  const y = new Float64Array(outDim);
  for (let o = 0; o < outDim; o++) {
    let s = weights[offset + outDim * inDim + o];
    for (let i = 0; i < inDim; i++) s += weights[offset + o * inDim + i] * x[i];
    y[o] = relu ? Math.max(s, 0) : s;
  }
  return y;
}

// dq_grid's node transforms for one code: unit dual quaternions [A][8]
function nodeTransforms(m, a, code) {
  const d = m.deformer, W = d.width, C = m.avatar.code_dim;
  const out = [];
  for (let n = 0; n < d.nodes; n++) {
    let h = new Float64Array(W);
    for (let w = 0; w < W; w++) {
      let s = a.deform_pos[n * W + w];
      if (a.deform_code) for (let c = 0; c < C; c++) s += a.deform_code[w * C + c] * code[c];
      h[w] = Math.max(s, 0);
    }
    let off = 0;
    for (let l = 0; l < d.trunk_layers; l++) {
      h = dense(a.deform_net, off, W, W, h, true);
      off += W * W + W;
    }
    const o = dense(a.deform_net, off, W, d.out_dim, h, false);
    let q;
    if (d.rotation === "axis_angle") {
      const theta = Math.hypot(o[0], o[1], o[2]);
      const k = theta > 0 ? Math.sin(theta / 2) / theta : 0.5;
      q = [Math.cos(theta / 2), o[0] * k, o[1] * k, o[2] * k];
    } else {
      const r = [o[0] + 1, o[1], o[2], o[3]], len = Math.max(Math.hypot(...r), 1e-12);
      q = r.map(v => v / len);
    }
    const g = [0, 1, 2].map(i => a.deform_nodes[n * 3 + i]);
    const rg = quatRotate(q, g);
    const t = [0, 1, 2].map(i => o[d.out_dim - 3 + i] * d.scale + g[i] - rg[i]);
    const dual = quatMul([0, t[0], t[1], t[2]], q).map(v => 0.5 * v);
    out.push([...q, ...dual]);
  }
  return out;
}

// The frame's warp table [(W + 1) * 4] (row 0 unused): every warp-lattice vertex moved by the
// dual-quaternion blend of its nodes (plugins/deformers/dq_grid.py, geometry/dual_quaternion.py)
export function warpTable(pkg, code) {
  const m = pkg.manifest, a = pkg.arrays, d = m.deformer, k = d.k;
  const dq = nodeTransforms(m, a, code);
  const lat = m.warp, n = lat.res + 1, lo = lat.aabb.slice(0, 3), hi = lat.aabb.slice(3);
  const verts = a.warp_vertices, table = new Float32Array((verts.length + 1) * 4);
  for (let v = 0; v < verts.length; v++) {
    const id = verts[v], ijk = [Math.floor(id / (n * n)), Math.floor(id / n) % n, id % n];
    const x = [0, 1, 2].map(i => lo[i] + ijk[i] / lat.res * (hi[i] - lo[i]));
    let pivot = 0, total = 0;
    for (let j = 0; j < k; j++) {
      const w = a.warp_weights[v * k + j];
      total += w;
      if (w > a.warp_weights[v * k + pivot]) pivot = j;
    }
    let b = [1, 0, 0, 0, 0, 0, 0, 0];
    if (total > 1.1920929e-7) {
      const p = dq[a.warp_slots[v * k + pivot]];
      b = [0, 0, 0, 0, 0, 0, 0, 0];
      for (let j = 0; j < k; j++) {
        const e = dq[a.warp_slots[v * k + j]];
        const dot = e[0] * p[0] + e[1] * p[1] + e[2] * p[2] + e[3] * p[3];
        const w = a.warp_weights[v * k + j] * (dot < 0 ? -1 : 1);
        for (let c = 0; c < 8; c++) b[c] += w * e[c];
      }
    }
    const norm = Math.max(Math.hypot(b[0], b[1], b[2], b[3]), 1e-12);
    const r = b.slice(0, 4).map(s => s / norm);
    let du = b.slice(4).map(s => s / norm);
    const rd = r[0] * du[0] + r[1] * du[1] + r[2] * du[2] + r[3] * du[3];
    du = du.map((s, i) => s - r[i] * rd);
    const t = quatMul(du, [r[0], -r[1], -r[2], -r[3]]).map(s => 2 * s);
    const moved = quatRotate(r, x);
    for (let i = 0; i < 3; i++) table[(v + 1) * 4 + i] = moved[i] + t[i + 1];
  }
  return table;
}

// ------------------------------------------------------------------ the shader

function fragmentSource(m) {
  const head = m.color_head, F = head.feature_dim, FT = Math.ceil(F / 4);
  const D = head.direction ? head.direction.degree ** 2 : 0;
  const layers = head.layers, H = Math.max(...layers.map(l => l[0]));
  const INP = Math.max(H, F + D);
  return `#version 300 es
precision highp float; precision highp int; precision highp usampler3D;
precision highp isampler3D; precision highp usampler2D;
#define F ${F}
#define FT ${FT}
#define D ${D}
#define HMAX ${H}
#define NLAYERS ${layers.length}
uniform highp usampler3D occ; uniform highp isampler3D bakedIndex; uniform highp isampler3D warpIndex;
uniform sampler2D density; uniform highp usampler2D features; uniform sampler2D warpTable;
uniform sampler2D head;
uniform int useWarp; uniform int occRes; uniform int bakedRes; uniform int bakedRows;
uniform int warpRows, warpRes; uniform vec3 occLo, occHi, warpLo, warpHi, boxLo, boxHi, bakedLo, bakedHi;
uniform vec3 sceneLo, sceneHi;
uniform float stepSize, earlyStop, maxLogDensity, colorPad; uniform vec3 background;
uniform mat3 Kinv; uniform mat4 camToHead; uniform int height;
uniform vec4 fLo[FT]; uniform vec4 fScale[FT];
uniform float bias0[HMAX]; uniform int layerOut[NLAYERS]; uniform int layerIn[NLAYERS];
uniform int layerOffset[NLAYERS];
out vec4 color;

ivec2 texel(int r) { return ivec2(r % ${TEX_W}, r / ${TEX_W}); }

vec2 slab(float o, float d, float lo, float hi) {
  if (d == 0.0) return (o >= lo && o <= hi) ? vec2(-1e30, 1e30) : vec2(1e30, -1e30);
  float a = (lo - o) / d, b = (hi - o) / d;
  return vec2(min(a, b), max(a, b));
}
vec2 box(vec3 o, vec3 d, vec3 lo, vec3 hi) {
  vec2 x = slab(o.x, d.x, lo.x, hi.x), y = slab(o.y, d.y, lo.y, hi.y), z = slab(o.z, d.z, lo.z, hi.z);
  return vec2(max(max(x.x, y.x), z.x), min(min(x.y, y.y), z.y));
}

// the 8 corner cells and trilinear weights of x on a res^3 grid over [lo, hi] (march._corners)
void corners(vec3 x, vec3 lo, vec3 hi, int res, out ivec3 cell, out vec3 f) {
  vec3 u = clamp((x - lo) / (hi - lo) * float(res), 0.0, float(res));
  vec3 c = min(floor(u), float(res - 1));
  f = u - c;
  cell = clamp(ivec3(c), ivec3(0), ivec3(res - 1));
}
float weight(int c, vec3 f) {
  return ((c >> 2) == 1 ? f.x : 1.0 - f.x) * (((c >> 1) & 1) == 1 ? f.y : 1.0 - f.y) *
         ((c & 1) == 1 ? f.z : 1.0 - f.z);
}
ivec3 corner(ivec3 cell, int c) {  // lattice vertex (i, j, k) as a 3-D texel (k, j, i)
  ivec3 v = cell + ivec3(c >> 2, (c >> 1) & 1, c & 1);
  return v.zyx;
}

float sh[16];
void encodeDir(vec3 d) {
  float x = d.x, y = d.y, z = d.z, x2 = x * x, y2 = y * y, z2 = z * z;
  sh[0] = 0.28209479177387814;
  sh[1] = -0.48860251190291987 * y; sh[2] = 0.48860251190291987 * z; sh[3] = -0.48860251190291987 * x;
  sh[4] = 1.0925484305920792 * x * y; sh[5] = -1.0925484305920792 * y * z;
  sh[6] = 0.94617469575755997 * z2 - 0.31539156525251999; sh[7] = -1.0925484305920792 * x * z;
  sh[8] = 0.54627421529603959 * (x2 - y2);
  sh[9] = 0.59004358992664352 * y * (y2 - 3.0 * x2); sh[10] = 2.8906114426405538 * x * y * z;
  sh[11] = 0.45704579946446572 * y * (1.0 - 5.0 * z2); sh[12] = 0.3731763325901154 * z * (5.0 * z2 - 3.0);
  sh[13] = 0.45704579946446572 * x * (1.0 - 5.0 * z2); sh[14] = 1.4453057213202769 * z * (x2 - y2);
  sh[15] = 0.59004358992664352 * x * (3.0 * y2 - x2);
}
float oneMinusExp(float tau) {  // compositing.one_minus_exp: Kahan's (u - 1) x / log u
  float u = exp(-tau);
  if (u == 1.0) return tau;
  if (u == 0.0) return 1.0;
  return (u - 1.0) * tau / log(u);
}
float w(int i) { return texelFetch(head, texel(i), 0).r; }

void main() {
  int col = int(gl_FragCoord.x), row = height - 1 - int(gl_FragCoord.y);
  vec3 dc = Kinv * vec3(float(col) + 0.5, float(row) + 0.5, 1.0);
  vec3 d = normalize(mat3(camToHead) * dc);
  vec3 o = camToHead[3].xyz;
  vec2 scene = box(o, d, sceneLo, sceneHi);  // cameras.rays_in_box: near/far in the scene box
  float near = max(scene.x, 0.0), far = max(scene.y, near);
  vec2 clip = box(o, d, boxLo, boxHi);
  float t0 = max(near, clip.x), t1 = min(far, clip.y);
  int count = t1 > t0 ? int(ceil(t1 / stepSize - t0 / stepSize)) : 0;
  float s0 = t0 / stepSize, s1 = t1 / stepSize;
  vec4 acc[FT];
  for (int i = 0; i < FT; i++) acc[i] = vec4(0.0);
  float opacity = 0.0, optical = 0.0, trans = 1.0; int n = 0;
  vec3 cellSize = (occHi - occLo) / float(occRes);
  int k = 0;
  for (; k < count; k++) {
    float sa = s0 + float(k);
    float ts = max(sa * stepSize, t0), te = min(min(sa + 1.0, s1) * stepSize, t1);
    float mid = 0.5 * (ts + te);
    vec3 p = o + d * mid;
    ivec3 oc = clamp(ivec3(floor((p - occLo) / (occHi - occLo) * float(occRes))), ivec3(0),
                     ivec3(occRes - 1));
    if (texelFetch(occ, oc.zyx, 0).r == 0u) {
      // an empty cell is left in one step (march._next_sample's DDA): to the first step whose
      // midpoint can lie past the cell's exit, less 1 % of a step for rounding
      float tExit = 1e30;
      for (int a = 0; a < 3; a++)
        if (d[a] != 0.0) {
          float face = float(oc[a]) + (d[a] > 0.0 ? 1.0 : 0.0);
          tExit = min(tExit, (occLo[a] + face * cellSize[a] - o[a]) / d[a]);
        }
      float target = min((tExit - t0) / stepSize, float(count)) - 0.5 - 1e-2;
      k = max(k + 1, int(ceil(target))) - 1;  // the loop's k++ follows
      continue;
    }
    if (!(te > ts)) continue;
    vec3 x = p;
    ivec3 cell; vec3 f;
    if (useWarp != 0) {
      corners(p, warpLo, warpHi, warpRes, cell, f);
      x = vec3(0.0);
      for (int c = 0; c < 8; c++) {
        int r = clamp(texelFetch(warpIndex, corner(cell, c), 0).r, 0, warpRows - 1);
        x += weight(c, f) * texelFetch(warpTable, texel(r), 0).xyz;
      }
    }
    corners(x, bakedLo, bakedHi, bakedRes, cell, f);
    float raw = 0.0; vec4 v[FT];
    for (int i = 0; i < FT; i++) v[i] = vec4(0.0);
    for (int c = 0; c < 8; c++) {
      int r = clamp(texelFetch(bakedIndex, corner(cell, c), 0).r, 0, bakedRows - 1);
      float wc = weight(c, f);
      raw += wc * texelFetch(density, texel(r), 0).r;
      if (r != 0)  // row 0 is the empty row: zero features (not their quantised zero)
        for (int i = 0; i < FT; i++)
          v[i] += wc * (fLo[i] + vec4(texelFetch(features, texel(r * FT + i), 0)) * fScale[i]);
    }
    float tau = exp(min(raw, maxLogDensity)) * (te - ts);
    float wt = trans * oneMinusExp(tau);
    optical += min(tau, 80.0);  // compositing.TAU_MAX
    trans = exp(-optical);
    for (int i = 0; i < FT; i++) acc[i] += wt * v[i];
    opacity += wt; n += 1;
    if (trans < earlyStop) break;
  }
  if (n == 0) { color = vec4(background, 1.0); return; }
  // deferred shading: the colour head on [features / opacity, sh(dir)], the code's first-layer
  // part already in bias0
  float inp[${INP}]; float hid[HMAX];
  float a = max(opacity, 1e-6);
  for (int i = 0; i < F; i++) inp[i] = acc[i / 4][i % 4] / a;
  ${D ? "encodeDir(d); for (int i = 0; i < D; i++) inp[F + i] = sh[i];" : ""}
  vec3 rgb;
  for (int l = 0; l < NLAYERS; l++) {
    int no = layerOut[l], ni = layerIn[l], off = layerOffset[l];
    int used = l == 0 ? F + D : ni;
    for (int j = 0; j < no; j++) {
      float s = l == 0 ? bias0[j] : w(off + no * ni + j);
      for (int i = 0; i < used; i++) s += w(off + j * ni + i) * inp[i];
      hid[j] = l < NLAYERS - 1 ? max(s, 0.0) : s;
    }
    for (int j = 0; j < no; j++) inp[j] = hid[j];
    if (l == NLAYERS - 1) rgb = vec3(hid[0], hid[1], hid[2]);
  }
  rgb = (1.0 + 2.0 * colorPad) / (1.0 + exp(-rgb)) - colorPad;
  color = vec4(opacity * rgb + (1.0 - opacity) * background, 1.0);
}`;
}

const VERTEX = `#version 300 es
void main() { gl_Position = vec4(gl_VertexID == 1 ? 3.0 : -1.0, gl_VertexID == 2 ? 3.0 : -1.0, 0.0, 1.0); }`;

// ------------------------------------------------------------------ the renderer

export class WebAvatar {
  constructor(canvas, pkg) {
    const gl = canvas.getContext("webgl2", {antialias: false, preserveDrawingBuffer: true});
    if (!gl) throw new Error("this browser has no WebGL2: use the server's video path");
    this.gl = gl; this.pkg = pkg; this.canvas = canvas;
    const m = pkg.manifest, a = pkg.arrays;
    this.program = this.compile(fragmentSource(m));
    gl.useProgram(this.program);
    const occ = m.occupancy, baked = m.baked;
    this.units = 0;
    this.texture3d("occ", gl.R8UI, gl.RED_INTEGER, gl.UNSIGNED_BYTE, occ.res, a.occupied);
    this.texture3d("bakedIndex", gl.R32I, gl.RED_INTEGER, gl.INT, baked.res + 1,
                   this.index(a.baked_vertices, baked.res + 1));
    this.texture2d("density", gl.R16F, gl.RED, gl.HALF_FLOAT, 1, a.density);
    const FT = Math.ceil(m.color_head.feature_dim / 4);
    this.texture2d("features", gl.RGBA8UI, gl.RGBA_INTEGER, gl.UNSIGNED_BYTE, 4,
                   this.padFeatures(a.features, m.color_head.feature_dim, FT));
    this.texture2d("head", gl.R32F, gl.RED, gl.FLOAT, 1, a.color_head);
    const useWarp = m.deformer !== null;
    if (useWarp) {
      this.texture3d("warpIndex", gl.R32I, gl.RED_INTEGER, gl.INT, m.warp.res + 1,
                     this.index(a.warp_vertices, m.warp.res + 1));
      this.warpTexture = this.texture2d("warpTable", gl.RGBA32F, gl.RGBA, gl.FLOAT, 4,
                                        new Float32Array((a.warp_vertices.length + 1) * 4));
    } else {
      this.texture3d("warpIndex", gl.R32I, gl.RED_INTEGER, gl.INT, 1, new Int32Array(1));
      this.texture2d("warpTable", gl.RGBA32F, gl.RGBA, gl.FLOAT, 4, new Float32Array(4));
    }
    const lo = q => q.slice(0, 3), hi = q => q.slice(3);
    const pad4 = v => { const out = new Float32Array(FT * 4); out.set(v); return out; };
    const u = this.uniforms = {
      useWarp: ["1i", useWarp ? 1 : 0], occRes: ["1i", occ.res], bakedRes: ["1i", baked.res],
      bakedRows: ["1i", baked.rows],
      warpRows: ["1i", useWarp ? a.warp_vertices.length + 1 : 1],
      warpRes: ["1i", useWarp ? m.warp.res : 1],
      warpLo: ["3fv", useWarp ? lo(m.warp.aabb) : [0, 0, 0]],
      warpHi: ["3fv", useWarp ? hi(m.warp.aabb) : [1, 1, 1]],
      occLo: ["3fv", lo(occ.aabb)], occHi: ["3fv", hi(occ.aabb)], boxLo: ["3fv", lo(occ.box)],
      boxHi: ["3fv", hi(occ.box)], bakedLo: ["3fv", lo(baked.aabb)],
      bakedHi: ["3fv", hi(baked.aabb)], sceneLo: ["3fv", lo(m.avatar.aabb)],
      sceneHi: ["3fv", hi(m.avatar.aabb)], stepSize: ["1f", occ.step],
      earlyStop: ["1f", occ.early_stop_eps], maxLogDensity: ["1f", baked.max_log_density],
      colorPad: ["1f", m.color_head.color_pad], background: ["3fv", m.avatar.background],
      "fLo[0]": ["4fv", pad4(baked.feature_quant.lo)],
      "fScale[0]": ["4fv", pad4(baked.feature_quant.scale)],
    };
    let off = 0;
    const offsets = m.color_head.layers.map(([o, i]) => { const at = off; off += o * i + o; return at; });
    u["layerOut[0]"] = ["1iv", m.color_head.layers.map(l => l[0])];
    u["layerIn[0]"] = ["1iv", m.color_head.layers.map(l => l[1])];
    u["layerOffset[0]"] = ["1iv", offsets];
    for (const [name, [kind, value]] of Object.entries(u)) this.set(name, kind, value);
  }

  compile(fragment) {
    const gl = this.gl, program = gl.createProgram();
    for (const [type, src] of [[gl.VERTEX_SHADER, VERTEX], [gl.FRAGMENT_SHADER, fragment]]) {
      const s = gl.createShader(type);
      gl.shaderSource(s, src); gl.compileShader(s);
      if (!gl.getShaderParameter(s, gl.COMPILE_STATUS))
        throw new Error("shader: " + gl.getShaderInfoLog(s).split("\n")[0]);
      gl.attachShader(program, s);
    }
    gl.linkProgram(program);
    if (!gl.getProgramParameter(program, gl.LINK_STATUS))
      throw new Error("shader link: " + gl.getProgramInfoLog(program).split("\n")[0]);
    return program;
  }

  set(name, kind, value) {
    const loc = this.gl.getUniformLocation(this.program, name);
    if (loc !== null) this.gl["uniform" + kind](loc, value);
  }

  index(vertices, n) {  // the lattice's vertex -> row volume (grid.vertex_rows)
    const index = new Int32Array(n * n * n);
    for (let i = 0; i < vertices.length; i++) index[vertices[i]] = i + 1;
    return index;
  }

  padFeatures(q, F, FT) {
    const rows = q.length / F, out = new Uint8Array(rows * FT * 4);
    for (let r = 0; r < rows; r++) out.set(q.subarray(r * F, r * F + F), r * FT * 4);
    return out;
  }

  bind(name) {
    const unit = this.units++;
    this.gl.activeTexture(this.gl.TEXTURE0 + unit);
    this.set(name, "1i", unit);
    return unit;
  }

  texture3d(name, internal, format, type, n, data) {
    const gl = this.gl;
    this.bind(name);
    const t = gl.createTexture();
    gl.bindTexture(gl.TEXTURE_3D, t);
    gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
    gl.texImage3D(gl.TEXTURE_3D, 0, internal, n, n, n, 0, format, type, data);
    for (const p of [gl.TEXTURE_MIN_FILTER, gl.TEXTURE_MAG_FILTER])
      gl.texParameteri(gl.TEXTURE_3D, p, gl.NEAREST);
    return t;
  }

  // a table of rows (channels values each) as a TEX_W-wide 2-D texture, zero-padded
  texture2d(name, internal, format, type, channels, data) {
    const gl = this.gl;
    const unit = this.bind(name);
    const texels = data.length / channels, h = Math.max(1, Math.ceil(texels / TEX_W));
    const full = new data.constructor(TEX_W * h * channels);
    full.set(data);
    const t = gl.createTexture();
    gl.bindTexture(gl.TEXTURE_2D, t);
    gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
    gl.texImage2D(gl.TEXTURE_2D, 0, internal, TEX_W, h, 0, format, type, full);
    for (const p of [gl.TEXTURE_MIN_FILTER, gl.TEXTURE_MAG_FILTER])
      gl.texParameteri(gl.TEXTURE_2D, p, gl.NEAREST);
    return {texture: t, unit, internal, format, type, h, channels};
  }

  // One frame: the code's per-frame work (warp table, the colour head's code bias), then the
  // view of camera {K [3][3], camToHead [4][4]} at width x height.
  setFrame(code) {
    const gl = this.gl, m = this.pkg.manifest, a = this.pkg.arrays;
    if (code.length !== m.avatar.code_dim)
      throw new Error(`a code of ${code.length} numbers; this avatar takes ${m.avatar.code_dim}`);
    if (m.deformer !== null) {
      this.lastWarp = warpTable(this.pkg, code);
      const t = this.warpTexture, full = new Float32Array(TEX_W * t.h * 4);
      full.set(this.lastWarp);
      gl.activeTexture(gl.TEXTURE0 + t.unit);
      gl.bindTexture(gl.TEXTURE_2D, t.texture);
      gl.texSubImage2D(gl.TEXTURE_2D, 0, 0, 0, TEX_W, t.h, t.format, t.type, full);
    }
    const head = m.color_head, [out, inp] = head.layers[0], C = head.code_dim;
    const bias = new Float32Array(Math.max(...head.layers.map(l => l[0])));
    for (let j = 0; j < out; j++) {
      let s = a.color_head[out * inp + j];
      for (let c = 0; c < C; c++) s += a.color_head[j * inp + inp - C + c] * code[c];
      bias[j] = s;
    }
    this.set("bias0[0]", "1fv", bias);
  }

  render(camera, width, height) {
    const gl = this.gl;
    this.canvas.width = width; this.canvas.height = height;
    gl.viewport(0, 0, width, height);
    const K = camera.K, T = camera.camToHead;
    const inv = invert3(K);
    // column-major for GLSL
    gl.uniformMatrix3fv(gl.getUniformLocation(this.program, "Kinv"), false,
                             [0, 1, 2].flatMap(c => [0, 1, 2].map(r => inv[r][c])));
    gl.uniformMatrix4fv(gl.getUniformLocation(this.program, "camToHead"), false,
                        [0, 1, 2, 3].flatMap(c => [0, 1, 2, 3].map(r => T[r][c])));
    this.set("height", "1i", height);
    gl.drawArrays(gl.TRIANGLES, 0, 3);
  }

  pixels(width, height) {  // RGBA rows top to bottom
    const gl = this.gl, raw = new Uint8Array(width * height * 4);
    gl.readPixels(0, 0, width, height, gl.RGBA, gl.UNSIGNED_BYTE, raw);
    const out = new Uint8Array(raw.length), line = width * 4;
    for (let y = 0; y < height; y++)
      out.set(raw.subarray((height - 1 - y) * line, (height - y) * line), y * line);
    return out;
  }
}

function invert3(m) {
  const [a, b, c] = m[0], [d, e, f] = m[1], [g, h, i] = m[2];
  const A = e * i - f * h, B = -(d * i - f * g), C = d * h - e * g;
  const det = a * A + b * B + c * C;
  return [[A / det, -(b * i - c * h) / det, (b * f - c * e) / det],
          [B / det, (a * i - c * g) / det, -(a * f - c * d) / det],
          [C / det, -(a * h - b * g) / det, (a * e - b * d) / det]];
}

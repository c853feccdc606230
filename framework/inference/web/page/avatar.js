// The receiver's renderer of a baked package: ray-marched in a WebGL2 fragment shader with
// framework/kernels/march.py's rule, one fragment per ray: clip to the occupied box, fixed
// steps kept where the midpoint's occupancy cell is occupied (an empty cell skipped in one
// step, the kernel's DDA), the frame's warp grid (trilinear on the warp lattice's vertices),
// the baked grid's trilinear lookup (sigma = exp(min(raw, 15))), front-to-back compositing with
// early termination, then deferred shading: the colour head once per ray on the composited
// features. The per-frame warp table is the package's deformer graph run on the frame's code
// (deformer.js: ONNX Runtime Web).
"use strict";

const query = new URL(import.meta.url).search;
const {cellBit, cellVertices} = await import("./package.js" + query);
const {FULL_SCREEN_VS, compileProgram, context, invert3, readRows} = await import("./webgl.js" + query);

const TEX_W = 2048;  // width of the 2-D row textures (a table row r is texel r, row-major)

// What the shader indexes, derived once from the verified arrays: the stored baked vertices,
// the occupancy as one byte per cell, the warp lattice's vertices
function bakedTables(pkg) {
  const m = pkg.manifest, a = pkg.arrays;
  const vertices = cellVertices(a.baked_cells, m.baked.res);
  if (vertices.length !== m.baked.rows - 1)
    throw new Error(`baked_cells stores ${vertices.length} vertices, the tables have ` +
                    `${m.baked.rows - 1} rows`);
  const occupied = new Uint8Array(m.occupancy.res ** 3);
  for (let c = 0; c < occupied.length; c++) occupied[c] = cellBit(a.occupancy, c);
  const warp = m.deformer === null ? null : cellVertices(a.warp_cells, m.warp.res);
  if (warp !== null && warp.length !== m.deformer.points)
    throw new Error(`the deformer moves ${m.deformer.points} points; the warp lattice has ` +
                    `${warp.length} vertices`);
  return {vertices, occupied, warp};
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

// ------------------------------------------------------------------ the renderer

export class WebAvatar {
  // warp: the package's FrameWarp (deformer.js), null for a rigid avatar
  constructor(canvas, pkg, warp) {
    const gl = this.gl = context(canvas);
    this.pkg = pkg; this.canvas = canvas; this.warp = warp;
    const m = pkg.manifest, a = {...pkg.arrays, ...bakedTables(pkg)};
    this.program = compileProgram(gl, FULL_SCREEN_VS, fragmentSource(m));
    gl.useProgram(this.program);
    const occ = m.occupancy, baked = m.baked;
    this.units = 0;
    this.texture3d("occ", gl.R8UI, gl.RED_INTEGER, gl.UNSIGNED_BYTE, occ.res, a.occupied);
    this.texture3d("bakedIndex", gl.R32I, gl.RED_INTEGER, gl.INT, baked.res + 1,
                   this.index(a.vertices, baked.res + 1));
    this.texture2d("density", gl.R16F, gl.RED, gl.HALF_FLOAT, 1, a.density);
    const FT = Math.ceil(m.color_head.feature_dim / 4);
    this.texture2d("features", gl.RGBA8UI, gl.RGBA_INTEGER, gl.UNSIGNED_BYTE, 4,
                   this.padFeatures(a.features, m.color_head.feature_dim, FT));
    this.texture2d("head", gl.R32F, gl.RED, gl.FLOAT, 1, a.color_head);
    const useWarp = m.deformer !== null;
    if (useWarp) {
      this.texture3d("warpIndex", gl.R32I, gl.RED_INTEGER, gl.INT, m.warp.res + 1,
                     this.index(a.warp, m.warp.res + 1));
      this.warpTexture = this.texture2d("warpTable", gl.RGBA32F, gl.RGBA, gl.FLOAT, 4,
                                        new Float32Array((a.warp.length + 1) * 4));
    } else {
      this.texture3d("warpIndex", gl.R32I, gl.RED_INTEGER, gl.INT, 1, new Int32Array(1));
      this.texture2d("warpTable", gl.RGBA32F, gl.RGBA, gl.FLOAT, 4, new Float32Array(4));
    }
    const lo = q => q.slice(0, 3), hi = q => q.slice(3);
    const pad4 = v => { const out = new Float32Array(FT * 4); out.set(v); return out; };
    const u = this.uniforms = {
      useWarp: ["1i", useWarp ? 1 : 0], occRes: ["1i", occ.res], bakedRes: ["1i", baked.res],
      bakedRows: ["1i", baked.rows],
      warpRows: ["1i", useWarp ? a.warp.length + 1 : 1],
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
  async setFrame(code) {
    const gl = this.gl, m = this.pkg.manifest, a = this.pkg.arrays;
    if (code.length !== m.avatar.code_dim)
      throw new Error(`a code of ${code.length} numbers; this avatar takes ${m.avatar.code_dim}`);
    if (m.deformer !== null) {
      const moved = await this.warp.points(code);
      this.lastWarp = new Float32Array((moved.length / 3 + 1) * 4);  // row 0 unused
      for (let v = 0; v < moved.length / 3; v++)
        for (let i = 0; i < 3; i++) this.lastWarp[(v + 1) * 4 + i] = moved[v * 3 + i];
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

  pixels(width, height) { return readRows(this.gl, width, height); }  // RGBA, top row first
}

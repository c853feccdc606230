// The receiver's renderer of a Gaussian head (a ``splats`` package, framework/inference/web/
// splat_package.py): per frame the mesh-bound splats follow the face mesh of the received code
// (BoundSplats' rule, framework/core/contracts.py), the deformer graph (deformer.js) moves the
// free ones; per view every splat is projected with framework/kernels/splatting_reference.py's
// maths (EWA Jacobian with its clamp, the 0.3 px low-pass, the 3-sigma pixel rect), sorted by
// depth and drawn as one instanced quad over exactly its rect, front to back ("under"
// blending) into a float framebuffer, then the background and an 8-bit copy to the canvas.
//
// Why the projection and the sort on the CPU: they are O(splats) (~20k: a few ms in
// JavaScript), and doing them here in float64 with the reference's own rules gives the
// rasteriser's rects and order exactly; the GPU (or SwiftShader's CPU) does what costs, the
// per-pixel blend. Why front to back with "under" blending: it is the rasteriser's order, so
// early-terminated pixels agree (what is left after transmittance 1e-4 is below the canvas's
// 8 bits).
"use strict";

const query = new URL(import.meta.url).search;
const {halfToFloat} = await import("./package.js" + query);
const {compileProgram, context, readRows} = await import("./webgl.js" + query);

// framework/kernels/splatting_reference.py's constants
const LOW_PASS = 0.3, ALPHA_MIN = 1 / 255, ALPHA_MAX = 0.99, NEAR = 0.01;
const SH_C0 = 0.28209479177387814, SH_C1 = 0.4886025119029199;
const FLOATS = 16;  // per splat instance: rect (4), centre + conic (2 + 3), opacity, rgb, pad

const SPLAT_VS = `#version 300 es
layout(location = 0) in vec4 rect;       // x0, x1, y0, y1: the pixels it covers
layout(location = 1) in vec4 centreConic; // centre x, y; conic a, b
layout(location = 2) in vec4 conicOpacity; // conic c; opacity; rgb.r, rgb.g
layout(location = 3) in vec4 rgbPad;      // rgb.b
uniform vec2 size;
flat out vec2 centre; flat out vec3 conic; flat out float opacity; flat out vec3 rgb;
void main() {
  vec2 corner = vec2(gl_VertexID & 1, gl_VertexID >> 1);
  vec2 pixel = vec2(mix(rect.x, rect.y, corner.x), mix(rect.z, rect.w, corner.y));
  gl_Position = vec4(pixel.x / size.x * 2.0 - 1.0, 1.0 - pixel.y / size.y * 2.0, 0.0, 1.0);
  centre = centreConic.xy; conic = vec3(centreConic.zw, conicOpacity.x);
  opacity = conicOpacity.y; rgb = vec3(conicOpacity.zw, rgbPad.x);
}`;

const SPLAT_FS = `#version 300 es
precision highp float;
uniform vec2 size;
flat in vec2 centre; flat in vec3 conic; flat in float opacity; flat in vec3 rgb;
out vec4 color;
void main() {
  // the pixel (col, row) with row 0 at the top, its centre at (col + 0.5, row + 0.5)
  vec2 d = vec2(floor(gl_FragCoord.x) + 0.5, size.y - floor(gl_FragCoord.y) - 0.5) - centre;
  float power = 0.5 * (conic.x * d.x * d.x + conic.z * d.y * d.y) + conic.y * d.x * d.y;
  float alpha = min(${ALPHA_MAX}, opacity * exp(-power));
  if (power < 0.0 || alpha < ${ALPHA_MIN}) discard;
  color = vec4(rgb * alpha, alpha);  // premultiplied, blended under what is in front
}`;

const FULL_VS = `#version 300 es
void main() { gl_Position = vec4(gl_VertexID == 1 ? 3.0 : -1.0, gl_VertexID == 2 ? 3.0 : -1.0, 0.0, 1.0); }`;
const BACKGROUND_FS = `#version 300 es
precision highp float; uniform vec3 background; out vec4 color;
void main() { color = vec4(background, 1.0); }`;
const COPY_FS = `#version 300 es
precision highp float; uniform sampler2D image; out vec4 color;
void main() { color = vec4(clamp(texelFetch(image, ivec2(gl_FragCoord.xy), 0).rgb, 0.0, 1.0), 1.0); }`;

function floats(half) { return Float64Array.from(half, halfToFloat); }

function normalize(v) {  // F.normalize: v / max(|v|, 1e-12)
  const n = Math.max(Math.hypot(v[0], v[1], v[2]), 1e-12);
  return [v[0] / n, v[1] / n, v[2] / n];
}
function cross(a, b) {
  return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
}

// kornia's quaternion_to_rotation_matrix of (w, x, y, z), normalised first; row-major [9]
function rotation(q, i) {
  const n = Math.max(Math.hypot(q[i], q[i + 1], q[i + 2], q[i + 3]), 1e-12);
  const w = q[i] / n, x = q[i + 1] / n, y = q[i + 2] / n, z = q[i + 3] / n;
  return [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
          2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
          2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)];
}

function matmul3(a, b) {  // row-major 3x3
  const out = new Array(9);
  for (let r = 0; r < 3; r++)
    for (let c = 0; c < 3; c++)
      out[r * 3 + c] = a[r * 3] * b[c] + a[r * 3 + 1] * b[3 + c] + a[r * 3 + 2] * b[6 + c];
  return out;
}

export class SplatAvatar {
  // warp: the package's FrameWarp (deformer.js), null when rigid or nothing is free
  constructor(canvas, pkg, warp) {
    const gl = this.gl = context(canvas);
    this.canvas = canvas; this.pkg = pkg; this.warp = warp;
    const m = pkg.manifest, a = pkg.arrays, s = m.splats;
    this.n = s.count; this.k = s.sh_k;
    this.local = floats(a.splat_means); this.scales = floats(a.splat_scales);
    this.opacity = floats(a.splat_opacity); this.sh = floats(a.splat_sh);
    this.rotations = new Array(this.n);
    const quats = floats(a.splat_quats);
    for (let i = 0; i < this.n; i++) this.rotations[i] = rotation(quats, 4 * i);
    this.triangle = a.splat_triangle;
    this.free = [];
    for (let i = 0; i < this.n; i++) if (this.triangle[i] < 0) this.free.push(i);
    this.background = m.avatar.background;
    // float accumulation: 8-bit blending would round at every splat
    this.floatTarget = gl.getExtension("EXT_color_buffer_float") !== null;
    this.blendFloat32 = this.floatTarget && gl.getExtension("EXT_float_blend") !== null;
    this.splatProgram = compileProgram(gl, SPLAT_VS, SPLAT_FS);
    this.backgroundProgram = compileProgram(gl, FULL_VS, BACKGROUND_FS);
    this.copyProgram = compileProgram(gl, FULL_VS, COPY_FS);
    this.instances = gl.createBuffer();
    this.vao = gl.createVertexArray();
    gl.bindVertexArray(this.vao);
    gl.bindBuffer(gl.ARRAY_BUFFER, this.instances);
    for (let l = 0; l < 4; l++) {
      gl.enableVertexAttribArray(l);
      gl.vertexAttribPointer(l, 4, gl.FLOAT, false, FLOATS * 4, l * 16);
      gl.vertexAttribDivisor(l, 1);
    }
    gl.bindVertexArray(null);
    this.target = null;
  }

  // One frame: every splat's head-frame mean, rotation and covariance for the code
  async setFrame(code) {
    const m = this.pkg.manifest, a = this.pkg.arrays, n = this.n;
    if (code.length !== m.avatar.code_dim)
      throw new Error(`a code of ${code.length} numbers; this avatar takes ${m.avatar.code_dim}`);
    const V = m.splats.vertices, T = m.splats.triangles, C = code.length;
    const verts = Float64Array.from(a.mesh_base);
    for (let c = 0; c < C; c++)
      if (code[c] !== 0)
        for (let j = 0; j < V * 3; j++) verts[j] += code[c] * a.mesh_basis[c * V * 3 + j];
    const origins = new Float64Array(T * 3), frames = new Array(T);
    for (let t = 0; t < T; t++) {  // triangle_frames: centroid; columns e1, e2, n
      const v = [0, 1, 2].map(k => { const i = a.mesh_triangles[t * 3 + k] * 3;
                                     return [verts[i], verts[i + 1], verts[i + 2]]; });
      const d1 = [0, 1, 2].map(i => v[1][i] - v[0][i]), d2 = [0, 1, 2].map(i => v[2][i] - v[0][i]);
      const e1 = normalize(d1), nn = normalize(cross(d1, d2)), e2 = cross(nn, e1);
      for (let i = 0; i < 3; i++) origins[t * 3 + i] = (v[0][i] + v[1][i] + v[2][i]) / 3;
      frames[t] = [e1[0], e2[0], nn[0], e1[1], e2[1], nn[1], e1[2], e2[2], nn[2]];
    }
    const moved = this.warp ? await this.warp.points(code) : null;
    const means = new Float64Array(n * 3), covariances = new Float64Array(n * 6);
    let f = 0;
    for (let i = 0; i < n; i++) {
      const t = this.triangle[i], x = this.local.subarray(3 * i, 3 * i + 3);
      let R = this.rotations[i];
      if (t >= 0) {
        const F = frames[t];
        for (let r = 0; r < 3; r++)
          means[3 * i + r] = origins[3 * t + r] + F[3 * r] * x[0] + F[3 * r + 1] * x[1] + F[3 * r + 2] * x[2];
        R = matmul3(F, R);
      } else {
        for (let r = 0; r < 3; r++) means[3 * i + r] = moved ? moved[3 * f + r] : x[r];
        f++;
      }
      // Sigma = (R S)(R S)^T: xx, xy, xz, yy, yz, zz
      const s = this.scales.subarray(3 * i, 3 * i + 3);
      const M = [0, 1, 2].map(r => [0, 1, 2].map(c => R[r * 3 + c] * s[c]));
      const dot = (p, q) => M[p][0] * M[q][0] + M[p][1] * M[q][1] + M[p][2] * M[q][2];
      covariances.set([dot(0, 0), dot(0, 1), dot(0, 2), dot(1, 1), dot(1, 2), dot(2, 2)], 6 * i);
    }
    this.means = means; this.covariances = covariances;
  }

  // Every visible splat's instance (splatting_reference.project and sh_colors), front first
  project(camera, width, height) {
    const K = camera.K, T = camera.camToHead, n = this.n;
    const R = [0, 1, 2].map(r => [0, 1, 2].map(c => T[r][c])), t = [T[0][3], T[1][3], T[2][3]];
    const fx = K[0][0], fy = K[1][1], cx = K[0][2], cy = K[1][2];
    const limX = (1.3 * width / 2 + Math.abs(width / 2 - cx)) / fx;
    const limY = (1.3 * height / 2 + Math.abs(height / 2 - cy)) / fy;
    const data = new Float32Array(n * FLOATS), depth = new Float64Array(n), order = [];
    const clamp = (v, lo, hi) => Math.min(Math.max(v, lo), hi);
    for (let i = 0; i < n; i++) {
      const x = [0, 1, 2].map(r => this.means[3 * i + r] - t[r]);
      const p = [0, 1, 2].map(c => R[0][c] * x[0] + R[1][c] * x[1] + R[2][c] * x[2]);  // R^T x
      const z = p[2];
      if (!(z > NEAR)) continue;
      const tx = clamp(p[0] / z, -limX, limX), ty = clamp(p[1] / z, -limY, limY);
      const J = [[fx / z, 0, -fx * tx / z], [0, fy / z, -fy * ty / z]];
      const M = J.map(row => [0, 1, 2].map(c => row[0] * R[c][0] + row[1] * R[c][1] + row[2] * R[c][2]));
      const s = this.covariances.subarray(6 * i, 6 * i + 6);
      const S = [[s[0], s[1], s[2]], [s[1], s[3], s[4]], [s[2], s[4], s[5]]];
      const MS = M.map(row => [0, 1, 2].map(c => row[0] * S[0][c] + row[1] * S[1][c] + row[2] * S[2][c]));
      const cov = (r, c) => MS[r][0] * M[c][0] + MS[r][1] * M[c][1] + MS[r][2] * M[c][2];
      const A = cov(0, 0) + LOW_PASS, B = cov(0, 1), Cc = cov(1, 1) + LOW_PASS;
      const det = A * Cc - B * B;
      if (!(det > 0) || !Number.isFinite(det)) continue;
      const mx = fx * p[0] / z + cx, my = fy * p[1] / z + cy;
      const hx = 3 * Math.sqrt(Math.max(A, 0)), hy = 3 * Math.sqrt(Math.max(Cc, 0));
      const x0 = Math.max(clamp(Math.ceil(mx - hx - 0.5), -1, width), 0);
      const x1 = clamp(Math.floor(mx + hx - 0.5) + 1, -1, width);
      const y0 = Math.max(clamp(Math.ceil(my - hy - 0.5), -1, height), 0);
      const y1 = clamp(Math.floor(my + hy - 0.5) + 1, -1, height);
      if (!(x1 > x0 && y1 > y0)) continue;
      const rgb = this.color(i, t);
      data.set([x0, x1, y0, y1, mx, my, Cc / det, -B / det, A / det, this.opacity[i],
                rgb[0], rgb[1], rgb[2]], i * FLOATS);
      depth[i] = z;
      order.push(i);
    }
    order.sort((a, b) => depth[a] - depth[b] || a - b);  // the reference's stable depth order
    const sorted = new Float32Array(order.length * FLOATS);
    order.forEach((i, j) => sorted.set(data.subarray(i * FLOATS, (i + 1) * FLOATS), j * FLOATS));
    return sorted;
  }

  color(i, eye) {  // sh_colors along the unit direction camera -> splat
    const k = this.k, sh = this.sh, base = i * k * 3, rgb = [0, 0, 0];
    const d = normalize([0, 1, 2].map(r => this.means[3 * i + r] - eye[r]));
    for (let c = 0; c < 3; c++) {
      let v = 0.5 + SH_C0 * sh[base + c];
      if (k === 4) v += SH_C1 * (-d[1] * sh[base + 3 + c] + d[2] * sh[base + 6 + c] -
                                 d[0] * sh[base + 9 + c]);
      rgb[c] = Math.max(v, 0);
    }
    return rgb;
  }

  framebuffer(width, height) {  // the float accumulation target, remade when the size changes
    const gl = this.gl;
    if (this.target && this.target.width === width && this.target.height === height) return this.target;
    if (this.target) { gl.deleteTexture(this.target.texture); gl.deleteFramebuffer(this.target.fbo); }
    const texture = gl.createTexture();
    gl.bindTexture(gl.TEXTURE_2D, texture);
    const [internal, type] = !this.floatTarget ? [gl.RGBA8, gl.UNSIGNED_BYTE] :
      this.blendFloat32 ? [gl.RGBA32F, gl.FLOAT] : [gl.RGBA16F, gl.HALF_FLOAT];
    gl.texImage2D(gl.TEXTURE_2D, 0, internal, width, height, 0, gl.RGBA, type, null);
    for (const p of [gl.TEXTURE_MIN_FILTER, gl.TEXTURE_MAG_FILTER])
      gl.texParameteri(gl.TEXTURE_2D, p, gl.NEAREST);
    const fbo = gl.createFramebuffer();
    gl.bindFramebuffer(gl.FRAMEBUFFER, fbo);
    gl.framebufferTexture2D(gl.FRAMEBUFFER, gl.COLOR_ATTACHMENT0, gl.TEXTURE_2D, texture, 0);
    if (gl.checkFramebufferStatus(gl.FRAMEBUFFER) !== gl.FRAMEBUFFER_COMPLETE)
      throw new Error("this browser cannot draw into the splat accumulation buffer");
    this.target = {width, height, texture, fbo};
    return this.target;
  }

  render(camera, width, height) {
    const gl = this.gl, t0 = performance.now();
    const instances = this.project(camera, width, height);
    const t1 = performance.now();
    this.canvas.width = width; this.canvas.height = height;
    const target = this.framebuffer(width, height);
    gl.bindFramebuffer(gl.FRAMEBUFFER, target.fbo);
    gl.viewport(0, 0, width, height);
    gl.clearColor(0, 0, 0, 0);
    gl.clear(gl.COLOR_BUFFER_BIT);
    gl.enable(gl.BLEND);
    gl.blendEquation(gl.FUNC_ADD);
    // under: dst += (1 - dst.a) * src, src premultiplied; dst.a is the opacity so far
    gl.blendFuncSeparate(gl.ONE_MINUS_DST_ALPHA, gl.ONE, gl.ONE_MINUS_DST_ALPHA, gl.ONE);
    gl.useProgram(this.splatProgram);
    gl.uniform2f(gl.getUniformLocation(this.splatProgram, "size"), width, height);
    gl.bindVertexArray(this.vao);
    gl.bindBuffer(gl.ARRAY_BUFFER, this.instances);
    gl.bufferData(gl.ARRAY_BUFFER, instances, gl.DYNAMIC_DRAW);
    gl.drawArraysInstanced(gl.TRIANGLE_STRIP, 0, 4, instances.length / FLOATS);
    gl.bindVertexArray(null);
    gl.useProgram(this.backgroundProgram);  // what the splats left: T * background
    gl.uniform3fv(gl.getUniformLocation(this.backgroundProgram, "background"), this.background);
    gl.drawArrays(gl.TRIANGLES, 0, 3);
    gl.disable(gl.BLEND);
    gl.bindFramebuffer(gl.FRAMEBUFFER, null);
    gl.useProgram(this.copyProgram);
    gl.activeTexture(gl.TEXTURE0);
    gl.bindTexture(gl.TEXTURE_2D, target.texture);
    gl.uniform1i(gl.getUniformLocation(this.copyProgram, "image"), 0);
    gl.drawArrays(gl.TRIANGLES, 0, 3);
    this.lastProject = {ms: t1 - t0, splats: instances.length / FLOATS};
  }

  pixels(width, height) { return readRows(this.gl, width, height); }  // RGBA, top row first
}

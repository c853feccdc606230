// The receiver's renderer of a Gaussian head (a ``splats`` package, framework/inference/web/
// splat_package.py): per frame the mesh-bound splats follow the face mesh of the received code
// (BoundSplats' rule, framework/core/contracts.py), the deformer graph (deformer.js) moves the
// free ones; per view every splat is projected with framework/kernels/splatting_reference.py's
// maths (EWA Jacobian with its clamp, the 0.3 px low-pass, the 3-sigma pixel rect), sorted by
// depth and drawn as one point (a square over its rect, the rest discarded) front to back
// ("under" blending) into a float framebuffer, then the background and an 8-bit copy to the
// canvas.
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
const {FULL_SCREEN_VS, compileProgram, context, readRows} = await import("./webgl.js" + query);

// framework/kernels/splatting_reference.py's constants
const LOW_PASS = 0.3, ALPHA_MIN = 1 / 255, ALPHA_MAX = 0.99, NEAR = 0.01;
const SH_C0 = 0.28209479177387814, SH_C1 = 0.4886025119029199;
const FLOATS = 16;  // per splat instance: rect (4), centre + conic (2 + 3), opacity, rgb, pad
const INDEX_SPAN = 2 ** 22;  // > MAX_GAUSSIANS_LIMIT (plugins/fields/gaussians.py)

const SPLAT_VS = `#version 300 es
layout(location = 0) in vec4 rect;       // x0, x1, y0, y1: the pixels it covers
layout(location = 1) in vec4 centreConic; // centre x, y; conic a, b
layout(location = 2) in vec4 conicOpacity; // conic c; opacity; rgb.r, rgb.g
layout(location = 3) in vec4 rgbPad;      // rgb.b
uniform vec2 size; uniform int quads;  // 0: one point per splat; 1: two triangles (6 vertices)
flat out vec4 box; flat out vec2 centre; flat out vec3 conic; flat out float opacity;
flat out vec3 rgb;
void main() {
  int v = gl_VertexID % 6, c = v < 3 ? v : (v == 3 ? 1 : (v == 4 ? 3 : 2));
  vec2 corner = quads == 1 ? vec2(c & 1, c >> 1) : vec2(0.5);
  vec2 pixel = vec2(mix(rect.x, rect.y, corner.x), mix(rect.z, rect.w, corner.y));
  gl_Position = vec4(pixel.x / size.x * 2.0 - 1.0, 1.0 - pixel.y / size.y * 2.0, 0.0, 1.0);
  gl_PointSize = max(rect.y - rect.x, rect.w - rect.z);  // a square over the rect
  box = rect; centre = centreConic.xy; conic = vec3(centreConic.zw, conicOpacity.x);
  opacity = conicOpacity.y; rgb = vec3(conicOpacity.zw, rgbPad.x);
}`;

const SPLAT_FS = `#version 300 es
precision highp float;
uniform vec2 size;
flat in vec4 box; flat in vec2 centre; flat in vec3 conic; flat in float opacity;
flat in vec3 rgb;
out vec4 color;
void main() {
  // the pixel (col, row) with row 0 at the top, its centre at (col + 0.5, row + 0.5)
  vec2 at = vec2(floor(gl_FragCoord.x), size.y - 1.0 - floor(gl_FragCoord.y));
  if (at.x < box.x || at.x >= box.y || at.y < box.z || at.y >= box.w) discard;  // the rect
  vec2 d = at + 0.5 - centre;
  float power = 0.5 * (conic.x * d.x * d.x + conic.z * d.y * d.y) + conic.y * d.x * d.y;
  float alpha = min(${ALPHA_MAX}, opacity * exp(-power));
  if (power < 0.0 || alpha < ${ALPHA_MIN}) discard;
  color = vec4(rgb * alpha, alpha);  // premultiplied, blended under what is in front
}`;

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

// The arrays against the counts this renderer indexes them by (splat_package.check_splats,
// again: the page trusts no server); a reason in one line, or nothing
function checkSplats(m, a) {
  const s = m.splats, n = s.count, C = m.avatar.code_dim;
  const sizes = {splat_means: n * 3, splat_quats: n * 4, splat_scales: n * 3, splat_opacity: n,
                 splat_sh: n * s.sh_k * 3, splat_triangle: n, mesh_triangles: s.triangles * 3,
                 mesh_base: s.vertices * 3, mesh_basis: C * s.vertices * 3};
  for (const [name, size] of Object.entries(sizes))
    if (!a[name] || a[name].length !== size)
      throw new Error(`${name} has ${a[name] ? a[name].length : "no"} values; the manifest's ` +
                      `counts need ${size}`);
  if (![1, 4].includes(s.sh_k)) throw new Error(`${s.sh_k} SH coefficients per channel`);
  let free = 0;
  for (const t of a.splat_triangle) {
    if (t < -1 || t >= s.triangles) throw new Error("splat_triangle names a triangle outside the mesh");
    if (t < 0) free++;
  }
  for (const v of a.mesh_triangles)
    if (v >= s.vertices) throw new Error("mesh_triangles names a vertex outside the mesh");
  if (free !== s.free || (m.deformer && m.deformer.points !== free))
    throw new Error(`${free} free splats; the manifest says ${s.free}`);
}

export class SplatAvatar {
  // warp: the package's FrameWarp (deformer.js), null when rigid or nothing is free
  constructor(canvas, pkg, warp) {
    const gl = this.gl = context(canvas);
    this.canvas = canvas; this.pkg = pkg; this.warp = warp;
    const m = pkg.manifest, a = pkg.arrays, s = m.splats;
    checkSplats(m, a);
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
    this.backgroundProgram = compileProgram(gl, FULL_SCREEN_VS, BACKGROUND_FS);
    this.copyProgram = compileProgram(gl, FULL_SCREEN_VS, COPY_FS);
    this.instances = gl.createBuffer();
    this.vao = gl.createVertexArray();
    gl.bindVertexArray(this.vao);
    gl.bindBuffer(gl.ARRAY_BUFFER, this.instances);
    for (let l = 0; l < 4; l++) {
      gl.enableVertexAttribArray(l);
      gl.vertexAttribPointer(l, 4, gl.FLOAT, false, FLOATS * 4, l * 16);
    }
    gl.bindVertexArray(null);
    this.maxPoint = gl.getParameter(gl.ALIASED_POINT_SIZE_RANGE)[1];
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
    const local = this.local, scales = this.scales, R = this.rotations;
    for (let i = 0, f = 0; i < n; i++) {
      const t = this.triangle[i], r = R[i];
      let g = r;  // the splat's rotation in the head frame
      if (t >= 0) {
        const F = frames[t], x = local[3 * i], y = local[3 * i + 1], z = local[3 * i + 2];
        means[3 * i] = origins[3 * t] + F[0] * x + F[1] * y + F[2] * z;
        means[3 * i + 1] = origins[3 * t + 1] + F[3] * x + F[4] * y + F[5] * z;
        means[3 * i + 2] = origins[3 * t + 2] + F[6] * x + F[7] * y + F[8] * z;
        g = matmul3(F, r);
      } else {
        const from = moved || local, at = moved ? 3 * f : 3 * i;
        means[3 * i] = from[at]; means[3 * i + 1] = from[at + 1]; means[3 * i + 2] = from[at + 2];
        f++;
      }
      // Sigma = (G S)(G S)^T: xx, xy, xz, yy, yz, zz
      const s0 = scales[3 * i], s1 = scales[3 * i + 1], s2 = scales[3 * i + 2];
      const a0 = g[0] * s0, a1 = g[1] * s1, a2 = g[2] * s2, b0 = g[3] * s0, b1 = g[4] * s1,
            b2 = g[5] * s2, c0 = g[6] * s0, c1 = g[7] * s1, c2 = g[8] * s2, o = 6 * i;
      covariances[o] = a0 * a0 + a1 * a1 + a2 * a2;
      covariances[o + 1] = a0 * b0 + a1 * b1 + a2 * b2;
      covariances[o + 2] = a0 * c0 + a1 * c1 + a2 * c2;
      covariances[o + 3] = b0 * b0 + b1 * b1 + b2 * b2;
      covariances[o + 4] = b0 * c0 + b1 * c1 + b2 * c2;
      covariances[o + 5] = c0 * c0 + c1 * c1 + c2 * c2;
    }
    this.means = means; this.covariances = covariances;
  }

  // Every visible splat's instance (splatting_reference.project and sh_colors), front first;
  // scalar code: this runs over every splat for every view
  project(camera, width, height) {
    const K = camera.K, T = camera.camToHead, n = this.n, means = this.means;
    const r00 = T[0][0], r01 = T[0][1], r02 = T[0][2], r10 = T[1][0], r11 = T[1][1],
          r12 = T[1][2], r20 = T[2][0], r21 = T[2][1], r22 = T[2][2];
    const ex = T[0][3], ey = T[1][3], ez = T[2][3];
    const fx = K[0][0], fy = K[1][1], cx = K[0][2], cy = K[1][2];
    const limX = (1.3 * width / 2 + Math.abs(width / 2 - cx)) / fx;
    const limY = (1.3 * height / 2 + Math.abs(height / 2 - cy)) / fy;
    const data = new Float32Array(n * FLOATS), keys = new Float64Array(n);
    const f32 = new Float32Array(1), bits = new Uint32Array(f32.buffer);
    const k = this.k, sh = this.sh, opacity = this.opacity;
    let visible = 0;
    for (let i = 0; i < n; i++) {
      const x = means[3 * i] - ex, y = means[3 * i + 1] - ey, w = means[3 * i + 2] - ez;
      const px = r00 * x + r10 * y + r20 * w, py = r01 * x + r11 * y + r21 * w;
      const z = r02 * x + r12 * y + r22 * w;  // R^T (x - t)
      if (!(z > NEAR)) continue;
      const tx = Math.min(Math.max(px / z, -limX), limX);
      const ty = Math.min(Math.max(py / z, -limY), limY);
      // M = J R^T: J = [[fx/z, 0, -fx tx/z], [0, fy/z, -fy ty/z]]
      const j0 = fx / z, j2 = -fx * tx / z, k1 = fy / z, k2 = -fy * ty / z;
      const m00 = j0 * r00 + j2 * r02, m01 = j0 * r10 + j2 * r12, m02 = j0 * r20 + j2 * r22;
      const m10 = k1 * r01 + k2 * r02, m11 = k1 * r11 + k2 * r12, m12 = k1 * r21 + k2 * r22;
      const c = this.covariances, o = 6 * i;
      const sxx = c[o], sxy = c[o + 1], sxz = c[o + 2], syy = c[o + 3], syz = c[o + 4], szz = c[o + 5];
      const a0 = m00 * sxx + m01 * sxy + m02 * sxz, a1 = m00 * sxy + m01 * syy + m02 * syz,
            a2 = m00 * sxz + m01 * syz + m02 * szz;
      const b0 = m10 * sxx + m11 * sxy + m12 * sxz, b1 = m10 * sxy + m11 * syy + m12 * syz,
            b2 = m10 * sxz + m11 * syz + m12 * szz;
      const A = a0 * m00 + a1 * m01 + a2 * m02 + LOW_PASS, B = a0 * m10 + a1 * m11 + a2 * m12;
      const C = b0 * m10 + b1 * m11 + b2 * m12 + LOW_PASS;
      const det = A * C - B * B;
      if (!(det > 0) || !Number.isFinite(det)) continue;
      const mx = fx * px / z + cx, my = fy * py / z + cy;
      const hx = 3 * Math.sqrt(Math.max(A, 0)), hy = 3 * Math.sqrt(Math.max(C, 0));
      const x0 = Math.max(Math.min(Math.max(Math.ceil(mx - hx - 0.5), -1), width), 0);
      const x1 = Math.min(Math.max(Math.floor(mx + hx - 0.5) + 1, -1), width);
      const y0 = Math.max(Math.min(Math.max(Math.ceil(my - hy - 0.5), -1), height), 0);
      const y1 = Math.min(Math.max(Math.floor(my + hy - 0.5) + 1, -1), height);
      if (!(x1 > x0 && y1 > y0)) continue;
      // sh_colors along the unit direction camera -> splat
      const dn = Math.max(Math.hypot(x, y, w), 1e-12), dx = x / dn, dy = y / dn, dz = w / dn;
      const q = i * FLOATS, base = i * k * 3;
      data[q] = x0; data[q + 1] = x1; data[q + 2] = y0; data[q + 3] = y1;
      data[q + 4] = mx; data[q + 5] = my;
      data[q + 6] = C / det; data[q + 7] = -B / det; data[q + 8] = A / det;
      data[q + 9] = opacity[i];
      for (let ch = 0; ch < 3; ch++) {
        let v = 0.5 + SH_C0 * sh[base + ch];
        if (k === 4) v += SH_C1 * (-dy * sh[base + 3 + ch] + dz * sh[base + 6 + ch] -
                                   dx * sh[base + 9 + ch]);
        data[q + 10 + ch] = Math.max(v, 0);
      }
      // the reference's stable order by float32 depth: a positive float's bits grow with it,
      // so (bits, index) packed in one exact double sorts natively (2^31 * 2^22 < 2^53)
      f32[0] = z;
      keys[visible++] = bits[0] * INDEX_SPAN + i;
    }
    const front = keys.subarray(0, visible).sort();
    const sorted = new Float32Array(visible * FLOATS);
    for (let j = 0; j < visible; j++) {
      const i = front[j] % INDEX_SPAN;
      sorted.set(data.subarray(i * FLOATS, (i + 1) * FLOATS), j * FLOATS);
    }
    return sorted;
  }

  // The sorted splats as draw runs [quads, vertices]: one point each (one vertex: SwiftShader
  // pays ~20 us per instance of an instanced draw, so no instancing), or, for a splat wider
  // than the largest point this GPU draws, two triangles (the same vertex six times)
  runs(instances) {
    const count = instances.length / FLOATS, runs = [];
    let start = 0;
    const wide = i => Math.max(instances[i * FLOATS + 1] - instances[i * FLOATS],
                               instances[i * FLOATS + 3] - instances[i * FLOATS + 2]) > this.maxPoint;
    while (start < count) {
      const quads = wide(start) ? 1 : 0;
      let end = start + 1;
      while (end < count && (wide(end) ? 1 : 0) === quads) end++;
      const run = instances.subarray(start * FLOATS, end * FLOATS);
      if (!quads) runs.push([0, run]);
      else {
        const six = new Float32Array(run.length * 6);
        for (let i = 0; i < end - start; i++)
          for (let j = 0; j < 6; j++) six.set(run.subarray(i * FLOATS, (i + 1) * FLOATS), (i * 6 + j) * FLOATS);
        runs.push([1, six]);
      }
      start = end;
    }
    return runs;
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
    for (const [quads, vertices] of this.runs(instances)) {  // in depth order, run by run
      gl.uniform1i(gl.getUniformLocation(this.splatProgram, "quads"), quads);
      gl.bufferData(gl.ARRAY_BUFFER, vertices, gl.DYNAMIC_DRAW);
      gl.drawArrays(quads ? gl.TRIANGLES : gl.POINTS, 0, vertices.length / FLOATS);
    }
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

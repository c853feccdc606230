// What both renderers (avatar.js, splats.js) do with WebGL2 the same way: a context that keeps
// its pixels, a program compiled or refused in one line, the pixels read back top row first.
"use strict";

// one triangle over the whole viewport (the marcher's rays, the splat renderer's passes)
export const FULL_SCREEN_VS = `#version 300 es
void main() { gl_Position = vec4(gl_VertexID == 1 ? 3.0 : -1.0, gl_VertexID == 2 ? 3.0 : -1.0, 0.0, 1.0); }`;

export function context(canvas) {
  const gl = canvas.getContext("webgl2", {antialias: false, preserveDrawingBuffer: true});
  if (!gl) throw new Error("this browser has no WebGL2: use the server's video path");
  return gl;
}

export function compileProgram(gl, vertex, fragment) {
  const program = gl.createProgram();
  for (const [type, src] of [[gl.VERTEX_SHADER, vertex], [gl.FRAGMENT_SHADER, fragment]]) {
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

// RGBA rows top to bottom of the bound framebuffer (a read waits for the draw to finish)
export function readRows(gl, width, height) {
  const raw = new Uint8Array(width * height * 4);
  gl.readPixels(0, 0, width, height, gl.RGBA, gl.UNSIGNED_BYTE, raw);
  const out = new Uint8Array(raw.length), line = width * 4;
  for (let y = 0; y < height; y++)
    out.set(raw.subarray((height - 1 - y) * line, (height - y) * line), y * line);
  return out;
}

export function invert3(m) {
  const [a, b, c] = m[0], [d, e, f] = m[1], [g, h, i] = m[2];
  const A = e * i - f * h, B = -(d * i - f * g), C = d * h - e * g;
  const det = a * A + b * B + c * C;
  return [[A / det, -(b * i - c * h) / det, (b * f - c * e) / det],
          [B / det, (a * i - c * g) / det, -(a * f - c * d) / det],
          [C / det, -(a * h - b * g) / det, (a * e - b * d) / det]];
}

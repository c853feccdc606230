// The sender's side of a frame in the page (issue 30): head pose and expression code from one
// face's 2-D landmarks, the numbers plugins/pose/landmark.py computes from the same landmarks
// (tests/test_web_sender.py checks them against it):
//
// * the rigid pose: the stable landmarks against the subject's neutral face (the package's
//   face model: mean + identity), minimising the reprojection error in pixels with
//   Levenberg-Marquardt, as OpenCV's solvePnPRefineLM does after SQPnP -- started here from
//   Horn's closed-form rotation between the neutral face and the landmarks lifted to the
//   face's depth (a face fills a small cone, so that start is in the minimum's basin);
// * the expression: the ridge-damped linear solve of solve_expression, in float64.
//
// No imports: pure maths on arrays, so it runs in a page, a worker or node alike.
"use strict";

export function rodrigues(r) {  // axis-angle [3] -> row-major R [9]
  const theta = Math.hypot(r[0], r[1], r[2]);
  if (theta < 1e-12) return [1, -r[2], r[1], r[2], 1, -r[0], -r[1], r[0], 1];
  const k = r.map(v => v / theta), c = Math.cos(theta), s = Math.sin(theta), v = 1 - c;
  return [c + k[0] * k[0] * v, k[0] * k[1] * v - k[2] * s, k[0] * k[2] * v + k[1] * s,
          k[1] * k[0] * v + k[2] * s, c + k[1] * k[1] * v, k[1] * k[2] * v - k[0] * s,
          k[2] * k[0] * v - k[1] * s, k[2] * k[1] * v + k[0] * s, c + k[2] * k[2] * v];
}

export function axisAngle(R) {  // row-major R [9] -> axis-angle [3] (OpenCV's Rodrigues)
  const c = Math.min(Math.max((R[0] + R[4] + R[8] - 1) / 2, -1), 1), theta = Math.acos(c);
  const w = [R[7] - R[5], R[2] - R[6], R[3] - R[1]], s = Math.hypot(...w) / 2;
  if (s > 1e-6) return w.map(x => x * theta / (2 * s));
  if (c > 0) return w.map(x => x / 2);
  // theta near pi: the axis from the symmetric part
  const d = [R[0], R[4], R[8]].map(x => Math.sqrt(Math.max((x + 1) / 2, 0)));
  const i = d.indexOf(Math.max(...d)), axis = [0, 0, 0];
  axis[i] = d[i];
  for (let j = 0; j < 3; j++) if (j !== i) axis[j] = (R[i * 3 + j] + R[j * 3 + i]) / (4 * d[i]);
  const n = Math.hypot(...axis);
  return axis.map(x => x / n * theta);
}

function solve(A, b) {  // A x = b, A [n][n] symmetric positive definite-ish: Gaussian elimination
  const n = b.length, M = A.map((row, i) => [...row, b[i]]);
  for (let c = 0; c < n; c++) {
    let p = c;
    for (let r = c + 1; r < n; r++) if (Math.abs(M[r][c]) > Math.abs(M[p][c])) p = r;
    [M[c], M[p]] = [M[p], M[c]];
    for (let r = c + 1; r < n; r++) {
      const f = M[r][c] / M[c][c];
      for (let k = c; k <= n; k++) M[r][k] -= f * M[c][k];
    }
  }
  const x = new Array(n).fill(0);
  for (let r = n - 1; r >= 0; r--) {
    let s = M[r][n];
    for (let k = r + 1; k < n; k++) s -= M[r][k] * x[k];
    x[r] = s / M[r][r];
  }
  return x;
}

function jacobiEigen(N) {  // symmetric 4x4 -> [values, vectors (columns)] by Jacobi rotations
  const A = N.map(row => row.slice()), V = [0, 1, 2, 3].map(i => [0, 1, 2, 3].map(j => +(i === j)));
  for (let sweep = 0; sweep < 50; sweep++) {
    let off = 0;
    for (let p = 0; p < 4; p++) for (let q = p + 1; q < 4; q++) off += A[p][q] * A[p][q];
    if (off < 1e-30) break;
    for (let p = 0; p < 4; p++)
      for (let q = p + 1; q < 4; q++) {
        if (Math.abs(A[p][q]) < 1e-300) continue;
        const theta = (A[q][q] - A[p][p]) / (2 * A[p][q]);
        const t = Math.sign(theta || 1) / (Math.abs(theta) + Math.sqrt(theta * theta + 1));
        const c = 1 / Math.sqrt(t * t + 1), s = t * c;
        for (let k = 0; k < 4; k++) {
          const akp = A[k][p], akq = A[k][q];
          A[k][p] = c * akp - s * akq; A[k][q] = s * akp + c * akq;
        }
        for (let k = 0; k < 4; k++) {
          const apk = A[p][k], aqk = A[q][k];
          A[p][k] = c * apk - s * aqk; A[q][k] = s * apk + c * aqk;
        }
        for (let k = 0; k < 4; k++) {
          const vkp = V[k][p], vkq = V[k][q];
          V[k][p] = c * vkp - s * vkq; V[k][q] = s * vkp + c * vkq;
        }
      }
  }
  return [[0, 1, 2, 3].map(i => A[i][i]), V];
}

// Horn's rotation R (row-major) best mapping the centred points a onto b (least squares)
function horn(a, b) {
  const S = [0, 1, 2].map(i => [0, 1, 2].map(j => a.reduce((s, p, k) => s + p[i] * b[k][j], 0)));
  const [xx, xy, xz] = S[0], [yx, yy, yz] = S[1], [zx, zy, zz] = S[2];
  const N = [[xx + yy + zz, yz - zy, zx - xz, xy - yx],
             [yz - zy, xx - yy - zz, xy + yx, zx + xz],
             [zx - xz, xy + yx, -xx + yy - zz, yz + zy],
             [xy - yx, zx + xz, yz + zy, -xx - yy + zz]];
  const [values, V] = jacobiEigen(N);
  const best = values.indexOf(Math.max(...values)), [w, x, y, z] = V.map(row => row[best]);
  return [w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y),
          2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x),
          2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z];
}

function residuals(r, t, X, uv, K) {  // reprojection errors in pixels [2S]
  const R = rodrigues(r), out = new Float64Array(2 * X.length);
  for (let i = 0; i < X.length; i++) {
    const p = X[i], x = R[0] * p[0] + R[1] * p[1] + R[2] * p[2] + t[0],
          y = R[3] * p[0] + R[4] * p[1] + R[5] * p[2] + t[1],
          z = R[6] * p[0] + R[7] * p[1] + R[8] * p[2] + t[2];
    out[2 * i] = K[0][0] * x / z + K[0][2] - uv[i][0];
    out[2 * i + 1] = K[1][1] * y / z + K[1][2] - uv[i][1];
  }
  return out;
}

// head_to_camera (R row-major [9], t [3]) of the model points X [S][3] seen at uv [S][2]
export function solvePnP(X, uv, K) {
  const cx = K[0][2], cy = K[1][2], fx = K[0][0], fy = K[1][1];
  const mean = a => [0, 1, 2].map(i => a.reduce((s, p) => s + (p[i] || 0), 0) / a.length);
  const mX = mean(X), mU = mean(uv.map(p => [p[0], p[1], 0]));
  const spreadX = Math.sqrt(X.reduce((s, p) => s + (p[0] - mX[0]) ** 2 + (p[1] - mX[1]) ** 2, 0));
  const spreadU = Math.sqrt(uv.reduce((s, p) => s + ((p[0] - mU[0]) / fx) ** 2 +
                                              ((p[1] - mU[1]) / fy) ** 2, 0));
  const z0 = spreadX / Math.max(spreadU, 1e-12);  // the face's depth from its size
  const lifted = uv.map(p => [(p[0] - cx) / fx * z0, (p[1] - cy) / fy * z0, z0]);
  const mL = mean(lifted);
  const R0 = horn(X.map(p => p.map((v, i) => v - mX[i])), lifted.map(p => p.map((v, i) => v - mL[i])));
  let r = axisAngle(R0);
  let t = [0, 1, 2].map(i => mL[i] - (R0[i * 3] * mX[0] + R0[i * 3 + 1] * mX[1] + R0[i * 3 + 2] * mX[2]));
  let e = residuals(r, t, X, uv, K), cost = e.reduce((s, v) => s + v * v, 0), lambda = 1e-3;
  for (let iter = 0; iter < 60; iter++) {
    const J = [];  // central differences: 6 columns of [2S]
    for (let k = 0; k < 6; k++) {
      const h = k < 3 ? 1e-7 : 1e-7 * Math.max(1, Math.abs(t[2]));
      const rp = r.slice(), tp = t.slice(), rm = r.slice(), tm = t.slice();
      if (k < 3) { rp[k] += h; rm[k] -= h; } else { tp[k - 3] += h; tm[k - 3] -= h; }
      const ep = residuals(rp, tp, X, uv, K), em = residuals(rm, tm, X, uv, K);
      J.push(ep.map((v, i) => (v - em[i]) / (2 * h)));
    }
    const JtJ = J.map(a => J.map(b => a.reduce((s, v, i) => s + v * b[i], 0)));
    const Jte = J.map(a => a.reduce((s, v, i) => s + v * e[i], 0));
    let improved = false;
    for (let tries = 0; tries < 10 && !improved; tries++) {
      const A = JtJ.map((row, i) => row.map((v, j) => v + (i === j ? lambda * (1 + v) : 0)));
      const d = solve(A, Jte.map(v => -v));
      const rn = r.map((v, i) => v + d[i]), tn = t.map((v, i) => v + d[3 + i]);
      const en = residuals(rn, tn, X, uv, K), cn = en.reduce((s, v) => s + v * v, 0);
      if (cn < cost) {
        const step = Math.hypot(...d);
        r = rn; t = tn; e = en; improved = true;
        const done = cost - cn < 1e-13 * cost || step < 1e-12;
        cost = cn; lambda = Math.max(lambda / 10, 1e-12);
        if (done) return {R: rodrigues(r), t, rvec: r, rms: Math.sqrt(cost / X.length), iterations: iter + 1};
      } else lambda *= 10;
    }
    if (!improved) break;
  }
  return {R: rodrigues(r), t, rvec: r, rms: Math.sqrt(cost / X.length)};
}

// plugins/pose/landmark.py solve_expression: the ridge-damped code [C] under the pose
export function solveExpression(neutral, basis, landmarks, K, R, t, ridge) {
  const L = neutral.length, C = basis.length;
  const AtA = [...Array(C)].map(() => new Array(C).fill(0)), Atb = new Array(C).fill(0);
  const f = [K[0][0], K[1][1]], c = [K[0][2], K[1][2]];
  for (let l = 0; l < L; l++) {
    const p = neutral[l];
    const q = [0, 1, 2].map(i => R[i * 3] * p[0] + R[i * 3 + 1] * p[1] + R[i * 3 + 2] * p[2] + t[i]);
    const G = basis.map(b => [0, 1, 2].map(i => R[i * 3] * b[l][0] + R[i * 3 + 1] * b[l][1] +
                                                R[i * 3 + 2] * b[l][2]));  // [C][3]
    for (let a = 0; a < 2; a++) {
      const un = (landmarks[l][a] - c[a]) / f[a], scale = f[a] / Math.max(q[2], 1e-9);
      const row = G.map(g => (g[a] - un * g[2]) * scale), rhs = -(q[a] - un * q[2]) * scale;
      for (let i = 0; i < C; i++) {
        Atb[i] += row[i] * rhs;
        for (let j = 0; j < C; j++) AtA[i][j] += row[i] * row[j];
      }
    }
  }
  for (let i = 0; i < C; i++) AtA[i][i] += ridge;
  return solve(AtA, Atb);
}

// One frame of a fitted-code avatar: {R, t, rvec, code} from the landmarks [L][2] (pixels),
// with face = {mean [L][3], identityBasis [K][L][3], identity [K], expressionBasis [C][L][3],
// stable [S]}
export function landmarkPose(face, landmarks, K, ridge) {
  const neutral = face.mean.map((p, l) => p.map((v, i) => v + face.identityBasis.reduce(
    (s, b, k) => s + face.identity[k] * b[l][i], 0)));
  const fit = solvePnP(face.stable.map(s => neutral[s]), face.stable.map(s => landmarks[s]), K);
  const code = solveExpression(neutral, face.expressionBasis, landmarks, K, fit.R, fit.t, ridge);
  return {...fit, code};
}

// A web avatar package (framework/inference/web/package.py), fetched and verified: every file
// the manifest lists is checked against its size and SHA-256, the owner's Ed25519 signature of
// the manifest against the consent record's key, and what a renderer indexes against the
// manifest's numbers. Shared by both renderers (avatar.js: baked; splats.js: Gaussians).
"use strict";

const VERSION = 2;
const KINDS = ["baked", "splats"];

export function hex(buffer) {  // bytes -> lowercase hex
  return Array.from(new Uint8Array(buffer), b => b.toString(16).padStart(2, "0")).join("");
}

const VIEWS = {uint8: Uint8Array, uint16: Uint16Array, float16: Uint16Array,
               int32: Int32Array, float32: Float32Array};

export function halfToFloat(h) {  // IEEE binary16 bits -> number
  const e = (h >> 10) & 31, f = h & 1023, sign = h & 0x8000 ? -1 : 1;
  if (e === 0) return sign * f * 2 ** -24;
  if (e === 31) return f ? NaN : sign * Infinity;
  return sign * (1 + f / 1024) * 2 ** (e - 15);
}

export function cellBit(bits, c) { return (bits[c >> 3] >> (c & 7)) & 1; }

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
  if (manifest.version !== VERSION)
    throw new Error(`package version ${manifest.version}; this page reads version ${VERSION}`);
  if (!KINDS.includes(manifest.kind))
    throw new Error(`package kind ${manifest.kind}; this page draws ${KINDS.join(" and ")}`);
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
    // a copy when unaligned: a typed view needs its element size's alignment
    const buffer = bytes.byteOffset % View.BYTES_PER_ELEMENT ? bytes.slice().buffer : bytes.buffer;
    arrays[name] = new View(buffer, buffer === bytes.buffer ? bytes.byteOffset : 0, count);
  }
  manifest.signature = await verifySignature(manifest, manifestBytes, get);
  if ((manifest.deformer === null) !== (arrays.deformer_onnx === undefined))
    throw new Error("the package's deformer section and its deformer graph disagree");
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

// A package's deformer: the ONNX graph the export made from the plugin's own module
// (framework/inference/web/deformer_graph.py: code [C] -> moved points [N, 3]), run with ONNX
// Runtime Web's WASM backend, vendored with the page (page/vendor/, web/vendor.py) so nothing
// is fetched from elsewhere. One thread: threads need a cross-origin-isolated page, and the
// graph is small (the node network and a blend).
"use strict";

const query = new URL(import.meta.url).search;
let runtime = null;

async function ort() {
  if (!runtime) runtime = import("./vendor/ort.wasm.bundle.min.mjs" + query).then(module => {
    module.env.wasm.numThreads = 1;
    module.env.wasm.wasmPaths = {wasm: new URL("./vendor/ort-wasm-simd-threaded.wasm" + query,
                                                import.meta.url).href};
    return module;
  });
  return runtime;
}

export class FrameWarp {
  // throws a one-line reason when the graph does not load or does not map a code to points
  static async create(manifest, bytes) {
    const module = await ort();
    let session;
    try {
      session = await module.InferenceSession.create(bytes, {executionProviders: ["wasm"]});
    } catch (err) {
      throw new Error("the deformer graph does not load: " + String(err.message || err).split("\n")[0]);
    }
    const warp = new FrameWarp(module, session, manifest.avatar.code_dim, manifest.deformer.points);
    const moved = await warp.points(new Float32Array(warp.codeDim));
    if (moved.length !== warp.count * 3) throw new Error(`the deformer graph gives ` +
      `${moved.length / 3} points, the manifest says ${warp.count}`);
    return warp;
  }

  constructor(module, session, codeDim, count) {
    this.module = module; this.session = session; this.codeDim = codeDim; this.count = count;
  }

  // the moved points [N * 3] for one code (the frame's warp: ~ms on one WASM thread)
  async points(code) {
    const input = new this.module.Tensor("float32", Float32Array.from(code), [this.codeDim]);
    const out = await this.session.run({code: input});
    return out.moved.data;
  }
}

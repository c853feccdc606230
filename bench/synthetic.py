"""Synthetic-clip cost per frame: mesh deformation, BVH build, ray casting, side by side.

Compares rebuilding the whole Embree BVH every frame with reusing the static part's BVH (what
``framework.data.raycast.Raycaster`` does), at a few image sizes. Prints a table, writes JSON.

    python bench/synthetic.py --frames 10 --out bench_synthetic.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=10)
    parser.add_argument("--sizes", default="224x224,320x240,640x480", help="WxH,...")
    parser.add_argument("--out", default="bench_synthetic.json")
    args = parser.parse_args()

    from framework.data.raycast import Raycaster, render_mesh
    from framework.data.synthetic import SyntheticConfig, motion
    from framework.data.synthetic_head import SyntheticHead
    from framework.geometry.cameras import intrinsics_from_fov
    from framework.geometry.rigid import invert_rigid

    t0 = time.perf_counter()
    head = SyntheticHead(0)
    build_s = time.perf_counter() - t0
    rows = []
    for size in args.sizes.split(","):
        W, H = (int(v) for v in size.split("x"))
        cfg = SyntheticConfig(num_frames=args.frames, width=W, height=H)
        T, expression = motion(cfg)
        K = intrinsics_from_fov(cfg.fov, W, H)
        for reuse in (False, True):
            caster = Raycaster()
            mesh_ms, render_ms = [], []
            for f in range(args.frames):
                t = time.perf_counter()
                mesh = head.mesh(expression[f])
                if not reuse:
                    mesh = dataclasses.replace(mesh, static_faces=0, static_key=None)
                t1 = time.perf_counter()
                render_mesh(mesh, K, invert_rigid(T[f]), (H, W), cfg.background, caster)
                t2 = time.perf_counter()
                mesh_ms.append(1e3 * (t1 - t))
                render_ms.append(1e3 * (t2 - t1))
            rows.append({"size": size, "static_bvh_reused": reuse,
                         "mesh_ms": float(np.median(mesh_ms)),
                         "render_ms": float(np.median(render_ms)),
                         "frame_ms": float(np.median(np.add(mesh_ms, render_ms)))})
    print(f"head construction: {build_s:.2f} s; {len(head.skin_faces) + len(head.part_faces)} "
          f"faces; median of {args.frames} frames")
    print(f"{'size':>9} {'static BVH':>10} {'mesh ms':>8} {'render ms':>9} {'frame ms':>8}")
    for r in rows:
        print(f"{r['size']:>9} {'reused' if r['static_bvh_reused'] else 'rebuilt':>10} "
              f"{r['mesh_ms']:8.1f} {r['render_ms']:9.1f} {r['frame_ms']:8.1f}")
    with open(args.out, "w") as fh:
        json.dump({"head_build_s": build_s, "frames": args.frames, "rows": rows}, fh, indent=2)


if __name__ == "__main__":
    main()

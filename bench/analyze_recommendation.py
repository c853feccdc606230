"""Is task=analyze's recommended preset no worse than the default, and cheaper? Measured.

One synthetic dataset (task=preprocess), task=analyze on it, then the same train -> evaluate job
(task=main on that dataset, same budget) twice: with the default config and with the recommended
preset (``--config-dir <analyze run> preset=recommended``). Prints a side-by-side table (PSNR on
held-out frames and novel views, ms/frame, samples/ray, train seconds, parameters) and writes
JSON. Both jobs use the base preset's budgets (``--base``) so only the components differ. The
two avatars are then re-timed interleaved in one process (``ms_per_frame_interleaved``: the
comparison to trust; each job's own ``ms_per_frame`` was taken at a different moment).

    python bench/analyze_recommendation.py --frames 24 --size 32 --steps 150   # ~10 min, 2 cores
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
KEYS = ("psnr_val", "psnr_novel", "ssim_val", "ms_per_frame_interleaved", "ms_per_frame",
        "samples_per_ray", "train_seconds", "parameters", "peak_memory_mb")


def run(args, label: str, log: Path) -> None:
    started = time.perf_counter()
    with open(log, "w") as out:
        code = subprocess.call([sys.executable, "-m", "framework.run", *args], cwd=REPO,
                               stdout=out, stderr=subprocess.STDOUT)
    if code:
        sys.exit(f"{label} failed (exit {code}); see {log}")
    print(f"{label}: {time.perf_counter() - started:.0f} s")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("/tmp/roundtable-analyze-bench"))
    parser.add_argument("--frames", type=int, default=24)
    parser.add_argument("--size", type=int, default=32)
    parser.add_argument("--steps", type=int, default=150)
    parser.add_argument("--base", default="fast", help="preset whose budgets both jobs use")
    parser.add_argument("--json", type=Path, default=REPO / "bench" / "results" /
                        "analyze_recommendation.json")
    a = parser.parse_args()
    out = a.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    budget = [f"train.steps={a.steps}", "train.max_seconds=0", f"data.image_size={a.size}",
              "render.turntable_frames=2", "render.size=32"]
    run(["task=preprocess", f"data.num_frames={a.frames}", f"data.image_size={a.size}",
         "task.novel_every=6", f"hydra.run.dir={out}/pre"], "preprocess", out / "pre.log")
    dataset = out / "pre" / "dataset"
    run(["task=analyze", f"task.dataset={dataset}", f"task.base_preset={a.base}",
         f"hydra.run.dir={out}/analyze"], "analyze", out / "analyze.log")
    jobs = {"default": [f"preset={a.base}"],
            "recommended": ["--config-dir", str(out / "analyze"), "preset=recommended"]}
    results = {}
    for label, extra in jobs.items():
        run([*extra, "task=main", f"train.dataset={dataset}", *budget,
             f"hydra.run.dir={out}/{label}"], label, out / f"{label}.log")
        results[label] = json.loads((out / label / "metrics.json").read_text())
    from framework.inference.evaluation import interleaved_ms_per_frame  # both avatars, side by side

    retimed = interleaved_ms_per_frame({j: out / j / "train" / "checkpoint.pt" for j in jobs},
                                       rounds=5, frames=3)
    for label, ms in retimed.items():
        results[label]["ms_per_frame_interleaved"] = ms
    recommended = (out / "analyze" / "preset" / "recommended.yaml").read_text()
    print(f"\nrecommended preset:\n{recommended}")
    print(f"| metric | {' | '.join(results)} |\n|---|" + "---|" * len(results))
    for key in KEYS:
        cells = [f"{results[j].get(key, float('nan')):.4g}" for j in results]
        print(f"| {key} | {' | '.join(cells)} |")
    a.json.parent.mkdir(parents=True, exist_ok=True)
    a.json.write_text(json.dumps({
        "date": time.strftime("%Y-%m-%d %H:%M"), "machine": platform.platform(),
        "cpus": os.cpu_count(), "args": {k: str(v) for k, v in vars(a).items()},
        "recommended_preset": recommended,
        "results": {j: {k: results[j].get(k) for k in KEYS} for j in results}}, indent=2))
    print(f"\nwrote {a.json}")


if __name__ == "__main__":
    main()

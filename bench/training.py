"""Training cost, torch vs Warp kernels: ms per step and held-out PSNR after N steps.

The main job's configuration (``preset=balanced`` unless overridden) on its own synthetic data,
trained twice in one process from the same seed -- once with the plain-torch hash encoder and
compositor (``encoder.kernels=torch train.kernels=torch``), once with the fused Warp kernels
(the defaults) -- step by step in turn, so the machine's load drifts over both alike. Each
trainer keeps its own global RNG state between its steps, so both see exactly the batches and
stratified offsets a standalone run with that seed would. Then each is evaluated on the
held-out frames (the product's ``evaluate``).

    python bench/training.py [--steps 200] [--dataset <dir>] [overrides ...]

Prints a table, writes bench/results/training.json and training.png.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

import torch

RESULTS = Path(__file__).parent / "results"
ARMS = {"torch": ["encoder.kernels=torch", "train.kernels=torch"], "warp": []}


def compose(overrides):
    from hydra import compose as hydra_compose
    from hydra import initialize_config_module

    from framework.core.discovery import load_plugins

    load_plugins()
    with initialize_config_module("conf", version_base="1.3"):
        return hydra_compose("config", overrides=list(overrides))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--dataset", help="a preprocessed dataset (default: the main job's "
                                          "synthetic data, preprocessed here)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", default=str(RESULTS / "training"))
    parser.add_argument("overrides", nargs="*")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    from omegaconf import open_dict

    from framework.core import registry
    from framework.core.config import InferenceConfig
    from framework.core.io import atomic_path, write_json
    from framework.data.dataset import Dataset
    from framework.rendering.avatar import load_avatar
    from framework.inference.evaluation import evaluate
    from framework.training.trainer import Trainer

    work = Path(tempfile.mkdtemp(prefix="bench-training-"))
    base = [f"train.steps={args.steps}", "train.max_seconds=0", "train.val_every=100000",
            "train.checkpoint_every=100000", *args.overrides]
    dataset_dir = args.dataset
    if not dataset_dir:
        cfg = compose(["task=preprocess", *base])
        registry.build("task", cfg.task).run(cfg, work / "pre")
        dataset_dir = str(work / "pre" / "dataset")
    dataset = Dataset.load(dataset_dir)
    trainers, rng, ms = {}, {}, {arm: [] for arm in ARMS}
    for arm, extra in ARMS.items():
        cfg = compose([*base, *extra])
        with open_dict(cfg):
            cfg.train.dataset = dataset_dir
            cfg.train.checkpoint = str(work / arm / "checkpoint.pt")
        trainers[arm] = Trainer(cfg, dataset, work / arm, "cpu")  # seeds the global RNG
        rng[arm] = torch.get_rng_state()
    for _ in range(args.steps):
        for arm, trainer in trainers.items():
            torch.set_rng_state(rng[arm])
            start = time.perf_counter()
            trainer.train_step()
            ms[arm].append(1000 * (time.perf_counter() - start))
            rng[arm] = torch.get_rng_state()
    rows = {}
    for arm, trainer in trainers.items():
        trainer.save()
        avatar = load_avatar(trainer.ckpt_path)
        metrics = evaluate(avatar, avatar.renderer(InferenceConfig(kernels=arm)), dataset,
                           work / arm)
        steady = ms[arm][10:] or ms[arm]  # the first steps pay for kernel compilation
        rows[arm] = {"ms_per_step_median": statistics.median(steady),
                     "ms_per_step_p95": sorted(steady)[int(0.95 * (len(steady) - 1))],
                     "first_step_ms": ms[arm][0], "psnr_val": metrics["psnr_val"],
                     "psnr_masked_val": metrics["psnr_masked_val"],
                     "ssim_val": metrics["ssim_val"]}
    speedup = rows["torch"]["ms_per_step_median"] / rows["warp"]["ms_per_step_median"]
    load = os.getloadavg()
    info = {"date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "load_average": load,
            "machine": f"{os.cpu_count()} CPU cores, torch {torch.__version__}, "
                       f"{args.threads} threads", "steps": args.steps,
            "batch_rays": trainers["warp"].opts.batch_rays, "overrides": args.overrides,
            "speedup": speedup,
            "psnr_difference_db": rows["warp"]["psnr_val"] - rows["torch"]["psnr_val"]}
    print(f"{info['machine']}; load average {load[0]:.2f} {load[1]:.2f}; {args.steps} steps "
          f"of {info['batch_rays']} rays, interleaved")
    print("| kernels | ms/step median | p95 | first step | held-out PSNR | masked PSNR | SSIM |")
    print("|---|---|---|---|---|---|---|")
    for arm, r in rows.items():
        print(f"| {arm} | {r['ms_per_step_median']:.1f} | {r['ms_per_step_p95']:.1f} | "
              f"{r['first_step_ms']:.0f} | {r['psnr_val']:.2f} | {r['psnr_masked_val']:.2f} | "
              f"{r['ssim_val']:.3f} |")
    print(f"speed-up {speedup:.2f}x; PSNR warp - torch {info['psnr_difference_db']:+.2f} dB")
    out = Path(args.out)
    write_json(out.with_suffix(".json"), {"info": info, "rows": rows})
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(8, 3.2))
    for arm in ARMS:
        axes[0].plot(ms[arm], label=arm, lw=0.8)
    axes[0].set(xlabel="step", ylabel="ms per step", yscale="log", title="training step")
    axes[0].legend()
    axes[1].bar(list(rows), [r["psnr_val"] for r in rows.values()], color=["C0", "C1"])
    axes[1].set(ylabel="held-out PSNR (dB)", title=f"after {args.steps} steps")
    fig.suptitle(f"{info['machine']}, load {load[0]:.2f}, {info['date']}", fontsize=8)
    fig.tight_layout()
    with atomic_path(out.with_suffix(".png")) as tmp:
        fig.savefig(tmp, dpi=110)
    print(f"wrote {out.with_suffix('.json')} and {out.with_suffix('.png')}")


if __name__ == "__main__":
    main()

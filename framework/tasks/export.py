"""``task=export``: a checkpoint's radiance function as ONNX, verified against PyTorch; with
``export.format=web`` a baked avatar's web package (framework/inference/web/package.py).

Writes ``<export.output or run dir/onnx>/`` (radiance.onnx, density.onnx, frame.onnx for a
deformer with per-frame work, export.json; see framework/inference/onnx_export.py). Render, evaluate and stream
then take ``inference.backend=onnx inference.onnx_model=<that directory>``.
"""

from pathlib import Path

from framework.core.config import device_of
from framework.core.contracts import Task
from framework.core.registry import register


@register("task", "export")
class ExportTask(Task):
    """Export the trained field (deformer + encoders + MLPs) to ONNX and verify it."""

    def check(self, cfg, output_dir):
        from framework.core.io import require_writable

        require_writable("export.output", self._output(cfg, output_dir).parent)

    @staticmethod
    def _output(cfg, output_dir) -> Path:
        return Path(cfg.export.output) if cfg.export.output else \
            Path(output_dir) / ("web" if cfg.export.format == "web" else "onnx")

    def run(self, cfg, output_dir):
        from omegaconf import OmegaConf

        from framework.inference.loading import avatar_path, load_avatar
        from framework.inference.onnx_export import export_onnx

        opts = OmegaConf.to_object(cfg.export)
        avatar = load_avatar(avatar_path(cfg), device_of(cfg))
        out = self._output(cfg, output_dir)
        if opts.format == "web":  # a baked avatar for the browser path (docs/live.md)
            from framework.inference.web.package import export_web
            from framework.inference.web.provenance import owner_signature

            consent, sign, made = owner_signature(opts.signing_key, opts.owner, opts.source_clip) \
                if opts.signing_key else (None, None, False)
            metrics = export_web(avatar, out, consent, sign, cfg.inference.warp_grid_res)
            print(f"export: {out} (web package, {metrics['package_bytes'] / 2 ** 20:.2f} MiB, "
                  + (f"signed by {opts.owner}" + (f", new key {Path(opts.signing_key).resolve()}" if made else "")
                     if consent else "unsigned") + ")")
            return metrics
        metrics = export_onnx(avatar.graph, out, opts.verify_samples, seed=cfg.seed,
                              tolerance=opts.tolerance, source=str(cfg.avatar))
        print(f"export: {out} (max |d sigma| {metrics['sigma_max_abs_diff']:.2e}, "
              f"max |d rgb| {metrics['rgb_max_abs_diff']:.2e} on {metrics['samples']} random "
              f"samples); use it with inference.backend=onnx inference.onnx_model={out}")
        return metrics

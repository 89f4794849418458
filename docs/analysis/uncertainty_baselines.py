"""How much Z3D's per-pixel spread says about its error, beside trivial per-pixel predictors (docs/models.md, T5).

    python3 docs/analysis/uncertainty_baselines.py --data data/toy112 --split test \
        [--checkpoint toy] [--samples 20] [--uncertainty-samples 16]

The samples and the measurement of `z3d analyze z3d`'s uncertainty row (the first `--samples`
1->1 samples of the split, one per scene and bucket, 50 Euler steps, seed 0, the |error| of the
model's point estimate against the GT depth over each target's valid pixels): Spearman's rank
correlation of that |error| with each predictor, averaged over the targets. The predictors: the
std of the `--uncertainty-samples` samples (the shipped uncertainty); that std relative to the
depth; the depth itself; the pixels no source sees (`target_pixels_seen`, from the GT); the pixels
no source point of the 3DFM's depth landed on (the pipeline's `reprojected_depth`); the distance
to the nearest pixel one landed on; the point estimate's log-depth gradient magnitude (its
edges); the DPT head's inverse confidence; the log gap to the landed depth; with an error
head, its expected error. Prints one JSON line: predictor -> [mean Spearman, targets].
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch
from scipy.ndimage import distance_transform_edt

from z3d.eval.diagnostics import DiagnosticsConfig, uncertainty_inputs, view_errors
from z3d.eval.metrics.uncertainty import spearman
from z3d.eval.runner import target_pixels_seen
from z3d.pipeline import Z3DPipeline


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True)
    parser.add_argument("--split", default="test")
    parser.add_argument("--checkpoint", default="toy")
    parser.add_argument("--samples", type=int, default=20)
    parser.add_argument("--uncertainty-samples", type=int, default=16)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    pipeline = Z3DPipeline.from_pretrained(args.checkpoint)
    config = DiagnosticsConfig(
        split=args.split, samples=args.samples, uncertainty_samples=args.uncertainty_samples
    )
    rhos: dict[str, list[float]] = {}
    for sample, pred in uncertainty_inputs(pipeline, args.data, config):
        seen = target_pixels_seen(sample)  # [S_tgt, H, W]
        for v, valid, err in view_errors(sample, pred):
            keep = valid.numpy()  # [H, W]
            std, depth = pred.depth_std[v].numpy()[keep], pred.depth[v].numpy()[keep]
            landed = (pred.reprojected_depth[v] > 0).numpy()  # 0 where no source point landed
            gy, gx = np.gradient(pred.depth[v].clamp_min(1e-6).log().numpy())  # [H, W] each
            predictors = {
                "std": std,
                "std / depth": std / depth,
                "depth": depth,
                "unseen": (~seen[v]).numpy()[keep].astype(np.float64),
                "no source point": (~landed)[keep].astype(np.float64),
                "|grad log depth|": np.hypot(gx, gy)[keep],
                "1 / head confidence": 1.0 / pred.depth_conf[v].numpy()[keep],
            }
            if pred.depth_error is not None:
                predictors["the error head's expected error"] = pred.depth_error[v].numpy()[keep]
            if landed.any():
                predictors["distance to a landed point"] = distance_transform_edt(~landed)[keep]
                gap = (pred.depth[v] / pred.reprojected_depth[v].clamp_min(1e-6)).log().abs().numpy()
                predictors["|log depth / landed depth|"] = np.where(landed, gap, 0.0)[keep]
            for name, x in predictors.items():
                rho = spearman(x, err)
                if np.isfinite(rho):
                    rhos.setdefault(name, []).append(rho)
    print(json.dumps({k: [round(float(np.mean(v)), 3), len(v)] for k, v in rhos.items()}))


if __name__ == "__main__":
    main()

"""Quality against denoiser evaluations (NFE) for every solver, on held-out rooms.

For each protocol (1→1, 2→4), solver (:data:`z3d.diffusion.sampling.SOLVERS`) and NFE budget,
Z3D draws ``--draws`` samples per held-out sequence through the pipeline. Each draw is scored
on its own (the per-view IRLS scale-and-shift alignment of the runner, DECISIONS §13):
AbsRel, δ<1.25 and the Wasserstein-1 distance between the prediction's and the ground truth's
depth-gradient distributions. Beside them:

* ``diversity``: the per-pixel standard deviation across the draws (aligned depth, relative to
  the ground truth), averaged over valid pixels — 0 for a sampler that ignores its noise;
* ``to_ref``: the mean relative distance of a draw to the same-noise draw of the reference
  setting (Euler at the largest NFE), i.e. how far the ODE solution still is from the
  reference one.

Every setting sees the same sequences and the same noise (the runner's per-sample seeds), so
the rows are paired. A solver's steps are the most whose NFE fits the budget (Heun's ``N``
steps cost ``2N − 1``); the table gives the NFE actually spent.

    python benchmarks/solvers.py --checkpoint toy --data data/toy112 --split test \\
        --num-sequences 20 --draws 2 --out benchmarks/results/solvers \\
        --plot docs/images/solvers_nfe.png

Rerun with ``--checkpoint`` on any bundle or Z3D pipeline directory after retraining.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import torch

from z3d.diffusion.sampling import SOLVER_NAMES, solver_nfe, steps_for_nfe
from z3d.eval.loading import build_methods, method_sources
from z3d.eval.methods import Z3D
from z3d.eval.metrics.alignment import AlignmentConfig, align_with_config
from z3d.eval.metrics.depth import depth_metrics
from z3d.eval.metrics.gradients import compare_depth_gradients
from z3d.eval.metrics.names import ABS_REL, DELTA1, GRAD_WASSERSTEIN
from z3d.eval.runner import EvalConfig, iter_samples, sample_id, sample_seed
from z3d.model import source_depth_scale

METRICS = (ABS_REL, DELTA1, GRAD_WASSERSTEIN, "diversity", "to_ref")


def _score(draws: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor, ref: torch.Tensor | None) -> dict:
    """Per-draw metrics (averaged over draws), the draws' spread and the distance to ``ref``.

    Shapes:
        draws, ref [N, S_tgt, H, W]; gt, valid [S_tgt, H, W].
    """
    config = AlignmentConfig()
    keep = valid.flatten(1).any(1)
    gt, valid = gt[keep], valid[keep]
    aligned, per_draw = [], []
    for depth in draws[:, keep]:
        ok = valid & torch.isfinite(depth)
        depth_aligned = align_with_config(depth, gt, ok, config=config).depth
        metrics = {k: float(v.mean()) for k, v in depth_metrics(depth_aligned, gt, ok).items()}
        metrics.update(compare_depth_gradients(depth_aligned, gt, ok))
        per_draw.append(metrics)
        aligned.append(depth_aligned)
    stack = torch.stack(aligned)  # [N, S, H, W]
    out = {k: sum(m[k] for m in per_draw) / len(per_draw) for k in (ABS_REL, DELTA1, GRAD_WASSERSTEIN)}
    rel = stack.std(0, correction=0) / gt.clamp_min(1e-6)
    out["diversity"] = float(rel[valid].mean()) if stack.shape[0] > 1 else float("nan")
    if ref is not None:
        out["to_ref"] = float(((stack - ref).abs() / gt.clamp_min(1e-6))[:, valid].mean())
    return out, stack


def run_protocol(args, protocol: str) -> list[dict]:
    sources = method_sources(args.checkpoint, protocol=protocol)
    methods, _ = build_methods(sources, names=(Z3D,), num_steps=1, num_samples=args.draws)
    pipeline = methods[0].pipeline
    per_bucket = max(1, args.num_sequences // 2)
    config = EvalConfig(protocol=protocol, split=args.split, max_per_scene=1, max_per_bucket=per_bucket)
    samples = [sample for _, sample in iter_samples(args.data, config)][: args.num_sequences]
    budgets = sorted(args.nfe)
    # One run per distinct (solver, steps): Heun's budgets 1 and 2 are both 1 step.
    settings = list({(s, steps_for_nfe(s, b)): (s, b) for s in args.solvers for b in budgets}.values())
    ref_setting = ("euler", budgets[-1])
    settings.sort(key=lambda sb: sb != ref_setting)  # the reference first: the others compare to it
    sums: dict[tuple[str, int], dict] = {}
    seconds: dict[tuple[str, int], float] = {}
    for index, sample in enumerate(samples):
        print(f"  {protocol}: sequence {index + 1}/{len(samples)}", file=sys.stderr, flush=True)
        sid = sample_id(sample.meta)
        src, tgt = sample.sources, sample.targets
        scale = float(source_depth_scale(src.depth[None], src.valid[None])[0])
        ref = None
        for solver, budget in settings:
            steps = steps_for_nfe(solver, budget)
            start = time.perf_counter()
            pred = pipeline(
                src.images, targets_cam_from_world=tgt.cam_from_world, targets_K=tgt.K,
                source_cam_from_world=src.cam_from_world, metric_scale=scale, num_steps=steps,
                num_samples=args.draws, seed=sample_seed(args.seed, sid), solver=solver,
            )  # fmt: skip
            seconds[(solver, budget)] = seconds.get((solver, budget), 0.0) + time.perf_counter() - start
            metrics, aligned = _score(pred.depth_samples, tgt.depth, tgt.valid, ref)
            if (solver, budget) == ref_setting:
                ref = aligned
            acc = sums.setdefault((solver, budget), {})
            for k, v in metrics.items():
                acc[k] = acc.get(k, 0.0) + v
    rows = []
    for solver, budget in sorted(sums, key=lambda sb: (args.solvers.index(sb[0]), sb[1])):
        steps = steps_for_nfe(solver, budget)
        means = {k: v / len(samples) for k, v in sums[(solver, budget)].items()}
        rows.append({
            "protocol": protocol, "solver": solver, "nfe_budget": budget, "steps": steps,
            "nfe": solver_nfe(solver, steps), "num_sequences": len(samples), "draws": args.draws,
            "s_per_sequence": seconds[(solver, budget)] / len(samples), **means,
        })  # fmt: skip
        print(_format_row(rows[-1]), flush=True)
    return rows


def _format_row(r: dict) -> str:
    return (
        f"| {r['protocol']} | {r['solver']} | {r['nfe']} | {r['steps']} | {r[ABS_REL]:.4f} | "
        f"{r[DELTA1]:.4f} | {r[GRAD_WASSERSTEIN]:.4f} | {r['diversity']:.4f} | {r.get('to_ref', 0.0):.4f} | "
        f"{r['s_per_sequence']:.2f} |"
    )


HEADER = (
    "| protocol | solver | NFE | steps | AbsRel ↓ | δ<1.25 ↑ | grad W1 ↓ | diversity | to ref | s/seq |\n"
    "|---|---|---|---|---|---|---|---|---|---|"
)


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    protocols = sorted({r["protocol"] for r in rows})
    panels = ((ABS_REL, "AbsRel ↓"), (DELTA1, "δ<1.25 ↑"), (GRAD_WASSERSTEIN, "gradient W1 ↓"),
              ("diversity", "diversity (rel. std over draws)"))  # fmt: skip
    fig, axes = plt.subplots(len(protocols), len(panels), figsize=(4 * len(panels), 3.2 * len(protocols)),
                             squeeze=False)  # fmt: skip
    for i, protocol in enumerate(protocols):
        for j, (key, label) in enumerate(panels):
            ax = axes[i][j]
            for solver in dict.fromkeys(r["solver"] for r in rows):
                pts = sorted(
                    (r["nfe"], r[key]) for r in rows if r["protocol"] == protocol and r["solver"] == solver
                )
                ax.plot([p[0] for p in pts], [p[1] for p in pts], marker="o", label=solver)
            ax.set_xscale("log")
            ax.set_xlabel("denoiser evaluations (NFE)")
            ax.set_title(f"{protocol}: {label}", fontsize=10)
            ax.grid(alpha=0.3)
    axes[0][0].legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--checkpoint", default="toy", help="a model bundle, 'toy', or a Z3D pipeline directory"
    )
    parser.add_argument("--data", default="data/toy112", help="dataset root with mined scenes")
    parser.add_argument("--split", default="test")
    parser.add_argument("--protocols", default="1to1,2to4")
    parser.add_argument("--solvers", default=",".join(SOLVER_NAMES))
    parser.add_argument("--nfe", default="1,2,4,8,16,50", help="comma list of NFE budgets")
    parser.add_argument("--num-sequences", type=int, default=20, help="held-out sequences per protocol")
    parser.add_argument("--draws", type=int, default=2, help="samples per sequence (>= 2 for diversity)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads")
    parser.add_argument("--out", default=None, help="write <out>.json and <out>.md")
    parser.add_argument("--plot", default=None, help="write the plot (PNG) here")
    parser.add_argument(
        "--from-json", default=None, help="comma list of earlier --out JSONs: only merge, tabulate and plot"
    )
    args = parser.parse_args(argv)
    if args.from_json:
        rows = [r for path in args.from_json.split(",") for r in json.loads(Path(path).read_text())["rows"]]
        _write(rows, args, seconds=None)
        return rows
    args.protocols = [p.strip() for p in args.protocols.split(",") if p.strip()]
    args.solvers = [s.strip() for s in args.solvers.split(",") if s.strip()]
    args.nfe = [int(n) for n in args.nfe.split(",") if n.strip()]
    if args.threads:
        torch.set_num_threads(args.threads)
    start = time.perf_counter()
    print(f"checkpoint {args.checkpoint}, {args.data}/{args.split}, {args.num_sequences} sequences x "
          f"{args.draws} draws, CPU {platform.processor() or platform.machine()} x{torch.get_num_threads()}")  # fmt: skip
    print(HEADER)
    rows = []
    for protocol in args.protocols:
        rows += run_protocol(args, protocol)
    elapsed = time.perf_counter() - start
    print(f"\n{elapsed:.0f} s in all")
    _write(rows, args, seconds=elapsed)
    return rows


def _write(rows: list[dict], args, *, seconds: float | None) -> None:
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        meta = {k: v for k, v in vars(args).items() if k not in ("out", "plot")}
        payload = {"args": meta, "seconds": seconds, "rows": rows}
        out.with_suffix(".json").write_text(json.dumps(payload, indent=2))
        out.with_suffix(".md").write_text(HEADER + "\n" + "\n".join(_format_row(r) for r in rows) + "\n")
    if args.plot:
        plot(rows, Path(args.plot))


if __name__ == "__main__":
    main()

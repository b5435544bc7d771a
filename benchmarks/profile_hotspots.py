"""Where the time of an update and of ``predict`` goes: torch.profiler's operator table (self CPU time) and the
matrix-multiply FLOPs per call, for CoQL, IQL and Diffusion-QL updates and for ``predict`` on 1 and 16 observations.

Writes ``benchmarks/results/profile_ops.md`` (the findings are in ``profile.md`` beside it).
Example: ``python benchmarks/profile_hotspots.py --updates 20 --predict-calls 50``
"""

import argparse
import platform
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import torch as th
from torch.profiler import ProfilerActivity, profile

from sb3_coql import ALGORITHMS
from update_speed import OBSERVATION_DIM, BoxEnv, random_dataset

RESULTS = Path(__file__).parent / "results"
ROW_LIMIT = 12


def summarize(prof: profile, n_calls: int, title: str) -> tuple[list[str], float, float]:
    """Markdown table of the operators with most self CPU time; returns it, ms per call and matmul GFLOP per call."""
    events = sorted(prof.key_averages(), key=lambda event: event.self_cpu_time_total, reverse=True)
    total_us = sum(event.self_cpu_time_total for event in events)
    matmul_flops = sum(event.flops for event in events if event.key in ("aten::addmm", "aten::mm", "aten::bmm", "aten::baddbmm"))
    lines = [f"### {title}", "", f"{total_us / 1000 / n_calls:.2f} ms of CPU per call, "
             f"{matmul_flops / 1e9 / n_calls:.3f} GFLOP of matrix products per call", "",
             "| operator | self CPU % | self CPU per call (ms) | calls per call |", "|---|---|---|---|"]
    for event in events[:ROW_LIMIT]:
        lines.append(f"| `{event.key}` | {100 * event.self_cpu_time_total / total_us:.1f} "
                     f"| {event.self_cpu_time_total / 1000 / n_calls:.3f} | {event.count / n_calls:.0f} |")
    return [*lines, ""], total_us / 1000 / n_calls, matmul_flops / 1e9 / n_calls


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--updates", type=int, default=20)
    parser.add_argument("--predict-calls", type=int, default=50)
    parser.add_argument("--n-diffusion-steps", type=int, default=5)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--output", default=str(RESULTS / "profile_ops.md"))
    args = parser.parse_args()

    dataset = random_dataset()
    sections: list[str] = []
    summary: list[str] = []
    for algo in ("coql", "iql", "diffusion_ql"):
        chain = {} if algo == "iql" else {"n_diffusion_steps": args.n_diffusion_steps}
        model = ALGORITHMS[algo]("MlpPolicy", BoxEnv(), dataset=dataset, seed=0, device=args.device, **chain)
        model._setup_learn(1)
        model.train(gradient_steps=5, batch_size=256)  # warm-up
        with profile(activities=[ProfilerActivity.CPU], with_flops=True) as prof:
            model.train(gradient_steps=args.updates, batch_size=256)
        lines, ms, gflop = summarize(prof, args.updates, f"{algo} update (batch 256{'' if algo == 'iql' else f', T={args.n_diffusion_steps}'})")
        sections += lines
        summary.append(f"| {algo} update | {ms:.2f} | {gflop:.3f} |")

    model = ALGORITHMS["coql"]("MlpPolicy", BoxEnv(), dataset=dataset, seed=0, device=args.device,
                               n_diffusion_steps=args.n_diffusion_steps)
    for n_observations in (1, 16):
        observations = np.zeros((n_observations, OBSERVATION_DIM), np.float32)
        for _ in range(10):
            model.predict(observations, deterministic=True)
        with profile(activities=[ProfilerActivity.CPU], with_flops=True) as prof:
            for _ in range(args.predict_calls):
                model.predict(observations, deterministic=True)
        title = f"coql predict, {n_observations} observation(s), N=50, T={args.n_diffusion_steps}"
        lines, ms, gflop = summarize(prof, args.predict_calls, title)
        sections += lines
        summary.append(f"| {title} | {ms:.2f} | {gflop:.3f} |")

    header = [
        "# Operator profile (torch.profiler, self CPU time)",
        "",
        f"{datetime.now(timezone.utc).isoformat(timespec='seconds')}, {platform.platform()}, torch {th.__version__}, "
        f"{th.get_num_threads()} thread(s), device {args.device}; Hopper-sized problem ({OBSERVATION_DIM}-d observations, "
        "3-d actions), default networks. Profiler overhead included; the machine is shared, so absolute times are noisy.",
        "",
        "| measured | CPU ms per call | matrix-product GFLOP per call |",
        "|---|---|---|",
        *summary,
        "",
    ]
    Path(args.output).write_text("\n".join(header + sections))
    print("\n".join(header + sections))


if __name__ == "__main__":
    main()

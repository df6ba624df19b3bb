"""
What makes SB3's SAC gradient step cheaper on this CPU without changing the algorithm: torch threads, Adam's
implementation (``foreach`` / ``fused``), ``torch.compile`` of the actor and the critics, flushing denormals, skipping
the critic's weight gradients in the actor loss (which SB3 computes and discards); and
the floor under all of them: the step's floating-point operations (counted with ``torch.utils.flop_counter``) over
the machine's matrix-multiply rate at the step's largest shape (256 x 256 x 256). One SAC gradient step = SB3's
``SAC.train(gradient_steps=1)`` at the cpu preset's sizes (batch 256, two 256 x 256 critics, Hopper's spaces), timed
over ``--steps`` steps after a warm-up, each variant in a fresh process; ``--repeats`` rounds over all variants
(interleaved, so a slow spell of the machine hits every variant), the table gives the median.

    python benchmarks/sac_update.py --out results/perf/sac_update.md
"""

import argparse
import contextlib
import json
import os
import shlex
import statistics
import subprocess
import sys
import time

VARIANTS = {
    "plain, 1 thread": {"threads": 1},
    "plain, 2 threads": {"threads": 2},
    "Adam foreach, 1 thread": {"threads": 1, "optimizer_kwargs": {"foreach": True}},
    "Adam fused, 1 thread": {"threads": 1, "optimizer_kwargs": {"fused": True}},
    "Adam fused, 2 threads": {"threads": 2, "optimizer_kwargs": {"fused": True}},
    "flush denormals, 1 thread": {"threads": 1, "flush_denormal": True},
    "torch.compile (actor, critics), 1 thread": {"threads": 1, "compile": True},
    "critic frozen in the actor loss, 1 thread": {"threads": 1, "freeze_critic": True},
    "critic frozen in the actor loss, Adam fused, 2 threads": {
        "threads": 2,
        "optimizer_kwargs": {"fused": True},
        "freeze_critic": True,
    },
}


def time_variant(variant: dict, steps: int) -> dict:
    """ms per SAC gradient step of one variant (in this process)."""
    from sb3_dpc.sac_step import critic_frozen_in_actor_loss

    agent = _agent(variant)
    start = time.perf_counter()
    if variant.get("compile"):
        for module in (agent.actor, agent.critic, agent.critic_target):
            module.compile()
    frozen = critic_frozen_in_actor_loss(agent) if variant.get("freeze_critic") else contextlib.nullcontext()
    with frozen:
        agent.train(gradient_steps=20, batch_size=256)  # warm-up (and compilation)
        warm_up = time.perf_counter() - start
        start = time.perf_counter()
        agent.train(gradient_steps=steps, batch_size=256)
    return {"ms_per_step": 1000 * (time.perf_counter() - start) / steps, "warm_up_seconds": warm_up}


def _agent(variant: dict):
    import gymnasium as gym
    import torch as th
    from stable_baselines3 import SAC

    import sb3_dpc  # noqa: F401  (registers the envs)

    th.set_num_threads(variant["threads"])
    if variant.get("flush_denormal"):
        th.set_flush_denormal(True)
    policy_kwargs = {"net_arch": [256, 256], "optimizer_kwargs": variant.get("optimizer_kwargs", {})}
    agent = SAC("MlpPolicy", gym.make("ConfoundedHopper-v0"), batch_size=256, learning_starts=0, seed=0,
                policy_kwargs=policy_kwargs, device="cpu")  # fmt: skip
    agent.learn(300)
    return agent


def compute_floor(threads: int, repeats: int = 2000) -> dict:
    """FLOPs of one SAC gradient step, the rate of a 256 x 256 x 256 matmul, and the ms the FLOPs take at that rate."""
    import torch as th
    from torch.utils.flop_counter import FlopCounterMode

    from sb3_dpc.sac_step import critic_frozen_in_actor_loss

    agent = _agent({"threads": threads})
    agent.train(gradient_steps=5, batch_size=256)
    with FlopCounterMode(display=False) as counter:
        agent.train(gradient_steps=1, batch_size=256)
    flops = counter.get_total_flops()
    with FlopCounterMode(display=False) as counter, critic_frozen_in_actor_loss(agent):
        agent.train(gradient_steps=1, batch_size=256)
    frozen_flops = counter.get_total_flops()
    left, right = th.randn(256, 256), th.randn(256, 256)
    for _ in range(100):
        left @ right
    start = time.perf_counter()
    for _ in range(repeats):
        left @ right
    rate = 2 * 256**3 * repeats / (time.perf_counter() - start)
    return {"flops": flops, "frozen_flops": frozen_flops, "gflops_per_s": rate / 1e9, "floor_ms": 1000 * flops / rate}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=500)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", default="results/perf/sac_update.md")
    parser.add_argument("--variant", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--floor-threads", type=int, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    from sb3_dpc.utils import machine

    if args.floor_threads is not None:
        print(json.dumps(compute_floor(args.floor_threads)))
        return
    if args.variant is not None:
        print(json.dumps(time_variant(VARIANTS[args.variant], args.steps)))
        return
    lines = [
        "# One SAC gradient step (SB3 SAC.train, batch 256, 2 x 256 x 256 critics, Hopper), ms",
        "",
        "Command: `python benchmarks/sac_update.py " + shlex.join(sys.argv[1:]) + "`",
        "",
        "Machine: {cpu}, {cores} cores, torch {torch}".format(**machine()),
        "",
        f"| variant | ms per gradient step (median of {args.repeats}) | / plain 1 thread | all runs | warm-up s |",
        "|---|---|---|---|---|",
    ]
    runs: dict[str, list[dict]] = {name: [] for name in VARIANTS}
    for _ in range(args.repeats):
        for name, variant in VARIANTS.items():
            env = dict(os.environ, OMP_NUM_THREADS=str(variant["threads"]))
            worker = [sys.executable, __file__, "--variant", name, "--steps", str(args.steps)]
            output = subprocess.run(worker, check=True, stdout=subprocess.PIPE, text=True, env=env).stdout
            runs[name].append(json.loads(output.strip().splitlines()[-1]))
            print(name, runs[name][-1], flush=True)
    medians = {name: statistics.median(run["ms_per_step"] for run in results) for name, results in runs.items()}
    for name, results in runs.items():
        every = ", ".join(f"{run['ms_per_step']:.2f}" for run in results)
        warm_up = statistics.median(run["warm_up_seconds"] for run in results)
        lines.append(
            f"| {name} | {medians[name]:.2f} | {medians[name] / medians['plain, 1 thread']:.2f} | {every} | {warm_up:.1f} |"
        )
    lines += [
        "",
        "The floor: floating-point operations of one gradient step (``torch.utils.flop_counter``) over the rate of a",
        "256 x 256 x 256 matmul on this machine (the step's largest shape), i.e. the ms the step would take if every",
        "operation ran at matmul speed and Python, elementwise kernels and Adam cost nothing.",
        "",
        "| threads | MFLOP per gradient step | critic frozen in the actor loss | matmul GFLOP/s | floor ms | plain / floor |"
        " fused Adam / floor |",
        "|---|---|---|---|---|---|---|",
    ]
    baselines = {1: ("plain, 1 thread", "Adam fused, 1 thread"), 2: ("plain, 2 threads", "Adam fused, 2 threads")}
    for threads, (plain_name, fused_name) in baselines.items():
        env = dict(os.environ, OMP_NUM_THREADS=str(threads))
        worker = [sys.executable, __file__, "--floor-threads", str(threads)]
        floor = json.loads(
            subprocess.run(worker, check=True, stdout=subprocess.PIPE, text=True, env=env).stdout.strip().splitlines()[-1]
        )
        print("floor", threads, floor, flush=True)
        plain, fused = medians[plain_name], medians[fused_name]
        lines.append(
            f"| {threads} | {floor['flops'] / 1e6:.0f} | {floor['frozen_flops'] / 1e6:.0f} | {floor['gflops_per_s']:.0f} | "
            f"{floor['floor_ms']:.2f} | "
            f"{plain / floor['floor_ms']:.2f} | {fused / floor['floor_ms']:.2f} |"
        )
    tmp = f"{args.out}.tmp"
    with open(tmp, "w") as handle:
        handle.write("\n".join(lines) + "\n")
    os.replace(tmp, args.out)


if __name__ == "__main__":
    main()

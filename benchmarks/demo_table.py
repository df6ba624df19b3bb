"""
The confounding sanity demo (``python -m sb3_dpc.envs.demo``) on every task, with and without the reflex:

    python benchmarks/demo_table.py --n-steps 2000 --out results/envs/demo.md
"""

import argparse

from sb3_dpc.envs import TASKS, env_id_for
from sb3_dpc.envs.demo import run_demo
from sb3_dpc.utils import atomic_write_text


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--n-steps", type=int, default=2000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="results/envs/demo.md")
    args = parser.parse_args()
    lines = [
        "# The demo's confounding check on every task (default env: paper structure, `actuated_velocity`)",
        "",
        f"Command: `python benchmarks/demo_table.py --n-steps {args.n_steps} --seed {args.seed} --out {args.out}`",
        "(per task, `python -m sb3_dpc.envs.demo --env <task> --n-steps N [--action-confounding 0]`).",
        "",
        "corr: correlation between the summed executed action and the summed confounder-driven displacement of the next",
        "state (observed next state minus the physics alone), uniform random policy.",
        "",
        "| task | c | corr, κ = 1 | corr, κ = 0 | mean episode length κ = 1 | κ = 0 |",
        "|---|---|---|---|---|---|",
    ]
    for task in TASKS:
        confounded = run_demo(env_id_for(task), args.n_steps, args.seed, action_confounding=1.0)
        plain = run_demo(env_id_for(task), args.n_steps, args.seed, action_confounding=0.0)
        lines.append(
            f"| {task} | {confounded['state_confounding']:g} | {confounded['corr_action_displacement']:+.3f} | "
            f"{plain['corr_action_displacement']:+.3f} | {confounded['mean_length']:.1f} | {plain['mean_length']:.1f} |"
        )
        print(lines[-1], flush=True)
    atomic_write_text(args.out, "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()

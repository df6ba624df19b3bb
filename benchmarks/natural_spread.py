"""
Measure the natural per-step velocity spread of every task's actuated joints (the unit of the ``actuated_velocity``
channel, ``sb3_dpc.envs.scales.NATURAL_VELOCITY_SPREAD``):

    python benchmarks/natural_spread.py --n-steps 5000 --out results/envs/natural_spread.md
"""

import argparse

from sb3_dpc.envs import TASKS
from sb3_dpc.envs.scales import NATURAL_VELOCITY_SPREAD, natural_velocity_spread
from sb3_dpc.utils import atomic_write_text


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--n-steps", type=int, default=5000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="results/envs/natural_spread.md")
    args = parser.parse_args()
    lines = [
        "# Natural per-step velocity spread of the actuated joints (unit of the `actuated_velocity` channel)",
        "",
        f"Command: `python benchmarks/natural_spread.py --n-steps {args.n_steps} --seed {args.seed} --out {args.out}`",
        "",
        "Std of qvel_j(t+1) − qvel_j(t) per actuated joint j (actuator order), plain gymnasium `-v5` task, uniform random",
        "actions, the task's own termination. `shipped` is `NATURAL_VELOCITY_SPREAD` in `sb3_dpc/envs/scales.py`.",
        "",
        "| task | measured | shipped |",
        "|---|---|---|",
    ]
    for task in TASKS:
        spread = natural_velocity_spread(task, args.n_steps, args.seed)
        measured = str(tuple(float(f"{v:.3g}") for v in spread))
        shipped = NATURAL_VELOCITY_SPREAD.get(task)
        lines.append(f"| {task} | {measured} | {shipped if shipped is None else tuple(shipped)} |")
        print(f'    "{task}": {measured},')
    atomic_write_text(args.out, "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()

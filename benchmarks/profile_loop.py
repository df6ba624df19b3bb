"""
Where the wall-clock of a training run goes, per env step: env, SAC update, model fit, rollout (model forward,
policy forward, host rules), evaluation, the rest (acting, buffers, logging).

Each algorithm is one ``python -m sb3_dpc.run`` training run in its own process, with timers around the methods of
each part (exclusive times: a part nested in another is subtracted from it; everything inside an evaluation counts as
evaluation). The script only wraps methods by name, so it also profiles another checkout of the package: put that
checkout first on ``PYTHONPATH`` (``--label landed``, the landed commit in a ``git worktree``)::

    python benchmarks/profile_loop.py --algos sac-mbpo sac-dpc sac-m2ac sac-dpc-m2ac sac-macura sac-dpc-macura \\
        --out results/perf/profile_new.json
    git worktree add /tmp/landed ab284d5
    PYTHONPATH=/tmp/landed python benchmarks/profile_loop.py --label landed --out results/perf/profile_landed.json

Defaults: Hopper, ``--preset cpu``, 2 000 env steps with ``learning_starts`` 500 (6 fits), one torch thread, an
evaluation every 1 000 steps. ``--json-row`` is the per-run worker (one algorithm, in a fresh process).
"""

import argparse
import contextlib
import functools
import json
import os
import shlex
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

MODEL_BASED_ALGOS = ("sac-mbpo", "sac-dpc", "sac-m2ac", "sac-dpc-m2ac", "sac-macura", "sac-dpc-macura")
PARTS = ("env", "sac_update", "model_fit", "model_forward", "policy_forward", "host_rules", "evaluation", "kstep_error")


class Profiler:
    """Exclusive wall-clock per part; regions nested inside an evaluation are not split out of it."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)
        self._stack: list[list[Any]] = []  # [part, start, child seconds]

    def wrap(self, owner: type, name: str, part: str) -> None:
        original = getattr(owner, name)
        profiler = self

        @functools.wraps(original)
        def timed(*args: Any, **kwargs: Any) -> Any:
            if any(frame[0] in ("evaluation", "kstep_error") for frame in profiler._stack):
                return original(*args, **kwargs)
            profiler._stack.append([part, time.perf_counter(), 0.0])
            try:
                return original(*args, **kwargs)
            finally:
                frame = profiler._stack.pop()
                elapsed = time.perf_counter() - frame[1]
                profiler.seconds[part] += elapsed - frame[2]
                profiler.calls[part] += 1
                if profiler._stack:
                    profiler._stack[-1][2] += elapsed

        setattr(owner, name, timed)


def _patch(profiler: Profiler) -> None:
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import EvalCallback
    from stable_baselines3.common.vec_env import DummyVecEnv

    from sb3_dpc.callbacks import DPCDynamicsCallback, NormalizedObsPolicy
    from sb3_dpc.rollouts.base import RolloutStrategy
    from sb3_dpc.world_models.base import WorldModel

    profiler.wrap(DummyVecEnv, "step_wait", "env")
    profiler.wrap(DummyVecEnv, "reset", "env")
    profiler.wrap(SAC, "train", "sac_update")
    profiler.wrap(WorldModel, "fit", "model_fit")
    for name in ("member_predictions", "sample", "predict"):
        profiler.wrap(WorldModel, name, "model_forward")
    profiler.wrap(NormalizedObsPolicy, "predict", "policy_forward")
    pending = [RolloutStrategy]
    while pending:  # every strategy class that defines its own round
        strategy = pending.pop()
        pending.extend(strategy.__subclasses__())
        if "rollout" in vars(strategy):
            profiler.wrap(strategy, "rollout", "host_rules")
    profiler.wrap(EvalCallback, "_on_step", "evaluation")
    profiler.wrap(DPCDynamicsCallback, "kstep_interventional_error", "kstep_error")


def run_one(args: argparse.Namespace) -> dict[str, Any]:
    """One training run with the timers on (in this process)."""
    import sb3_dpc
    from sb3_dpc.run import main as run_main

    profiler = Profiler()
    _patch(profiler)
    with tempfile.TemporaryDirectory() as folder:
        argv = [
            "--env", args.env, "--algo", args.algo, "--preset", args.preset, "-n", str(args.n_timesteps),
            "--seed", str(args.seed), "-f", folder, "--threads", str(args.threads), "--eval-freq", str(args.eval_freq),
            "--verbose", "0", "--no-progress", "-params", f"learning_starts:{args.learning_starts}", *args.params,
        ]  # fmt: skip
        start = time.perf_counter()
        with contextlib.redirect_stdout(sys.stderr):
            run_main(argv)
        total = time.perf_counter() - start
    learning_steps = args.n_timesteps - args.learning_starts
    parts = {part: profiler.seconds.get(part, 0.0) for part in PARTS}
    parts["other"] = total - sum(parts.values())
    return {
        "algo": args.algo,
        "env": args.env,
        "package": str(Path(sb3_dpc.__file__).resolve().parent),
        "n_timesteps": args.n_timesteps,
        "learning_starts": args.learning_starts,
        "total_seconds": total,
        "env_steps_per_second": args.n_timesteps / total,
        "ms_per_env_step": {part: 1000 * seconds / args.n_timesteps for part, seconds in parts.items()},
        "learning_ms_per_env_step": 1000
        * (total - parts["env"] * args.learning_starts / args.n_timesteps)
        / max(learning_steps, 1),
        "calls": dict(profiler.calls),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algos", nargs="+", default=list(MODEL_BASED_ALGOS))
    parser.add_argument("--algo", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--env", default="Hopper")
    parser.add_argument("--preset", default="cpu")
    parser.add_argument("-n", "--n-timesteps", type=int, default=2000)
    parser.add_argument("--learning-starts", type=int, default=500)
    parser.add_argument("--eval-freq", type=int, default=1000)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("-params", "--hyperparams", dest="params", nargs="*", default=[], help="extra -params of every run")
    parser.add_argument("--label", default="new", help="name of this checkout in the output")
    parser.add_argument("--out", default=None, help="JSON file (default results/perf/profile_<label>.json)")
    parser.add_argument("--json-row", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--report", nargs="+", default=None, metavar="JSON", help="only write --out (.md) from these files")
    args = parser.parse_args()
    if args.json_row:
        print(json.dumps(run_one(args)))
        return
    if args.report:
        write_report([json.loads(Path(path).read_text()) for path in args.report], Path(args.out), sys.argv[1:])
        return
    out = Path(args.out or f"results/perf/profile_{args.label}.json")
    earlier = json.loads(out.read_text()) if out.exists() else {"rows": []}
    rows, machine = earlier["rows"], _machine(args.threads)
    if rows and earlier.get("machine") != machine:
        parser.error(
            f"{out} holds rows measured on {earlier.get('machine') or 'an unrecorded machine'}, this is {machine}: "
            "one file is one machine; give another --out"
        )
    done = {row["algo"] for row in rows}
    for algo in args.algos:
        if algo in done:
            print(f"{algo}: already in {out}, skipped", flush=True)
            continue
        worker = [sys.executable, __file__, "--json-row", "--algo", algo] + [
            flag for key in ("env", "preset", "n_timesteps", "learning_starts", "eval_freq", "threads", "seed")
            for flag in (f"--{key.replace('_', '-')}", str(getattr(args, key)))
        ] + (["-params", *args.params] if args.params else [])  # fmt: skip
        env = dict(os.environ, OMP_NUM_THREADS=str(args.threads), MKL_NUM_THREADS=str(args.threads))
        result = subprocess.run(worker, check=True, stdout=subprocess.PIPE, text=True, env=env)
        row = json.loads(result.stdout.strip().splitlines()[-1])
        rows.append(row)
        print(f"{algo}: {row['env_steps_per_second']:.1f} env steps/s, " + ", ".join(
            f"{part} {ms:.1f}" for part, ms in row["ms_per_env_step"].items()) + " ms/step", flush=True)  # fmt: skip
        command = "python benchmarks/profile_loop.py " + shlex.join(sys.argv[1:])
        if os.environ.get("PYTHONPATH"):
            command = f"PYTHONPATH={os.environ['PYTHONPATH']} {command}"
        _atomic_json(out, {"label": args.label, "command": command, "machine": machine, "rows": rows})


def _machine(threads: int) -> dict[str, Any]:
    """
    The machine as ``sb3_dpc.utils.machine()`` of this script's own checkout names it, in a fresh process (the checkout
    being profiled may predate that function), with the runs' torch threads.
    """
    code = "import json; from sb3_dpc.utils import machine; print(json.dumps(machine()))"
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    result = subprocess.run([sys.executable, "-c", code], check=True, stdout=subprocess.PIPE, text=True, env=env)
    return {**json.loads(result.stdout), "torch_threads": threads}


def write_report(profiles: list[dict[str, Any]], out: Path, argv: list[str]) -> None:
    """A markdown table per profile (ms per env step of each part) and the ratios the perf issue asks for."""
    lines = ["# Wall-clock per env step", "", "Report: `python benchmarks/profile_loop.py " + shlex.join(argv) + "`", ""]
    speeds: dict[str, dict[str, float]] = {}
    for profile in profiles:
        lines += [f"## {profile['label']}", "", f"Command: `{profile['command']}`", ""]
        machine = profile.get("machine")
        named = "{cpu}, {cores} cores, {torch_threads} torch threads, torch {torch}".format(**machine) if machine else None
        lines += [f"Machine: {named or 'not recorded'}", ""]
        lines += ["| algo | env steps/s | ms / env step | " + " | ".join(PARTS + ("other",)) + " |"]
        lines += ["|---|---|---|" + "---|" * (len(PARTS) + 1)]
        speeds[profile["label"]] = {}
        for row in profile["rows"]:
            parts = row["ms_per_env_step"]
            total = 1000 / row["env_steps_per_second"]
            speeds[profile["label"]][row["algo"]] = row["env_steps_per_second"]
            cells = " | ".join(f"{parts.get(part, 0.0):.1f}" for part in PARTS + ("other",))
            lines.append(f"| {row['algo']} | {row['env_steps_per_second']:.1f} | {total:.1f} | {cells} |")
        lines.append("")
        pairs = [("sac-dpc", "sac-mbpo"), ("sac-dpc-m2ac", "sac-m2ac"), ("sac-dpc-macura", "sac-macura")]
        ratios = [
            f"{dpc} / {naive} per env step: {speeds[profile['label']][naive] / speeds[profile['label']][dpc]:.2f}"
            for dpc, naive in pairs
            if dpc in speeds[profile["label"]] and naive in speeds[profile["label"]]
        ]
        lines += [f"- {ratio}" for ratio in ratios] + [""]
    labels = list(speeds)
    for before, after in zip(labels, labels[1:], strict=False):
        common = [algo for algo in speeds[before] if algo in speeds[after]]
        if common:
            lines += [f"## {after} / {before}: env steps per second", ""]
            lines += [f"- {algo}: {speeds[after][algo] / speeds[before][algo]:.2f}x" for algo in common] + [""]
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    tmp.write_text("\n".join(lines))
    os.replace(tmp, out)


def _atomic_json(path: Path, payload: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(payload, indent=1) + "\n")
    os.replace(tmp, path)


if __name__ == "__main__":
    main()

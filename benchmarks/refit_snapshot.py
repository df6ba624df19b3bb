"""
Which weights a refit keeps, on a large buffer where the cpu preset's budget is only a few epochs per fit.

Every fit of the world models restores, per member, the snapshot with the lowest held-out loss, and the fit's
starting weights count as the first snapshot (mbrl-lib's rule): a member whose epochs do not beat its starting
weights by ``improvement_threshold`` keeps them. MBPO starts each fit from a held-out loss of 1e10, so each member
keeps its best epoch of this fit even when it is worse than the weights it started from. Since the held-out split is
redrawn on every fit, most of its rows were training rows of the starting weights, which favours keeping them.

Protocol: a 5-member 3 x 200 naive model (the cpu preset's) fitted ``--base-fits`` times on ``--base-rows`` Hopper
transitions of a small-action behaviour policy (uniform in [-0.3, 0.3]), then refitted ``--refits`` times, each
after adding 250 transitions of the full uniform policy (new states, as an improving policy reaches), at the cpu
preset's budget (``max_rows`` 76 800); from the same base model under each rule. Reported per refit: the members the
fit updated (``updated_members``) and the error on 5 000 held-out transitions of the new policy (MSE of the predicted
next observation and reward, in env units).

    python benchmarks/refit_snapshot.py --out results/model_error/refit_snapshot.md
"""

import argparse
import copy
import shlex
import sys
import time

import gymnasium as gym
import numpy as np
import torch as th

from sb3_dpc.data import collect
from sb3_dpc.envs.registration import resolve_env_id
from sb3_dpc.utils import atomic_write_text
from sb3_dpc.world_models import NaiveWorldModel
from sb3_dpc.world_models.base import Transitions

MODEL_KWARGS = {
    "ensemble_size": 5,
    "n_elites": 3,
    "hidden_sizes": [200, 200, 200],
    "weight_decays": [2.5e-5, 5e-5, 7.5e-5, 1e-4],
    "seed": 0,
}
MAX_ROWS = 76_800  # zoo_configs/cpu: model_fit_kwargs.max_rows
ADD, N_TEST = 250, 5000


class FirstEpochCounts(NaiveWorldModel):
    """The naive model under MBPO's rule: each fit's first held-out loss is 1e10, so its first epoch always counts."""

    def fit(self, *args, **kwargs):
        self._fit_started = True
        return super().fit(*args, **kwargs)

    def _holdout_loss(self, holdout):
        loss = super()._holdout_loss(holdout)
        if getattr(self, "_fit_started", False):
            self._fit_started = False
            return th.full_like(loss, 1e10)
        return loss


def _rows(data: Transitions, start: int, stop: int) -> Transitions:
    return Transitions(*(field[start:stop] for field in data))


def _concat(first: Transitions, second: Transitions) -> Transitions:
    return Transitions(*(np.concatenate([a, b]) for a, b in zip(first, second, strict=True)))


def _test_error(model, test: Transitions) -> tuple[float, float]:
    next_obs, reward = model.predict(test.obs, test.action)
    return float(np.mean((next_obs - test.next_obs) ** 2)), float(np.mean((reward - test.reward) ** 2))


def run(base_rows: int, base_fits: int, refits: int) -> tuple[dict[str, list[dict]], float]:
    env = gym.make(resolve_env_id("Hopper"))  # the training env: episodes end when Hopper falls
    rng = np.random.default_rng(0)
    low, high = 0.3 * env.action_space.low, 0.3 * env.action_space.high
    base = collect(env, base_rows, seed=0, policy=lambda obs: rng.uniform(low, high).astype(np.float32)).transitions
    new = collect(env, refits * ADD + N_TEST, seed=1).transitions
    test = _rows(new, refits * ADD, refits * ADD + N_TEST)
    dims = (base.obs.shape[1], base.action.shape[1])
    model = NaiveWorldModel(*dims, **MODEL_KWARGS)
    start = time.perf_counter()
    for _ in range(base_fits):
        model.fit(base, max_rows=MAX_ROWS)
    base_seconds = time.perf_counter() - start
    logs = {}
    for rule in ("fit start counts (the package)", "first epoch counts (MBPO)"):
        refitted = copy.deepcopy(model)  # the same weights, optimiser state and generator under both rules
        if rule.startswith("first"):
            refitted.__class__ = FirstEpochCounts  # it only overrides methods
        data, log = base, []
        for i in range(refits):
            data = _concat(data, _rows(new, i * ADD, (i + 1) * ADD))
            stats = refitted.fit(data, max_rows=MAX_ROWS)
            state_error, reward_error = _test_error(refitted, test)
            log.append({"updated": int(stats["updated_members"]), "epochs": int(stats["epochs"]), "state": state_error,
                        "reward": reward_error})  # fmt: skip
            print(rule, i + 1, log[-1], flush=True)
        logs[rule] = log
    return logs, base_seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--base-rows", type=int, default=40_000)
    parser.add_argument("--base-fits", type=int, default=6)
    parser.add_argument("--refits", type=int, default=16)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", default="results/model_error/refit_snapshot.md")
    args = parser.parse_args()
    th.set_num_threads(args.threads)
    logs, base_seconds = run(args.base_rows, args.base_fits, args.refits)
    rules = list(logs)
    lines = [
        "# Which weights a refit keeps (Hopper, naive model, cpu preset budget)",
        "",
        "Command: `python benchmarks/refit_snapshot.py " + shlex.join(sys.argv[1:]) + "`",
        "",
        f"Base model: {args.base_fits} fits on {args.base_rows} small-action transitions ({base_seconds:.0f} s); then "
        f"{args.refits} refits, each after {ADD} new transitions; error on {N_TEST} held-out transitions of the new policy.",
        "",
        "| refit | " + " | ".join(f"{rule}: updated members, state MSE, reward MSE" for rule in rules) + " |",
        "|---|" + "---|" * len(rules),
    ]
    for i in range(args.refits):
        cells = [f"{logs[r][i]['updated']}, {logs[r][i]['state']:.4f}, {logs[r][i]['reward']:.4f}" for r in rules]
        lines.append(f"| {i + 1} | " + " | ".join(cells) + " |")
    for name in ("state", "reward"):
        means = [np.mean([entry[name] for entry in logs[rule][-4:]]) for rule in rules]
        summary = ", ".join(f"{rule} {mean:.4f}" for rule, mean in zip(rules, means, strict=True))
        lines += ["", f"Mean {name} MSE over the last 4 refits: {summary}"]
    atomic_write_text(args.out, "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()

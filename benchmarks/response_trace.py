"""
Can a held-out statistic tell when a bridge's fit loses the action response? A trace along one long fit.

``benchmarks/overlap_control.py`` found that a longer fit of the corrected bridge's (s, a, w) regression improves its
levels and worsens its action response. This script replays the same rows (the run's saved buffer from its recorded
start states, under the env's confounding, seeded with ``--seed``), holds out ``--eval-rows`` of them for good, and
fits the bridge (``--bridge-kwargs`` on top of ``overlap_control.BRIDGE_KWARGS``, no early stopping) on the rest in
``--chunks`` refits of ``--chunk-steps`` gradient steps each, as the SB3 loop refits it from its last weights. After
each refit it records:

- the action response of h (the bridge) and of g (its regression, the correction set to zero) against the do() truth,
  scored as ``benchmarks/action_response.py`` scores (the same arguments give the same states, actions and truth);
- on the held-out rows, for g and for h: the squared error of the standardised targets (all outputs, and the reward
  alone), and the MMR U-statistic of their residuals with the model's kernel over (s, a, z) (all outputs, the reward
  alone), and with RBF kernels over (a, z) and over z alone (the reward; median bandwidths).

A statistic that rises as the response error rises could stop or select the fit; one that falls cannot.

    python benchmarks/response_trace.py --env ConfoundedHopper-v0 --env-kwargs reward_confounding:0.3 \\
        --states RUN/rl_model_20000_steps.zip RUN/rl_model_replay_buffer_20000_steps.pkl --mc-samples 256 \\
        --out results/policy/hopper_60k_residual_noise/overlap_control/seed1_20k_trace.json
"""

import argparse
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th

# the sibling scripts' states, truth, scores and replay (run from the repository root)
from action_response import add_response_arguments, check_response_arguments, report, response_problem, score_model
from overlap_control import BRIDGE_KWARGS, load_proxy_buffer, recorded_starts, replay

import sb3_dpc  # noqa: F401 (registers the envs)
from sb3_dpc.model_error import CPU_MODEL_KWARGS
from sb3_dpc.utils import parse_key_values
from sb3_dpc.world_models import BridgeWorldModel, Transitions
from sb3_dpc.world_models.kernels import mmr_loss, product_rbf_kernel


def held_out_statistics(model: BridgeWorldModel, data: Transitions, chunk_rows: int) -> dict[str, float]:
    """The held-out statistics of the module docstring for g and h, averaged over the elites and the chunks."""
    n_chunks = data.n_transitions // chunk_rows
    rows = np.arange(n_chunks * chunk_rows)
    obs, action = th.as_tensor(data.obs[rows]), th.as_tensor(data.action[rows])
    proxy_w, proxy_z = th.as_tensor(data.proxy_w[rows]), th.as_tensor(data.proxy_z[rows])
    targets = th.cat([th.as_tensor(data.next_obs[rows]) - obs, th.as_tensor(data.reward[rows])[:, None]], dim=1)
    inputs = model.normalizers["inputs"](th.cat([obs, action, proxy_w], dim=1))
    targets = model.normalizers["targets"](targets).view(n_chunks, chunk_rows, -1)
    instruments = model.normalizers["instruments"](th.cat([obs, action, proxy_z], dim=1)).view(n_chunks, chunk_rows, -1)
    _, action_block, z_block = instruments.split([data.obs.shape[1], data.action.shape[1], data.proxy_z.shape[1]], -1)
    kernels = {
        "kernel": model._kernel(instruments),
        "az_kernel": product_rbf_kernel([action_block, z_block]),
        "z_kernel": product_rbf_kernel([z_block]),
    }
    elites = model.elites
    stats = {}
    with th.no_grad():
        for name, mean in (("g", model._regression_mean), ("h", model._mean)):
            residuals = targets - mean(inputs)[elites].view(len(elites), n_chunks, chunk_rows, -1)
            reward = residuals[..., -1:]
            stats[f"{name}_mse"] = float((residuals**2).sum(-1).mean())
            stats[f"{name}_reward_mse"] = float((reward**2).mean())
            stats[f"{name}_U"] = float(mmr_loss(residuals, kernels["kernel"], "U").mean())
            stats[f"{name}_reward_U"] = float(mmr_loss(reward, kernels["kernel"], "U").mean())
            stats[f"{name}_reward_U_az"] = float(mmr_loss(reward, kernels["az_kernel"], "U").mean())
            stats[f"{name}_reward_U_z"] = float(mmr_loss(reward, kernels["z_kernel"], "U").mean())
    return stats


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_response_arguments(parser, models=False)
    parser.add_argument(
        "--bridge-kwargs", nargs="*", default=[], help=f"key:value on top of the Table-1 kwargs and {BRIDGE_KWARGS}"
    )
    parser.add_argument("--chunk-steps", type=int, default=500, help="gradient steps of each refit")
    parser.add_argument("--chunks", type=int, default=12, help="refits")
    parser.add_argument("--eval-rows", type=int, default=4096, help="replayed rows held out of every refit")
    parser.add_argument("--eval-chunk-rows", type=int, default=512, help="rows per kernel block of the statistics")
    args = parser.parse_args()
    check_response_arguments(parser, args)
    if min(args.chunk_steps, args.chunks) < 1 or args.eval_chunk_rows < 2 or args.eval_rows < args.eval_chunk_rows:
        parser.error("--chunk-steps and --chunks must be >= 1, --eval-chunk-rows >= 2 and --eval-rows >= it")
    th.set_num_threads(1)
    try:
        env: Any = gym.make(args.env, **parse_key_values(args.env_kwargs, "--env-kwargs")).unwrapped
        bridge_kwargs = {**BRIDGE_KWARGS, **parse_key_values(args.bridge_kwargs, "--bridge-kwargs")}
        if bridge_kwargs.get("moment_correction") != "linear":
            raise ValueError("--bridge-kwargs: the trace compares h with its regression g, so it needs a corrected bridge")
        sim_states, _, actions = recorded_starts(load_proxy_buffer(args.states[1]))
        data = replay(env, sim_states, actions, args.seed)
        if data.n_transitions < args.eval_rows + 1000:
            raise ValueError(f"--eval-rows {args.eval_rows} leaves under 1000 of the {data.n_transitions} replayed rows")
        order = np.random.default_rng(args.seed).permutation(data.n_transitions)
        held_out, train = data.index(order[: args.eval_rows]), data.index(order[args.eval_rows :])
        model_kwargs = {**CPU_MODEL_KWARGS, "patience": 10**9}  # every refit runs its --chunk-steps
        try:
            model = BridgeWorldModel(
                data.obs.shape[1], data.action.shape[1], data.proxy_w.shape[1], data.proxy_z.shape[1],
                **{**model_kwargs, **bridge_kwargs}, seed=args.seed,
            )  # fmt: skip
        except TypeError as error:  # a --bridge-kwargs key the bridge does not take
            raise ValueError(f"--bridge-kwargs: {error}") from error
        problem = response_problem(env, args, np.random.default_rng(args.seed))
    except ValueError as error:
        parser.error(str(error))
    correction = model.network.correction
    results: dict[str, dict[str, float]] = {"oracle": {**problem.oracle, "replayed_rows": float(data.n_transitions)}}
    for chunk in range(1, args.chunks + 1):
        model.fit(train, max_gradient_steps=args.chunk_steps)
        bridge = score_model(model, problem)
        saved = [param.detach().clone() for param in correction.parameters()]
        with th.no_grad():
            for param in correction.parameters():
                param.zero_()
            regression = score_model(model, problem)
            for param, value in zip(correction.parameters(), saved, strict=True):
                param.copy_(value)
        row = {"gradient_steps": float(model.gradient_steps_done)}
        for name, scores in (("h", bridge), ("g", regression)):
            row.update({f"{name}_{key}": scores[key] for key in ("reward_action_mse", "reward_action_slope")})
            row.update({f"{name}_{key}": scores[key] for key in ("state_mse", "state_action_mse")})
        row.update(held_out_statistics(model, held_out, args.eval_chunk_rows))
        results[f"after {chunk * args.chunk_steps} steps"] = row
        print(f"{chunk * args.chunk_steps:>6}", " ".join(f"{key} {value:.5f}" for key, value in row.items()), flush=True)
    report(results, args)


if __name__ == "__main__":
    main()

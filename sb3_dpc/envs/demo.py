"""
A newcomer's sanity check that the confounding is there: ``python -m sb3_dpc.envs.demo --env Hopper``.

Steps a uniform random policy, prints episode statistics and the correlation between the executed action and the
confounder-driven displacement of the next state (``next_obs - physics_step(...)``, the observed next state minus
what the physics alone gives). With ``--action-confounding 0`` the executed action is the agent's own and the
correlation vanishes.
"""

import argparse
import sys
from typing import Any

import gymnasium as gym
import numpy as np

import sb3_dpc  # noqa: F401  (registers the envs)
from sb3_dpc.envs.confounding import CONFOUNDING_STRUCTURES
from sb3_dpc.envs.mujoco_env import STATE_EFFECTS
from sb3_dpc.envs.registration import LINEAR_ENV_ID, resolve_env_id


def run_demo(env_id: str, n_steps: int, seed: int, **env_kwargs: float | str) -> dict[str, Any]:
    """
    Step a uniform random policy for ``n_steps`` and measure the confounding.

    :return: episode count, mean return and length, corr(sum of executed action, sum of displacement), and the
        outcome channel and its scale c
    """
    env = gym.make(env_id, **env_kwargs)
    env.action_space.seed(seed)
    obs, info = env.reset(seed=seed)
    returns, lengths, episode_return, episode_length = [], [], 0.0, 0
    action_sums, displacement_sums, reflex_sizes = [], [], []
    for _ in range(n_steps):
        action = env.action_space.sample()
        next_obs, reward, terminated, truncated, step_info = env.step(action)
        applied = step_info["applied_action"]
        displacement = next_obs - env.unwrapped.physics_step(info["sim_state"], applied)
        action_sums.append(float(applied.sum()))
        displacement_sums.append(float(displacement.sum()))
        reflex_sizes.append(float(np.abs(applied - action).mean()))
        episode_return += float(reward)
        episode_length += 1
        obs, info = next_obs, step_info
        if terminated or truncated:
            returns.append(episode_return)
            lengths.append(episode_length)
            episode_return, episode_length = 0.0, 0
            obs, info = env.reset()
    channel = getattr(env.unwrapped, "state_effect", "additive (every state coordinate)")
    c = env.unwrapped.confounding.state_confounding
    env.close()
    corr = np.corrcoef(action_sums, displacement_sums)[0, 1] if np.std(displacement_sums) > 0 else 0.0
    return {
        "episodes": len(returns),
        "mean_return": float(np.mean(returns)) if returns else float("nan"),
        "mean_length": float(np.mean(lengths)) if lengths else float("nan"),
        "mean_reflex": float(np.mean(reflex_sizes)),
        "corr_action_displacement": float(corr),
        "state_effect": channel,
        "state_confounding": c,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="Hopper", help="task name (Hopper, ..., Linear) or env id")
    parser.add_argument("--n-steps", type=int, default=2000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--confounding", default="paper", choices=CONFOUNDING_STRUCTURES)
    parser.add_argument("--action-confounding", type=float, default=1.0, help="kappa (0 = intervention)")
    parser.add_argument("--state-confounding", type=float, default=None, help="c (default: the env's, per task)")
    parser.add_argument("--state-effect", default=None, choices=STATE_EFFECTS, help="outcome channel (default: the env's)")
    parser.add_argument("--proxy-noise", type=float, default=None, help="std of the proxies' noise (default: the seed's)")
    parser.add_argument("--reward-confounding", type=float, default=0.0, help="rho")
    args = parser.parse_args(argv)
    try:
        env_id = resolve_env_id(args.env)
        optional = {"state_confounding": args.state_confounding, "proxy_noise": args.proxy_noise}
        if args.state_effect is not None:
            if env_id == LINEAR_ENV_ID:
                raise ValueError(f"--state-effect applies to the MuJoCo tasks, not {LINEAR_ENV_ID}")
            optional["state_effect"] = args.state_effect
        stats = run_demo(
            env_id,
            args.n_steps,
            args.seed,
            confounding=args.confounding,
            action_confounding=args.action_confounding,
            reward_confounding=args.reward_confounding,
            **{key: value for key, value in optional.items() if value is not None},
        )
    except ValueError as error:
        parser.error(str(error))
    print(f"{env_id}  confounding={args.confounding}  kappa={args.action_confounding}  steps={args.n_steps}")
    print(f"  outcome channel: {stats['state_effect']}, c = {stats['state_confounding']}")
    print(f"  episodes finished: {stats['episodes']}  mean return: {stats['mean_return']:.2f}", end="")
    print(f"  mean length: {stats['mean_length']:.1f}")
    print(f"  mean |applied - agent action|: {stats['mean_reflex']:.3f}")
    print(f"  corr(executed action, confounder-driven displacement): {stats['corr_action_displacement']:+.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

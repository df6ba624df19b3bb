"""
Watch a trained agent in the deployment env (kappa = 0), as the RL Zoo's ``enjoy.py``:

    python -m sb3_dpc.enjoy --algo sac-dpc --env Hopper -f logs              # the latest run, 5 episodes
    python -m sb3_dpc.enjoy --run logs/sac-dpc/ConfoundedHopper-v0_1 --load-best
    MUJOCO_GL=egl python -m sb3_dpc.enjoy --algo sac --env Hopper --video videos/

The run is found with rl_zoo3's ``get_model_path`` (``--exp-id``, 0 = latest; ``--load-best``,
``--load-checkpoint N``, ``--load-last-checkpoint``) or given with ``--run`` (a run folder or an agent zip inside
one). Prints each episode's deployed return and length, then their mean and std. ``--video FOLDER`` records the
first ``--video-length`` steps through SB3's ``VecVideoRecorder`` (needs moviepy and, for MuJoCo on a machine
without a display, ``MUJOCO_GL=egl`` or ``osmesa``); ``--render`` opens MuJoCo's window.
"""

import argparse
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch as th
from rl_zoo3.utils import EnvironmentName, get_model_path
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import VecEnv, VecVideoRecorder

import sb3_dpc  # noqa: F401  (registers the envs)
from sb3_dpc.algos import ALGOS
from sb3_dpc.cli import OneLineArgumentParser, positive_int
from sb3_dpc.envs.registration import resolve_env_id
from sb3_dpc.zoo.agents import load_agent
from sb3_dpc.zoo.deployment import deployment_env, open_run
from sb3_dpc.zoo.experiment import resolve_algo
from sb3_dpc.zoo.layout import RunFolder


def make_parser() -> argparse.ArgumentParser:
    """The ``python -m sb3_dpc.enjoy`` parser."""
    parser = OneLineArgumentParser(
        prog="sb3_dpc.enjoy", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--env", default=None, help="task name or env id (with --algo and -f)")
    parser.add_argument("--algo", default=None, help=f"one of {', '.join(ALGOS)}")
    parser.add_argument("-f", "--folder", default="logs", help="log folder of the runs")
    parser.add_argument("--exp-id", type=int, default=0, help="run number N of <env_id>_<N> (0: the latest)")
    parser.add_argument("--run", default=None, metavar="RUN_OR_ZIP", help="a run folder or an agent zip inside one")
    which = parser.add_mutually_exclusive_group()
    which.add_argument("--load-best", action="store_true", help="best_model.zip instead of the final agent")
    which.add_argument("--load-checkpoint", type=int, default=None, metavar="STEPS", help="rl_model_<STEPS>_steps.zip")
    which.add_argument("--load-last-checkpoint", action="store_true", help="the latest rl_model_<k>_steps.zip")
    parser.add_argument("--n-episodes", type=positive_int, default=5, help="episodes in the deployment env")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--stochastic", action="store_true", help="sample actions instead of the policy's mean")
    parser.add_argument("--video", default=None, metavar="FOLDER", help="record a video into FOLDER")
    parser.add_argument("--video-length", type=positive_int, default=1000, help="steps recorded")
    parser.add_argument("--render", action="store_true", help="show the episodes in MuJoCo's window")
    parser.add_argument("--device", default="auto")
    parser.add_argument("--threads", type=positive_int, default=1, help="torch threads")
    return parser


def find_agent(args: argparse.Namespace) -> tuple[RunFolder, Path]:
    """The run folder and agent zip named by ``--run`` or by ``--algo --env -f --exp-id`` (rl_zoo3's lookup)."""
    if args.run is not None:
        if args.load_best or args.load_checkpoint is not None or args.load_last_checkpoint:
            run, _ = open_run(args.run)
            return _zoo_model_path(args, run.path.parent.parent, run.path.parent.name, run.env_id, run.path)
        return open_run(args.run)
    if args.algo is None or args.env is None:
        raise ValueError("give --run RUN_OR_ZIP, or --algo and --env (and -f, --exp-id) to find the run")
    algo, env_id = resolve_algo(args.algo), resolve_env_id(args.env)
    return _zoo_model_path(args, Path(args.folder), algo, env_id, None)


def _zoo_model_path(
    args: argparse.Namespace, folder: Path, algo: str, env_id: str, run_path: Path | None
) -> tuple[RunFolder, Path]:
    exp_id = int(run_path.name.rsplit("_", 1)[1]) if run_path is not None else args.exp_id
    try:
        _, model_path, log_path = get_model_path(
            exp_id, str(folder), algo, EnvironmentName(env_id), args.load_best, args.load_checkpoint, args.load_last_checkpoint
        )
    except (AssertionError, ValueError) as error:
        raise ValueError(f"no agent found: {error} (--algo {algo}, --env {env_id}, -f {folder}, --exp-id {exp_id})") from error
    return open_run(log_path)[0], Path(model_path)


def _render_modes(env_id: str, args: argparse.Namespace) -> tuple[str | None, str | None]:
    """The render modes of the video's env (``rgb_array``) and of the evaluation's (``human`` with --render)."""
    video, evaluation = "rgb_array" if args.video is not None else None, "human" if args.render else None
    modes = gym.make(env_id).metadata.get("render_modes", [])
    for mode in (video, evaluation):
        if mode is not None and mode not in modes:
            raise ValueError(f"{env_id} cannot render {mode!r} (its render modes: {modes})")
    return video, evaluation


def _video_env(env: VecEnv, run: RunFolder, args: argparse.Namespace) -> VecEnv:
    try:
        import moviepy  # noqa: F401
    except ImportError as error:
        raise ValueError("--video needs moviepy: pip install moviepy (or pip install -e '.[video]')") from error
    env.reset()
    try:
        frame = env.render()
    except Exception as error:  # MuJoCo raises its own FatalError (or GLFW's) where no OpenGL context can be made
        raise ValueError(
            f"cannot render {run.env_id} on this machine ({' '.join(str(error).split())}); without a display set "
            "MUJOCO_GL=egl (or osmesa)"
        ) from error
    if frame is None:
        raise ValueError(f"{run.env_id} returned no frame to record")
    prefix = f"{run.path.parent.name}-{run.path.name}"
    return VecVideoRecorder(env, args.video, record_video_trigger=lambda step: step == 0, video_length=args.video_length,
                            name_prefix=prefix)  # fmt: skip


def _record(env: VecEnv, agent: BaseAlgorithm, args: argparse.Namespace) -> None:
    obs = env.reset()
    for _ in range(args.video_length):
        action, _ = agent.predict(obs, deterministic=not args.stochastic)
        obs, _, _, _ = env.step(action)
    env.close()


def main(argv: list[str] | None = None) -> int:
    parser = make_parser()
    args = parser.parse_args(argv)
    th.set_num_threads(args.threads)
    try:
        run, model_file = find_agent(args)
        algo = run.read_args()["algo"]
        agent = load_agent(model_file, algo, device=args.device)
        video_mode, render_mode = _render_modes(run.env_id, args)
        env = deployment_env(run, 1, args.seed, render_mode=video_mode or render_mode)
        if args.video is not None:
            _record(_video_env(env, run, args), agent, args)
            print(f"video of {args.video_length} steps written to {args.video}")
            env = deployment_env(run, 1, args.seed, render_mode=render_mode)
    except ValueError as error:
        parser.error(str(error))
    returns, lengths = evaluate_policy(
        agent, env, n_eval_episodes=args.n_episodes, deterministic=not args.stochastic, render=args.render,
        return_episode_rewards=True,
    )  # fmt: skip
    print(f"{model_file} ({algo}) in {run.env_id}, kappa = 0:")
    for episode, (episode_return, length) in enumerate(zip(returns, lengths, strict=True), start=1):
        print(f"episode {episode}: return {episode_return:.2f}, length {length}")
    print(f"deployed return {np.mean(returns):.2f} ± {np.std(returns):.2f} over {args.n_episodes} episodes")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""
The RL Zoo's run-folder layout, so that rl_zoo3's loaders and plotting scripts read sb3_dpc runs::

    <log_folder>/<algo>/<env_id>_<N>/
        <env_id>.zip            the agent (for model-based algos, the world model inside)
        best_model.zip          the best agent of the deployment-env evaluations
        evaluations.npz         EvalCallback's evaluations (deployment env, kappa = 0)
        <rank>.monitor.csv      Monitor files of the training envs
        rl_model_<k>_steps.zip  checkpoints (--save-freq), each with rl_model_timing_<k>_steps.json (timing.json
                                up to step k), rl_model_vecnormalize_<k>_steps.pkl (normalize) and
                                rl_model_replay_buffer_<k>_steps.pkl (--save-replay-buffer; the latest two kept)
        replay_buffer.pkl       the real replay buffer (--save-replay-buffer)
        world_model.pt          the world model alone (model-based algos)
        timing.json             wall time and its split, and the machine (CPU, cores, torch threads)
        <env_id>/
            args.yml            the command-line arguments
            config.yml          the resolved hyperparameters
            command.txt         the command line
            vecnormalize.pkl    VecNormalize statistics (normalize)

Tensorboard: ``<tensorboard_log>/<env_id>/<ALGO>_<K>``. Every file written whole (all but the appended monitor and
tensorboard logs) goes through a partial file and ``os.replace`` (:mod:`sb3_dpc.zoo.callbacks`), so a killed run
keeps the previous complete version of each.
"""

import os
import re
from pathlib import Path
from typing import Any, NamedTuple

import yaml
from rl_zoo3.utils import get_latest_run_id

REPLAY_BUFFER_FILE = "replay_buffer.pkl"
VECNORMALIZE_FILE = "vecnormalize.pkl"
WORLD_MODEL_FILE = "world_model.pt"
TIMING_FILE = "timing.json"
BEST_MODEL_FILE = "best_model.zip"
CHECKPOINT_PREFIX = "rl_model"  # CheckpointCallback's name_prefix
_CHECKPOINT = re.compile(rf"{CHECKPOINT_PREFIX}_(\d+)_steps\.zip")


def checkpoint_steps(agent_zip: str | os.PathLike[str]) -> int | None:
    """The env step of a checkpoint ``rl_model_<k>_steps.zip`` (k), ``None`` for any other agent zip."""
    match = _CHECKPOINT.fullmatch(Path(agent_zip).name)
    return None if match is None else int(match.group(1))


_COMPANION = re.compile(rf"{CHECKPOINT_PREFIX}_(?:replay_buffer|timing|vecnormalize)_(\d+)_steps\.(?:pkl|json)")


def companion_steps(path: str | os.PathLike[str]) -> int | None:
    """The env step of a checkpoint's companion file (replay buffer, timing, VecNormalize), ``None`` for any other."""
    match = _COMPANION.fullmatch(Path(path).name)
    return None if match is None else int(match.group(1))


def tb_log_name(algo: str) -> str:
    """The tensorboard run name of an algo (``sac`` -> ``SAC`` as in the zoo, ``sac-dpc`` -> ``SAC-DPC``)."""
    return algo.upper()


def next_run_folder(log_folder: str | os.PathLike[str], algo: str, env_id: str) -> Path:
    """``<log_folder>/<algo>/<env_id>_<N>`` with N one more than the largest existing (rl_zoo3's numbering)."""
    parent = Path(log_folder) / algo
    return parent / f"{env_id}_{get_latest_run_id(str(parent), env_id) + 1}"


class RunFolder(NamedTuple):
    """
    The files of one run folder.

    :param path: ``<log_folder>/<algo>/<env_id>_<N>``
    :param env_id: the env id (names the agent file and the parameter folder)
    """

    path: Path
    env_id: str

    @property
    def model_file(self) -> Path:
        return self.path / f"{self.env_id}.zip"

    @property
    def params_dir(self) -> Path:
        return self.path / self.env_id

    @property
    def args_file(self) -> Path:
        return self.params_dir / "args.yml"

    @property
    def config_file(self) -> Path:
        return self.params_dir / "config.yml"

    @property
    def command_file(self) -> Path:
        return self.params_dir / "command.txt"

    @property
    def vecnormalize_file(self) -> Path:
        return self.params_dir / VECNORMALIZE_FILE

    @property
    def replay_buffer_file(self) -> Path:
        return self.path / REPLAY_BUFFER_FILE

    @property
    def world_model_file(self) -> Path:
        return self.path / WORLD_MODEL_FILE

    @property
    def timing_file(self) -> Path:
        return self.path / TIMING_FILE

    def checkpoint_file(self, steps: int, kind: str = "", extension: str = "zip") -> Path:
        """A checkpoint's file: the agent (``kind`` ""), ``replay_buffer_``, ``vecnormalize_`` or ``timing_``."""
        return self.path / f"{CHECKPOINT_PREFIX}_{kind}{steps}_steps.{extension}"

    def checkpoints(self) -> list[int]:
        """The env steps of the run's checkpoints, in order."""
        return sorted(k for k in map(checkpoint_steps, self.path.glob(f"{CHECKPOINT_PREFIX}_*_steps.zip")) if k is not None)

    def companion_files(self, agent_zip: str | os.PathLike[str]) -> tuple[Path, Path]:
        """
        The replay buffer and the VecNormalize statistics saved with an agent zip: a checkpoint's own
        (``rl_model_replay_buffer_<k>_steps.pkl``, ``rl_model_vecnormalize_<k>_steps.pkl``), the run's
        ``replay_buffer.pkl`` and ``vecnormalize.pkl`` for any other zip.
        """
        steps = checkpoint_steps(agent_zip)
        if steps is None:
            return self.replay_buffer_file, self.vecnormalize_file
        return self.checkpoint_file(steps, "replay_buffer_", "pkl"), self.checkpoint_file(steps, "vecnormalize_", "pkl")

    def read_args(self) -> dict[str, Any]:
        """The run's command-line arguments (``args.yml``)."""
        return yaml.safe_load(self.args_file.read_text())

    def read_config(self) -> dict[str, Any]:
        """The run's resolved hyperparameters (``config.yml``)."""
        return yaml.safe_load(self.config_file.read_text())


def find_run_folder(path: str | os.PathLike[str]) -> RunFolder | None:
    """
    The run folder that holds ``path``: a run folder itself, or a zip inside one (the final agent, ``best_model.zip``
    or a checkpoint); ``None`` for a zip outside any run folder.

    :raises ValueError: a folder that is not a run folder, or a path that does not exist
    """
    path = Path(path)
    if not path.exists():
        raise ValueError(f"{path} does not exist; give a run folder (<log_folder>/<algo>/<env_id>_<N>) or an agent .zip")
    folder = path if path.is_dir() else path.parent
    args_files = sorted(folder.glob("*/args.yml"))
    if len(args_files) == 1:
        return RunFolder(folder, args_files[0].parent.name)
    if path.is_dir():
        raise ValueError(f"{path} is not a run folder (it needs <env_id>/args.yml next to <env_id>.zip)")
    return None

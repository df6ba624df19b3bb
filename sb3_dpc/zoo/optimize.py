"""
``-optimize``: hyperparameter search as the RL Zoo does it (optuna; a sampler, a pruner, ``--storage`` so that
several workers share one study), over SAC's keys (rl_zoo3's ``sample_sac_params``) and, for model-based algos, the
world-model and rollout keys. Each trial trains on the confounded env and is scored by its deployed return
(kappa = 0) at ``n_evaluations`` evaluations (rl_zoo3's ``TrialEvalCallback``, which reports them for pruning).
The best trial's hyperparameters are written as a YAML section to paste into a ``zoo_configs`` file.
"""

import os
import time
from pathlib import Path
from typing import Any

import optuna
import sqlalchemy.exc
import yaml
from optuna.pruners import BasePruner, MedianPruner, NopPruner, SuccessiveHalvingPruner
from optuna.samplers import BaseSampler, RandomSampler, TPESampler
from rl_zoo3.callbacks import TrialEvalCallback
from rl_zoo3.hyperparams_opt import sample_sac_params

from sb3_dpc.algos import ALGOS
from sb3_dpc.hyperparams import check_values, merge_params
from sb3_dpc.utils import atomic_write_text
from sb3_dpc.zoo.agents import build_agent
from sb3_dpc.zoo.envs import make_envs, train_env_kwargs, train_env_wrapper
from sb3_dpc.zoo.experiment import resolve_run

SAMPLERS: tuple[str, ...] = ("tpe", "random")
PRUNERS: tuple[str, ...] = ("halving", "median", "none")


def make_sampler(name: str, n_startup_trials: int, seed: int) -> BaseSampler:
    """The zoo's samplers: "tpe" (multivariate, after ``n_startup_trials`` random ones) or "random"."""
    if name == "tpe":
        return TPESampler(n_startup_trials=n_startup_trials, seed=seed, multivariate=True)
    if name == "random":
        return RandomSampler(seed=seed)
    raise ValueError(f"--sampler must be one of {list(SAMPLERS)}, got {name!r}")


def make_pruner(name: str, n_startup_trials: int, n_evaluations: int) -> BasePruner:
    """The zoo's pruners: "halving" (successive halving), "median" or "none"."""
    if name == "halving":
        return SuccessiveHalvingPruner(min_resource=1, reduction_factor=4, min_early_stopping_rate=0)
    if name == "median":
        return MedianPruner(n_startup_trials=n_startup_trials, n_warmup_steps=n_evaluations // 3)
    if name == "none":
        return NopPruner()
    raise ValueError(f"--pruner must be one of {list(PRUNERS)}, got {name!r}")


def sample_model_params(trial: optuna.Trial, algo: str, config: dict[str, Any]) -> dict[str, Any]:
    """
    World-model and rollout keys of a model-based algo: ``model_train_freq``, ``rollout_batch_size``, ``real_ratio``,
    the ensemble (size, elites), the fit budget, the bridge's proxy draws, and the host's horizon (MBPO: the last
    horizon of ``rollout_schedule``; M2AC: ``horizon``, ``penalty_coef``; MACURA: ``zeta``, ``xi``, ``max_horizon``).

    :param trial: the optuna trial
    :param algo: a model-based ``--algo`` name
    :param config: the resolved config (the sampled mappings update its ``world_model_kwargs`` and friends)
    """
    spec = ALGOS[algo]
    params: dict[str, Any] = {
        "model_train_freq": trial.suggest_categorical("model_train_freq", [100, 250, 500]),
        "rollout_batch_size": trial.suggest_categorical("rollout_batch_size", [400, 2000, 5000]),
        "real_ratio": trial.suggest_categorical("real_ratio", [0.0, 0.05, 0.1, 0.5]),
    }
    ensemble_size, n_elites = trial.suggest_categorical("ensemble", ["5-3", "7-5"]).split("-")
    world_model_kwargs = {**(config.get("world_model_kwargs") or {}), "ensemble_size": int(ensemble_size)}
    world_model_kwargs["n_elites"] = int(n_elites)
    if spec.world_model == "dpc":
        world_model_kwargs["n_proxy_samples"] = trial.suggest_categorical("n_proxy_samples", [8, 16, 32])
    params["world_model_kwargs"] = world_model_kwargs
    # a budget in rows seen (the cpu presets' unit): the same work for the bridge's and the naive model's minibatches
    fit_rows = trial.suggest_categorical("max_rows", [25_600, 76_800, 256_000])
    fit_kwargs = {key: value for key, value in (config.get("model_fit_kwargs") or {}).items() if key != "max_gradient_steps"}
    params["model_fit_kwargs"] = {**fit_kwargs, "max_rows": fit_rows}
    if spec.rollout_strategy == "mbpo":
        e0, e1, k0, _ = config.get("rollout_schedule", (20, 100, 1, 1))
        params["rollout_schedule"] = [e0, e1, k0, trial.suggest_int("max_rollout_horizon", max(k0, 1), 15)]
    elif spec.rollout_strategy == "m2ac":
        params["rollout_kwargs"] = {
            "horizon": trial.suggest_int("m2ac_horizon", 1, 10),
            "penalty_coef": trial.suggest_float("penalty_coef", 1e-4, 1e-1, log=True),
        }
    else:
        params["rollout_kwargs"] = {
            "zeta": trial.suggest_float("zeta", 80.0, 99.0),
            "xi": trial.suggest_float("xi", 0.1, 30.0, log=True),
            "max_horizon": trial.suggest_int("max_horizon", 1, 10),
        }
    return params


def sample_params(trial: optuna.Trial, algo: str, config: dict[str, Any], n_actions: int) -> dict[str, Any]:
    """SAC's keys from rl_zoo3's sampler, plus the world-model and rollout keys of model-based algos."""
    sampled = sample_sac_params(trial, n_actions, config["n_envs"], {"using_her_replay_buffer": False, "her_kwargs": {}})
    if ALGOS[algo].world_model is not None:
        sampled.update(sample_model_params(trial, algo, config))
    return sampled


def _storage(storage: str | None) -> Any:
    if storage is None or not storage.endswith(".log"):
        return storage
    Path(storage).parent.mkdir(parents=True, exist_ok=True)
    return optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(storage))


def optimize(
    env: str | None = None,
    algo: str | None = None,
    seed: int = 0,
    log_folder: str | os.PathLike[str] = "logs",
    preset: str = "full",
    conf: str | os.PathLike[str] | None = None,
    params: dict[str, Any] | None = None,
    env_kwargs: dict[str, Any] | None = None,
    n_timesteps: int | None = None,
    eval_episodes: int | None = None,
    device: str = "auto",
    verbose: int = 1,
    n_eval_envs: int = 1,
    vec_env: str = "dummy",
    n_trials: int = 10,
    n_jobs: int = 1,
    sampler: str = "tpe",
    pruner: str = "median",
    n_startup_trials: int = 10,
    n_evaluations: int | None = None,
    storage: str | None = None,
    study_name: str | None = None,
) -> Path:
    """
    Run ``n_trials`` trials of the search (this worker's share of the study) and write the best trial's
    hyperparameters as a YAML section ``<log_folder>/<algo>/report_<env_id>_<n>-trials-<steps>-<sampler>-<pruner>_<t>.yml``;
    returns that file. The configuration is resolved as for :func:`~sb3_dpc.zoo.experiment.train`; sampled keys
    override it.

    :param n_trials: trials of this worker
    :param n_jobs: trials run in parallel (threads)
    :param sampler: "tpe" or "random"
    :param pruner: "halving", "median" or "none"
    :param n_startup_trials: random trials before TPE, and trials before the median pruner prunes
    :param n_evaluations: evaluations per trial (default: one per 100k steps, at least one)
    :param storage: optuna storage URL (``sqlite:///study.db``, ...) or a ``.log`` journal file
    :param study_name: the study to create or join
    :raises ValueError: bad input, named with what is allowed
    """
    env_id, algo, config = resolve_run(env, algo, preset, conf, params, env_kwargs, n_timesteps, None, eval_episodes)
    for name, value in (("--n-trials", n_trials), ("--n-jobs", n_jobs), ("--n-eval-envs", n_eval_envs)):
        if value < 1:
            raise ValueError(f"{name} must be >= 1, got {value}")
    if n_startup_trials < 0:
        raise ValueError(f"--n-startup-trials must be >= 0, got {n_startup_trials}")
    n_evaluations = max(1, config["n_timesteps"] // 100_000) if n_evaluations is None else n_evaluations
    if not 1 <= n_evaluations <= config["n_timesteps"]:
        raise ValueError(f"--n-evaluations must be in [1, n_timesteps = {config['n_timesteps']}], got {n_evaluations}")
    try:
        study = optuna.create_study(
            sampler=make_sampler(sampler, n_startup_trials, seed),
            pruner=make_pruner(pruner, n_startup_trials, n_evaluations),
            storage=_storage(storage),
            study_name=study_name,
            load_if_exists=True,
            direction="maximize",
        )
    except (ValueError, ImportError, RuntimeError, optuna.exceptions.OptunaError, sqlalchemy.exc.SQLAlchemyError) as error:
        raise ValueError(f"cannot open the optuna study (--storage {storage!r}): {' '.join(str(error).split())}") from error
    eval_freq = max(config["n_timesteps"] // n_evaluations // config["n_envs"], 1)

    def objective(trial: optuna.Trial) -> float:
        train_kwargs = train_env_kwargs(algo, config["env_kwargs"])
        train_env = make_envs(env_id, config["n_envs"], seed + trial.number, train_kwargs, vec_env=vec_env,
                              normalize=config.get("normalize"), frame_stack=config.get("frame_stack"),
                              wrapper_class=train_env_wrapper(algo))  # fmt: skip
        action_dim = int(train_env.action_space.shape[0])
        sampled = sample_params(trial, algo, config, action_dim)
        trial.set_user_attr("hyperparams", sampled)
        trial_config = merge_params(config, sampled)  # e.g. the sampled net_arch on top of the config's fused Adam
        check_values(trial_config, algo, f"trial {trial.number}")
        eval_env = make_envs(env_id, n_eval_envs, seed + 1000, config["env_kwargs"], deployment=True, vec_env=vec_env,
                             normalize=config.get("normalize"), frame_stack=config.get("frame_stack"))  # fmt: skip
        agent = build_agent(algo, env_id, trial_config, train_env, train_kwargs, seed + trial.number, device,
                            verbose=verbose if verbose >= 2 else 0)  # fmt: skip
        callback = TrialEvalCallback(eval_env, trial, n_eval_episodes=config["eval_episodes"], eval_freq=eval_freq)
        try:
            agent.learn(config["n_timesteps"], callback=callback)
        except (AssertionError, ValueError) as error:  # as the zoo: sampled values that diverge (NaN) prune the trial
            print(f"trial {trial.number} pruned: {error}")
            raise optuna.exceptions.TrialPruned() from error
        finally:
            train_env.close()
            eval_env.close()
        if callback.is_pruned:
            raise optuna.exceptions.TrialPruned()
        return float(callback.last_mean_reward)

    study.optimize(objective, n_trials=n_trials, n_jobs=n_jobs, gc_after_trial=True)
    completed = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    if not completed:
        raise ValueError(f"no trial of the study completed ({len(study.trials)} pruned or failed); use more --n-trials")
    best = study.best_trial
    if verbose >= 1:
        print(f"trials: {len(study.trials)}, best: trial {best.number} with deployed return {best.value:.2f}")
    name = f"report_{env_id}_{n_trials}-trials-{config['n_timesteps']}-{sampler}-{pruner}_{int(time.time())}_{os.getpid()}.yml"
    report = Path(log_folder) / algo / name
    header = (
        f"# best of {len(study.trials)} trials of study {study.study_name!r}: trial {best.number}, deployed return "
        f"{best.value:.4g} (mean of {config['eval_episodes']} episodes, kappa = 0) after {config['n_timesteps']} steps\n"
    )
    atomic_write_text(report, header + yaml.safe_dump({env_id: best.user_attrs["hyperparams"]}, sort_keys=True))
    return report

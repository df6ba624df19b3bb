"""
The RL Zoo side of sb3_dpc: the run-folder layout (:mod:`~sb3_dpc.zoo.layout`), env creation with the zoo's
wrappers (:mod:`~sb3_dpc.zoo.envs`), building and loading agents (:mod:`~sb3_dpc.zoo.agents`), progress output
(:mod:`~sb3_dpc.zoo.progress`), one training run (:mod:`~sb3_dpc.zoo.experiment`) and the optuna search
(:mod:`~sb3_dpc.zoo.optimize`). The entry points are ``python -m sb3_dpc.run`` and ``python -m sb3_dpc.enjoy``.
"""

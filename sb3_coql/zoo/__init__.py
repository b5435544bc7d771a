"""
RL Zoo integration: every algorithm of :data:`sb3_coql.ALGORITHMS` registered with rl_zoo3.

``register()`` adds the algorithms to rl_zoo3's ``ALGOS`` table and their optuna samplers to
``HYPERPARAMS_SAMPLER`` / ``HYPERPARAMS_CONVERTER``, in place, so rl_zoo3's own ``ExperimentManager``,
``train``, ``enjoy``, ``record_video`` and ``--optimize`` run them unchanged. Importing this package registers.

Two ways in:

- ``python -m sb3_coql.zoo train|enjoy|record_video|... <rl_zoo3 arguments>`` (see :mod:`sb3_coql.zoo.__main__`);
- rl_zoo3's own entry points. Their ``--algo`` choices are fixed when the parser is built, *before*
  ``--gym-packages`` is imported, so ``--gym-packages sb3_coql.zoo`` registers too late for ``--algo coql``.
  The hook rl_zoo3 runs before parsing is ``import custom_envs`` (in ``rl_zoo3.import_envs``): the folder
  :data:`RL_ZOO3_HOOK_PATH` holds a ``custom_envs`` module that calls ``register()``, so
  ``PYTHONPATH=sb3_coql/zoo/rl_zoo3_hook python -m rl_zoo3.train --algo coql ...`` works.

Offline specifics, all handled by rl_zoo3's machinery as it is: ``n_timesteps`` (and ``-n``, ``--eval-freq``,
``--save-freq``, ``--n-evaluations``) count gradient steps, since ``learn`` calls the callbacks once per
gradient step; the env the zoo builds is only read for its spaces and stepped by the evaluation callback;
``dataset`` is a constructor argument, so it is an ordinary zoo key.

Importing rl_zoo3 (so this package) replaces gymnasium's ``TimeLimit`` with rl_zoo3's ``PatchedTimeLimit``, which
only adds ``info["TimeLimit.truncated"]``; that is rl_zoo3's doing, and why nothing else in sb3-coql imports it.
"""

from pathlib import Path

import rl_zoo3.hyperparams_opt
import rl_zoo3.utils

from sb3_coql import ALGORITHMS
from sb3_coql.zoo.hyperparams_opt import HYPERPARAMS_CONVERTER, HYPERPARAMS_SAMPLER

# Put this folder on PYTHONPATH to make rl_zoo3's own CLI import the registration before it parses --algo.
RL_ZOO3_HOOK_PATH = Path(__file__).resolve().parent / "rl_zoo3_hook"


def register() -> None:
    """
    Add every algorithm of :data:`sb3_coql.ALGORITHMS` to rl_zoo3's tables; calling it again changes nothing.

    The tables are updated in place: ``rl_zoo3.exp_manager``, ``rl_zoo3.train`` and ``rl_zoo3.enjoy`` hold
    references to the same dicts (``from rl_zoo3.utils import ALGOS``), not copies.

    :raises ValueError: when rl_zoo3 already has a different algorithm under one of the names
    """
    for name, algorithm in ALGORITHMS.items():
        registered = rl_zoo3.utils.ALGOS.get(name)
        if registered is not None and registered is not algorithm:
            raise ValueError(
                f"rl_zoo3 already has {registered.__module__}.{registered.__name__} as {name!r}; sb3-coql cannot "
                f"register {algorithm.__name__} under the same name. Remove the other registration."
            )
        rl_zoo3.utils.ALGOS[name] = algorithm
        rl_zoo3.hyperparams_opt.HYPERPARAMS_SAMPLER[name] = HYPERPARAMS_SAMPLER[name]
        rl_zoo3.hyperparams_opt.HYPERPARAMS_CONVERTER[name] = HYPERPARAMS_CONVERTER[name]


register()

__all__ = ["HYPERPARAMS_CONVERTER", "HYPERPARAMS_SAMPLER", "RL_ZOO3_HOOK_PATH", "register"]

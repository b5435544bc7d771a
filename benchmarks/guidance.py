"""The consistent critic at inference (issue 17), measured: success and return against inference cost for value-guided
denoising (``guidance_scale`` lambda) and early pruning (``prune_keep_fraction`` f after p = half the reverse steps),
beside unguided CoQL (N = 50 candidates, energy-based selection) and IDQL-style selection (the same N candidates
chosen with IDQL's expectile weights: on CoQL's own candidates, and by IDQL trained on the same data).

Two tasks, each trained once per seed (CoQL and IDQL), then every inference setting evaluated on the same trained
models with the same sampling seed and the same evaluation episodes, so settings differ only in how they sample:

- **bandit** (``bandit/gaussian-v0``, T = 20, ``sb3_coql.experiments.bandit_critic``'s settings): the success rate of
  the chosen actions (reward 1 inside the goal disc) over many draws, with the stochastic selection (the paper's
  protocol) and the arg-max; and the guidance direction grad_a Q~(s, a_t, t) against the exact gradient of
  E[r(a_0) | a_t] at several t (cosine similarity per t; grad_a Q(s, a_t) beside it).
- **env** (default ``sb3_coql/Navigation-v0`` with ``navigation/noisy-v1``, single actions, the zoo configs'
  hyperparameters, fewer gradient steps on the quick budget): success rate and return over evaluation episodes with
  ``deterministic=False`` (the stochastic energy-based selection of the paper). ``--env/--dataset`` picks another
  task, e.g. a MuJoCo dataset of ours (``--tasks env --env Hopper-v5 --dataset sb3coql/hopper/medium-replay-v0``;
  the dataset must be in the local Minari storage; an env that reports no success is judged by the D4RL-normalised
  score of its episodes instead); ``--chunk-size H`` (and ``--n-action-steps k``, default H // 2)
  trains and evaluates chunked policies instead, costs then counted per chosen chunk.

Cost per setting: the denoiser rows evaluated per chosen action and the Q~ rows (guidance gradients and pruning
scores), counted by forward hooks during one single-observation ``predict``, and the milliseconds of that ``predict``,
measured side by side: all settings of one seed (CoQL's and IDQL's) in one process, in shuffled round-robin order.
Seeds are aggregated as the mean with a 95% stratified-bootstrap interval over seeds (``rliable``, through
``benchmarks/confidence.py``, as every benchmark); the differences to unguided CoQL are paired by seed.

Every (task, seed) writes its own JSON (``benchmarks/results/guidance_run__<task>__seed<k>.json``) when it finishes;
running the command again skips the finished ones; ``--report-only`` trains nothing and rewrites
``benchmarks/results/guidance.{json,md}`` and ``docs/guidance.png`` from them.

    # quick budget (CPU, one process, one torch thread: about 40 min on a loaded 2-core machine)
    python benchmarks/guidance.py
    # full budget: the zoo configs' steps, 5 seeds, more episodes and draws
    python benchmarks/guidance.py --full
    # what the README reports (CPU, one torch thread, two processes side by side, wall time per seed):
    python benchmarks/guidance.py --tasks bandit --seeds 0 1 2 3 4  # 2 min
    python benchmarks/guidance.py --tasks env --env-steps 10000 --seeds 0 1 2 3 4 \
        --output benchmarks/results/guidance_10k --figure docs/guidance_10k.png  # 12 min
    python benchmarks/guidance.py --tasks env --chunk-size 4 --env-steps 10000 --seeds 0 1 2 3 4  # 12 min
    python benchmarks/guidance.py --tasks env --env Hopper-v5 --dataset sb3coql/hopper/medium-replay-v0 \
        --env-steps 10000 --seeds 0 1 2 3  # 36 min: long episodes, IDQL's larger denoiser
"""

import argparse
import contextlib
import dataclasses
import json
import math
import os
import sys
import time
import types
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

# results_io and finetune sit beside this script; their folder is on sys.path when it runs, not when imported by path.
sys.path.insert(0, str(Path(__file__).resolve().parent))
# The statistics of the navigation protocol, shared with the fine-tuning benchmark.
from confidence import METHOD, curve_interval
from results_io import DOCS, REPO, RESULTS, code_version, run_metadata, utc_now, write_report

NAVIGATION_ENV = "sb3_coql/Navigation-v0"
NAVIGATION_DATASET = "navigation/noisy-v1"
TASKS = ("bandit", "env")
GUIDANCE_SCALES = {"bandit": (0.1, 0.3, 1.0, 3.0), "env": (0.01, 0.03, 0.1, 0.3, 1.0, 3.0)}
KEEP_FRACTIONS = (0.5, 0.25, 0.1)
# The one guided-and-pruned setting: chosen before any result, the middle of both ranges.
COMBINED = {"bandit": (0.3, 0.25), "env": (0.1, 0.25)}
# Guidance alone, without the selection among candidates (N = 1): does it replace selection at 1/N of the cost?
SINGLE_SAMPLE_SCALES = {"bandit": (0.0, 0.1, 0.3, 1.0, 3.0), "env": (0.0, 0.03, 0.3, 3.0)}
N_CANDIDATES = 50
# Diffusion steps at which the bandit's guidance direction is compared with the exact one.
COSINE_STEPS = (1, 2, 3, 4, 5, 6, 8, 10, 15, 20)
# Central-difference step of the exact gradient, and the norm below which E[r(a_0) | a_t] counts as flat there.
GRADIENT_STEP = 1e-3
INFORMATIVE_NORM = 0.05
QUICK = {
    "seeds": [0, 1, 2],
    "bandit_steps": None,  # bandit_critic's QUICK_CONFIG
    "env_steps": 5000,
    "n_eval_episodes": 30,
    "n_eval_envs": 10,
    "bandit_draws": 1000,
    "n_cosine_points": 1000,
    "timing_rounds": 30,
}
FULL = {
    "seeds": [0, 1, 2, 3, 4],
    "bandit_steps": None,  # bandit_critic's FULL_CONFIG
    "env_steps": None,  # the zoo config's n_timesteps
    "n_eval_episodes": 50,
    "n_eval_envs": 10,
    "bandit_draws": 10000,
    "n_cosine_points": 4000,
    "timing_rounds": 100,
}
BANDIT_CHUNK = 500
MISSING = "\u2013"


@dataclasses.dataclass(frozen=True)
class Setting:
    """
    One way to choose an action.

    :param name: row label
    :param family: "baseline", "guidance", "pruning", "matched" (unpruned N at a pruning row's cost), "combined",
        "expectile" (CoQL's candidates, IDQL's weights) or "idql" (the IDQL model)
    :param guidance_scale: lambda
    :param keep_fraction: f (1: no pruning)
    :param n_candidates: N
    """

    name: str
    family: str
    guidance_scale: float = 0.0
    keep_fraction: float = 1.0
    n_candidates: int = N_CANDIDATES


def denoiser_cost(n_candidates: int, keep_fraction: float, steps: int) -> int:
    """Denoiser rows per action: N S, or N p + ceil(f N) (S - p) with pruning after p = max(S // 2, 1) steps."""
    if keep_fraction >= 1.0:
        return n_candidates * steps
    after = max(steps // 2, 1)
    return n_candidates * after + math.ceil(keep_fraction * n_candidates) * (steps - after)


def settings_for(task: str, steps: int) -> list[Setting]:
    """Every setting of a task whose chain has ``steps`` inference steps (the matched N depend on it)."""
    rows = [Setting(f"CoQL, N={N_CANDIDATES}, unguided", "baseline")]
    rows += [Setting(f"guidance lambda={scale:g}", "guidance", guidance_scale=scale) for scale in GUIDANCE_SCALES[task]]
    for fraction in KEEP_FRACTIONS:
        rows.append(Setting(f"pruning f={fraction:g}", "pruning", keep_fraction=fraction))
        matched = max(round(denoiser_cost(N_CANDIDATES, fraction, steps) / steps), 1)
        rows.append(Setting(f"unpruned N={matched} (cost of f={fraction:g})", "matched", n_candidates=matched))
    scale, fraction = COMBINED[task]
    rows.append(Setting(f"guidance lambda={scale:g} + pruning f={fraction:g}", "combined", scale, fraction))
    for scale in SINGLE_SAMPLE_SCALES[task]:
        label = "unguided" if scale == 0 else f"guidance lambda={scale:g}"
        rows.append(Setting(f"one sample (N=1), {label}", "single", guidance_scale=scale, n_candidates=1))
    rows.append(Setting(f"CoQL candidates, IDQL expectile weights, N={N_CANDIDATES}", "expectile"))
    rows.append(Setting(f"IDQL (trained on the same data), N={N_CANDIDATES}", "idql"))
    return rows


# ----------------------------------------------------------------------------------------------- models


def expectile_select(policy, features, candidates, deterministic, generator):
    """IDQL's selection (``IDQLPolicy.select_action``'s expectile branch) on any policy with Q and V."""
    import torch as th

    from sb3_coql.common.losses import expectile_weight
    from sb3_coql.common.selection import select_by_energy

    scores = policy.candidate_scores(features, candidates)
    if deterministic:
        return select_by_energy(candidates, scores, policy.selection_temperature, True, generator)
    with th.no_grad():
        weights = expectile_weight(scores - policy.value_net(features), policy.selection_expectile)
    return select_by_energy(candidates, scores, policy.selection_temperature, False, generator, weights=weights)


@contextlib.contextmanager
def applied(models: dict, setting: Setting) -> Iterator[Any]:
    """The model that realises ``setting``, its policy's options set for the duration (restored after)."""
    if setting.family == "idql":
        # IDQL's own default N is 64: compared at the same N as CoQL.
        policy = models["idql"].policy
        saved_n, policy.n_action_samples = policy.n_action_samples, setting.n_candidates
        try:
            yield models["idql"]
        finally:
            policy.n_action_samples = saved_n
        return
    model = models["coql"]
    policy = model.policy
    saved = (policy.guidance_scale, policy.prune_keep_fraction, policy.n_action_samples)
    policy.guidance_scale, policy.prune_keep_fraction = setting.guidance_scale, setting.keep_fraction
    policy.n_action_samples = setting.n_candidates
    if setting.family == "expectile":
        # An instance attribute shadows the class's method: only this policy, only inside the block.
        policy.selection_expectile = model.expectile
        policy.select_action = types.MethodType(expectile_select, policy)
    try:
        yield model
    finally:
        policy.guidance_scale, policy.prune_keep_fraction, policy.n_action_samples = saved
        policy.__dict__.pop("select_action", None)
        policy.__dict__.pop("selection_expectile", None)


def count_rows(model, observation: np.ndarray) -> dict[str, int]:
    """Denoiser and Q~ rows evaluated by one ``predict`` of one observation (forward hooks)."""
    policy = model.policy
    counts = {"denoiser": 0, "consistent_critic": 0}

    def counter(key):
        def hook(_module, inputs, _output):
            counts[key] += inputs[0].shape[0]

        return hook

    handles = [policy.actor.register_forward_hook(counter("denoiser"))]
    if getattr(policy, "actor_target", None) is not None:
        handles.append(policy.actor_target.register_forward_hook(counter("denoiser")))
    if getattr(policy, "consistent_critic", None) is not None:
        handles.append(policy.consistent_critic.register_forward_hook(counter("consistent_critic")))
    try:
        model.predict(observation[None], deterministic=False)
    finally:
        for handle in handles:
            handle.remove()
    return counts


def time_settings(models: dict, settings: list[Setting], observation: np.ndarray, rounds: int, seed: int) -> dict:
    """Milliseconds of one single-observation ``predict`` per setting, all settings side by side: ``rounds``
    rounds, each timing every setting once in a fresh shuffled order, after two warm-up calls each."""
    rng = np.random.default_rng(seed)
    times: dict[str, list[float]] = {setting.name: [] for setting in settings}
    for setting in settings:
        with applied(models, setting) as model:
            for _ in range(2):
                model.predict(observation[None], deterministic=False)
    for _ in range(rounds):
        for index in rng.permutation(len(settings)):
            setting = settings[index]
            with applied(models, setting) as model:
                start = time.perf_counter()
                model.predict(observation[None], deterministic=False)
                times[setting.name].append(1000 * (time.perf_counter() - start))
    return times


def sampling_steps(model) -> int:
    return int(model.policy.n_inference_steps)


# ----------------------------------------------------------------------------------------------- bandit


def train_bandit(seed: int, steps: int | None, full: bool) -> tuple[dict, dict]:
    """CoQL (``bandit_critic.make_model``) and IDQL with the same networks, batch, learning rate, T and steps."""
    import gymnasium as gym

    from sb3_coql.datasets import load_offline_data
    from sb3_coql.datasets.bandit import BANDIT_GAUSSIAN
    from sb3_coql.envs import BANDIT_ENV_ID
    from sb3_coql.experiments.bandit_critic import FULL_CONFIG, N_DIFFUSION_STEPS, QUICK_CONFIG, make_model
    from sb3_coql.idql import IDQL

    config = dataclasses.replace(FULL_CONFIG if full else QUICK_CONFIG, seed=seed)
    if steps is not None:
        config = dataclasses.replace(config, steps=steps)
    data = load_offline_data(BANDIT_GAUSSIAN)
    seconds = {}
    start = time.perf_counter()
    coql = make_model(config, data)
    coql.learn(config.steps)
    seconds["coql"] = time.perf_counter() - start
    start = time.perf_counter()
    idql = IDQL(
        "MlpPolicy",
        gym.make(BANDIT_ENV_ID),
        dataset=data,
        batch_size=config.batch_size,
        learning_rate=config.learning_rate,
        n_diffusion_steps=N_DIFFUSION_STEPS,
        actor_lr_decay_steps=config.steps,
        normalize_observations=True,
        policy_kwargs={"net_arch": list(config.actor_net_arch), "critic_net_arch": list(config.critic_net_arch)},
        seed=seed,
        device="cpu",
    )
    idql.learn(config.steps)
    seconds["idql"] = time.perf_counter() - start
    info = {"config": dataclasses.asdict(config), "train_seconds": {k: round(v, 1) for k, v in seconds.items()}}
    return {"coql": coql, "idql": idql, "data": data}, info


def evaluate_bandit(models: dict, setting: Setting, draws: int, seed: int) -> dict:
    """
    Success rate (mean reward) of ``draws`` chosen actions with the stochastic selection and with the arg-max, both
    among the same candidates: the steps of the policy's ``_predict`` (sample_candidates, then select_action), so
    the two selections are paired and the candidates cost once.
    """
    import torch as th

    from sb3_coql.envs.bandit import bandit_reward

    rewards: dict[bool, list[np.ndarray]] = {False: [], True: []}
    with applied(models, setting) as model:
        policy = model.policy
        policy.set_training_mode(False)
        policy.seed_sampling(seed)
        generator = policy.sampling_generator()
        for start in range(0, draws, BANDIT_CHUNK):
            with th.no_grad():
                features = policy.observation_features(th.zeros(min(BANDIT_CHUNK, draws - start), 1))
                candidates = policy.sample_candidates(features, generator)
                for deterministic in (False, True):
                    chosen = policy.select_action(features, candidates, deterministic, generator)
                    rewards[deterministic].append(bandit_reward(policy.unscale_action(chosen.numpy())))
    success = float(np.concatenate(rewards[False]).mean())
    return {"success": success, "success_argmax": float(np.concatenate(rewards[True]).mean()), "mean_return": success}


def guidance_cosines(coql, data, n_points: int, seed: int) -> list[dict]:
    """
    Per t: grad_a Q~(s, a_t, t) (what guidance follows) and grad_a Q(s, a_t) against the exact gradient of
    E[r(a_0) | a_t] (central differences of ``expected_reward_given_noisy``), on dataset actions noised to t.
    The cosine is averaged over the points where the exact gradient's norm exceeds ``INFORMATIVE_NORM``.
    """
    import torch as th

    from sb3_coql.experiments.bandit_critic import expected_reward_gradient

    policy, schedule = coql.policy, coql.policy.schedule
    generator = th.Generator().manual_seed(seed)
    rows = np.random.default_rng(seed).choice(len(data.actions), n_points, replace=len(data.actions) < n_points)
    clean = th.as_tensor(data.actions[rows], dtype=th.float32)
    features = policy.observation_features(th.zeros(n_points, 1))
    # The closure reads guidance_scale when called: 1 for the whole loop, so it returns grad Q~ itself.
    saved, policy.guidance_scale = policy.guidance_scale, 1.0
    guidance = policy.value_guidance(features)
    records = []
    for t_value in COSINE_STEPS:
        if t_value > schedule.n_diffusion_steps:
            continue
        t = th.full((n_points,), t_value, dtype=th.long)
        noisy = schedule.q_sample(clean, t, th.randn(clean.shape, generator=generator))
        exact = expected_reward_gradient(noisy, t_value, schedule, GRADIENT_STEP)
        q_tilde_gradient = guidance(noisy, t).double()
        with th.enable_grad():
            actions = noisy.detach().requires_grad_(True)
            (q_gradient,) = th.autograd.grad(policy.q_value(features, actions).sum(), actions)
        informative = exact.norm(dim=1) > INFORMATIVE_NORM
        record = {"t": t_value, "informative_share": float(informative.float().mean())}
        if informative.any():
            for key, gradient in (("q_tilde", q_tilde_gradient), ("q", q_gradient.double())):
                cosine = th.nn.functional.cosine_similarity(gradient[informative], exact[informative], dim=1)
                ratio = gradient[informative].norm(dim=1) / exact[informative].norm(dim=1)
                record[f"cosine_{key}"] = float(cosine.mean())
                record[f"norm_ratio_{key}"] = float(ratio.median())
        records.append(record)
    policy.guidance_scale = saved
    return records


# ----------------------------------------------------------------------------------------------- env task


def train_env(
    env_id: str,
    dataset: str,
    seed: int,
    steps: int | None,
    device: str,
    algos: tuple[str, ...] = ("coql", "idql"),
    chunking: dict[str, int] | None = None,
) -> tuple[dict, dict]:
    """CoQL and IDQL with their zoo-config hyperparameters for ``env_id`` (the actors' lr decay spans the run),
    chunked when ``chunking`` gives ``chunk_size`` H > 1 and ``n_action_steps`` k."""
    import gymnasium as gym

    import sb3_coql  # noqa: F401  (registers the envs and datasets)
    from sb3_coql import ALGORITHMS
    from sb3_coql.common.hyperparameters import load_hyperparameters
    from sb3_coql.datasets import load_offline_data

    env = gym.make(env_id)
    data = load_offline_data(dataset, env.observation_space, env.action_space)
    models, info = {"data": data}, {"steps": {}, "hyperparameters": {}, "train_seconds": {}}
    for algo in algos:
        n_timesteps, hyperparameters = load_hyperparameters(algo, env_id, dataset)
        budget = steps or n_timesteps
        if "actor_lr_decay_steps" in hyperparameters:
            hyperparameters["actor_lr_decay_steps"] = budget
        hyperparameters.update(chunking or {})
        start = time.perf_counter()
        model = ALGORITHMS[algo]("MlpPolicy", env, dataset=data, seed=seed, device=device, **hyperparameters)
        model.learn(budget)
        info["train_seconds"][algo] = round(time.perf_counter() - start, 1)
        info["steps"][algo] = budget
        info["hyperparameters"][algo] = {key: repr(value) for key, value in hyperparameters.items()}
        models[algo] = model
    return models, info


def evaluate_env(models: dict, setting: Setting, env_id: str, n_episodes: int, n_envs: int, seed: int) -> dict:
    """Return and success over ``n_episodes`` (``deterministic=False``), the same episodes for every setting."""
    import gymnasium as gym
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    from sb3_coql.common.evaluation import evaluate_with_success

    env = DummyVecEnv([lambda: Monitor(gym.make(env_id)) for _ in range(n_envs)])
    env.seed(seed)
    with applied(models, setting) as model:
        model.policy.seed_sampling(seed)
        result = evaluate_with_success(model, env, n_episodes, deterministic=False)
    env.close()
    return {
        "success": result.success_rate,
        "mean_return": result.mean_return,
        "std_return": result.std_return,
        "returns": result.returns.tolist(),
    }


# ----------------------------------------------------------------------------------------------- one run


def run_one(task: str, seed: int, budget: dict, args, path: Path) -> dict:
    import torch as th

    th.set_num_threads(args.threads)
    th.manual_seed(seed)
    started, wall = utc_now(), time.perf_counter()
    if task == "bandit":
        models, info = train_bandit(seed, budget["bandit_steps"], args.full)
        observation = np.zeros(1, np.float32)
    else:
        # IDQL is trained only when one of the settings asks for it (--only may leave it out).
        algos = ("coql", "idql") if not args.only or any("IDQL (" in name for name in args.only) else ("coql",)
        models, info = train_env(
            args.env, args.dataset, seed, budget["env_steps"], args.device, algos, chunking_of(args)
        )
        observation = np.asarray(models["data"].observations[0], np.float32)
    steps = sampling_steps(models["coql"])
    settings = settings_for(task, steps)
    if args.only:
        # The unguided baseline stays: every difference is paired against it.
        settings = [setting for index, setting in enumerate(settings) if index == 0 or setting.name in args.only]
    results = []
    evaluation_start = time.perf_counter()
    for setting in settings:
        if task == "bandit":
            record = evaluate_bandit(models, setting, budget["bandit_draws"], seed + 1000)
        else:
            record = evaluate_env(
                models, setting, args.env, budget["n_eval_episodes"], budget["n_eval_envs"], seed + 1000
            )
        with applied(models, setting) as model:
            record["rows"] = count_rows(model, observation)
            record["inference_steps"] = sampling_steps(model)
        record["expected_denoiser_rows"] = denoiser_cost(setting.n_candidates, setting.keep_fraction, steps)
        results.append({**dataclasses.asdict(setting), **record})
        print(
            f"  {task} seed {seed} {setting.name}: success {record['success']:.3f}, return "
            f"{record['mean_return']:.2f}, denoiser rows {record['rows']['denoiser']}",
            flush=True,
        )
    evaluation_seconds = time.perf_counter() - evaluation_start
    times = time_settings(models, settings, observation, budget["timing_rounds"], seed)
    for row in results:
        row["ms"] = times[row["name"]]
    record = {
        "task": task,
        "seed": seed,
        **run_identity(task, args, budget),
        "inference_steps": steps,
        "pruning_step": max(steps // 2, 1),
        **info,
        "evaluation_seconds": round(evaluation_seconds, 1),
        "results": results,
        "started": started,
        "finished": utc_now(),
        "wall_seconds": round(time.perf_counter() - wall, 1),
        "torch_threads": th.get_num_threads(),
        "code": code_version(),
    }
    if task == "bandit":
        record["cosines"] = guidance_cosines(models["coql"], models["data"], budget["n_cosine_points"], seed)
    partial = path.with_suffix(".json.partial")
    partial.write_text(json.dumps(record, indent=2) + "\n")
    os.replace(partial, path)  # a killed run leaves no half JSON that would count as finished
    print(f"{task} seed {seed} done in {record['wall_seconds']:.0f} s", flush=True)
    return record


def run_identity(task: str, args, budget: dict[str, Any]) -> dict[str, Any]:
    """What a run was trained and evaluated on: recorded in its JSON, and checked before a stored run is reused."""
    return {
        "env": BANDIT_ENV if task == "bandit" else args.env,
        "dataset": BANDIT_DATASET if task == "bandit" else args.dataset,
        "budget": {key: budget[key] for key in budget if key != "seeds"},
        "chunking": chunking_of(args) if task != "bandit" else {},
    }


def stored_run(path: Path, task: str, args, budget: dict[str, Any]) -> dict[str, Any]:
    """
    A finished run, reused only if it was trained on the data, chunking and budget asked for now.

    :raises ValueError: naming the file and what differs (e.g. a run on an older dataset version), instead of
        reporting it under the new request
    """
    run = json.loads(path.read_text())
    # Runs from before chunking was recorded were single-action runs.
    stored = {"chunking": {}, **run}
    differences = [
        f"{key} {stored.get(key)!r} (asked: {value!r})"
        for key, value in run_identity(task, args, budget).items()
        if stored.get(key) != value
    ]
    if differences:
        raise ValueError(
            f"{path} was run with {', '.join(differences)}; move it away (e.g. rename it with a _v0 suffix) or "
            "choose another --output so the report does not mix runs"
        )
    return run


def chunking_of(args) -> dict[str, int]:
    """The env task's chunking arguments (none for single actions)."""
    if args.chunk_size == 1:
        return {}
    return {"chunk_size": args.chunk_size, "n_action_steps": args.n_action_steps or max(1, args.chunk_size // 2)}


BANDIT_ENV = "sb3_coql/Bandit-v0"
METHOD_LABELS = {"coql": "CoQL", "idql": "IDQL"}
BANDIT_DATASET = "bandit/gaussian-v0"


# ----------------------------------------------------------------------------------------------- report


def interval_cell(values: list[float], fmt: str, signed: bool = False) -> str:
    values = [value for value in values if value is not None and np.isfinite(value)]
    if not values:
        return MISSING
    mean, lower, upper = curve_interval(np.array(values, dtype=float)[:, None])
    spec = f"+{fmt}" if signed else fmt
    if len(values) == 1:
        return f"{mean[0]:{spec}} (1 seed)"
    return f"{mean[0]:{spec}} [{lower[0]:{spec}}, {upper[0]:{spec}}]"


def with_normalized_scores(runs: list[dict]) -> list[dict]:
    """
    Env runs whose env reports no success (MuJoCo), each setting scored by the D4RL-normalised score of its episode
    returns, 100 (R - R_random) / (R_expert - R_random) with the dataset's reference returns (Table 1's score).
    Runs that report success are returned unchanged.
    """
    import minari

    from sb3_coql.common.evaluation import d4rl_normalized_score

    if not runs or runs[0]["task"] == "bandit" or np.isfinite(runs[0]["results"][0]["success"]):
        return runs
    dataset = minari.load_dataset(runs[0]["dataset"])
    return [
        {
            **run,
            "results": [
                {**row, "normalized_score": float(np.mean(d4rl_normalized_score(dataset, row["returns"])))}
                for row in run["results"]
            ],
        }
        for run in runs
    ]


def headline_metric(table: list[dict]) -> tuple[str, str, str]:
    """The quality a setting is judged by: success where the env reports it, else the D4RL-normalised score."""
    if "normalized_score" in table[0]:
        return "normalized_score", "normalised score", ".1f"
    return "success", "success", ".2f"


def aggregate(runs: list[dict]) -> list[dict]:
    """Per setting, over seeds: success, return, their paired differences to unguided CoQL, rows and ms."""
    names = [row["name"] for row in runs[0]["results"]]
    baseline = names[0]
    table = []
    for name in names:
        per_seed = [next(row for row in run["results"] if row["name"] == name) for run in runs]
        base = [next(row for row in run["results"] if row["name"] == baseline) for run in runs]
        entry = {key: per_seed[0][key] for key in ("name", "family", "guidance_scale", "keep_fraction", "n_candidates")}
        for metric in ("success", "success_argmax", "normalized_score", "mean_return"):
            if metric not in per_seed[0]:
                continue
            values = [row[metric] for row in per_seed]
            entry[metric] = values
            entry[f"{metric}_diff"] = [row[metric] - b[metric] for row, b in zip(per_seed, base, strict=True)]
        entry["denoiser_rows"] = per_seed[0]["rows"]["denoiser"]
        entry["consistent_critic_rows"] = per_seed[0]["rows"]["consistent_critic"]
        entry["ms_median_per_seed"] = [float(np.median(row["ms"])) for row in per_seed]
        table.append(entry)
    return table


def markdown_table(task: str, table: list[dict], runs: list[dict]) -> list[str]:
    bandit = task == "bandit"
    # A chunked policy pays its sampling once per chosen chunk, every k actions.
    unit = "chunk" if runs[0].get("chunking") else "action"
    metric, label, spec = headline_metric(table)
    head = (
        f"| setting | denoiser rows / {unit} | Q~ rows / {unit} | ms / predict | success, stochastic | "
        "success, arg-max | success - unguided |"
        if bandit
        else f"| setting | denoiser rows / {unit} | Q~ rows / {unit} | ms / predict | {label} | return | "
        f"{label} - unguided | return - unguided |"
    )
    lines = [head, "|---|---:|---:|---:|---|---|---|" + ("" if bandit else "---|")]
    for entry in table:
        ms = entry["ms_median_per_seed"]
        cells = [
            entry["name"],
            str(entry["denoiser_rows"]),
            str(entry["consistent_critic_rows"]),
            f"{np.median(ms):.1f}",
            interval_cell(entry[metric], ".3f" if bandit else spec),
        ]
        if bandit:
            cells.append(interval_cell(entry["success_argmax"], ".3f"))
            cells.append(interval_cell(entry["success_diff"], ".3f", signed=True))
        else:
            cells += [
                interval_cell(entry["mean_return"], ".1f"),
                interval_cell(entry[f"{metric}_diff"], spec, signed=True),
                interval_cell(entry["mean_return_diff"], ".1f", signed=True),
            ]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def cosine_table(runs: list[dict]) -> tuple[list[str], list[dict]]:
    steps = [row["t"] for row in runs[0]["cosines"]]
    lines = [
        "| t | points where E[r(a_0) given a_t] is not flat | cos(grad Q~, exact) | cos(grad Q, exact) | "
        "norm of grad Q~ / exact (median) |",
        "|---:|---:|---|---|---:|",
    ]
    summary = []
    for t in steps:
        rows = [next(row for row in run["cosines"] if row["t"] == t) for run in runs]
        share = float(np.mean([row["informative_share"] for row in rows]))
        cos_tilde = [row.get("cosine_q_tilde", float("nan")) for row in rows]
        cos_q = [row.get("cosine_q", float("nan")) for row in rows]
        ratio = [row.get("norm_ratio_q_tilde", float("nan")) for row in rows]
        summary.append({"t": t, "informative_share": share, "cosine_q_tilde": cos_tilde, "cosine_q": cos_q})
        finite_ratio = [value for value in ratio if np.isfinite(value)]
        lines.append(
            f"| {t} | {share:.1%} | {interval_cell(cos_tilde, '.2f')} | {interval_cell(cos_q, '.2f')} | "
            f"{np.median(finite_ratio):.2f} |"
            if finite_ratio
            else f"| {t} | {share:.1%} | {MISSING} | {MISSING} | {MISSING} |"
        )
    return lines, summary


FAMILY_STYLE = {
    "baseline": ("black", "o"),
    "guidance": ("tab:red", "o"),
    "pruning": ("tab:blue", "s"),
    "matched": ("tab:gray", "^"),
    "combined": ("tab:purple", "P"),
    "expectile": ("tab:green", "D"),
    "single": ("tab:brown", "v"),
    "idql": ("tab:orange", "*"),
}


def plot(tables: dict[str, list[dict]], cosines: list[dict] | None, titles: dict[str, str], figure: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = list(tables) + (["cosine"] if cosines else [])
    fig, axes = plt.subplots(1, len(panels), figsize=(6.0 * len(panels), 4.6), squeeze=False)
    for axis, panel in zip(axes[0], panels, strict=True):
        if panel == "cosine":
            # Steps where E[r(a_0) | a_t] is flat everywhere the data goes have no direction to compare.
            shown = [row for row in cosines if np.isfinite(row["cosine_q_tilde"]).any()]
            steps = [row["t"] for row in shown]
            for key, label, color in (
                ("cosine_q_tilde", "grad Q~(s, a_t, t)", "tab:red"),
                ("cosine_q", "grad Q(s, a_t)", "tab:gray"),
            ):
                values = np.array([row[key] for row in shown], dtype=float)
                axis.plot(steps, np.nanmean(values, axis=1), marker="o", color=color, label=label)
                axis.fill_between(steps, np.nanmin(values, axis=1), np.nanmax(values, axis=1), color=color, alpha=0.2)
            axis.set_xlabel("diffusion step t")
            axis.set_ylabel("cosine with the exact grad E[r(a_0) | a_t]")
            axis.set_ylim(-1.05, 1.05)
            axis.axhline(0, color="black", linewidth=0.5)
            axis.legend(fontsize=8)
            axis.set_title("bandit: the guidance direction (mean, range over seeds)", fontsize=9)
            axis.grid(alpha=0.3)
            continue
        labelled = set()
        metric, label, _ = headline_metric(tables[panel])
        for entry in tables[panel]:
            color, marker = FAMILY_STYLE[entry["family"]]
            quality = np.array(entry[metric], dtype=float)
            mean, lower, upper = curve_interval(quality[:, None])
            x = float(np.median(entry["ms_median_per_seed"]))
            legend = entry["family"] if entry["family"] not in labelled else None
            labelled.add(entry["family"])
            axis.errorbar(
                x,
                mean[0],
                yerr=[[mean[0] - lower[0]], [upper[0] - mean[0]]],
                color=color,
                marker=marker,
                markersize=8 if marker == "*" else 6,
                capsize=3,
                linestyle="none",
                label=legend,
            )
            short = {
                "baseline": "unguided",
                "matched": f"N={entry['n_candidates']}",
                "single": "N=1, " + entry["name"].split(", ")[-1],
            }.get(entry["family"], entry["name"].split(",")[0])
            short = short.replace("guidance lambda=", "\u03bb=").replace("pruning ", "").replace(" + ", "+")
            axis.annotate(short, (x, mean[0]), textcoords="offset points", xytext=(4, 3), fontsize=6)
        axis.set_xscale("log")
        axis.set_xlabel("ms per predict (one observation, median)")
        axis.set_ylabel(f"{label} (stochastic selection)")
        axis.set_title(titles[panel], fontsize=9)
        axis.grid(alpha=0.3)
        axis.legend(fontsize=7, loc="best")
    fig.tight_layout()
    figure.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(figure, dpi=120)
    plt.close(fig)


def chunking_text(chunking: dict[str, int]) -> str:
    if not chunking:
        return "single actions"
    return (
        f"action chunks of H = {chunking['chunk_size']} executed k = {chunking['n_action_steps']} at a time "
        "(rows and ms per chosen chunk)"
    )


def write_all(
    runs_by_task: dict[str, list[dict]], args, budget: dict, budget_name: str, output: Path, figure: Path, wall: float
) -> None:
    tables, titles, sections, cosines = {}, {}, [], None
    for task, runs in runs_by_task.items():
        if not runs:
            continue
        runs = with_normalized_scores(sorted(runs, key=lambda run: run["seed"]))
        table = aggregate(runs)
        tables[task] = table
        first = runs[0]
        seeds = [run["seed"] for run in runs]
        steps = first.get("steps") or {"coql": first["config"]["steps"], "idql": first["config"]["steps"]}
        train = {
            algo: float(np.mean([run["train_seconds"].get(algo, float("nan")) for run in runs]))
            for algo in ("coql", "idql")
        }
        titles[task] = f"{first['env']}, {first['dataset']} ({len(runs)} seeds; mean, 95% CI)"
        interval = METHOD if len(runs) > 1 else "one seed: no interval"
        if task == "bandit":
            protocol = (
                f"CoQL and IDQL, {steps['coql']} gradient steps each (bandit_critic's "
                f"{'FULL' if args.full else 'QUICK'}_CONFIG; IDQL with the same networks, batch, learning rate and "
                f"T), T = {first['inference_steps']} DDPM steps, pruning after p = {first['pruning_step']}. "
                f"{first['budget']['bandit_draws']} actions chosen per setting and seed from the same sampling seed; "
                "success = share inside the goal disc (= mean reward)."
            )
        else:
            protocol = (
                f"CoQL {steps['coql']} and IDQL {steps.get('idql', MISSING)} gradient steps (zoo-config "
                "hyperparameters, sb3_coql/zoo/configs/{coql,idql}.yml), "
                + chunking_text(first.get("chunking", {}))
                + ", T = "
                f"{first['inference_steps']} DDPM steps, pruning after p = {first['pruning_step']}. "
                f"{first['budget']['n_eval_episodes']} evaluation episodes per setting and seed, "
                f"`deterministic=False` (the stochastic energy-based selection of the paper; IDQL: its expectile "
                "weights), the same env seeds and sampling seed for every setting."
            )
        sections += [
            f"## {first['env']} ({first['dataset']})",
            "",
            protocol + f" Seeds {seeds}; cells: mean over seeds [95% interval over seeds: {interval}]; differences "
            "are paired by seed. Rows per action (per chosen chunk when chunked) are counted by forward hooks during "
            "one single-observation "
            "predict (Q~ rows: guidance gradients and pruning scores); ms: median of "
            f"{first['budget']['timing_rounds']} single-observation predicts per setting, all settings (CoQL's and "
            "IDQL's) side by side in one process in shuffled round-robin order, median over seeds. Mean training "
            "time per seed: "
            + ", ".join(
                f"{METHOD_LABELS[algo]} {seconds:.0f} s" for algo, seconds in train.items() if np.isfinite(seconds)
            )
            + ".",
            "",
            *markdown_table(task, table, runs),
            "",
        ]
        if task == "bandit":
            lines, cosines = cosine_table(runs)
            sections += [
                "The guidance direction against the exact one: dataset actions noised to step t, grad_a Q~(s, a_t, t) "
                "(what lambda multiplies) and grad_a Q(s, a_t) (the critic alone, as without the consistent critic) "
                "against the central-difference gradient of the exact E[r(a_0) | a_t]; cosine averaged over the "
                f"points where that gradient's norm exceeds {INFORMATIVE_NORM} (where the expected reward is not "
                "flat), "
                "mean over seeds [interval].",
                "",
                *lines,
                "",
            ]
    report = {
        **run_metadata("guidance", device=args.device),
        "budget_name": budget_name,
        "budget": budget,
        "wall_seconds_this_invocation": round(wall, 1),
        "wall_seconds_runs": round(sum(run["wall_seconds"] for runs in runs_by_task.values() for run in runs), 1),
        "tables": tables,
        "cosines": cosines,
        "runs": runs_by_task,
    }
    shown = figure.relative_to(REPO) if figure.is_relative_to(REPO) else figure
    if tables:
        plot(tables, cosines, titles, figure)
    header = [
        "# The consistent critic at inference: value-guided denoising and early pruning (issue 17)",
        "",
        f"{budget_name.capitalize()} budget; wall time of the finished runs (training, evaluation, timing) "
        f"{report['wall_seconds_runs'] / 60:.1f} min, one process, one torch thread. Figure: `{shown}`.",
        "",
    ]
    write_report(report, output, header + sections)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--full", action="store_true", help="zoo-config steps, 5 seeds, more episodes and draws")
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
    parser.add_argument("--env", default=NAVIGATION_ENV, help="the env task's env id")
    parser.add_argument("--dataset", default=NAVIGATION_DATASET, help="the env task's dataset (local Minari id)")
    parser.add_argument("--seeds", type=int, nargs="+", default=None)
    parser.add_argument("--env-steps", type=int, default=None, help=f"quick: {QUICK['env_steps']}")
    parser.add_argument("--bandit-steps", type=int, default=None, help="default: bandit_critic's config")
    parser.add_argument("--n-eval-episodes", type=int, default=None, help=f"quick: {QUICK['n_eval_episodes']}")
    parser.add_argument("--chunk-size", type=int, default=1, help="H of the env task's policies (1: single actions)")
    parser.add_argument("--n-action-steps", type=int, default=None, help="k of chunked policies (default H // 2)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1: the machine is shared)")
    parser.add_argument("--output", default=None, help="report path without suffix (default: results/guidance)")
    parser.add_argument("--figure", default=None, help="default: docs/guidance.png")
    parser.add_argument("--report-only", action="store_true", help="train nothing: report the finished runs")
    parser.add_argument(
        "--only",
        nargs="+",
        default=None,
        metavar="SETTING",
        help="evaluate only these settings (row labels; the unguided baseline always), e.g. for a check at another "
        "budget with its own --output and --figure",
    )
    args = parser.parse_args()

    budget_name = "full" if args.full else "quick"
    budget = dict(FULL if args.full else QUICK)
    for key in ("seeds", "env_steps", "bandit_steps", "n_eval_episodes"):
        if getattr(args, key) is not None:
            budget[key] = getattr(args, key)
            budget_name = budget_name if key == "seeds" else "custom"
    default_env = args.env == NAVIGATION_ENV and args.dataset == NAVIGATION_DATASET
    chunking = chunking_of(args)
    chunk_suffix = f"_H{chunking['chunk_size']}_k{chunking['n_action_steps']}" if chunking else ""
    dataset_key = args.dataset.replace("/", "_").lower()
    suffix = ("" if default_env else "_" + dataset_key) + chunk_suffix
    output = Path(args.output or RESULTS / f"guidance{suffix}")
    figure = Path(args.figure or DOCS / f"guidance{suffix}.png")
    env_key = ("navigation" if default_env else dataset_key) + chunk_suffix
    output.parent.mkdir(parents=True, exist_ok=True)

    def run_path(task: str, seed: int) -> Path:
        name = "bandit" if task == "bandit" else env_key
        return output.parent / f"{output.name}_run__{name}__{budget_name}__seed{seed}.json"

    runs_by_task: dict[str, list[dict]] = {task: [] for task in args.tasks}
    jobs = []
    # Seed-major order: a budget cut short still has both tasks on the same seeds.
    for seed in budget["seeds"]:
        for task in args.tasks:
            path = run_path(task, seed)
            if path.exists():
                runs_by_task[task].append(stored_run(path, task, args, budget))
            elif not args.report_only:
                jobs.append((task, seed, path))
    print(f"{sum(map(len, runs_by_task.values()))} runs finished, {len(jobs)} to run", flush=True)
    start = time.perf_counter()
    for task, seed, path in jobs:
        runs_by_task[task].append(run_one(task, seed, budget, args, path))
        write_all(runs_by_task, args, budget, budget_name, output, figure, time.perf_counter() - start)
    if not jobs:
        write_all(runs_by_task, args, budget, budget_name, output, figure, 0.0)


if __name__ == "__main__":
    main()

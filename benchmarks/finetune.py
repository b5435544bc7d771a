"""Offline-to-online fine-tuning (issue 15): offline training, then ``learn(online=True)`` in the env, against SB3's
own SAC trained from scratch for the same number of env steps and against the offline starting point.

For every method and seed: CoQL and IQL train offline on the dataset for ``offline_steps`` gradient steps (quick:
navigation's zoo budget of 10k there, 5k elsewhere), then fine-tune for ``online_steps`` env steps with the settings of
``RECOMMENDED_SETTINGS`` unless the command line changes them: one gradient step per env step, the first 1000 env
steps collected by the offline policy itself before any update (``--learning-starts``, ``--warmup-actions``), and an
offline share of each batch that falls from 1 to RLPD's 0.5 while the online buffer fills its first 2000 transitions
(``--offline-data-ratio linear:1:0.5:0.1 --buffer-size 20000``; a fixed share or ``none``, IQL's append, also work).
The zoo entry's fine-tuning settings apply (CoQL on navigation: ``online_actor_learning_rate=0.0``, the actor kept as
offline training left it). SAC (SB3's defaults) learns from scratch for the same ``online_steps``. Every
``eval_freq`` env steps, and once before the first env step (for CoQL and IQL: the offline
starting point), SB3's ``EvalCallback`` rolls the policy out for ``n_eval_episodes`` episodes, each method as its
authors evaluate it (``EVALUATION_DETERMINISTIC``): CoQL with the paper's stochastic energy-based selection
(``deterministic=False``), IQL and SAC with their Gaussian's mean (``deterministic=True``). After the last env step the
policy is evaluated once more with the other selection, for comparison.
Return, success rate (where the env reports it) and the D4RL-normalised score (on D4RL tasks) against env steps are
aggregated as the mean over seeds with a 95% stratified-bootstrap interval (``rliable``, through
``benchmarks/confidence.py``: the same runs give the same intervals). The critic's values on offline and online
transitions (and the discounted returns the online episodes actually earned) are recorded at every evaluation, to
tell why fine-tuning helps or does not.

Writes ``benchmarks/results/finetune.{json,md}`` and ``docs/finetune.png`` (other datasets: ``finetune_<name>``).
Every (method, seed) run writes its own JSON into ``--runs-dir`` when it finishes (atomically, so a killed run
leaves nothing behind); running the same command again skips the finished runs and restarts the unfinished one from
scratch (runs are a few minutes each on the quick budget). ``--report-only`` trains nothing and rewrites the tables and
the figure from the finished runs.

    # quick budget (CPU, one torch thread: about 25 min per seed on navigation, 15 on Hopper; --seeds splits the
    # seeds between processes writing the same runs folder, then --report-only reports them all)
    python benchmarks/finetune.py
    # full budget (GPU / long): the zoo config's offline budget, 50k env steps, 50 evaluation episodes
    python benchmarks/finetune.py --full --device cuda
    # a MuJoCo task (the dataset must be built locally first: python -m sb3_coql.datasets build ...)
    python benchmarks/finetune.py --env Hopper-v5 --dataset sb3coql/hopper/medium-replay-v0

Hyperparameters: CoQL and IQL take the ``sb3_coql/zoo/configs/<algo>.yml`` entry of the env (IQL's cosine decay of
the actor's learning rate spans the offline phase); SAC takes SB3's defaults.
"""

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

# results_io sits beside this script; its folder is on sys.path when the script runs, not when it is imported by path.
sys.path.insert(0, str(Path(__file__).resolve().parent))
from confidence import CELL_REPS, CONFIDENCE, METHOD, curve_interval
from curves import CurveCallback
from results_io import DOCS, REPO, RESULTS, code_version, run_metadata, utc_now, write_report

NAVIGATION_ENV = "sb3_coql/Navigation-v0"
NAVIGATION_DATASET = "navigation/slow-noisy-v1"
# (method key, label); the fine-tuned methods first.
METHODS = {"coql": "CoQL", "iql": "IQL", "sac": "SAC from scratch"}
OFFLINE_METHODS = ("coql", "iql")
# Each method's evaluation protocol, as its authors evaluate it: CoQL samples among its N candidates by the softmax
# over Q (the paper's protocol); IQL acts with its Gaussian's mean (IQL's evaluation.py, temperature=0.0, which its
# train_finetune.py uses too); SAC with its mean (the SAC paper's evaluation, and SB3's EvalCallback default).
# Runs recorded before 2026-12-24 sampled IQL and SAC; they are trained again, not mixed in.
EVALUATION_DETERMINISTIC = {"coql": False, "iql": True, "sac": True}
QUICK = {
    # Navigation: its zoo configs' budget; elsewhere (MuJoCo): the medium Table 1 budget (see quick_offline_steps).
    "offline_steps": None,
    "online_steps": 5000,
    "eval_freq": 500,
    "n_eval_episodes": 10,
    # About 25 min per seed for the three methods on navigation on the shared 2-core machine (one thread each).
    "seeds": [0, 1, 2, 3, 4],
}
QUICK_NAVIGATION_OFFLINE_STEPS = 10_000
QUICK_OFFLINE_STEPS = 5000
# offline_steps None: the zoo config's n_timesteps.
FULL = {
    "offline_steps": None,
    "online_steps": 50_000,
    "eval_freq": 2500,
    "n_eval_episodes": 50,
    "seeds": [0, 1, 2, 3, 4],
}
# Transitions (offline and online) the critic is probed on at every evaluation.
N_PROBE = 1000
MISSING = "\u2013"
# The fine-tuning settings of the benchmark's budgets, chosen from the 2026-12-15 diagnostics: the offline policy
# collects 1000 env steps before the first update, and the offline share of each batch falls from 1 to RLPD's 0.5 while
# the online buffer fills its first 2000 transitions, so the first updates do not draw half of every batch from a
# handful of online transitions.
RECOMMENDED_SETTINGS: dict[str, Any] = {
    "learning_starts": 1000,
    "warmup_actions": "policy",
    "offline_data_ratio": "linear:1.0:0.5:0.1",  # as parse_ratio writes linear:1:0.5:0.1
    "train_freq": 1,
    "gradient_steps": 1,
    "buffer_size": 20_000,
}
# The fine-tuning settings every run records in its "hyperparameters", with the value of runs that predate a setting.
FINETUNE_DEFAULTS: dict[str, Any] = {
    "learning_starts": 0,
    "warmup_actions": "policy",
    "offline_data_ratio": 0.5,
    "train_freq": 1,
    "gradient_steps": 1,
    "buffer_size": None,  # None: the algorithm's default (1M)
}


def slug(text: str) -> str:
    return text.replace("/", "_").replace(" ", "_").lower()


def run_name(method: str, dataset: str, seed: int) -> str:
    return f"{method}__{slug(dataset)}__seed{seed}"


# ----------------------------------------------------------------------------------------------- one run


class FineTuningCurve(CurveCallback):
    """The benchmarks' ``CurveCallback`` from the offline starting point (an evaluation before the first env step),
    also counting the training episodes' returns and successes and probing the critic at every evaluation."""

    def __init__(
        self, eval_env, n_eval_episodes: int, eval_freq: int, log_path: str, probe=None, deterministic: bool = False
    ):
        super().__init__(
            eval_env, n_eval_episodes, eval_freq, log_path, evaluate_at_start=True, deterministic=deterministic
        )
        self.probe = probe
        self.train_episodes: list[dict[str, Any]] = []
        self.probes: list[dict[str, Any]] = []

    def _on_step(self) -> bool:
        for done, info in zip(self.locals.get("dones", []), self.locals.get("infos", []), strict=False):
            if done and "episode" in info:
                self.train_episodes.append(
                    {
                        "env_step": int(self.num_timesteps),
                        "return": float(info["episode"]["r"]),
                        "length": int(info["episode"]["l"]),
                        "success": bool(info.get("is_success", False)),
                    }
                )
        return super()._on_step()

    def _on_evaluation(self) -> None:
        if self.probe is not None:
            self.probes.append({"env_step": int(self.num_timesteps), **self.probe(self.model)})


def discounted_returns_to_go(rewards: np.ndarray, dones: np.ndarray, gamma: float) -> tuple[np.ndarray, np.ndarray]:
    """Discounted return of every transition up to its episode's end, and which transitions have an ended episode
    (the running last episode has no known return yet). A time-limit end counts as an end although the critic
    bootstraps there, so those returns leave out what would have followed."""
    returns = np.zeros(len(rewards))
    known = np.zeros(len(rewards), dtype=bool)
    running, ended = 0.0, False
    for index in range(len(rewards) - 1, -1, -1):
        if dones[index]:
            running, ended = 0.0, True
        running = rewards[index] + gamma * running
        returns[index], known[index] = running, ended
    return returns, known


def critic_probe(offline_observations: np.ndarray, offline_actions: np.ndarray):
    """Mean Q(s, a) and V(s) of the model's critic on fixed offline transitions and on the online ones so far, with the
    discounted returns the online episodes earned (in training reward units), to see whether Q tracks them."""
    import torch as th

    def values(model, observations: np.ndarray, actions: np.ndarray) -> tuple[float, float]:
        policy = model.policy
        with th.no_grad():
            features = policy.observation_features(th.as_tensor(observations, dtype=th.float32, device=model.device))
            scaled = th.as_tensor(policy.scale_action(actions), dtype=th.float32, device=model.device)
            q = policy.q_value(features, scaled)
            v = policy.value_net(features)
        return float(q.mean()), float(v.mean())

    def probe(model) -> dict[str, Any]:
        q_offline, v_offline = values(model, offline_observations, offline_actions)
        record: dict[str, Any] = {"q_offline": q_offline, "v_offline": v_offline}
        buffer = model.replay_buffer
        n_online = 0 if buffer is None else (buffer.buffer_size if buffer.full else buffer.pos)
        if n_online == 0:
            return record
        rows = np.arange(n_online)
        # The transform the training batches apply (reward_scale, or IQL's return normalisation, and the bias).
        scale = getattr(model, "_training_reward_scale", model.reward_scale)
        rewards = scale * buffer.rewards[rows, 0] + model.reward_bias
        returns, known = discounted_returns_to_go(rewards, buffer.dones[rows, 0] > 0, model.gamma)
        recent = rows[-min(N_PROBE, n_online):]
        # buffer.actions holds the actions scaled to [-1, 1]: unscale them, since values() scales again.
        actions = model.policy.unscale_action(buffer.actions[recent, 0])
        q_online, v_online = values(model, buffer.observations[recent, 0], actions)
        record.update(
            q_online=q_online,
            v_online=v_online,
            mc_return_online=float(returns[recent][known[recent]].mean()) if known[recent].any() else float("nan"),
            n_online=int(n_online),
        )
        return record

    return probe


def parse_ratio(text: str) -> float | str | None:
    """
    ``--offline-data-ratio``: 'none', a share, or 'linear:START:END:END_FRACTION' (SB3's ``LinearSchedule`` of the
    online buffer's free capacity), kept as that text so that the budget and the run records stay JSON.
    """
    if text.lower() == "none":
        return None
    if text.startswith("linear:"):
        parts = text.split(":")[1:]
        if len(parts) != 3:
            raise argparse.ArgumentTypeError(f"expected linear:START:END:END_FRACTION, got {text!r}")
        return "linear:" + ":".join(str(float(part)) for part in parts)
    return float(text)


def ratio_value(ratio: float | str | None) -> Any:
    """The ``offline_data_ratio`` argument a ``parse_ratio`` value stands for."""
    if not isinstance(ratio, str):
        return ratio
    from stable_baselines3.common.utils import LinearSchedule

    start, end, end_fraction = (float(part) for part in ratio.split(":")[1:])
    return LinearSchedule(start, end, end_fraction)


def quick_offline_steps(env_id: str) -> int:
    """The quick budget's offline gradient steps: navigation's zoo budget there, the medium Table 1 budget elsewhere."""
    return QUICK_NAVIGATION_OFFLINE_STEPS if env_id == NAVIGATION_ENV else QUICK_OFFLINE_STEPS


def offline_hyperparameters(method: str, env_id: str, dataset: str, offline_steps: int | None) -> tuple[int, dict]:
    from sb3_coql.common.hyperparameters import load_hyperparameters

    n_timesteps, hyperparameters = load_hyperparameters(method, env_id, dataset)
    steps = offline_steps or n_timesteps
    if "actor_lr_decay_steps" in hyperparameters:
        # IQL decays its actor's learning rate over the whole offline run, whatever its budget.
        hyperparameters["actor_lr_decay_steps"] = steps
    return steps, hyperparameters


def train_one(job: dict) -> dict:
    """One (method, seed) run: offline training and fine-tuning (CoQL, IQL) or SAC from scratch, with its curve."""
    import gymnasium as gym
    import torch as th
    from stable_baselines3 import SAC
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    import sb3_coql  # noqa: F401  (registers the navigation env and datasets)
    from sb3_coql import ALGORITHMS
    from sb3_coql.common.evaluation import evaluate_with_success
    from sb3_coql.datasets import load_offline_data

    th.set_num_threads(job["threads"])
    method, seed, env_id = job["method"], job["seed"], job["env"]
    eval_env = DummyVecEnv([lambda: Monitor(gym.make(env_id))])
    eval_env.seed(seed + 1000)
    record: dict[str, Any] = {
        "method": method, "label": METHODS[method], "env": env_id, "dataset": job["dataset"], "seed": seed,
        "online_steps": job["online_steps"], "eval_freq": job["eval_freq"], "n_eval_episodes": job["n_eval_episodes"],
        "deterministic": EVALUATION_DETERMINISTIC[method], "started": utc_now(),
    }
    probe = None
    if method == "sac":
        record["hyperparameters"] = {"sb3_defaults": True}
        model = SAC("MlpPolicy", gym.make(env_id), seed=seed, device=job["device"])
        record["offline_steps"], record["offline_seconds"] = 0, 0.0
    else:
        algorithm = ALGORITHMS[method]
        steps, hyperparameters = offline_hyperparameters(method, env_id, job["dataset"], job["offline_steps"])
        record["offline_steps"] = steps
        settings = {key: job.get(key, default) for key, default in FINETUNE_DEFAULTS.items()}
        record["hyperparameters"] = {**hyperparameters, **settings}
        warmup_actions = settings.pop("warmup_actions")
        settings["offline_data_ratio"] = ratio_value(settings["offline_data_ratio"])
        if isinstance(settings["train_freq"], list):  # SB3 reads only a tuple as (n, "episode")
            settings["train_freq"] = tuple(settings["train_freq"])
        if settings["buffer_size"] is None:
            del settings["buffer_size"]
        start = time.perf_counter()
        model = algorithm(
            "MlpPolicy", gym.make(env_id), dataset=job["dataset"], seed=seed, device=job["device"],
            **settings, **hyperparameters,
        )
        # An attribute of the base read when learn(online=True) starts (not every algorithm's constructor takes it).
        model.warmup_actions = warmup_actions
        model.learn(steps)
        record["offline_seconds"] = round(time.perf_counter() - start, 1)
        data = load_offline_data(job["dataset"], model.observation_space, model.action_space)
        rows = np.random.default_rng(0).choice(len(data.actions), min(N_PROBE, len(data.actions)), replace=False)
        probe = critic_probe(data.observations[rows], data.actions[rows])
    with tempfile.TemporaryDirectory(prefix="finetune_eval_") as log_path:
        callback = FineTuningCurve(
            eval_env, job["n_eval_episodes"], job["eval_freq"], log_path, probe, record["deterministic"]
        )
        start = time.perf_counter()
        if method == "sac":
            model.learn(job["online_steps"], callback=callback)
        else:
            model.learn(job["online_steps"], callback=callback, online=True)
        online_seconds = time.perf_counter() - start
    start = time.perf_counter()
    other = evaluate_with_success(model, eval_env, job["n_eval_episodes"], deterministic=not record["deterministic"])
    record["comparison_final"] = {
        "deterministic": not record["deterministic"],
        "mean_return": other.mean_return,
        "success_rate": other.success_rate,
        "returns": other.returns.tolist(),
    }
    comparison_seconds = time.perf_counter() - start
    record.update(
        online_seconds=round(online_seconds - callback.eval_seconds, 1),
        eval_seconds=round(callback.eval_seconds + comparison_seconds, 1),
        curve=callback.curve("env_steps"),
        train_episodes=callback.train_episodes,
        critic_probes=callback.probes,
        finished=utc_now(),
        # Runs of one report may come from several invocations, so each records the code it ran.
        code=code_version(),
    )
    path = Path(job["path"])
    partial = path.with_suffix(".json.partial")
    partial.write_text(json.dumps(record, indent=2) + "\n")
    os.replace(partial, path)  # a killed run never leaves a half-written JSON that would count as finished
    curve = record["curve"]
    print(
        f"{METHODS[method]} seed {seed}: return {curve['mean_return'][0]:.1f} -> {curve['mean_return'][-1]:.1f}, "
        f"success {curve['success_rate'][0]:.2f} -> {curve['success_rate'][-1]:.2f} "
        f"(offline {record['offline_seconds']:.0f} s, online {record['online_seconds']:.0f} s, "
        f"eval {record['eval_seconds']:.0f} s)",
        flush=True,
    )
    return record


# ----------------------------------------------------------------------------------------------- aggregation


# (key in a run's curve, name, format): the metrics a report shows, where its runs have them.
METRICS = (
    ("mean_return", "return", ".1f"),
    ("normalized_score", "normalised score", ".1f"),
    ("success_rate", "success", ".2f"),
)


def metric_format(metric: str) -> str:
    return next(fmt for key, _, fmt in METRICS if key == metric)


def with_normalized_scores(runs: list[dict], dataset: str) -> list[dict]:
    """
    The runs with a ``normalized_score`` curve, 100 (R - R_random) / (R_expert - R_random), where ``dataset`` is a
    D4RL task whose reference returns can be read here (the D4RL-normalised score of Table 1); else unchanged.
    """
    import minari

    from sb3_coql.datasets.d4rl import d4rl_task, reference_scores

    if d4rl_task(dataset) is None:
        return runs
    try:
        random_return, expert_return, _ = reference_scores(minari.load_dataset(dataset))
    except Exception as error:  # the report must not fail on a machine without the dataset
        print(f"no normalised scores: {error}", flush=True)
        return runs
    def normalized(returns):
        return 100 * (np.asarray(returns, dtype=float) - random_return) / (expert_return - random_return)

    scored = []
    for run in runs:
        scores = normalized(run["curve"]["mean_return"]).tolist()
        scored.append({**run, "curve": {**run["curve"], "normalized_score": scores}})
        if "comparison_final" in run:
            other = run["comparison_final"]
            scored[-1]["comparison_final"] = {**other, "normalized_score": float(normalized(other["mean_return"]))}
    return scored


def shown_metrics(runs: list[dict]) -> list[tuple[str, str, str]]:
    """The metrics some run has a finite value of (navigation: success; D4RL tasks: the normalised score)."""
    return [
        (key, name, fmt) for key, name, fmt in METRICS
        if any(key in run["curve"] and np.isfinite(np.asarray(run["curve"][key], dtype=float)).any() for run in runs)
    ]


def aggregate_curves(runs: list[dict]) -> dict[str, dict]:
    """Per method: the eval steps and the mean and interval over seeds of every metric the runs have at each."""
    curves: dict[str, dict] = {}
    for method in METHODS:
        method_runs = [run for run in runs if run["method"] == method]
        if not method_runs:
            continue
        n_points = min(len(run["curve"]["env_steps"]) for run in method_runs)
        aggregated: dict[str, Any] = {
            "env_steps": method_runs[0]["curve"]["env_steps"][:n_points],
            "seeds": [run["seed"] for run in method_runs],
        }
        for metric in (key for key, _, _ in METRICS if all(key in run["curve"] for run in method_runs)):
            values = np.array([run["curve"][metric][:n_points] for run in method_runs], dtype=float)
            mean, lower, upper = curve_interval(values, CELL_REPS)
            aggregated[metric] = {"mean": mean.tolist(), "lower": lower.tolist(), "upper": upper.tolist()}
        curves[method] = aggregated
    return curves


def updates_text(budget: dict) -> str:
    train_freq, gradient_steps = budget.get("train_freq", 1), budget.get("gradient_steps", 1)
    if train_freq == 1 and gradient_steps == 1:
        return "one gradient step per env step (`train_freq=1`, `gradient_steps=1`)"
    return f"`train_freq={train_freq!r}`, `gradient_steps={gradient_steps}` (-1: as many as env steps collected)"


def warmup_text(budget: dict) -> str:
    learning_starts = budget.get("learning_starts", 0)
    if learning_starts == 0:
        return (
            "`learning_starts=0` (the offline policy acts from the first step, exploring with its stochastic "
            "selection)"
        )
    if budget.get("warmup_actions", "policy") == "policy":
        actor = "the offline policy itself (`warmup_actions='policy'`, exploring with its stochastic selection)"
    else:
        actor = "SB3's uniformly random actions (`warmup_actions='random'`, as SAC)"
    return f"`learning_starts={learning_starts}` env steps collected by {actor} before the first update"


def ratio_text(ratio: float | str | None, buffer_size: int | None = None) -> str:
    if ratio is None:
        return "online transitions appended to the offline data (`offline_data_ratio=None`, IQL's fine-tuning)"
    if isinstance(ratio, str):
        return (
            f"an offline share of every batch that follows the online buffer's growth (`offline_data_ratio="
            f"{ratio_value(ratio)!r}` of its free capacity, `buffer_size={buffer_size or 1_000_000}`)"
        )
    return f"a share {ratio} of every batch from the offline data (`offline_data_ratio={ratio}`; 0.5 is RLPD's)"


def online_actor_text(runs: list[dict]) -> str:
    """What each fine-tuned method's actor learns at online, from the runs' zoo settings."""
    parts = []
    for method in OFFLINE_METHODS:
        rates = {run["hyperparameters"].get("online_actor_learning_rate") for run in runs if run["method"] == method}
        if not rates:
            continue
        rate = rates.pop() if len(rates) == 1 else "mixed"
        if rate is None:
            decays = any(run["hyperparameters"].get("actor_lr_decay_steps") for run in runs if run["method"] == method)
            what = (
                "learns online on its offline schedule, restarted (a cosine decay that follows `num_timesteps`, which "
                "counts env steps from 0 there)" if decays else "learns online at its offline learning rate"
            )
        elif rate == 0:
            what = "is frozen online (`online_actor_learning_rate=0.0`: it stays as offline training left it)"
        else:
            what = f"learns online at a constant `online_actor_learning_rate={rate}`"
        parts.append(f"{METHODS[method]}'s actor {what}")
    return "; ".join(parts) + "." if parts else ""


def cell(curve: dict, metric: str, index: int, fmt: str) -> str:
    values = curve[metric]
    mean, lower, upper = values["mean"][index], values["lower"][index], values["upper"][index]
    if np.isnan(mean):
        return MISSING
    return f"{format(mean, fmt)} [{format(lower, fmt)}, {format(upper, fmt)}]"


def second_half(runs: list[dict], method: str, metric: str, online_steps: int) -> str:
    """Mean over seeds [interval] of each seed's mean over its evaluations in the second half of the online phase."""
    values = []
    for run in runs:
        if run["method"] == method:
            curve = run["curve"]
            pairs = zip(curve["env_steps"], curve[metric], strict=True)
            late = [value for step, value in pairs if step >= online_steps // 2]
            values.append(np.mean(late) if late else float("nan"))
    return interval_text(values, metric_format(metric))


def interval_text(values: list[float], fmt: str) -> str:
    """'mean [lower, upper]' over seeds (the bootstrap interval of ``curve_interval``); a dash with no value."""
    if not values or np.isnan(values).all():
        return MISSING
    mean, lower, upper = curve_interval(np.array([values]).T, CELL_REPS)
    return f"{format(mean[0], fmt)} [{format(lower[0], fmt)}, {format(upper[0], fmt)}]"


def paired_difference(runs: list[dict], method: str, other: str | None, metric: str) -> str:
    """Mean and interval over seeds of (method's final value) - (other's final value, or method's own start)."""
    own = {run["seed"]: run["curve"][metric] for run in runs if run["method"] == method}
    if other is None:
        pairs = {seed: curve[-1] - curve[0] for seed, curve in own.items()}
    else:
        theirs = {run["seed"]: run["curve"][metric] for run in runs if run["method"] == other}
        pairs = {seed: own[seed][-1] - theirs[seed][-1] for seed in own.keys() & theirs.keys()}
    if not pairs:
        return MISSING
    values = np.array([list(pairs.values())], dtype=float).T
    if np.isnan(values).all():
        return MISSING
    mean, lower, upper = curve_interval(values, CELL_REPS)
    fmt = metric_format(metric)
    return f"{mean[0]:+{fmt}} [{lower[0]:+{fmt}}, {upper[0]:+{fmt}}] ({len(pairs)})"


def plot(curves: dict[str, dict], metrics: list[tuple[str, str, str]], figure: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(metrics), figsize=(5.5 * len(metrics), 4), squeeze=False)
    colors = {"coql": "tab:red", "iql": "tab:blue", "sac": "tab:gray"}
    for axis, (metric, name, _) in zip(axes[0], metrics, strict=True):
        for method, curve in curves.items():
            steps = np.asarray(curve["env_steps"])
            label = f"{METHODS[method]} ({len(curve['seeds'])} seeds)"
            if method in OFFLINE_METHODS:
                label = f"{METHODS[method]}, fine-tuned from offline ({len(curve['seeds'])} seeds)"
            axis.plot(steps, curve[metric]["mean"], color=colors[method], label=label, marker="o", markersize=3)
            axis.fill_between(steps, curve[metric]["lower"], curve[metric]["upper"], color=colors[method], alpha=0.2)
        if metric == "success_rate":
            axis.set_ylim(-0.03, 1.03)
        axis.set_xlabel("online env steps")
        axis.set_ylabel(name)
        axis.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8, loc="lower right")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    figure.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(figure, dpi=120)
    plt.close(fig)


def write_outputs(report: dict, output: Path, figure: Path) -> None:
    env, dataset = report["env"], report["dataset"]
    runs = with_normalized_scores(report["runs"], dataset)
    metrics = shown_metrics(runs)
    curves = aggregate_curves(runs)
    report["curves"] = curves
    budget = report["budget"]
    title = f"{env}, {dataset}: mean and {CONFIDENCE:.0%} bootstrap interval over seeds"
    if curves:
        plot(curves, metrics, figure, title)
    steps = budget["online_steps"]
    seeds_done = {method: sorted(run["seed"] for run in runs if run["method"] == method) for method in METHODS}
    several_seeds = any(len(curve["seeds"]) > 1 for curve in curves.values())
    interval = METHOD if several_seeds else "one seed: no interval"
    lines = [
        f"# Offline-to-online fine-tuning on {env} ({dataset})",
        "",
        f"Protocol ({report['budget_name']} budget): CoQL and IQL train offline on `{dataset}` for "
        f"{budget['offline_steps'] or 'the zoo config n_timesteps of'} gradient steps (zoo-config hyperparameters, "
        f"`sb3_coql/zoo/configs/<algo>.yml`; IQL's actor learning-rate decay spans the offline phase), then fine-tune "
        f"with `learn({steps}, online=True)`: {steps} env steps, {updates_text(budget)}, {warmup_text(budget)}, "
        f"{ratio_text(budget['offline_data_ratio'], budget.get('buffer_size'))}. {online_actor_text(runs)} "
        f"SAC is SB3's "
        f"`SAC('MlpPolicy')` with its defaults (`learning_starts=100`, [256, 256], auto entropy), trained from "
        f"scratch for the same {steps} env steps. Evaluation: SB3's `EvalCallback`, each method as its authors "
        f"evaluate it: CoQL with `deterministic=False` (sampling among the N candidates by the softmax over Q, the "
        f"paper's protocol), IQL and SAC with `deterministic=True` (their Gaussian's mean: IQL's evaluation.py acts "
        f"at temperature 0, the SAC paper evaluates the mean), {budget['n_eval_episodes']} episodes every "
        f"{budget['eval_freq']} env steps and once before the first one (the offline starting point); after the "
        f"last env step, {budget['n_eval_episodes']} more episodes with the other selection, for comparison. "
        f"Seeds {budget['seeds']} (finished: "
        + ", ".join(f"{METHODS[m]} {s}" for m, s in seeds_done.items())
        + f"). Cells: mean over seeds [{CONFIDENCE:.0%} interval: {interval}, {CELL_REPS} resamples]. "
        f"One torch thread per run; {report['runs_finished']} runs finished; training and evaluation time summed "
        f"over runs {report['seconds_total'] / 60:.1f} min.",
        "",
        "| | "
        + " | ".join(
            f"{name}, offline start | {name} after {steps} env steps | {name}, 2nd half" for _, name, _ in metrics
        )
        + " |",
        "|---" * (1 + 3 * len(metrics)) + "|",
    ]
    for method, curve in curves.items():
        untrained = "" if method in OFFLINE_METHODS else " (untrained)"
        row = [f"{METHODS[method]} ({len(curve['seeds'])} seeds)"]
        for metric, _, fmt in metrics:
            row += [
                cell(curve, metric, 0, fmt) + untrained,
                cell(curve, metric, -1, fmt),
                second_half(runs, method, metric, steps),
            ]
        lines.append("| " + " | ".join(row) + " |")
    lines += [
        "",
        f"2nd half: each seed's mean over its evaluations at env steps >= {steps // 2}, then the mean over seeds "
        f"[interval]: less noisy than one evaluation of {budget['n_eval_episodes']} episodes.",
    ]
    lines += ["", *comparison_lines(runs, metrics, steps)]
    lines += [
        "",
        "Paired differences per seed (mean [interval] (seeds)):",
        "",
        "| | " + " | ".join(name for _, name, _ in metrics) + " |",
        "|---" * (1 + len(metrics)) + "|",
    ]
    for method in OFFLINE_METHODS:
        if method not in curves:
            continue
        differences = [paired_difference(runs, method, None, metric) for metric, _, _ in metrics]
        lines.append(f"| {METHODS[method]}: fine-tuned - offline start | " + " | ".join(differences) + " |")
        if "sac" in curves:
            differences = [paired_difference(runs, method, "sac", metric) for metric, _, _ in metrics]
            label = f"{METHODS[method]}: fine-tuned - SAC at {steps} env steps"
            lines.append(f"| {label} | " + " | ".join(differences) + " |")
    shown = figure.relative_to(REPO) if figure.is_relative_to(REPO) else figure
    has_success = any(metric == "success_rate" for metric, _, _ in metrics)
    diagnostics = diagnostics_lines(runs, navigation=env == NAVIGATION_ENV, has_success=has_success)
    lines += ["", *diagnostics, "", f"Figure: `{shown}`"]
    write_report(report, output, lines)


def comparison_lines(runs: list[dict], metrics: list[tuple[str, str, str]], steps: int) -> list[str]:
    """
    After the last env step, each method under its protocol and under the other selection (mean [interval] over
    the seeds that recorded both; runs recorded before 2026-12-24 have no comparison).
    """
    rows = []
    for method, label in METHODS.items():
        compared = [run for run in runs if run["method"] == method and "comparison_final" in run]
        if not compared:
            continue
        own = "mean" if EVALUATION_DETERMINISTIC[method] else "softmax over Q"
        other = "a sample" if EVALUATION_DETERMINISTIC[method] else "arg-max over Q"
        row = [f"{label} ({len(compared)} seeds)", f"{own} / {other}"]
        for metric, _, fmt in metrics:
            mine = [run["curve"][metric][-1] for run in compared]
            theirs = [run["comparison_final"].get(metric, float("nan")) for run in compared]
            row += [interval_text(mine, fmt), interval_text(theirs, fmt)]
        rows.append("| " + " | ".join(row) + " |")
    if not rows:
        return []
    return [
        f"After {steps} env steps, each method's protocol against the other selection (the same seeds' last "
        f"evaluation; CoQL's other selection is the arg-max over Q, IQL's and SAC's a sample of their Gaussian):",
        "",
        "| | selection | " + " | ".join(f"{name} | {name}, other selection" for _, name, _ in metrics) + " |",
        "|---" * (2 + 2 * len(metrics)) + "|",
        *rows,
    ]


def offline_probe_return(run: dict, cache: dict) -> float:
    """Mean discounted return-to-go, in training reward units, of the offline transitions the run's critic was
    probed on (the same rows as in ``train_one``); NaN when the dataset cannot be loaded here."""
    key = (run["dataset"], json.dumps(run["hyperparameters"], sort_keys=True, default=str))
    if key in cache:
        return cache[key]
    try:
        from sb3_coql.datasets import load_offline_data

        data = load_offline_data(run["dataset"])
    except Exception as error:  # the report must not fail on a machine without the dataset
        print(f"no offline returns for the diagnostics: {error}", flush=True)
        cache[key] = float("nan")
        return cache[key]
    hyperparameters = run["hyperparameters"]
    scale = hyperparameters.get("reward_scale", 1.0)
    if hyperparameters.get("normalize_returns"):
        returns = data.episode_returns
        scale *= 1000.0 / float(returns.max() - returns.min())  # IQL_RETURN_RANGE, as the model scales them
    rewards = scale * data.rewards + hyperparameters.get("reward_bias", 0.0)
    ends = np.append(data.episode_ids[1:] != data.episode_ids[:-1], True)
    returns_to_go, _ = discounted_returns_to_go(rewards, ends, hyperparameters.get("gamma", 0.99))
    rows = np.random.default_rng(0).choice(len(data.actions), min(N_PROBE, len(data.actions)), replace=False)
    cache[key] = float(returns_to_go[rows].mean())
    return cache[key]


def diagnostics_lines(runs: list[dict], navigation: bool = True, has_success: bool = True) -> list[str]:
    """
    Training episodes and critic values at the start and end of fine-tuning, averaged over seeds.

    :param navigation: add what an MC return means on the navigation env
    :param has_success: the env reports ``info["is_success"]`` (else the training success column is empty)
    """
    lines = [
        "Diagnostics (mean over seeds): the training episodes of the online phase, and the critic's mean Q(s, a) "
        "/ V(s) on 1000 fixed offline transitions and on the last 1000 online ones, beside the discounted return "
        "the dataset's and the online episodes actually earned from those transitions (MC return; an episode cut "
        "by the time limit counts as ended, so there it is optimistic)."
        + (
            " On navigation, with gamma = 0.99 and -1 per step, a crash (-100) is worth exactly -100 from every "
            "state, the same as never arriving; reaching the goal n steps ahead is worth -100 (1 - gamma^n): an MC "
            "return of -100 means the online episodes never reached the goal."
            if navigation else ""
        ),
        "",
        "| | training episodes | training return | training success | Q offline (start -> end) | "
        "V offline (start -> end) | MC return offline | Q online (end) | V online (end) | MC return online (end) | "
        "online s/1k steps |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    cache: dict = {}
    for method in METHODS:
        method_runs = [run for run in runs if run["method"] == method]
        if not method_runs:
            continue

        def mean_of(values: list[float]) -> float:
            finite = [value for value in values if value is not None and np.isfinite(value)]
            return float(np.mean(finite)) if finite else float("nan")

        episodes = [run["train_episodes"] for run in method_runs]
        n_episodes = mean_of([len(e) for e in episodes])
        train_return = mean_of([mean_of([x["return"] for x in e]) for e in episodes])
        train_success = mean_of([mean_of([float(x["success"]) for x in e]) for e in episodes])
        speed = mean_of([1000 * run["online_seconds"] / run["online_steps"] for run in method_runs])
        success_text = MISSING if np.isnan(train_success) or not has_success else f"{train_success:.2f}"
        cells = [f"{n_episodes:.1f}", f"{train_return:.1f}", success_text]
        if method in OFFLINE_METHODS:
            first = [run["critic_probes"][0] for run in method_runs]
            last = [run["critic_probes"][-1] for run in method_runs]

            def pick(probes: list[dict], key: str) -> float:
                return mean_of([probe.get(key, float("nan")) for probe in probes])

            cells += [
                f"{pick(first, 'q_offline'):.1f} -> {pick(last, 'q_offline'):.1f}",
                f"{pick(first, 'v_offline'):.1f} -> {pick(last, 'v_offline'):.1f}",
                f"{mean_of([offline_probe_return(run, cache) for run in method_runs]):.1f}",
                f"{pick(last, 'q_online'):.1f}", f"{pick(last, 'v_online'):.1f}",
                f"{pick(last, 'mc_return_online'):.1f}",
            ]
        else:
            cells += [MISSING] * 6
        cells.append(f"{speed:.0f}")
        lines.append(f"| {METHODS[method]} | " + " | ".join(cells) + " |")
    return lines


# ----------------------------------------------------------------------------------------------- main


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--full", action="store_true", help="zoo-config offline budget, 50k env steps, 50 episodes")
    parser.add_argument("--env", default=NAVIGATION_ENV)
    parser.add_argument("--dataset", default=NAVIGATION_DATASET)
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS))
    parser.add_argument("--seeds", type=int, nargs="+", default=None)
    parser.add_argument(
        "--offline-steps", type=int, default=None,
        help=f"quick: {QUICK_NAVIGATION_OFFLINE_STEPS} on navigation, {QUICK_OFFLINE_STEPS} elsewhere",
    )
    parser.add_argument("--online-steps", type=int, default=None, help=f"quick: {QUICK['online_steps']}")
    parser.add_argument("--eval-freq", type=int, default=None, help=f"env steps, quick: {QUICK['eval_freq']}")
    parser.add_argument("--n-eval-episodes", type=int, default=None, help=f"quick: {QUICK['n_eval_episodes']}")
    parser.add_argument(
        "--offline-data-ratio", type=parse_ratio, default=RECOMMENDED_SETTINGS["offline_data_ratio"],
        help="share of each fine-tuning batch from the offline data; 'none': append online data (IQL's fine-tuning); "
        "'linear:START:END:END_FRACTION': SB3's LinearSchedule of the online buffer's free capacity, e.g. "
        "linear:1:0.5:0.1 goes from all offline to 50/50 while the buffer fills its first tenth",
    )
    parser.add_argument(
        "--learning-starts", type=int, default=RECOMMENDED_SETTINGS["learning_starts"],
        help="fine-tuning: env steps collected before the first update",
    )
    parser.add_argument(
        "--warmup-actions", choices=["policy", "random"], default=RECOMMENDED_SETTINGS["warmup_actions"],
        help="fine-tuning: what acts during --learning-starts (the offline policy, or SB3's uniform actions)",
    )
    parser.add_argument(
        "--buffer-size", type=int, default=RECOMMENDED_SETTINGS["buffer_size"],
        help="fine-tuning: online buffer capacity",
    )
    parser.add_argument(
        "--train-freq", default=str(RECOMMENDED_SETTINGS["train_freq"]),
        help="fine-tuning: env steps per update, or e.g. '1,episode'",
    )
    parser.add_argument(
        "--gradient-steps", type=int, default=RECOMMENDED_SETTINGS["gradient_steps"],
        help="fine-tuning: per update (-1: as many as steps)",
    )
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1: the machine is shared)")
    parser.add_argument("--runs-dir", default=None, help="one JSON per finished run (default: results/finetune_runs)")
    parser.add_argument("--output", default=None, help="report path without suffix (default: results/finetune)")
    parser.add_argument("--figure", default=None, help="default: docs/finetune.png")
    parser.add_argument("--report-only", action="store_true", help="train nothing: report the finished runs")
    args = parser.parse_args()

    budget_name = "full" if args.full else "quick"
    budget = dict(FULL if args.full else QUICK)
    if not args.full:
        budget["offline_steps"] = quick_offline_steps(args.env)
    for key in ("offline_steps", "online_steps", "eval_freq", "n_eval_episodes", "seeds"):
        if getattr(args, key) is not None:
            budget[key] = getattr(args, key)
            budget_name = "custom" if key != "seeds" else budget_name
    budget["offline_data_ratio"] = args.offline_data_ratio
    # "1,episode" is SB3's (1, "episode"): update after every finished episode.
    frequency = args.train_freq.split(",")
    budget["train_freq"] = int(frequency[0]) if len(frequency) == 1 else [int(frequency[0]), frequency[1]]
    budget["gradient_steps"] = args.gradient_steps
    budget["learning_starts"] = args.learning_starts
    budget["warmup_actions"] = args.warmup_actions
    budget["buffer_size"] = args.buffer_size
    if any(budget[key] != value for key, value in RECOMMENDED_SETTINGS.items()):
        budget_name = "custom"
    default = args.env == NAVIGATION_ENV and args.dataset == NAVIGATION_DATASET
    suffix = "" if default else f"_{slug(args.dataset)}"
    runs_dir = Path(args.runs_dir or RESULTS / f"finetune_runs{suffix}")
    output = Path(args.output or RESULTS / f"finetune{suffix}")
    figure = Path(args.figure or DOCS / f"finetune{suffix}.png")
    runs_dir.mkdir(parents=True, exist_ok=True)

    # Seed-major order: every seed of every method is finished before the next seed starts, so a budget cut short
    # still compares all methods on the same seeds.
    jobs, finished = [], []
    for seed in budget["seeds"]:
        for method in args.methods:
            name = run_name(method, args.dataset, seed)
            path = runs_dir / f"{name}.json"
            if path.exists():
                run = json.loads(path.read_text())
                if same_budget(run, budget, args.env):
                    finished.append(run)
                    continue
                print(f"{path} was run with another budget or evaluation protocol: training it again", flush=True)
            jobs.append(
                {
                    "method": method, "seed": seed, "env": args.env, "dataset": args.dataset,
                    "offline_steps": budget["offline_steps"], "online_steps": budget["online_steps"],
                    "eval_freq": budget["eval_freq"], "n_eval_episodes": budget["n_eval_episodes"],
                    **{key: budget[key] for key in FINETUNE_DEFAULTS},
                    "device": args.device, "threads": args.threads, "path": str(path),
                }
            )
    if args.report_only:
        jobs = []
    print(f"{len(finished)} runs already in {runs_dir}, {len(jobs)} to train", flush=True)
    start = time.perf_counter()
    for job in jobs:
        finished.append(train_one(job))
        write_all(args, budget, budget_name, finished, output, figure, time.perf_counter() - start)
    if not jobs:
        write_all(args, budget, budget_name, finished, output, figure, 0.0)


def same_budget(run: dict, budget: dict, env_id: str) -> bool:
    """
    Whether a finished run used this budget, its method's evaluation protocol and today's zoo configuration of its
    method (SAC has no offline phase and SB3's defaults; None offline steps: the zoo config's). A run without a
    recorded protocol sampled (``deterministic=False``).
    """
    same_online = all(run[key] == budget[key] for key in ("online_steps", "eval_freq", "n_eval_episodes"))
    same_online = same_online and run.get("deterministic", False) == EVALUATION_DETERMINISTIC[run["method"]]
    if run["method"] == "sac":
        return same_online
    _, zoo = offline_hyperparameters(run["method"], env_id, run["dataset"], budget["offline_steps"])
    recorded = {key: value for key, value in run["hyperparameters"].items() if key not in FINETUNE_DEFAULTS}
    if json.dumps(recorded, sort_keys=True) != json.dumps(zoo, sort_keys=True):
        return False
    same_settings = all(
        json.dumps(run["hyperparameters"].get(key, default)) == json.dumps(budget[key])
        for key, default in FINETUNE_DEFAULTS.items()
    )
    return same_online and same_settings and budget["offline_steps"] in (None, run["offline_steps"])


def write_all(
    args, budget: dict, budget_name: str, finished: list[dict], output: Path, figure: Path, wall: float
) -> None:
    """The report of every finished run so far (rewritten after each run, so a killed benchmark has one)."""
    wanted = {(method, seed) for method in args.methods for seed in budget["seeds"]}
    runs = sorted(
        (run for run in finished if (run["method"], run["seed"]) in wanted and run["dataset"] == args.dataset),
        key=lambda run: (list(METHODS).index(run["method"]), run["seed"]),
    )
    report = {
        **run_metadata("finetune", device=args.device),
        "budget_name": budget_name,
        "budget": budget,
        "env": args.env,
        "dataset": args.dataset,
        "runs_finished": f"{len(runs)} of {len(wanted)}",
        "wall_seconds_this_invocation": round(wall, 1),
        "seconds_total": round(
            sum(run["offline_seconds"] + run["online_seconds"] + run["eval_seconds"] for run in runs), 1
        ),
        "runs": runs,
    }
    write_outputs(report, output, figure)


if __name__ == "__main__":
    main()

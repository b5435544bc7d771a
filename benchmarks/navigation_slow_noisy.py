"""Why BC is below the demonstrations on nav-slow-noisy (issue 13): the hidden speed, or the policy?

nav-slow-noisy's demonstrator draws one speed per episode (``SLOW_SPEEDS``) and one slit, and scales its noisy
action by the speed. Neither is in the observation (the agent's position), so at a state the data's actions are a
mixture over speeds and, before the slits are lined up, over slits. A state-only policy cannot keep the episode's
speed: it draws one at every decision. This separates what that costs from what the learned policy adds:

- the scripted demonstrator with the data's noise, its speed drawn once per episode (how the dataset was recorded),
  anew at every step, anew every k steps (chunks replanned every k), fixed at each speed, and with chunks whose
  actions have the data's marginals but not their correlation;
- nearest-neighbour BC: the action of one of the data's transitions nearest to the state (no model error);
- trained chunked BC models (the chunked table's settings; also with backward coherence between replans,
  ``coherence_keep_fraction``) and single-action BC, over the same episodes, and
  chunked BC on nav-noisy (same noise and slits, one speed) as the control.

Every row says where its episodes end: success, the solid wall between the slits (the agent reached the wall
not lined up with either slit), a slit's edge (lined up, then drifted), elsewhere, or the time limit.

    python benchmarks/navigation_slow_noisy.py                 # demonstrator rows only (seconds)
    python benchmarks/navigation_slow_noisy.py --train-bc      # + BC with H = 4, k = 2 and H = 1, seed 0 (minutes)

Writes ``benchmarks/results/navigation/slow_noisy_speed.{json,md}``.
"""

import argparse
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from results_io import RESULTS, run_metadata, write_report
from sb3_coql.datasets.navigation import (
    ACTION_NOISE_STD,
    NAVIGATION_ENV_ID,
    NAVIGATION_NOISY,
    NAVIGATION_SLOW_NOISY,
    SLOW_SPEEDS,
)
from sb3_coql.envs.navigation import (
    MAX_SPEED,
    SLIT_CENTERS_Y,
    SLIT_WIDTH,
    WALL_HALF_THICKNESS,
    NavigationDemonstrator,
)

N_EPISODES = 1000
N_MODEL_EPISODES = 200
SEED = 0
# The chunked navigation table's replanning interval (H = 4, k = 2).
CHUNK_REPLAN_STEPS = 2
# Nearest-neighbour BC: sample among the actions of this many data transitions nearest to the state.
NEIGHBOURS = 10
# Backward coherence (Bidirectional Decoding) over the N = 50 candidate chunks: keep 12, or 5, of them.
COHERENCE_KEEP_FRACTIONS = (0.25, 0.1)
OUTCOMES = ("success", "middle_wall", "slit_edge", "elsewhere", "timeout")
# The solid wall between the two slits: |y| below the slits' inner edges.
MIDDLE_WALL_Y = min(abs(c) for c in SLIT_CENTERS_Y) - SLIT_WIDTH / 2


def outcome(observation: np.ndarray, info: dict[str, Any]) -> str:
    """Where an episode ended (see the module docstring)."""
    x, y = observation
    if info["is_success"]:
        return "success"
    if not info["collision"]:
        return "timeout"
    if abs(x) > WALL_HALF_THICKNESS + 1e-6:
        return "elsewhere"
    if abs(y) < MIDDLE_WALL_Y:
        return "middle_wall"
    return "slit_edge" if min(abs(y - c) for c in SLIT_CENTERS_Y) < SLIT_WIDTH else "elsewhere"


def run_episodes(act: Callable[[np.ndarray, int], np.ndarray], reset: Callable[[], None], n_episodes: int, seed: int):
    """Plays ``act(observation, step)`` for ``n_episodes`` seeded episodes; outcome shares, return and length."""
    env = gym.make(NAVIGATION_ENV_ID)
    outcomes, returns, lengths = [], [], []
    for episode in range(n_episodes):
        observation, _ = env.reset(seed=seed + episode)
        reset()
        done, step, episode_return, info = False, 0, 0.0, {}
        while not done:
            observation, reward, terminated, truncated, info = env.step(act(observation, step))
            episode_return += float(reward)
            done, step = terminated or truncated, step + 1
        outcomes.append(outcome(observation, info))
        returns.append(episode_return)
        lengths.append(step)
    env.close()
    return {
        **{f"{name}_rate": outcomes.count(name) / n_episodes for name in OUTCOMES},
        "mean_return": float(np.mean(returns)),
        "mean_length": float(np.mean(lengths)),
    }


def play(
    speed_every: int | None,
    fixed_speed: float | None,
    n_episodes: int,
    seed: int,
    uncorrelated_chunks: int = 1,
) -> dict[str, Any]:
    """
    The noisy demonstrator, its action scaled by a speed drawn from ``SLOW_SPEEDS`` every ``speed_every`` steps
    (None: once per episode) or fixed at ``fixed_speed``.

    :param uncorrelated_chunks: k > 1 plays chunks of k actions whose marginals are the data's but whose correlation
        is lost: the j-th action of a chunk is the demonstrator's at the end of an independent noisy "ghost" rollout
        of j steps from the chunk's first state, plus fresh noise, so it does not correct the noise actually executed
    """
    rng = np.random.default_rng(seed)
    demonstrator = NavigationDemonstrator(seed=seed)
    state: dict[str, Any] = {}

    def reset() -> None:
        demonstrator.reset()
        state["speed"] = fixed_speed if fixed_speed is not None else float(rng.choice(SLOW_SPEEDS))

    def noisy(observation: np.ndarray) -> np.ndarray:
        return np.clip(demonstrator(observation) + rng.normal(0.0, ACTION_NOISE_STD, 2), -1.0, 1.0)

    def act(observation: np.ndarray, step: int) -> np.ndarray:
        if fixed_speed is None and speed_every is not None and step % speed_every == 0:
            state["speed"] = float(rng.choice(SLOW_SPEEDS))
        if uncorrelated_chunks > 1:
            if step % uncorrelated_chunks == 0:
                state["ghost"] = observation
            else:
                state["ghost"] = state["ghost"] + state["speed"] * MAX_SPEED * noisy(state["ghost"])
            observation = state["ghost"]
        return (state["speed"] * noisy(observation)).astype(np.float32)

    return run_episodes(act, reset, n_episodes, seed)


def play_nearest_neighbour(dataset: str, n_neighbours: int, n_episodes: int, seed: int, n_steps: int = 1):
    """
    Nonparametric behaviour cloning: at every decision, the action of one of the ``n_neighbours`` data transitions
    nearest to the state, chosen uniformly (``n_steps`` > 1: that transition's next ``n_steps`` actions of its
    episode, executed open-loop, as a chunk). An exact sample of the data's actions near the state, with no
    model error: what a state-only imitation of the dataset does at best.
    """
    from sb3_coql.datasets import load_offline_data

    data = load_offline_data(dataset)
    rng = np.random.default_rng(seed)
    plan: list[np.ndarray] = []

    def reset() -> None:
        plan.clear()

    def act(observation: np.ndarray, step: int) -> np.ndarray:
        if not plan:
            distances = np.sum((data.observations - observation) ** 2, axis=1)
            start = int(rng.choice(np.argpartition(distances, n_neighbours)[:n_neighbours]))
            episode = data.episode_ids[start]
            for row in range(start, min(start + n_steps, data.n_transitions)):
                if data.episode_ids[row] != episode:
                    break
                plan.append(data.actions[row])
        return plan.pop(0)

    return run_episodes(act, reset, n_episodes, seed)


def stochastic_actor(model) -> tuple[Callable[[np.ndarray, int], np.ndarray], Callable[[], None]]:
    """``(act, reset)`` playing a trained model with the stochastic selection, its chunk state carried between steps
    and dropped by ``reset`` at each episode's start."""
    memory: dict[str, Any] = {"state": None}

    def reset() -> None:
        memory["state"] = None

    def act(observation: np.ndarray, step: int) -> np.ndarray:
        action, memory["state"] = model.predict(observation, state=memory["state"], deterministic=False)
        return action

    return act, reset


def play_model(model, n_episodes: int, seed: int) -> dict[str, Any]:
    """A trained model's episodes with the stochastic selection (:func:`stochastic_actor`)."""
    return run_episodes(*stochastic_actor(model), n_episodes, seed)


def train_as_the_tables(variant, dataset: str, seed: int, **arguments: Any):
    """One model as the navigation tables train it (zoo config, quick budget); ``arguments`` override them."""
    import sb3_coql  # noqa: F401  (registers the env and the navigation datasets)
    from navigation_tables import QUICK, run_arguments, run_spec
    from sb3_coql import ALGORITHMS

    spec = run_spec(variant, dataset, seed, QUICK)
    model = ALGORITHMS[variant.algo](
        "MlpPolicy", NAVIGATION_ENV_ID, dataset=dataset, seed=seed, **{**run_arguments(spec), **arguments}
    )
    return model.learn(spec["steps"])


def train_bc(chunk_size: int, seed: int, dataset: str = NAVIGATION_SLOW_NOISY, **arguments: Any):
    """DiffusionBC as the navigation tables train it (zoo config, quick budget); ``arguments`` override it."""
    from navigation_tables import Variant

    chunking = {"chunk_size": chunk_size, "n_action_steps": CHUNK_REPLAN_STEPS} if chunk_size > 1 else {}
    return train_as_the_tables(Variant("BC", "diffusion_bc", **chunking), dataset, seed, **arguments)


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=N_EPISODES)
    parser.add_argument("--seed", type=int, default=SEED)
    parser.add_argument("--train-bc", action="store_true", help="also train and play BC (H = 4, k = 2 and H = 1)")
    args = parser.parse_args(argv)
    n, seed = args.episodes, args.seed
    rows = [
        ("speed once per episode (the dataset's process)", play(None, None, n, seed)),
        ("speed anew every step (a state-only policy, single actions)", play(1, None, n, seed)),
        (f"speed anew every {CHUNK_REPLAN_STEPS} steps (chunks replanned every k = 2)", play(2, None, n, seed)),
        (
            "speed once per episode, chunks of 2 with the data's marginals, uncorrelated",
            play(None, None, n, seed, uncorrelated_chunks=CHUNK_REPLAN_STEPS),
        ),
        *((f"speed fixed at {speed}", play(None, speed, n, seed)) for speed in SLOW_SPEEDS),
        *(
            (
                f"nearest-neighbour BC on {short}, {NEIGHBOURS} neighbours"
                + (f", chunks of {steps}" if steps > 1 else ""),
                play_nearest_neighbour(dataset, NEIGHBOURS, N_MODEL_EPISODES, seed, steps),
            )
            for short, dataset in (("nav-slow-noisy", NAVIGATION_SLOW_NOISY), ("nav-noisy", NAVIGATION_NOISY))
            for steps in (1, CHUNK_REPLAN_STEPS)
        ),
    ]
    if args.train_bc:
        import torch as th

        th.set_num_threads(1)
        for chunk_size in (4, 1):
            model = train_bc(chunk_size, seed)
            chunking = f"H = {chunk_size}, k = {CHUNK_REPLAN_STEPS}" if chunk_size > 1 else "H = 1"
            rows.append((f"BC ({chunking}, seed {seed}, 10k steps)", play_model(model, N_MODEL_EPISODES, seed)))
            if chunk_size > 1:
                for fraction in COHERENCE_KEEP_FRACTIONS:
                    # The same model, each replan among the candidates closest to the unexecuted tail.
                    model.policy.coherence_keep_fraction = fraction
                    rows.append(
                        (
                            f"BC ({chunking}), coherence_keep_fraction {fraction}",
                            play_model(model, N_MODEL_EPISODES, seed),
                        )
                    )
        # A longer chain: does a finer denoiser fit the data's actions near the start better?
        model = train_bc(4, seed, n_diffusion_steps=20)
        rows.append((f"BC (H = 4, k = 2, T = 20, seed {seed})", play_model(model, N_MODEL_EPISODES, seed)))
        # The control: the same BC on nav-noisy, whose demonstrator has the same noise and slits, one speed.
        model = train_bc(4, seed, NAVIGATION_NOISY)
        rows.append(
            (f"control: BC on nav-noisy (H = 4, k = 2, seed {seed})", play_model(model, N_MODEL_EPISODES, seed))
        )
    lines = [
        "# nav-slow-noisy: where the episodes of the demonstrator (speed hidden) and of BC end",
        "",
        f"The scripted demonstrator with the dataset's noise (std {ACTION_NOISE_STD}) and speeds {SLOW_SPEEDS}, "
        f"{n} episodes per row; BC rows {N_MODEL_EPISODES} episodes, stochastic selection; seed {seed}. "
        "Middle wall: a collision with the solid wall between the slits. Written by "
        "`benchmarks/navigation_slow_noisy.py`.",
        "",
        "| row | success | middle wall | slit edge | elsewhere | time limit | return | length |",
        "|---|---|---|---|---|---|---|---|",
        *(
            f"| {label} | "
            + " | ".join(f"{r[f'{name}_rate']:.3f}" for name in OUTCOMES)
            + f" | {r['mean_return']:.1f} | {r['mean_length']:.1f} |"
            for label, r in rows
        ),
    ]
    report = {
        **run_metadata("navigation_slow_noisy"),
        "n_episodes": n,
        "seed": seed,
        "rows": [{"row": label, **r} for label, r in rows],
    }
    write_report(report, RESULTS / "navigation" / "slow_noisy_speed", lines)


if __name__ == "__main__":
    main()

"""Why is CoQL's single unguided sample 0.07 success on nav-noisy v1 while N=50 selection gives 0.95?
Train CoQL (zoo config, 10k) and DiffusionBC (zoo config) seed 0; N=1 success of each; CoQL's advantage weights by t."""

import json
import sys
import time

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_coql import ALGORITHMS
from sb3_coql.common.evaluation import evaluate_with_success
from sb3_coql.common.hyperparameters import load_hyperparameters, without_online_settings
from sb3_coql.datasets import load_offline_data

th.set_num_threads(1)
ENV, DATA = "sb3_coql/Navigation-v0", "navigation/noisy-v1"
env = gym.make(ENV)
data = load_offline_data(DATA, env.observation_space, env.action_space)
out = {}


def evaluate(model, n):
    model.policy.n_action_samples = n
    venv = DummyVecEnv([lambda: Monitor(gym.make(ENV)) for _ in range(10)])
    venv.seed(1)
    model.policy.seed_sampling(1)
    r = evaluate_with_success(model, venv, 30, deterministic=False)
    return r.success_rate, r.mean_return


for algo in sys.argv[1:]:
    steps, hp = load_hyperparameters(algo, ENV, DATA)
    hp = without_online_settings(hp) if callable(without_online_settings) else hp
    if "actor_lr_decay_steps" in hp:
        hp["actor_lr_decay_steps"] = steps
    t0 = time.time()
    model = ALGORITHMS[algo]("MlpPolicy", env, dataset=data, seed=0, device="cpu", **hp)
    model.learn(steps)
    rec = {"train_s": time.time() - t0, "hp": {k: repr(v) for k, v in hp.items()}}
    n_default = model.policy.n_action_samples if hasattr(model.policy, "n_action_samples") else 1
    for n in sorted({1, n_default, 50}):
        rec[f"N={n}"] = evaluate(model, n)
    if algo == "coql":
        # the weights by t on 20 batches of the dataset
        by_t = {}
        gen = th.Generator().manual_seed(0)
        for _ in range(20):
            batch = model._sample_training_batch(256)
            feats = batch.features
            t, noise, noisy, pred = model.policy.noised_prediction(feats, batch.actions, gen)
            w = model.denoising_weights(feats, t, noisy, pred, th.randn(noisy.shape, generator=gen))
            for ti, wi in zip(t.tolist(), w.flatten().tolist(), strict=True):
                by_t.setdefault(ti, []).append(wi)
        rec["weights_by_t"] = {
            int(k): [float(np.mean(v)), float(np.median(v)), len(v)] for k, v in sorted(by_t.items())
        }
    out[algo] = rec
    print(algo, json.dumps(rec, indent=1), flush=True)
json.dump(out, open(f"/work/logs/diag_n1/result_{'_'.join(sys.argv[1:])}.json", "w"), indent=1)

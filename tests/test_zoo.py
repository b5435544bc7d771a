"""RL Zoo integration, driven end to end through rl_zoo3's own train / enjoy / record_video / --optimize."""

import inspect
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import optuna
import pytest
import torch as th
import yaml
from torch import nn

import sb3_coql
from sb3_coql import CoQL
from sb3_coql.common.hyperparameters import PER_DATASET_KEY, ZOO_CONFIGS, load_hyperparameters
from sb3_coql.config_strings import parse_config_value
from sb3_coql.datasets import load_offline_data

REPO = Path(__file__).resolve().parents[1]
NAV = "sb3_coql/Navigation-v0"
NAV_FOLDER = "sb3_coql-Navigation-v0"
# Tiny networks and few candidates: the tests check the plumbing, not the learning.
TINY = [
    "-params",
    "policy_kwargs:dict(net_arch=[16], critic_net_arch=[16], consistent_critic_net_arch=[16])",
    "n_action_samples:2",
    "batch_size:32",
]
ENVS = ["sb3_coql/Navigation-v0", "sb3_coql/Bandit-v0", "Hopper-v5", "HalfCheetah-v5", "Walker2d-v5"]
ENVS += ["AdroitHandPen-v1", "FrankaKitchen-v1"]


def run_zoo(monkeypatch: pytest.MonkeyPatch, *argv: str) -> None:
    """``python -m sb3_coql.zoo *argv`` in this process (rl_zoo3's scripts read sys.argv, restored afterwards)."""
    from sb3_coql.zoo.__main__ import main

    monkeypatch.setattr(sys, "argv", ["python -m sb3_coql.zoo", *argv])
    main(list(argv))


def test_every_algorithm_is_registered_with_samplers_that_give_constructor_arguments():
    import rl_zoo3.exp_manager

    import sb3_coql.zoo

    sb3_coql.zoo.register()  # a second call is harmless
    for name, algorithm in sb3_coql.ALGORITHMS.items():
        # exp_manager reads these tables: registering must have changed them, not copies of them.
        assert rl_zoo3.exp_manager.ALGOS[name] is algorithm
        trial = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0)).ask()
        sampled = rl_zoo3.exp_manager.HYPERPARAMS_SAMPLER[name](trial, 2, 1, {})
        assert set(sampled) <= set(inspect.signature(algorithm.__init__).parameters), name
        assert "learning_rate" in sampled
        # --trial-id rebuilds the arguments from the stored params through the converter.
        assert rl_zoo3.exp_manager.HYPERPARAMS_CONVERTER[name](trial.params) == sampled


@pytest.mark.parametrize("algo", sorted(sb3_coql.ALGORITHMS))
def test_every_zoo_entry_builds_arguments_the_constructor_takes(algo):
    parameters = set(inspect.signature(sb3_coql.ALGORITHMS[algo].__init__).parameters)
    configs = yaml.safe_load((ZOO_CONFIGS / f"{algo}.yml").read_text())
    env_ids = [key for key in configs if key != PER_DATASET_KEY]
    assert set(ENVS) <= set(env_ids), f"{algo}.yml lacks {set(ENVS) - set(env_ids)}"
    for env_id in env_ids:
        n_timesteps, hyperparameters = load_hyperparameters(algo, env_id)
        assert n_timesteps > 0 and set(hyperparameters) <= parameters, (algo, env_id)
        # rl_zoo3's expression strings come back parsed (CoQL's bandit entry writes policy_kwargs as one).
        assert not isinstance(hyperparameters.get("policy_kwargs", {}), str), (algo, env_id)
        for dataset in (configs.get(PER_DATASET_KEY) or {}).get(env_id, {}):
            _, per_dataset = load_hyperparameters(algo, env_id, dataset=dataset)
            assert set(per_dataset) <= parameters, (algo, env_id, dataset)


def test_the_shipped_bandit_policy_kwargs_string_is_parsed_into_its_mapping():
    _, hyperparameters = load_hyperparameters("coql", "sb3_coql/Bandit-v0")
    assert hyperparameters["policy_kwargs"] == {
        "net_arch": [64, 64],
        "critic_net_arch": [128, 128],
        "consistent_critic_net_arch": [128, 128],
    }


def test_configuration_strings_are_parsed_in_the_forms_rl_zoo3_writes(tmp_path):
    (tmp_path / "coql.yml").write_text(
        f"{NAV}:\n  n_timesteps: 1e4\n  policy: MlpPolicy\n  learning_rate: lin_3e-4\n"
        "  policy_kwargs: \"dict(net_arch=[64, 64], activation_fn=nn.ReLU, optimizer_kwargs=dict(eps=1e-5))\"\n"
    )
    n_timesteps, hyperparameters = load_hyperparameters("coql", NAV, config_dir=tmp_path)
    assert n_timesteps == 10_000
    assert hyperparameters["policy_kwargs"] == {
        "net_arch": [64, 64],
        "activation_fn": nn.ReLU,
        "optimizer_kwargs": {"eps": 1e-5},
    }
    # rl_zoo3's linear schedule: from the value down to 0 over training (progress_remaining 1 -> 0).
    schedule = hyperparameters["learning_rate"]
    assert [schedule(progress) for progress in (1.0, 0.5, 0.0)] == pytest.approx([3e-4, 1.5e-4, 0.0])
    # YAML reads 3e-4 without a dot as a string.
    assert parse_config_value("learning_rate", "3e-4") == pytest.approx(3e-4)
    assert parse_config_value("policy_kwargs", "{'net_arch': (32,), 'x': -1, 'y': None}") == {
        "net_arch": (32,),
        "x": -1,
        "y": None,
    }
    assert parse_config_value("policy_kwargs", "dict(optimizer_class=th.optim.AdamW)") == {
        "optimizer_class": th.optim.AdamW
    }


@pytest.mark.parametrize(
    ("text", "reason"),
    [
        ("__import__('os').system('touch evaluated')", "only dict\\(key=value, ...\\) is read"),
        ("dict(net_arch=open('evaluated', 'w'))", "only dict"),
        ("dict(**{'net_arch': [1]})", "only dict"),
        ("dict(activation_fn=nn.functional)", "nn.functional is not a torch.nn.Module class"),
        ("dict(activation_fn=os.system)", "os.system is not under nn"),
        ("[x for x in (1, 2)]", "is not a literal"),
        ("dict(net_arch=[64, 64]", "not a Python expression"),
    ],
)
def test_an_unsupported_configuration_string_is_refused_by_name_not_evaluated(tmp_path, monkeypatch, text, reason):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "coql.yml").write_text(f"{NAV}:\n  n_timesteps: 10\n  policy: MlpPolicy\n  policy_kwargs: {text!r}\n")
    with pytest.raises(ValueError, match=reason) as error:
        load_hyperparameters("coql", NAV, config_dir=tmp_path)
    message = str(error.value)
    assert "coql.yml" in message and "policy_kwargs" in message and repr(text) in message
    assert "the supported forms are" in message and "dict(key=value, ...)" in message
    assert not (tmp_path / "evaluated").exists()
    with pytest.raises(ValueError, match="lin_ must be followed by a number"):
        parse_config_value("learning_rate", "lin_fast")


def test_per_dataset_values_override_the_env_entry_and_reach_rl_zoo3(tmp_path):
    from sb3_coql.zoo.__main__ import prepare_train_arguments

    (tmp_path / "coql.yml").write_text(
        "Hopper-v5:\n  n_timesteps: 100\n  policy: MlpPolicy\n  dataset: mujoco/hopper/medium-expert-v0\n"
        "  temperature: 3.0\n  expectile: 0.7\n"
        "per_dataset:\n  Hopper-v5:\n    mujoco/hopper/medium-v0: {temperature: 1.0, n_timesteps: 50}\n"
    )
    assert load_hyperparameters("coql", "Hopper-v5", config_dir=tmp_path) == (
        100,
        {"temperature": 3.0, "expectile": 0.7},
    )
    assert load_hyperparameters("coql", "Hopper-v5", dataset="mujoco/hopper/medium-v0", config_dir=tmp_path) == (
        50,
        {"temperature": 1.0, "expectile": 0.7},
    )
    # A dataset without per_dataset values gets the env's entry.
    assert load_hyperparameters("coql", "Hopper-v5", dataset="sb3coql/hopper/medium-v0", config_dir=tmp_path)[1] == {
        "temperature": 3.0,
        "expectile": 0.7,
    }

    conf = str(tmp_path / "coql.yml")
    arguments = prepare_train_arguments(
        [
            "--algo",
            "coql",
            "--env",
            "Hopper-v5",
            "--conf-file",
            conf,
            "--dataset",
            "mujoco/hopper/medium-v0",
            "-params",
            "expectile:0.9",
        ]
    )
    # The dataset's values go before the user's own --hyperparams, which rl_zoo3 applies last.
    assert "--dataset" not in arguments
    position = arguments.index("-params")
    assert arguments[position + 1 :] == [
        "dataset:'mujoco/hopper/medium-v0'",
        "temperature:1.0",
        "n_timesteps:50",
        "expectile:0.9",
    ]
    # Without --conf-file, sb3-coql's own file is used (rl_zoo3 would look in its folder of online configs).
    arguments = prepare_train_arguments(["--algo", "coql", "--env", NAV])
    assert arguments[-2:] == ["--conf-file", str(ZOO_CONFIGS / "coql.yml")]
    # rl_zoo3's own algorithms pass through untouched.
    assert prepare_train_arguments(["--algo", "sac", "--env", NAV]) == ["--algo", "sac", "--env", NAV]


def test_normalize_is_refused_for_offline_training(tmp_path):
    from sb3_coql.zoo.__main__ import prepare_train_arguments

    with pytest.raises(ValueError, match=r"normalize.*never steps the env"):
        prepare_train_arguments(["--algo", "coql", "--env", NAV, "-params", "normalize:True"])
    with pytest.raises(ValueError, match=r"normalize.*never steps the env"):
        prepare_train_arguments(["--algo", "coql", "--env", NAV, "-params", "normalize:dict(norm_obs=True)"])
    with pytest.raises(ValueError, match="not a supported configuration string"):
        prepare_train_arguments(["--algo", "coql", "--env", NAV, "-params", "normalize:__import__('os')"])
    (tmp_path / "iql.yml").write_text(f"{NAV}:\n  n_timesteps: 10\n  policy: MlpPolicy\n  normalize: true\n")
    with pytest.raises(ValueError, match="normalize"):
        load_hyperparameters("iql", NAV, config_dir=tmp_path)


def test_train_writes_the_zoo_files_then_enjoy_and_record_video_replay(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    run_zoo(
        monkeypatch,
        "train", "--algo", "coql", "--env", NAV, "-n", "20", "--eval-freq", "10", "--eval-episodes", "1",
        "-f", "logs", "-tb", "tb", "--seed", "0", *TINY,
    )  # fmt: skip
    run_folder = tmp_path / "logs" / "coql" / f"{NAV_FOLDER}_1"
    evaluations = np.load(run_folder / "evaluations.npz")
    # eval_freq counts gradient steps: two evaluations in 20 steps.
    assert evaluations["timesteps"].tolist() == [10, 20]
    assert (run_folder / "best_model.zip").is_file()
    config = yaml.load((run_folder / NAV_FOLDER / "config.yml").read_text(), Loader=yaml.UnsafeLoader)
    assert config["dataset"] == "navigation/noisy-v1" and config["n_timesteps"] == 10000  # -n overrides the budget
    assert list((tmp_path / "tb").rglob("events.out.tfevents.*")), "TensorBoard logs are missing"

    model = CoQL.load(run_folder / f"{NAV_FOLDER}.zip")
    assert model.num_timesteps == 20 and model.n_action_samples == 2
    action, _ = model.predict(model.observation_space.sample(), deterministic=True)
    assert model.action_space.contains(action)

    capsys.readouterr()
    # 400 steps: more than one whole episode (Navigation-v0 truncates at 300), so enjoy reports at least one.
    run_zoo(
        monkeypatch,
        "enjoy", "--algo", "coql", "--env", NAV, "-f", "logs", "--no-render", "-n", "400", "--deterministic",
    )  # fmt: skip
    assert "Mean reward:" in capsys.readouterr().out

    run_zoo(monkeypatch, "record_video", "--algo", "coql", "--env", NAV, "-f", "logs", "-n", "20", "--load-best")
    assert list((run_folder / "videos").glob("*.mp4")), "Navigation-v0 renders rgb_array frames: a video is expected"


def test_two_workers_share_one_study_then_a_trial_is_retrained(tmp_path, monkeypatch):
    load_offline_data("navigation/noisy-v1")  # built here once, not by both workers at the same time
    storage = tmp_path / "coql_study.log"  # optuna JournalStorage, as rl_zoo3 makes it for a .log path
    common = [
        "--algo", "coql", "--env", NAV, "-optimize", "--storage", str(storage), "--study-name", "nav",
        "--n-trials", "1", "--sampler", "random", "--n-evaluations", "2", "-n", "20", "--eval-episodes", "1",
        "--no-optim-plots", "--num-threads", "1", *TINY,
    ]  # fmt: skip
    environment = dict(os.environ, OMP_NUM_THREADS="1")
    # One worker through sb3-coql's entry point, the other through rl_zoo3's own, with the import hook.
    hooked = dict(environment, PYTHONPATH=os.pathsep.join([str(REPO / "sb3_coql" / "zoo" / "rl_zoo3_hook"), str(REPO)]))
    workers = [
        subprocess.Popen(
            [sys.executable, "-m", "sb3_coql.zoo", "train", *common, "--seed", "1", "-f", "logs_a"],
            cwd=tmp_path, env=environment, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        ),
        subprocess.Popen(
            [sys.executable, "-m", "rl_zoo3.train", *common, "--conf-file", str(ZOO_CONFIGS / "coql.yml"),
             "--seed", "2", "-f", "logs_b"],
            cwd=tmp_path, env=hooked, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        ),
    ]  # fmt: skip
    for worker in workers:
        output, _ = worker.communicate(timeout=600)
        assert worker.returncode == 0, output[-3000:]

    study = optuna.load_study(
        study_name="nav",
        storage=optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(str(storage))),
    )
    finished = [
        trial
        for trial in study.trials
        if trial.state in (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.PRUNED)
    ]
    assert len(finished) == 2 and {trial.number for trial in finished} == {0, 1}
    assert all(
        {"learning_rate", "expectile", "temperature", "n_diffusion_steps", "n_action_samples"} <= set(t.params)
        for t in finished
    )
    assert list((tmp_path / "logs_a" / "coql").glob("report_*.csv")) and list(
        (tmp_path / "logs_b" / "coql").glob("report_*.csv")
    )

    # Train with trial 1's values (rl_zoo3 2.9.2 ignores --trial-id 0: it tests the id for truth).
    monkeypatch.chdir(tmp_path)
    run_zoo(
        monkeypatch,
        "train", "--algo", "coql", "--env", NAV, "-n", "5", "--eval-freq", "-1", "-f", "logs_c",
        "--storage", str(storage), "--study-name", "nav", "--trial-id", "1", *TINY,
    )  # fmt: skip
    model = CoQL.load(tmp_path / "logs_c" / "coql" / f"{NAV_FOLDER}_1" / f"{NAV_FOLDER}.zip")
    assert model.expectile == pytest.approx(study.trials[1].params["expectile"])
    assert model.n_diffusion_steps == study.trials[1].params["n_diffusion_steps"]

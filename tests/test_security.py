"""
Proof by attack and by crash of what README's Guarantees promise about files:

- a model file cannot run code on the default ``load`` path: a crafted archive whose pickles would create a file
  creates nothing and is refused; old-style (pickled-only) archives load only with ``trust_pickled=True``;
- every damaged archive (a seeded fuzz over more than a thousand: bytes flipped, members truncated, swapped,
  removed or oversized, sizes forged) ends in ``ModelLoadError`` and nothing else;
- a process killed (SIGKILL) at random points of a save loop, of a checkpointed ``learn`` and of a dataset build
  never costs the previous good file: it always loads, and predicts (or reads) exactly as before.

The kill tests fork the test process (no interpreter start per kill), so they run where ``os.fork`` exists.
"""

import base64
import hashlib
import io
import itertools
import json
import os
import pickle
import signal
import struct
import sys
import time
import warnings
import zipfile
from pathlib import Path
from typing import Any

import minari
import numpy as np
import pytest
import torch as th
from minari.data_collector.episode_buffer import EpisodeBuffer
from minari.storage import get_dataset_path
from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.save_util import recursive_getattr

from sb3_coql import IQL, CoQL, files
from sb3_coql.common.save_util import SAFE_DATA_MEMBER, TRUST_PICKLED, ModelLoadError, describe_attributes
from sb3_coql.datasets import BANDIT_GAUSSIAN, DatasetError, load_offline_data
from sb3_coql.datasets import registry as dataset_registry
from sb3_coql.datasets.bandit import build_bandit_dataset
from sb3_coql.datasets.registry import interrupted_dataset_builds, staged_dataset_build
from sb3_coql.files import (
    BUILD_MARKER,
    atomic_directory,
    atomic_write,
    atomic_write_text,
    interrupted_builds,
    remove_interrupted_builds,
    remove_stale_temporaries,
)
from tests.algorithm_cases import make_model
from tests.benchmark_modules import load_benchmark
from tests.good_bad import GoodBadEnv, make_good_bad_dataset

OBSERVATIONS = np.random.default_rng(0).uniform(-1, 1, (5, 2)).astype(np.float32)
# Tiny networks: every fuzzed archive and every killed run is then cheap.
TINY = {"policy_kwargs": {"net_arch": [8], "critic_net_arch": [8]}, "batch_size": 16, "device": "cpu"}
N_FUZZED = 1300
MIN_REFUSED = 1000
N_SAVE_LOOP_KILLS = 40
N_LEARN_KILLS = 20
N_BUILD_KILLS = 20

needs_fork = pytest.mark.skipif(not hasattr(os, "fork"), reason="the kill tests fork the test process")


def _trained(algo_class=CoQL, steps: int = 3, **settings: Any):
    model = make_model(algo_class, GoodBadEnv(), make_good_bad_dataset(200), **{**TINY, **settings})
    model.learn(steps)
    return model


def _predictions(model) -> list[np.ndarray]:
    """Deterministic then stochastic actions; sampling moves the generator, so compare from equal states only."""
    return [model.predict(OBSERVATIONS, deterministic=deterministic)[0] for deterministic in (True, False)]


def _snapshot(model) -> dict[str, Any]:
    """Parameters, optimizer moments, generator states, step count, then both kinds of predictions (in that order:
    sampling moves the generators)."""
    snapshot = {
        "parameters": {key: tensor.clone() for key, tensor in model.policy.state_dict().items()},
        "optimizers": {
            name: {
                (index, moment): value.clone()
                for index, moments in recursive_getattr(model, name).state_dict()["state"].items()
                for moment, value in moments.items()
            }
            for name in model._optimizer_names()
        },
        "generators": [model.train_generator.get_state(), model.policy.sampling_generator().get_state()],
        "num_timesteps": model.num_timesteps,
    }
    snapshot["predictions"] = _predictions(model)
    return snapshot


def _assert_matches(model, expected: dict[str, Any]) -> None:
    """``model`` equals the snapshot bit for bit, and predicts exactly the same actions."""
    actual = _snapshot(model)
    assert actual["parameters"].keys() == expected["parameters"].keys()
    for key, tensor in expected["parameters"].items():
        assert th.equal(actual["parameters"][key], tensor), key
    assert actual["optimizers"].keys() == expected["optimizers"].keys()
    for name, moments in expected["optimizers"].items():
        assert actual["optimizers"][name].keys() == moments.keys(), name
        for key, value in moments.items():
            assert th.equal(actual["optimizers"][name][key], value), (name, key)
    for got, want in zip(actual["generators"], expected["generators"], strict=True):
        assert th.equal(got, want)
    assert actual["num_timesteps"] == expected["num_timesteps"]
    for got, want in zip(actual["predictions"], expected["predictions"], strict=True):
        np.testing.assert_array_equal(got, want)


def _assert_same_model(actual, expected) -> None:
    """Two models equal bit for bit (both predict, so both generators move alike)."""
    _assert_matches(actual, _snapshot(expected))


def _old_style_archive(model, path: Path) -> Path:
    """What save() wrote before this release (and what SB3 writes): settings in ``data`` as cloudpickles only."""
    OffPolicyAlgorithm.save(model, path)
    return path


def _rezip(entries: list[tuple[str, bytes]]) -> bytes:
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as archive:
        for name, data in entries:
            archive.writestr(name, data)
    return buffer.getvalue()


def _entries(raw: bytes) -> list[tuple[str, bytes]]:
    with zipfile.ZipFile(io.BytesIO(raw)) as archive:
        return [(info.filename, archive.read(info)) for info in archive.infolist()]


def _with_recomputed_digests(entries: list[tuple[str, bytes]]) -> list[tuple[str, bytes]]:
    """What an attacker who knows the format does: make safe_data.json's digests match the altered members."""
    contents = dict(entries)
    description = json.loads(contents[SAFE_DATA_MEMBER])
    description["members"] = {
        name: {"size": len(data), "sha256": hashlib.sha256(data).hexdigest()}
        for name, data in entries
        if name != SAFE_DATA_MEMBER
    }
    del description["sha256"]
    canonical = json.dumps(description, sort_keys=True, separators=(",", ":")).encode()
    description["sha256"] = hashlib.sha256(canonical).hexdigest()
    contents[SAFE_DATA_MEMBER] = json.dumps(description).encode()
    return list(contents.items())


class _CreatesFile:
    """Unpickling this calls open(path, "w"): any code could stand in its place."""

    def __init__(self, path: Path):
        self.path = path

    def __reduce__(self):
        return (open, (str(self.path), "w"))


def _poisoned_data(data: bytes, marker: Path) -> bytes:
    """SB3's ``data`` with every pickled setting replaced by a pickle that creates ``marker``."""
    attributes = json.loads(data)
    payload = base64.b64encode(pickle.dumps(_CreatesFile(marker))).decode()
    for value in attributes.values():
        if isinstance(value, dict) and ":serialized:" in value:
            value[":serialized:"] = payload
    return json.dumps(attributes).encode()


# --- a model file cannot run code ---------------------------------------------------------------------------


def test_a_crafted_archive_whose_pickles_create_a_file_creates_nothing_and_is_refused(tmp_path):
    model = _trained()
    marker = tmp_path / "pwned"
    old_style = _old_style_archive(model, tmp_path / "old.zip")
    crafted = tmp_path / "crafted.zip"
    crafted.write_bytes(
        _rezip(
            [
                (name, _poisoned_data(data, marker) if name == "data" else data)
                for name, data in _entries(old_style.read_bytes())
            ]
        )
    )
    for load in (
        lambda: CoQL.load(crafted),
        lambda: CoQL.load(crafted.with_suffix(""), device="cpu"),
        lambda: CoQL.load(io.BytesIO(crafted.read_bytes())),
        lambda: CoQL.load(crafted, custom_objects={"learning_rate": 0.0}),  # replaces some pickles, not all
    ):
        with pytest.raises(ModelLoadError, match=TRUST_PICKLED) as refused:
            load()
        assert not marker.exists()
        assert "policy_class" in str(refused.value) and "runs whatever code" in str(refused.value)
    # The payload is live: the path that unpickles (SB3's, behind the opt-in) runs it.
    with pytest.raises(Exception):  # noqa: B017 (whatever the payload's return value makes SB3 fail with)
        CoQL.load(crafted, trust_pickled=True)
    assert marker.exists()


def test_the_default_load_never_unpickles_data_nor_torch_pickles(tmp_path):
    """Poisoned members of our own format, with digests an attacker recomputed: nothing runs."""
    model = _trained()
    model.save(tmp_path / "model.zip")
    entries = _entries((tmp_path / "model.zip").read_bytes())
    marker = tmp_path / "pwned"

    # Pickles in SB3's data member are never read: the model loads from safe_data.json alone, exactly.
    poisoned_data = tmp_path / "poisoned-data.zip"
    poisoned_data.write_bytes(
        _rezip(_with_recomputed_digests([(n, _poisoned_data(d, marker) if n == "data" else d) for n, d in entries]))
    )
    _assert_same_model(CoQL.load(poisoned_data), CoQL.load(tmp_path / "model.zip"))
    assert not marker.exists()

    # A torch file that would run code is refused by torch.load(weights_only=True).
    evil_tensors = io.BytesIO()
    th.save({"weights": _CreatesFile(marker)}, evil_tensors)
    poisoned_torch = tmp_path / "poisoned-torch.zip"
    poisoned_torch.write_bytes(
        _rezip(_with_recomputed_digests([(n, evil_tensors.getvalue() if n == "policy.pth" else d) for n, d in entries]))
    )
    with pytest.raises(ModelLoadError, match=r"policy\.pth.*weights_only"):
        CoQL.load(poisoned_torch)
    assert not marker.exists()

    # A description may only name allow-listed classes, and the policy among the algorithm's own.
    for forged in ({"class": "builtins.open"}, {"policy": {"class": "os.system"}}, {"policy": {"alias": "Evil"}}):
        description = json.loads(dict(entries)[SAFE_DATA_MEMBER])
        description["attributes"]["policy_class"] = {"value": forged}
        forged_entries = [(n, json.dumps(description).encode() if n == SAFE_DATA_MEMBER else d) for n, d in entries]
        forged_file = tmp_path / "forged.zip"
        forged_file.write_bytes(_rezip(_with_recomputed_digests(forged_entries)))
        with pytest.raises(ModelLoadError, match="policy"):
            CoQL.load(forged_file)


def test_an_old_style_archive_loads_only_with_the_opt_in(tmp_path):
    model = _trained()
    old_style = _old_style_archive(model, tmp_path / "old.zip")
    assert SAFE_DATA_MEMBER not in zipfile.ZipFile(old_style).namelist()
    with pytest.raises(ModelLoadError) as refused:
        CoQL.load(old_style)
    message = str(refused.value)
    for words in (TRUST_PICKLED, "pickled", "earlier release", "model.save(path)", "Fix:"):
        assert words in message
    trusted = CoQL.load(old_style, trust_pickled=True)
    trusted.save(tmp_path / "resaved.zip")
    _assert_same_model(trusted, model)
    # Saved again, it loads by default, and exactly like the trusted copy.
    _assert_same_model(CoQL.load(tmp_path / "resaved.zip"), CoQL.load(old_style, trust_pickled=True))


def test_an_old_style_archive_loads_without_unpickling_when_custom_objects_give_every_pickled_value(tmp_path):
    model = _trained()
    old_style = _old_style_archive(model, tmp_path / "old.zip")
    pickled = [
        key
        for key, value in json.loads(zipfile.ZipFile(old_style).read("data")).items()
        if ":serialized:" in str(value)
    ]
    custom = {key: model.__dict__[key] for key in pickled}
    marker = tmp_path / "pwned"
    crafted = tmp_path / "crafted.zip"
    crafted.write_bytes(
        _rezip([(n, _poisoned_data(d, marker) if n == "data" else d) for n, d in _entries(old_style.read_bytes())])
    )
    loaded = CoQL.load(crafted, custom_objects=custom)
    assert not marker.exists()
    _assert_same_model(loaded, CoQL.load(old_style, trust_pickled=True))


def test_a_setting_without_a_plain_description_is_named_at_save_and_load(tmp_path):
    model = make_model(IQL, GoodBadEnv(), None, **TINY, learning_rate=lambda progress: 1e-3 * progress)
    with pytest.warns(UserWarning, match="learning_rate"):
        model.save(tmp_path / "lambda.zip")
    with pytest.raises(ModelLoadError, match=r"learning_rate.*custom_objects=\{'learning_rate': \.\.\., 'lr_schedule'"):
        IQL.load(tmp_path / "lambda.zip")
    loaded = IQL.load(tmp_path / "lambda.zip", custom_objects={"learning_rate": 1e-3, "lr_schedule": lambda _: 1e-3})
    assert loaded.learning_rate == 1e-3


def test_the_description_keeps_every_kind_of_value_it_names(tmp_path):
    """Classes from the allow-list, tuples, numpy values, schedules and spaces come back as they were saved."""
    model = _trained(
        IQL,
        policy_kwargs={
            "net_arch": [8],
            "critic_net_arch": [8],
            "critic_activation_fn": th.nn.Tanh,
            "optimizer_class": th.optim.AdamW,
            "optimizer_kwargs": {"betas": (0.8, 0.9)},
        },
    )
    model.reward_scale = np.float32(0.5)
    model.action_space.sample()  # the space's own generator is saved by SB3 too
    model.save(tmp_path / "model.zip")
    loaded = IQL.load(tmp_path / "model.zip")
    trusted = IQL.load(tmp_path / "model.zip", trust_pickled=True)
    assert loaded.policy_kwargs == trusted.policy_kwargs
    assert loaded.policy_kwargs["optimizer_kwargs"]["betas"] == (0.8, 0.9)
    assert loaded.policy_kwargs["critic_activation_fn"] is th.nn.Tanh
    assert isinstance(loaded.actor.optimizer, th.optim.AdamW)
    assert type(loaded.reward_scale) is np.float32 and loaded.reward_scale == 0.5
    assert loaded.action_space == trusted.action_space
    assert loaded.action_space.sample().tolist() == trusted.action_space.sample().tolist()
    assert type(loaded.lr_schedule) is type(trusted.lr_schedule)
    assert loaded.lr_schedule(0.3) == trusted.lr_schedule(0.3)
    policy_aliases = IQL.policy_aliases
    assert describe_attributes(loaded._saved_attributes(), policy_aliases) == describe_attributes(
        trusted._saved_attributes(), policy_aliases
    )


# --- every damaged archive ends in ModelLoadError ---------------------------------------------------------------


def _central_directory(raw: bytes) -> list[tuple[int, str]]:
    """(offset, name) of every central-directory record."""
    with zipfile.ZipFile(io.BytesIO(raw)) as archive:
        position = archive.start_dir
        count = len(archive.infolist())
    records = []
    for _ in range(count):
        name_length, extra_length, comment_length = struct.unpack("<HHH", raw[position + 28 : position + 34])
        records.append((position, raw[position + 46 : position + 46 + name_length].decode()))
        position += 46 + name_length + extra_length + comment_length
    return records


def _structure_ranges(raw: bytes) -> list[tuple[int, int]]:
    """Byte ranges of the zip's own structure: local headers, the central directory and its end record."""
    ranges = []
    with zipfile.ZipFile(io.BytesIO(raw)) as archive:
        for info in archive.infolist():
            name_length, extra_length = struct.unpack("<HH", raw[info.header_offset + 26 : info.header_offset + 30])
            ranges.append((info.header_offset, info.header_offset + 30 + name_length + extra_length))
        ranges.append((archive.start_dir, len(raw)))
    return ranges


class _Damage:
    """A seeded mutator of one archive: every method returns damaged bytes and says what it did."""

    def __init__(self, raw: bytes, seed: int):
        self.raw = raw
        self.rng = np.random.default_rng(seed)
        self.entries = _entries(raw)
        self.structure = _structure_ranges(raw)

    def _member(self) -> int:
        return int(self.rng.integers(len(self.entries)))

    def _flip(self, data: bytes, positions: np.ndarray) -> bytes:
        damaged = bytearray(data)
        for position in positions:
            damaged[position] ^= int(self.rng.integers(1, 256))
        return bytes(damaged)

    def flip_bytes(self) -> tuple[str, bytes]:
        positions = self.rng.integers(len(self.raw), size=int(self.rng.integers(1, 9)))
        return "bytes flipped", self._flip(self.raw, positions)

    def flip_structure(self) -> tuple[str, bytes]:
        start, end = self.structure[int(self.rng.integers(len(self.structure)))]
        positions = self.rng.integers(start, end, size=int(self.rng.integers(1, 4)))
        return "header bytes flipped", self._flip(self.raw, positions)

    def cut_file(self) -> tuple[str, bytes]:
        return "file cut short", self.raw[: int(self.rng.integers(len(self.raw)))]

    def _rezip_with(self, index: int, data: bytes | None) -> bytes:
        entries = list(self.entries)
        if data is None:
            del entries[index]
        else:
            entries[index] = (entries[index][0], data)
        return _rezip(entries)

    def truncate_member(self) -> tuple[str, bytes]:
        index = self._member()
        name, data = self.entries[index]
        return f"{name} truncated", self._rezip_with(index, data[: int(self.rng.integers(len(data)))])

    def flip_inside_member(self) -> tuple[str, bytes]:
        """Damage that happened before zipping (its CRC-32 is valid): only the digests can see it."""
        index = self._member()
        name, data = self.entries[index]
        positions = self.rng.integers(len(data), size=int(self.rng.integers(1, 4)))
        return f"{name} altered under a valid CRC", self._rezip_with(index, self._flip(data, positions))

    def oversize_member(self) -> tuple[str, bytes]:
        index = self._member()
        name, data = self.entries[index]
        extra = bytes(self.rng.integers(0, 256, size=int(self.rng.integers(1, 4096)), dtype=np.uint8))
        return f"{name} oversized", self._rezip_with(index, data + b"\x00" + extra)

    def remove_member(self) -> tuple[str, bytes]:
        index = self._member()
        return f"{self.entries[index][0]} removed", self._rezip_with(index, None)

    def swap_members(self) -> tuple[str, bytes]:
        first, second = self.rng.choice(len(self.entries), size=2, replace=False)
        entries = list(self.entries)
        (name_a, data_a), (name_b, data_b) = entries[first], entries[second]
        entries[first], entries[second] = (name_a, data_b), (name_b, data_a)
        return f"{name_a} and {name_b} swapped", _rezip(entries)

    def forge_size(self) -> tuple[str, bytes]:
        """A central-directory record claiming a huge uncompressed size (what a zip bomb claims)."""
        records = [record for record in _central_directory(self.raw) if not record[1].endswith(".pth")]
        position, name = records[int(self.rng.integers(len(records)))]
        damaged = bytearray(self.raw)
        damaged[position + 24 : position + 28] = struct.pack("<I", int(self.rng.integers(2**28, 2**32 - 1)))
        return f"{name} claims a huge size", bytes(damaged)

    def any(self) -> tuple[str, str, bytes]:
        """One damage of a kind drawn at random: (kind, what it did, the damaged bytes)."""
        kinds = [
            self.flip_bytes, self.flip_structure, self.cut_file, self.truncate_member, self.flip_inside_member,
            self.oversize_member, self.remove_member, self.swap_members, self.forge_size,
        ]  # fmt: skip
        kind = kinds[int(self.rng.integers(len(kinds)))]
        return (kind.__name__, *kind())


def _readable_contents(raw: bytes) -> dict[str, bytes] | None:
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return dict(_entries(raw))
    except Exception:
        return None


def test_every_damaged_archive_ends_in_model_load_error(tmp_path):
    """
    A seeded fuzz over N_FUZZED damaged copies of a real saved model. A copy whose members all read back as saved
    (the damage hit bytes that carry nothing, e.g. a timestamp) may load, and then must equal the model exactly;
    every other one must raise ModelLoadError, and nothing else.
    """
    model = _trained()
    model.save(tmp_path / "model.zip")
    raw = (tmp_path / "model.zip").read_bytes()
    original = _readable_contents(raw)
    reference = CoQL.load(tmp_path / "model.zip")
    damage = _Damage(raw, seed=0)
    refused, harmless, kinds = 0, 0, set()
    for attempt in range(N_FUZZED):
        kind, what, damaged = damage.any()
        kinds.add(kind)
        source = io.BytesIO(damaged)
        if attempt % 50 == 0:  # the path route too (with .zip left out, as SB3 allows)
            source = tmp_path / "damaged.zip"
            source.write_bytes(damaged)
            source = source.with_suffix("")
        try:
            loaded = CoQL.load(source)
        except ModelLoadError as error:
            assert "Fix:" in str(error), what
            refused += 1
            continue
        assert _readable_contents(damaged) == original, f"{what}: a damaged archive loaded"
        for got, want in ((loaded, reference), (reference, loaded)):
            for key, tensor in want.policy.state_dict().items():
                assert th.equal(got.policy.state_dict()[key], tensor), (what, key)
        harmless += 1
    assert refused >= MIN_REFUSED, (refused, harmless)
    assert len(kinds) >= 9, kinds
    print(f"\n{N_FUZZED} damaged archives: {refused} refused with ModelLoadError, {harmless} harmless (loaded equal)")


def test_set_parameters_refuses_a_member_that_differs_from_what_save_wrote(tmp_path):
    model = _trained()
    model.save(tmp_path / "model.zip")
    entries = _entries((tmp_path / "model.zip").read_bytes())
    other = _trained(steps=4)
    other.save(tmp_path / "other.zip")
    swapped = [
        (n, dict(_entries((tmp_path / "other.zip").read_bytes()))[n] if n == "policy.pth" else d) for n, d in entries
    ]
    (tmp_path / "swapped.zip").write_bytes(_rezip(swapped))
    with pytest.raises(ModelLoadError, match=r"policy\.pth"):
        model.set_parameters(str(tmp_path / "swapped.zip"))


# --- a killed process never costs the previous good file --------------------------------------------------------


def _fork(work) -> int:
    """Run ``work`` in a forked child that never returns into pytest."""
    pid = os.fork()
    if pid == 0:  # pragma: no cover (the child)
        code = 0
        try:
            work()
        except BaseException:
            code = 1
        os._exit(code)
    return pid


def _kill(pid: int, delay: float) -> bool:
    """SIGKILL ``pid`` after ``delay`` seconds; whether it was still running (the kill landed)."""
    time.sleep(delay)
    os.kill(pid, signal.SIGKILL)
    _, status = os.waitpid(pid, 0)
    if os.WIFEXITED(status):
        assert os.WEXITSTATUS(status) == 0, "the child failed before it was killed"
    return os.WIFSIGNALED(status)


def _leftover_temporaries(path: Path) -> list[Path]:
    return [p for p in path.parent.iterdir() if p.name.startswith(f".{path.name}.") and p.name.endswith(".tmp")]


def _set_version(model, base: list[th.Tensor], version: int) -> None:
    """Every parameter moved by version * 1e-3: each saved version predicts differently."""
    with th.no_grad():
        for parameter, start in zip(model.policy.parameters(), base, strict=True):
            parameter.copy_(start + version * 1e-3)
    model.num_timesteps = version


@needs_fork
def test_a_save_loop_killed_at_random_points_always_leaves_the_previous_model(tmp_path):
    model = _trained()
    base = [parameter.detach().clone() for parameter in model.policy.parameters()]
    path = tmp_path / "model.zip"
    _set_version(model, base, 0)
    model.save(path)
    states = (model.policy.sampling_generator().get_state(), model.train_generator.get_state())
    rng = np.random.default_rng(0)
    started = time.perf_counter()
    for _ in range(5):
        model.save(tmp_path / "timing.zip")
    save_seconds = (time.perf_counter() - started) / 5
    last, kills, mid_write = 0, 0, 0
    for _ in range(N_SAVE_LOOP_KILLS):

        def save_forever(first=last + 1):
            for version in itertools.count(first):
                _set_version(model, base, version)
                model.save(path)

        pid = _fork(save_forever)
        kills += _kill(pid, float(rng.uniform(0, 4 * save_seconds)))
        mid_write += any(f"-{pid}." in p.name for p in _leftover_temporaries(path))
        loaded = CoQL.load(path)  # never a ModelLoadError: the file is always a whole model
        assert loaded.num_timesteps >= last
        last = loaded.num_timesteps
        _set_version(model, base, last)
        model.policy.sampling_generator().set_state(states[0])
        model.train_generator.set_state(states[1])
        _assert_same_model(loaded, model)
        model.policy.sampling_generator().set_state(states[0])  # predicting moved them
        model.train_generator.set_state(states[1])
    assert kills == N_SAVE_LOOP_KILLS and last > 0
    assert mid_write > 0, "no kill landed during a write: the test would not show anything"
    # The temporaries the killed writers left are removed by the next write of the same file.
    model.save(path)
    assert _leftover_temporaries(path) == []
    print(f"\nsave loop: {kills} kills survived, {mid_write} of them mid-write, last version {last}")


class _LatestCheckpoint(BaseCallback):
    """Overwrites one file every ``every`` steps, as a resumable run keeps its last checkpoint."""

    def __init__(self, path: Path, every: int):
        super().__init__()
        self.path, self.every = path, every

    def _on_step(self) -> bool:
        if self.n_calls % self.every == 0:
            self.model.save(self.path)
        return True


def _checkpointed_learn(folder: Path, steps: int, every: int):
    model = make_model(CoQL, GoodBadEnv(), make_good_bad_dataset(200), **TINY)
    latest = _LatestCheckpoint(folder / "latest.zip", every)
    model.learn(steps, callback=[CheckpointCallback(every, str(folder), name_prefix="ckpt"), latest])
    return model


@needs_fork
def test_a_checkpointed_learn_killed_at_random_points_always_leaves_whole_checkpoints(tmp_path):
    """
    CheckpointCallback (a new file every ``every`` steps) and a last checkpoint overwritten as often, in one
    ``learn`` killed at random points; the runs share one folder, so later runs overwrite earlier checkpoints.
    Every checkpoint there must load and equal the uninterrupted run's of the same step.
    """
    steps, every = 40, 4
    reference_folder, folder = tmp_path / "reference", tmp_path / "killed"
    started = time.perf_counter()
    _checkpointed_learn(reference_folder, steps, every)
    learn_seconds = time.perf_counter() - started
    expected = {p.name: _snapshot(CoQL.load(p)) for p in reference_folder.glob("ckpt_*.zip")}
    assert len(expected) == steps // every
    rng = np.random.default_rng(1)
    kills, checked, mid_write = 0, 0, 0
    for _ in range(N_LEARN_KILLS):
        forked = time.time_ns()
        pid = _fork(lambda: [_checkpointed_learn(folder, steps, every) for _ in itertools.count()])
        kills += _kill(pid, float(rng.uniform(0.05, 1.0) * learn_seconds))
        mid_write += any(f"-{pid}." in p.name for p in folder.iterdir() if p.name.endswith(".tmp"))
        # What this run wrote (the rest was checked after the run that wrote it).
        for checkpoint in (p for p in folder.glob("*.zip") if p.stat().st_mtime_ns >= forked):
            loaded = CoQL.load(checkpoint)
            name = checkpoint.name if checkpoint.name != "latest.zip" else f"ckpt_{loaded.num_timesteps}_steps.zip"
            _assert_matches(loaded, expected[name])
            checked += 1
    assert kills == N_LEARN_KILLS and checked > 0
    print(f"\ncheckpointed learn: {kills} kills survived, {mid_write} mid-write, {checked} checkpoints loaded equal")


# --- a dataset build that dies leaves no dataset ----------------------------------------------------------------


def _episodes(n_episodes: int, length: int = 40) -> list[EpisodeBuffer]:
    rng = np.random.default_rng(n_episodes)
    return [
        EpisodeBuffer(
            id=i,
            observations=rng.uniform(-1, 1, (length + 1, 2)).astype(np.float32),
            actions=rng.uniform(-1, 1, (length, 2)).astype(np.float32),
            rewards=rng.random(length),
            terminations=np.arange(length) == length - 1,
            truncations=np.zeros(length, bool),
        )
        for i in range(n_episodes)
    ]


DATASET_ID = "security/tiny-v0"


def _build_dataset(root: Path, n_episodes: int, replace: bool = False) -> None:
    """A Minari dataset built the crash-safe way: in a hidden staging root, renamed into place once whole."""
    env = GoodBadEnv()
    with atomic_directory(root / DATASET_ID, root=root, replace=replace) as staging:
        os.environ["MINARI_DATASETS_PATH"] = str(staging)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # Minari warns about every metadata field left out
                minari.create_dataset_from_buffers(
                    DATASET_ID, _episodes(n_episodes), observation_space=env.observation_space,
                    action_space=env.action_space, algorithm_name="test",
                )  # fmt: skip
        finally:
            os.environ["MINARI_DATASETS_PATH"] = str(root)


def _complete_episodes(root: Path) -> int | None:
    """How many episodes the stored dataset has (None: no dataset under the id); it must read whole."""
    if DATASET_ID not in minari.list_local_datasets():
        assert not (root / DATASET_ID).exists()
        return None
    dataset = minari.load_dataset(DATASET_ID)
    episodes = list(dataset.iterate_episodes())
    assert len(episodes) == dataset.total_episodes
    assert sum(len(episode.actions) for episode in episodes) == dataset.total_steps == 40 * len(episodes)
    return len(episodes)


@needs_fork
def test_a_dataset_build_killed_at_random_points_leaves_no_half_dataset(tmp_path, monkeypatch):
    root = tmp_path / "minari"
    root.mkdir()
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    started = time.perf_counter()
    _build_dataset(tmp_path / "timing", 6)
    build_seconds = time.perf_counter() - started
    rng = np.random.default_rng(2)
    kills, interrupted = 0, 0
    # A first build killed: there is no dataset under the id, or a whole one.
    for _ in range(N_BUILD_KILLS // 2):
        pid = _fork(lambda: (_build_dataset(root, 6, replace=True), time.sleep(60)))
        kills += _kill(pid, float(rng.uniform(0, 1.2) * build_seconds))
        assert _complete_episodes(root) in (None, 6)
        leftovers = interrupted_builds(root / DATASET_ID, root)
        assert all("stopped before it finished" in build.describe() for build in leftovers)
        interrupted += any(build.pid == pid for build in leftovers)
    # A rebuild killed: the previous whole dataset (3 episodes) stays until the new one (6) is whole.
    # Every other kill times its delay from the child's first build start (its staging folder), not from the fork:
    # a child starved on a loaded machine is still killed mid-build, so `interrupted` does not depend on the load.
    # The child rebuilds forever, so its staging folder always appears.
    _build_dataset(root, 3, replace=True)
    for index in range(N_BUILD_KILLS - N_BUILD_KILLS // 2):
        pid = _fork(lambda: [_build_dataset(root, 6, replace=True) for _ in itertools.count()])
        if index % 2:
            _wait_for_staging(pid, root)
        kills += _kill(pid, float(rng.uniform(0, 1.5) * build_seconds))
        assert _complete_episodes(root) in (3, 6)
        interrupted += any(build.pid == pid for build in interrupted_builds(root / DATASET_ID, root))
        _build_dataset(root, 3, replace=True)  # also clears what the killed build left
        assert interrupted_builds(root / DATASET_ID, root) == []
    assert kills == N_BUILD_KILLS and interrupted > 0, (kills, interrupted)
    assert [p.name for p in root.iterdir() if p.name.startswith(".")] == []
    print(f"\ndataset build: {kills} kills survived, {interrupted} of them mid-build, never a half dataset")


# --- the file helpers themselves --------------------------------------------------------------------------------


def test_a_failed_atomic_write_keeps_the_previous_file(tmp_path):
    path = tmp_path / "results.json"
    atomic_write_text(path, "previous")
    with pytest.raises(RuntimeError, match="interrupted"), atomic_write(path) as file:
        file.write("half")
        raise RuntimeError("interrupted")
    assert path.read_text() == "previous" and _leftover_temporaries(path) == []
    with open(tmp_path / "plain", "w"):
        pass
    assert path.stat().st_mode == (tmp_path / "plain").stat().st_mode  # the umask decides, as with open()


def test_a_rewritten_file_keeps_its_permissions_and_its_symlink(tmp_path):
    path = tmp_path / "model.zip"
    atomic_write_text(path, "first")
    path.chmod(0o600)
    link = tmp_path / "latest.zip"
    link.symlink_to(path)
    atomic_write_text(link, "second")
    assert link.is_symlink() and path.read_text() == "second" and path.stat().st_mode & 0o777 == 0o600


def test_a_replay_buffer_save_that_fails_keeps_the_previous_buffer(tmp_path, monkeypatch):
    model = make_model(IQL, GoodBadEnv(), make_good_bad_dataset(200), **TINY, learning_starts=2, buffer_size=50)
    model.learn(4, online=True)
    model.save_replay_buffer(tmp_path / "buffer")
    before = (tmp_path / "buffer.pkl").read_bytes()
    model.learn(3, online=True, reset_num_timesteps=False)

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr("stable_baselines3.common.save_util.pickle.dump", interrupted)
    with pytest.raises(KeyboardInterrupt):
        model.save_replay_buffer(tmp_path / "buffer")
    assert (tmp_path / "buffer.pkl").read_bytes() == before and _leftover_temporaries(tmp_path / "buffer.pkl") == []


def test_a_folder_build_that_raises_leaves_nothing_and_refuses_to_overwrite(tmp_path):
    target = tmp_path / "dataset"
    with pytest.raises(ValueError, match="bad episode"), atomic_directory(target) as staging:
        (staging / "part").write_text("half")
        raise ValueError("bad episode")
    assert not target.exists() and list(tmp_path.iterdir()) == []
    with atomic_directory(target) as staging:
        (staging / "whole").write_text("whole")
    assert sorted(p.name for p in target.iterdir()) == ["whole"]  # the marker is not kept
    with pytest.raises(FileExistsError, match="replace=True"), atomic_directory(target):
        pass
    assert not (target / BUILD_MARKER).exists()


def _rebuild_killed_at_the_swap(target: Path, *, swap: bool, kill_after: bool) -> None:
    """In a forked child, rebuild ``target`` (old -> new) and SIGKILL the child at the instant of the swap: just
    before or just after the atomic exchange (``swap``), or between the two renames of the fallback."""

    def rebuild() -> None:
        real_exchange, real_replace = files._exchange, os.replace

        def exchange(first, second):
            if not swap:
                return False
            if not kill_after:
                os.kill(os.getpid(), signal.SIGKILL)
            assert real_exchange(first, second), "this filesystem has no atomic exchange"
            os.kill(os.getpid(), signal.SIGKILL)

        def replace(source, destination):
            if Path(destination) == target:  # the old one is aside, the new one not yet in
                os.kill(os.getpid(), signal.SIGKILL)
            real_replace(source, destination)

        files._exchange, os.replace = exchange, replace
        with atomic_directory(target, replace=True) as staging:
            (staging / "version").write_text("new")

    _, status = os.waitpid(_fork(rebuild), 0)
    assert os.WIFSIGNALED(status) and os.WTERMSIG(status) == signal.SIGKILL, "the rebuild never reached the swap"


@needs_fork
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="renameat2 exchange is Linux's")
@pytest.mark.parametrize("kill_after", [False, True], ids=["killed before the swap", "killed after the swap"])
def test_a_rebuild_killed_at_the_swap_always_leaves_a_whole_folder(tmp_path, kill_after):
    (tmp_path / "a").mkdir(), (tmp_path / "b").mkdir()
    if not files._exchange(tmp_path / "a", tmp_path / "b"):
        pytest.skip("this filesystem has no atomic exchange: atomic_directory falls back to two renames")
    (tmp_path / "a").rmdir(), (tmp_path / "b").rmdir()
    target = tmp_path / "dataset"
    with atomic_directory(target) as staging:
        (staging / "version").write_text("old")
    _rebuild_killed_at_the_swap(target, swap=True, kill_after=kill_after)
    assert (target / "version").read_text() == ("new" if kill_after else "old")
    assert sorted(p.name for p in target.iterdir()) == ["version"]
    remove_interrupted_builds(target)
    assert [p.name for p in tmp_path.iterdir()] == ["dataset"]  # the swapped-out old version is cleared


@needs_fork
def test_a_rebuild_killed_between_the_fallback_renames_gets_the_old_folder_back(tmp_path):
    target = tmp_path / "dataset"
    with atomic_directory(target) as staging:
        (staging / "version").write_text("old")
    _rebuild_killed_at_the_swap(target, swap=False, kill_after=False)
    assert not target.exists()  # the window the atomic exchange closes
    remove_interrupted_builds(target)
    assert (target / "version").read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["dataset"]


@needs_fork
def test_temporaries_of_a_killed_writer_are_removed_only_when_it_is_dead(tmp_path):
    path = tmp_path / "model.zip"
    read, write = os.pipe()

    def write_slowly():
        with atomic_write(path, "wb") as file:
            file.write(b"partial")
            file.flush()
            os.write(write, b"x")
            time.sleep(60)

    pid = _fork(write_slowly)
    os.read(read, 1)
    assert remove_stale_temporaries(path) == [] and len(_leftover_temporaries(path)) == 1  # alive: kept
    assert _kill(pid, 0)
    assert not path.exists()
    assert len(remove_stale_temporaries(path)) == 1 and _leftover_temporaries(path) == []


# --- the builders themselves, killed: no dataset under the id, and the next load says what happened -------------


def _staging_of(pid: int, root: Path) -> Path | None:
    """The staging folder that process ``pid`` builds in (hidden, in the Minari root), once it has one."""
    return next((p for p in root.glob(".*.partial") if f"-{pid}." in p.name), None)


def _wait_for_staging(pid: int, root: Path, recording: bool = False) -> Path:
    """
    Wait until process ``pid`` has begun its build (its staging folder exists in the Minari root) and, with
    ``recording``, until its DataCollector records (its temporary episode storage, tmpXXXX, is in that folder).
    """
    deadline = time.monotonic() + 60
    while (staging := _staging_of(pid, root)) is None or (recording and not any(staging.glob("tmp*"))):
        assert time.monotonic() < deadline, "the build never started" + (" recording" if recording else "")
        time.sleep(0.005)
    return staging


def _kill_mid_collection(work, root: Path) -> int:
    """Fork ``work`` (a bandit build far too long to finish), SIGKILL it while its DataCollector is recording."""
    pid = _fork(work)
    _wait_for_staging(pid, root, recording=True)
    assert _kill(pid, 0.3), "the build finished before the kill: the test would show nothing"
    return pid


def _hidden_entries(root: Path) -> list[str]:
    return sorted(p.name for p in root.rglob(".*") if p.name != ".sb3_coql_build.lock")


def _bandit_actions(dataset: minari.MinariDataset) -> np.ndarray:
    return np.concatenate([episode.actions for episode in dataset.iterate_episodes()])


@needs_fork
def test_a_dataset_builder_killed_mid_build_leaves_no_dataset_and_the_next_load_says_so(tmp_path, monkeypatch):
    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    root.mkdir()
    # The registered builder, at a tenth of its size (the default 1000 one-step episodes take seconds).
    n_episodes = 100
    monkeypatch.setitem(dataset_registry._BUILDERS, BANDIT_GAUSSIAN, lambda: build_bandit_dataset(n_episodes))
    # A first build killed: nothing loads under the id, and nothing of it is listed among the datasets (Minari's
    # collector would otherwise leave its tmpXXXX folder there, listed as a misconfigured dataset).
    pid = _kill_mid_collection(lambda: build_bandit_dataset(n_episodes=10**6), root)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert minari.list_local_datasets() == {}
    assert not get_dataset_path(BANDIT_GAUSSIAN).exists()
    with pytest.raises(FileNotFoundError):
        minari.load_dataset(BANDIT_GAUSSIAN)
    assert [build.pid for build in interrupted_dataset_builds(BANDIT_GAUSSIAN)] == [pid]
    # The next load builds it (the id is buildable), after saying what the dead build left.
    with pytest.warns(UserWarning, match=rf"process {pid} .*stopped before it finished.*Building 'bandit/gaussian-v0'"):
        data = load_offline_data(BANDIT_GAUSSIAN)
    assert len(data.rewards) == n_episodes
    assert interrupted_dataset_builds(BANDIT_GAUSSIAN) == [] and _hidden_entries(root) == []
    stored = _bandit_actions(minari.load_dataset(BANDIT_GAUSSIAN))

    # A rebuild killed: the dataset already there stays, array for array, until a build finishes.
    pid = _kill_mid_collection(lambda: build_bandit_dataset(n_episodes=10**6, seed=1), root)
    np.testing.assert_array_equal(_bandit_actions(minari.load_dataset(BANDIT_GAUSSIAN)), stored)
    np.testing.assert_array_equal(load_offline_data(BANDIT_GAUSSIAN).actions, stored)  # stored: no build, no warning
    with pytest.warns(UserWarning, match=rf"process {pid} .*stopped before it finished"):
        rebuilt = build_bandit_dataset(n_episodes=20, seed=1)
    assert rebuilt.total_episodes == 20 and minari.load_dataset(BANDIT_GAUSSIAN).total_episodes == 20
    assert _hidden_entries(root) == []


@needs_fork
def test_loading_an_id_whose_build_died_says_what_it_found_and_what_to_run(tmp_path, monkeypatch):
    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    root.mkdir()
    read, write = os.pipe()

    def die_mid_build(dataset_id: str):
        with staged_dataset_build(dataset_id):
            os.write(write, b"x")
            time.sleep(60)

    # Two builds whose staging folders share a name pattern (the id's last part), both running before both die (a
    # build removes the dead leftovers of its name, not a live build's).
    pids = {}
    for dataset_id in ("sb3coql/hopper/medium-v0", "sb3coql/walker2d/medium-v0"):
        pids[dataset_id] = _fork(lambda dataset_id=dataset_id: die_mid_build(dataset_id))
        os.read(read, 1)
    assert all(_kill(pid, 0) for pid in pids.values())
    with pytest.raises(DatasetError) as missing:
        load_offline_data("sb3coql/hopper/medium-v0")
    message = str(missing.value)
    assert "'sb3coql/hopper/medium-v0' is not stored locally: a build of " in message
    assert f"by process {pids['sb3coql/hopper/medium-v0']} " in message
    assert "stopped before it finished, leaving only the partial folder" in message
    assert "run `python -m sb3_coql.datasets build --env <EnvId> --expert-policy <policy.zip>` with the same" in message
    assert "removes the partial folder" in message
    # The other env's dead build of a dataset with the same last name is not this one's.
    assert f"by process {pids['sb3coql/walker2d/medium-v0']} " not in message
    # Without a partial folder, the usual message.
    with pytest.raises(DatasetError, match=r"'sb3coql/ant/medium-v0' is neither stored locally nor buildable"):
        load_offline_data("sb3coql/ant/medium-v0")


def _temporaries_of(pid: int, folder: Path) -> list[Path]:
    return [p for p in folder.iterdir() if f"-{pid}." in p.name and p.name.endswith(".tmp")]


@needs_fork
def test_a_benchmark_killed_while_writing_its_report_keeps_the_previous_report_whole(tmp_path):
    results_io = load_benchmark("results_io")
    output = tmp_path / "report"
    # Large enough that a write takes a while, so that kills land mid-write.
    rows = [{"seed": i, "returns": np.random.default_rng(i).random(64).tolist()} for i in range(2000)]
    results_io.write_report({"version": 0, "results": rows}, output, ["| version |", "| 0 |"], echo=False)
    started = time.perf_counter()
    results_io.write_report({"version": 0, "results": rows}, tmp_path / "timing", "timing", echo=False)
    write_seconds = time.perf_counter() - started
    rng = np.random.default_rng(3)
    last, mid_write = 0, 0
    for attempt in range(10):

        def write_forever(first=last + 1):
            for version in itertools.count(first):
                results_io.write_report({"version": version, "results": rows}, output, f"| {version} |", echo=False)

        pid = _fork(write_forever)
        if attempt % 2:  # at a random point, mostly while json.dumps runs
            delay = float(rng.uniform(0, 3 * write_seconds))
        else:  # as soon as the child's temporary file appears: inside the write itself
            deadline = time.monotonic() + 30
            while not _temporaries_of(pid, tmp_path):
                assert time.monotonic() < deadline, "the writer never wrote"
            delay = 0.0
        assert _kill(pid, delay)
        mid_write += bool(_temporaries_of(pid, tmp_path))
        report = json.loads(output.with_suffix(".json").read_text())  # never half a JSON
        assert report["version"] >= last and report["results"] == rows
        last = report["version"]
        assert output.with_suffix(".md").read_text().endswith("\n")
    assert mid_write > 0, "no kill landed during a write: the test would not show anything"


def test_a_dead_build_of_one_target_is_not_taken_for_a_build_of_another_of_the_same_name(tmp_path):
    """hopper/medium-v0 and walker2d/medium-v0 stage side by side under one root: each build sees only its own."""
    import subprocess

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead_pid = int(dead.stdout)
    hopper, walker = tmp_path / "sb3coql" / "hopper" / "medium-v0", tmp_path / "sb3coql" / "walker2d" / "medium-v0"
    partial = tmp_path / f".medium-v0.{files._host()}-{dead_pid}.0123abcd.partial"
    partial.mkdir()
    (partial / files.BUILD_MARKER).write_text(json.dumps({"target": str(hopper), "started": 1.0}))
    assert [build.partial for build in files.interrupted_builds(hopper, tmp_path)] == [partial]
    assert files.interrupted_builds(walker, tmp_path) == []
    with files.atomic_directory(walker, root=tmp_path) as staging:
        (staging / "sb3coql" / "walker2d" / "medium-v0").mkdir(parents=True)
    assert walker.is_dir() and partial.is_dir(), "building walker2d must leave hopper's evidence for its own message"


if __name__ == "__main__":  # pragma: no cover
    sys.exit(pytest.main([__file__, "-q", "-s"]))

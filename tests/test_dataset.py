"""Reward-free collection (real cartpole at 32 px) and the dataset reader (synthetic datasets)."""

import hashlib
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import textwrap
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sb3_vpcpm.cli.pretraining import collect_command
from sb3_vpcpm.envs import make_dmc_env
from sb3_vpcpm.pretraining import (
    DatasetError,
    collect_dataset,
    dataset_fingerprint,
    load_dataset,
    load_datasets,
    write_dataset,
)
from sb3_vpcpm.pretraining.collect import default_transitions
from sb3_vpcpm.pretraining.dataset import MANIFEST_NAME, encode_episode, episode_filename

# cartpole's action repeat 8 gives 125-step episodes: 300 = 125 + 125 + a cut episode of 50.
TINY = dict(image_size=32, render_profile="fast", progress=False)
TRANSITIONS = 300
LENGTHS = [125, 125, 50]


def folder_bytes(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    return collect_dataset("cartpole", "swingup", tmp_path_factory.mktemp("ref") / "data",
                           transitions=TRANSITIONS, seed=0, **TINY)


# ---------------------------------------------------------------------------------------------- collection
def test_collection_files_and_manifest(reference):
    manifest = json.loads((reference / MANIFEST_NAME).read_text())
    assert sorted(p.name for p in reference.iterdir()) == [*(episode_filename(i) for i in range(3)), MANIFEST_NAME]
    assert manifest["format"] == "sb3_vpcpm-dataset" and manifest["format_version"] == 1
    assert manifest["task"] == "cartpole-swingup" and manifest["domain"] == "cartpole"
    assert manifest["policy"] == "uniform_random" and manifest["status"] == "complete"
    assert manifest["transitions"] == TRANSITIONS and manifest["seed"] == 0
    assert manifest["frame_stack"] == 3
    assert manifest["pixel_spec"] == dict(domain="cartpole", task="swingup", image_size=32, frame_stack=3,
                                          action_repeat=8, camera_id=0, render_profile="fast")
    episodes = manifest["episodes"]
    assert [e["length"] for e in episodes] == LENGTHS
    assert [e["seed"] for e in episodes] == [0, 1, 2]
    assert [e["complete"] for e in episodes] == [True, True, False]
    for entry in episodes:
        data = (reference / entry["file"]).read_bytes()
        assert hashlib.sha256(data).hexdigest() == entry["sha256"]
        with np.load(io.BytesIO(data), allow_pickle=False) as npz:
            t = entry["length"]
            assert npz["frames"].shape == (t + 1, 3, 32, 32) and npz["frames"].dtype == np.uint8
            assert npz["actions"].shape == (t, 1) and npz["actions"].dtype == np.float32
            assert npz["rewards"].shape == (t,) and npz["rewards"].dtype == np.float32
            assert npz["states"].shape == (t + 1, 5) and npz["states"].dtype == np.float32
            assert np.all(np.abs(npz["actions"]) <= 1)
            assert len(np.unique(npz["frames"].reshape(t + 1, -1), axis=0)) > t // 2  # the cart moves


def test_episode_replays_from_its_seed(reference):
    """Episode i is env.reset(seed=seed+i) driven by default_rng(seed+i): replay episode 1 by hand."""
    with np.load(reference / episode_filename(1), allow_pickle=False) as npz:
        frames, actions, rewards, states = npz["frames"], npz["actions"], npz["rewards"], npz["states"]
    env = make_dmc_env("cartpole", "swingup", image_size=32, render_profile="fast", frame_stack=1)
    obs, info = env.reset(seed=1)
    rng = np.random.default_rng(1)
    np.testing.assert_array_equal(obs, frames[0])
    np.testing.assert_array_equal(info["state"], states[0])
    for t in range(3):
        action = rng.uniform(-1, 1, size=1).astype(np.float32)
        np.testing.assert_array_equal(action, actions[t])
        obs, reward, *_, info = env.step(action)
        np.testing.assert_array_equal(obs, frames[t + 1])
        np.testing.assert_array_equal(info["state"], states[t + 1])
        assert np.float32(reward) == rewards[t]
    env.close()


def test_same_seed_is_byte_identical_with_one_or_two_workers(reference, tmp_path):
    again = collect_dataset("cartpole", "swingup", tmp_path / "w1", transitions=TRANSITIONS, seed=0, **TINY)
    assert folder_bytes(again) == folder_bytes(reference)
    parallel = collect_dataset("cartpole", "swingup", tmp_path / "w2", transitions=TRANSITIONS, seed=0,
                               workers=2, **TINY)
    assert folder_bytes(parallel) == folder_bytes(reference)


def test_base_seed_shifts_episodes(reference, tmp_path):
    shifted = collect_dataset("cartpole", "swingup", tmp_path / "s1", transitions=125, seed=1, **TINY)
    assert (shifted / episode_filename(0)).read_bytes() == (reference / episode_filename(1)).read_bytes()
    assert (shifted / MANIFEST_NAME).read_bytes() != (reference / MANIFEST_NAME).read_bytes()


def test_resume_extends_repairs_and_ignores_temp_files(reference, tmp_path):
    out = collect_dataset("cartpole", "swingup", tmp_path / "data", transitions=130, seed=0, **TINY)
    assert [e["length"] for e in json.loads((out / MANIFEST_NAME).read_text())["episodes"]] == [125, 5]
    damaged = bytearray((out / episode_filename(0)).read_bytes())
    damaged[len(damaged) // 2] ^= 0xFF
    (out / episode_filename(0)).write_bytes(bytes(damaged))
    (out / f".{episode_filename(2)}.x1y2.tmp").write_bytes(b"half an episode")  # a killed write
    (out / episode_filename(2)).write_bytes(b"written but never recorded in the manifest")
    collect_dataset("cartpole", "swingup", out, transitions=TRANSITIONS, seed=0, resume=True, **TINY)
    assert folder_bytes(out) == folder_bytes(reference)
    assert load_dataset(out).num_transitions == TRANSITIONS


def test_resume_after_kill(reference, tmp_path):
    out = tmp_path / "data"
    script = textwrap.dedent(f"""
        from sb3_vpcpm.pretraining import collect_dataset
        if __name__ == "__main__":
            collect_dataset("cartpole", "swingup", {str(out)!r}, transitions={TRANSITIONS}, seed=0,
                            image_size=32, render_profile="fast", progress=False)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], env={**os.environ, "MUJOCO_GL": "egl"})
    deadline = time.monotonic() + 60
    try:
        while proc.poll() is None and time.monotonic() < deadline:
            try:
                if json.loads((out / MANIFEST_NAME).read_text())["episodes"]:
                    break
            except (FileNotFoundError, ValueError):
                pass
            time.sleep(0.005)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait()
    if proc.returncode != -signal.SIGKILL:
        pytest.skip(f"the collection ended (rc {proc.returncode}) before it could be killed")
    with pytest.raises(DatasetError, match="did not finish"):
        load_dataset(out)
    collect_dataset("cartpole", "swingup", out, transitions=TRANSITIONS, seed=0, resume=True, **TINY)
    assert folder_bytes(out) == folder_bytes(reference)


def test_existing_out_needs_resume(reference, tmp_path):
    before = folder_bytes(reference)
    with pytest.raises(FileExistsError, match="pass --resume to continue or choose another --out"):
        collect_dataset("cartpole", "swingup", reference, transitions=TRANSITIONS, seed=0, **TINY)
    other = tmp_path / "notes"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="--resume"):
        collect_dataset("cartpole", "swingup", other, transitions=10, **TINY)
    with pytest.raises(DatasetError, match="not a dataset folder"):
        collect_dataset("cartpole", "swingup", other, transitions=10, resume=True, **TINY)
    with pytest.raises(FileNotFoundError, match=r"no collection at .*typo to continue; check --out"):
        collect_dataset("cartpole", "swingup", tmp_path / "typo", transitions=10, resume=True, **TINY)
    assert not (tmp_path / "typo").exists()
    assert (other / "notes.txt").read_text() == "mine"
    assert folder_bytes(reference) == before


@pytest.mark.parametrize(
    ("options", "match"),
    [(dict(seed=1), "seed"), (dict(image_size=40), "image_size"), (dict(transitions=200), "200 transitions")],
)
def test_resume_refuses_other_options(reference, tmp_path, options, match):
    out = tmp_path / "data"
    shutil.copytree(reference, out)
    kwargs = {**TINY, "transitions": TRANSITIONS, "seed": 0, **options}
    with pytest.raises(DatasetError, match=match):
        collect_dataset("cartpole", "swingup", out, resume=True, **kwargs)
    assert folder_bytes(out) == folder_bytes(reference)


def test_resume_of_a_complete_dataset_changes_nothing(reference, tmp_path):
    out = tmp_path / "data"
    shutil.copytree(reference, out)
    collect_dataset("cartpole", "swingup", out, transitions=TRANSITIONS, seed=0, resume=True, **TINY)
    assert folder_bytes(out) == folder_bytes(reference)


def test_cli(tmp_path):
    runner = CliRunner()
    result = runner.invoke(collect_command, ["--task", "cartpole-swingupp", "--out", str(tmp_path / "x")])
    assert result.exit_code == 2 and "Valid tasks" in result.output and "cartpole-swingup" in result.output
    args = ["--task", "cartpole-balance", "--transitions", "25", "--out", str(tmp_path / "d"), "--image-size",
            "32", "--render-profile", "fast", "--action-repeat", "50", "--seed", "3"]
    result = runner.invoke(collect_command, args)
    assert result.exit_code == 0, result.output
    dataset = load_dataset(tmp_path / "d")
    assert dataset.num_transitions == 25 and list(dataset.episode_lengths) == [20, 5]
    assert dataset.pixel_spec["action_repeat"] == 50 and dataset.manifest["seed"] == 3
    result = runner.invoke(collect_command, args)
    assert result.exit_code == 1 and "pass --resume" in result.output
    assert runner.invoke(collect_command, [*args, "--resume"]).exit_code == 0


def test_default_transitions():
    assert default_transitions("cartpole") == 25_000
    assert default_transitions("cheetah") == default_transitions("walker") == 50_000


def test_loaded_reference_matches_files(reference):
    dataset = load_dataset(reference)
    assert dataset.num_transitions == TRANSITIONS and dataset.num_episodes == 3
    assert dataset.frames.shape == (TRANSITIONS + 3, 3, 32, 32) and dataset.frames.flags.c_contiguous
    assert (dataset.frame_stack, dataset.image_size, dataset.action_dim, dataset.state_dim) == (3, 32, 1, 5)
    assert dataset.fingerprint == hashlib.sha256((reference / MANIFEST_NAME).read_bytes()).hexdigest()
    assert dataset_fingerprint(reference) == dataset_fingerprint(reference / MANIFEST_NAME) == dataset.fingerprint
    with pytest.raises(DatasetError, match="not a dataset"):
        dataset_fingerprint(reference / "episode_000000.npz")
    with np.load(reference / episode_filename(2), allow_pickle=False) as npz:
        np.testing.assert_array_equal(dataset.frames[-51:], npz["frames"])
        np.testing.assert_array_equal(dataset.actions[-50:], npz["actions"])
    # The first observation of an episode is its reset frame repeated, as the env's reset fill does.
    obs, action, next_obs = dataset.get(np.array([125]))
    first = dataset.frames[126]
    np.testing.assert_array_equal(obs[0], np.concatenate([first] * 3))
    np.testing.assert_array_equal(next_obs[0], np.concatenate([first, first, dataset.frames[127]]))


# ---------------------------------------------------------------------------------------------- synthetic
SPEC = dict(domain="cartpole", task="swingup", image_size=4, frame_stack=3, action_repeat=8, camera_id=0,
            render_profile="fast")


def synthetic_episodes(lengths, rng, action_dim=2, image_size=4):
    return [dict(frames=rng.integers(0, 256, (t + 1, 3, image_size, image_size), dtype=np.uint8),
                 actions=rng.uniform(-1, 1, (t, action_dim)).astype(np.float32),
                 rewards=rng.normal(size=t).astype(np.float32),
                 states=rng.normal(size=(t + 1, 3)).astype(np.float32)) for t in lengths]


def expected_stack(frames, t, k):
    return np.concatenate([frames[max(t - k + 1 + i, 0)] for i in range(k)])


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(lengths=st.lists(st.integers(1, 9), min_size=1, max_size=6), frame_stack=st.integers(1, 4),
       seed=st.integers(0, 2**31))
def test_samples_never_cross_episodes(lengths, frame_stack, seed):
    rng = np.random.default_rng(seed)
    episodes = synthetic_episodes(lengths, rng)
    with tempfile.TemporaryDirectory() as tmp:
        dataset = load_dataset(write_dataset(Path(tmp) / "d", episodes, {**SPEC, "frame_stack": frame_stack}))
    starts = np.cumsum([0, *lengths])
    indices = dataset.sample_indices(64, rng)
    obs, actions, next_obs = dataset.get(indices)
    assert obs.shape == next_obs.shape == (64, 3 * frame_stack, 4, 4) and obs.dtype == np.uint8
    for b, j in enumerate(indices):
        e = int(np.searchsorted(starts, j, side="right") - 1)
        t = int(j - starts[e])
        ep = episodes[e]
        np.testing.assert_array_equal(obs[b], expected_stack(ep["frames"], t, frame_stack))
        np.testing.assert_array_equal(next_obs[b], expected_stack(ep["frames"], t + 1, frame_stack))
        np.testing.assert_array_equal(actions[b], ep["actions"][t])
    # A different stack size at sampling time, and the probe's view of every frame.
    obs2, _, _ = dataset.sample(8, np.random.default_rng(seed), frame_stack=2)
    assert obs2.shape == (8, 6, 4, 4)
    seen = 0
    for obs, states, frames in dataset.iter_observations(batch_size=5):
        for o, s, f in zip(obs, states, frames):
            e = int(dataset.frame_episode[f])
            t = int(f - dataset.episode_frame_offsets[e])
            np.testing.assert_array_equal(o, expected_stack(episodes[e]["frames"], t, frame_stack))
            np.testing.assert_array_equal(s, episodes[e]["states"][t])
            seen += 1
    assert seen == sum(lengths) + len(lengths)


def test_sample_is_reproducible_from_the_generator(tmp_path):
    dataset = load_dataset(write_dataset(tmp_path / "d", synthetic_episodes([5, 7], np.random.default_rng(0)),
                                         SPEC))
    a = dataset.sample(16, np.random.default_rng(3))
    b = dataset.sample(16, np.random.default_rng(3))
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    held_out = dataset.episode_frame_indices([1])
    np.testing.assert_array_equal(held_out, np.arange(6, 14))


def test_episode_bytes_do_not_depend_on_the_clock(monkeypatch):
    arrays = synthetic_episodes([3], np.random.default_rng(0))[0]
    first = encode_episode(arrays)
    # Older numpy's savez stamps the current time into the zip; encode_episode must not.
    monkeypatch.setattr(time, "time", lambda: 2_000_000_000.0)
    monkeypatch.setattr(time, "localtime", lambda *_: time.gmtime(2_000_000_000.0))
    assert encode_episode(arrays) == first
    with np.load(io.BytesIO(first), allow_pickle=False) as npz:
        for name, array in arrays.items():
            np.testing.assert_array_equal(npz[name], array)


# ---------------------------------------------------------------------------------------------- load errors
def _manifest(folder):
    return json.loads((folder / MANIFEST_NAME).read_text())


def _set_manifest(folder, manifest):
    (folder / MANIFEST_NAME).write_text(json.dumps(manifest))


def _replace_episode(folder, arrays, update_sha=True):
    data = encode_episode(arrays)
    (folder / episode_filename(1)).write_bytes(data)
    if update_sha:
        m = _manifest(folder)
        m["episodes"][1]["sha256"] = hashlib.sha256(data).hexdigest()
        _set_manifest(folder, m)


def _corrupt(folder):
    (folder / episode_filename(1)).write_bytes(b"PK\x03\x04 not really a zip")
    m = _manifest(folder)
    m["episodes"][1]["sha256"] = hashlib.sha256(b"PK\x03\x04 not really a zip").hexdigest()
    _set_manifest(folder, m)


def _truncate(folder):
    data = (folder / episode_filename(1)).read_bytes()
    (folder / episode_filename(1)).write_bytes(data[: len(data) // 2])


def _other_action_dim(folder):
    _replace_episode(folder, synthetic_episodes([4], np.random.default_rng(1), action_dim=3)[0])


def _other_image_size(folder):
    _replace_episode(folder, synthetic_episodes([4], np.random.default_rng(1), image_size=5)[0])


def _float_frames(folder):
    arrays = synthetic_episodes([4], np.random.default_rng(1))[0]
    _replace_episode(folder, {**arrays, "frames": arrays["frames"].astype(np.float32)})


def _spec_image_size(folder):
    m = _manifest(folder)
    m["pixel_spec"]["image_size"] = 8
    _set_manifest(folder, m)


def _wrong_length(folder):
    m = _manifest(folder)
    m["episodes"][1]["length"] = 5
    m["transitions"] = 8
    _set_manifest(folder, m)


def _unfinished(folder):
    m = _manifest(folder)
    m["status"] = "collecting"
    _set_manifest(folder, m)


def _short(folder):
    m = _manifest(folder)
    m["transitions"] = 100
    _set_manifest(folder, m)


def _empty(folder):
    m = _manifest(folder)
    m["episodes"], m["transitions"] = [], 0
    _set_manifest(folder, m)


@pytest.mark.parametrize(
    ("damage", "match"),
    [
        (lambda f: (f / MANIFEST_NAME).unlink(), "No manifest.json"),
        (lambda f: (f / MANIFEST_NAME).write_text("{not json"), "not valid JSON"),
        (_empty, "empty"),
        (lambda f: (f / episode_filename(1)).unlink(), "episode_000001.npz is missing"),
        (_corrupt, "episode_000001.npz is corrupt"),
        (_truncate, "episode_000001.npz does not match the sha256"),
        (lambda f: _replace_episode(f, synthetic_episodes([4], np.random.default_rng(1))[0], update_sha=False),
         "episode_000001.npz does not match the sha256"),
        (_other_action_dim, "episode_000001.npz: actions have 3 columns"),
        (_other_image_size, "episode_000001.npz: frames have shape"),
        (_float_frames, "episode_000001.npz: frames are float32"),
        (_spec_image_size, r"episode_000000\.npz: frames have shape .*image_size 8"),
        (_wrong_length, r"episode_000001\.npz: frames have shape .*length 5 implies 6 rows"),
        (_unfinished, "did not finish.*--resume"),
        (_short, "100 were requested"),
    ],
)
def test_load_errors(tmp_path, damage, match):
    folder = write_dataset(tmp_path / "d", synthetic_episodes([3, 4], np.random.default_rng(0)), SPEC)
    load_dataset(folder)
    damage(folder)
    with pytest.raises(DatasetError, match=match):
        load_dataset(folder)


def test_load_errors_without_verify(tmp_path):
    folder = write_dataset(tmp_path / "d", synthetic_episodes([3, 4], np.random.default_rng(0)), SPEC)
    _truncate(folder)
    with pytest.raises(DatasetError, match=r"episode_000001\.npz is corrupt"):
        load_dataset(folder, verify=False)
    with pytest.raises(DatasetError, match="not a dataset"):
        load_dataset(tmp_path / "nowhere")


def test_write_dataset_refuses_a_used_folder(tmp_path):
    folder = write_dataset(tmp_path / "d", synthetic_episodes([2], np.random.default_rng(0)), SPEC)
    before = folder_bytes(folder)
    with pytest.raises(FileExistsError):
        write_dataset(folder, synthetic_episodes([3], np.random.default_rng(1)), SPEC)
    assert folder_bytes(folder) == before


def test_load_datasets(tmp_path):
    rng = np.random.default_rng(0)
    a = write_dataset(tmp_path / "a", synthetic_episodes([3], rng, action_dim=1), SPEC)
    b = write_dataset(tmp_path / "b", synthetic_episodes([4, 2], rng, action_dim=6),
                      {**SPEC, "domain": "cheetah", "task": "run"})
    datasets = load_datasets([a, b])
    assert [d.manifest["task"] for d in datasets] == ["cartpole-swingup", "cheetah-run"]
    assert [d.action_dim for d in datasets] == [1, 6]
    c = write_dataset(tmp_path / "c", synthetic_episodes([3], rng, image_size=5), {**SPEC, "image_size": 5})
    with pytest.raises(DatasetError, match="same --image-size"):
        load_datasets([a, c])


def test_episode_files_are_plain_zip(reference):
    with zipfile.ZipFile(reference / episode_filename(0)) as zf:
        assert sorted(zf.namelist()) == ["actions.npy", "frames.npy", "rewards.npy", "states.npy"]
        assert all(info.compress_type == zipfile.ZIP_DEFLATED for info in zf.infolist())

"""Hub specs, downloads and pushes, with the real huggingface_hub client against a loopback fake hub."""

from __future__ import annotations

import hashlib
import logging
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch as th
from click.testing import CliRunner
from huggingface_hub import ModelCard, constants
from huggingface_hub.utils import close_session

from sb3_vpcpm import hub as sb3_hub
from sb3_vpcpm.artifacts import CONFIG_NAME, MODEL_CARD_NAME, WEIGHTS_NAME, save_encoder
from sb3_vpcpm.cards import BASE_TAGS, card_text
from sb3_vpcpm.cli.hub import download_command, push_command
from sb3_vpcpm.encoder import PixelEncoder
from sb3_vpcpm.errors import VPCPMError
from sb3_vpcpm.hub import (
    ARTIFACT_FILES,
    download_encoder,
    load_encoder,
    parse_hub_spec,
    push_encoder,
    resolve,
)
from sb3_vpcpm.torch_layers import vpcpm_policy_kwargs

try:
    from hub_server import FakeHub
except ImportError:  # tests/ imported as a package
    from tests.hub_server import FakeHub

REPO = "org/enc"
PIXEL_SPEC = {"domain": "cartpole", "task": "swingup", "image_size": 40, "frame_stack": 3, "action_repeat": 8,
              "camera_id": 0, "render_profile": "fast"}


def make_artifact(folder: Path, seed: int = 0, **config) -> Path:
    th.manual_seed(seed)
    encoder = PixelEncoder((9, 40, 40), features_dim=8, n_filters=4, n_layers=2)
    base = {"pixel_spec": PIXEL_SPEC, "objective": "vpcpm", "iterations": 10, "device": "cpu", "precision": "fp32",
            "dataset": {"transitions": 250, "episodes": 2}}
    return save_encoder(encoder, folder, {**base, **config})


def files_of(folder: Path) -> dict[str, bytes]:
    return {path.name: path.read_bytes() for path in sorted(folder.iterdir())}


def same_weights(a: th.nn.Module, b: th.nn.Module) -> bool:
    return all(th.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))


@pytest.fixture
def hub(tmp_path, monkeypatch):
    server = FakeHub().start()
    home = tmp_path / "hf-home"
    for name in ("HF_HUB_CACHE", "HUGGINGFACE_HUB_CACHE", "HF_TOKEN", "HUGGING_FACE_HUB_TOKEN", "HF_HUB_OFFLINE",
                 "TRANSFORMERS_OFFLINE"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("HF_ENDPOINT", server.url)
    monkeypatch.setenv("HF_HOME", str(home))
    # huggingface_hub reads its environment once, when imported: mirror the settings into its constants.
    for name, value in {
        "ENDPOINT": server.url,
        "HUGGINGFACE_CO_URL_TEMPLATE": server.url + "/{repo_id}/resolve/{revision}/{filename}",
        "HF_HOME": str(home),
        "HF_HUB_CACHE": str(home / "hub"),
        "HF_TOKEN_PATH": str(home / "token"),
        "HF_STORED_TOKENS_PATH": str(home / "stored_tokens"),
        "AGENT_HARNESSES_PATH": str(home / "agent_harnesses.json"),
        "HF_HUB_OFFLINE": False,
        "HF_HUB_ETAG_TIMEOUT": 3,
        "HF_HUB_DOWNLOAD_TIMEOUT": 3,
    }.items():
        monkeypatch.setattr(constants, name, value)
    close_session()  # no pooled connection to a previous test's server
    yield server
    close_session()
    server.stop()


@pytest.fixture
def published(hub, tmp_path):
    """Two commits on main (the branch moved to the second), tag v1 on the first."""
    first, second = make_artifact(tmp_path / "first", seed=0), make_artifact(tmp_path / "second", seed=1)
    (first / MODEL_CARD_NAME).write_text("# first\n")
    c1 = hub.add_commit(REPO, files_of(first), tags=("v1",))
    c2 = hub.add_commit(REPO, files_of(second))
    return SimpleNamespace(hub=hub, first=first, second=second, c1=c1, c2=c2)


def snapshot_dir(commit: str, repo: str = REPO) -> Path:
    return Path(constants.HF_HUB_CACHE) / f"models--{repo.replace('/', '--')}" / "snapshots" / commit


# --- specs --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("spec", "expected"),
    [
        ("hub:org/enc@" + "a" * 40, ("org/enc", "a" * 40)),
        ("hub:org/enc@main", ("org/enc", "main")),
        ("hub:org/enc@refs/pr/1", ("org/enc", "refs/pr/1")),
        ("hub:my-org/enc.v2_b", ("my-org/enc.v2_b", None)),
    ],
)
def test_parse_hub_spec(spec, expected):
    assert parse_hub_spec(spec) == expected


@pytest.mark.parametrize(
    "spec",
    ["org/enc@main", "hub:", "hub:enc", "hub:org/", "hub:/enc", "hub:a/b/c", "hub:org/enc@", "hub:org/e nc@main",
     "hub:org/enc@ma in", "hub:org/--enc", "hub:org/enc..x@main"],
)
def test_parse_hub_spec_rejects(spec):
    with pytest.raises(VPCPMError, match=r"hub:ORG/NAME@REVISION|hub spec"):
        parse_hub_spec(spec)


# --- downloads ----------------------------------------------------------------------------------------------


def test_pinned_and_branch_downloads(published, caplog):
    hub = published.hub
    pinned = resolve(f"hub:{REPO}@{published.c1}")
    assert pinned == snapshot_dir(published.c1)
    assert sorted(p.name for p in pinned.iterdir()) == sorted([CONFIG_NAME, MODEL_CARD_NAME, WEIGHTS_NAME])
    assert (pinned / WEIGHTS_NAME).read_bytes() == (published.first / WEIGHTS_NAME).read_bytes()

    with caplog.at_level(logging.INFO, logger="sb3_vpcpm"):
        branch = resolve(f"hub:{REPO}@main")
    assert branch == snapshot_dir(published.c2)
    assert f"resolved to commit {published.c2}" in caplog.text
    assert f"hub:{REPO}@{published.c2}" in caplog.text
    assert resolve(f"hub:{REPO}@v1") == pinned
    assert resolve(f"hub:{REPO}") == branch

    # Through the artifact API: load_encoder and vpcpm_policy_kwargs take hub specs.
    encoder, config = load_encoder(f"hub:{REPO}@main")
    expected, _ = load_encoder(published.second)
    assert same_weights(encoder, expected) and config["weights_sha256"] == _["weights_sha256"]
    assert {r.filename for r in hub.requests if r.filename} <= set(ARTIFACT_FILES)
    kwargs = vpcpm_policy_kwargs(f"hub:{REPO}@{published.c1}")["features_extractor_kwargs"]
    assert kwargs["encoder"].source == f"hub:{REPO}@{published.c1}" and kwargs["image_size"] == 40
    # A branch is pinned to the commit it resolved to, in the reference the policy kwargs carry.
    reference = vpcpm_policy_kwargs(f"hub:{REPO}@main")["features_extractor_kwargs"]["encoder"]
    assert reference.source == f"hub:{REPO}@{published.c2}" and reference.sha256 == config["weights_sha256"]

    # A pinned commit in the cache needs no network at all.
    before = len(hub.requests)
    resolve(f"hub:{REPO}@{published.c1}")
    load_encoder(f"hub:{REPO}@{published.c1}")
    assert len(hub.requests) == before


def test_offline_warm_cache_and_cold_cache(published, monkeypatch):
    hub = published.hub
    resolve(f"hub:{REPO}@{published.c1}")
    resolve(f"hub:{REPO}@main")
    before = len(hub.requests)
    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", True)
    assert resolve(f"hub:{REPO}@{published.c1}") == snapshot_dir(published.c1)
    assert resolve(f"hub:{REPO}@main") == snapshot_dir(published.c2)
    hub.stop()
    encoder, _ = load_encoder(f"hub:{REPO}@main")
    assert same_weights(encoder, load_encoder(published.second)[0])
    assert len(hub.requests) == before

    with pytest.raises(FileNotFoundError) as info:
        resolve(f"hub:{REPO}@v1")  # a tag never resolved online is not in the cache
    message = str(info.value)
    for text in (f"repo {REPO}", "revision v1", "HF_HUB_OFFLINE", f"sb3-vpcpm download hub:{REPO}@v1", "unset"):
        assert text in message


def test_sha_mismatch_is_refused(hub, tmp_path):
    folder = make_artifact(tmp_path / "art")
    config = (folder / CONFIG_NAME).read_text()
    real_sha = load_encoder(folder)[1]["weights_sha256"]
    files = {**files_of(folder), CONFIG_NAME: config.replace(real_sha, "0" * 64).encode()}
    commit = hub.add_commit(REPO, files)
    for spec in (f"hub:{REPO}@main", f"hub:{REPO}@{commit}"):
        with pytest.raises(VPCPMError, match=f"sha256 {real_sha}.*records {'0' * 64}.*not used"):
            load_encoder(spec)
        assert not (snapshot_dir(commit) / WEIGHTS_NAME).exists()
    blobs = snapshot_dir(commit).parent.parent / "blobs"
    assert not [blob for blob in blobs.iterdir() if blob.read_bytes() == files[WEIGHTS_NAME]]


def test_corrupted_cache_entry_is_downloaded_again(published, monkeypatch):
    hub, spec = published.hub, f"hub:{REPO}@{published.c1}"
    weights = resolve(spec) / WEIGHTS_NAME
    blob = weights.resolve()
    os.chmod(blob, 0o644)
    blob.write_bytes(b"\0" * blob.stat().st_size)
    fetched = len(hub.fetched(WEIGHTS_NAME))
    assert same_weights(load_encoder(spec)[0], load_encoder(published.first)[0])
    assert len(hub.fetched(WEIGHTS_NAME)) == fetched + 1

    weights.resolve().write_bytes(b"\0" * blob.stat().st_size)
    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", True)
    with pytest.raises(FileNotFoundError, match=r"corrupted in the cache.*Run once online"):
        resolve(spec)
    assert not weights.exists()


def test_oversized_or_unsized_files_are_refused_before_downloading(hub, tmp_path):
    folder = make_artifact(tmp_path / "art")
    hub.add_commit(REPO, files_of(folder))
    for size, message in ((10**12, "is 1000000000000 bytes, more than the"), (None, "gives no size for")):
        hub.reported_size[WEIGHTS_NAME] = size
        with pytest.raises(VPCPMError, match=message):
            load_encoder(f"hub:{REPO}@main")
        assert not [r for r in hub.requests if "/resolve/" in r.path]


def test_pickle_only_repo_is_refused_without_fetching(hub, tmp_path):
    hub.add_commit("org/pickled", {"pytorch_model.bin": b"\x80\x04fake pickle", "config.json": b"{}",
                                   "README.md": b"# pickled\n"})
    with pytest.raises(VPCPMError, match=r"refused.*pickled weights \(pytorch_model.bin\).*never downloads"):
        load_encoder("hub:org/pickled@main")
    assert not [r for r in hub.requests if "pytorch_model" in r.path or r.filename == "pytorch_model.bin"]
    assert not [r for r in hub.requests if "/resolve/" in r.path]

    # Pickles next to the safetensors artifact are simply never fetched.
    folder = make_artifact(tmp_path / "art")
    hub.add_commit("org/mixed", {**files_of(folder), "encoder.pt": b"\x80\x04pickle", "notes.txt": b"x"})
    load_encoder("hub:org/mixed@main")
    assert not hub.fetched("encoder.pt") and not hub.fetched("notes.txt")


def test_unknown_repo_revision_and_non_artifacts(hub):
    hub.add_commit("org/text", {"README.md": b"# text only\n"})
    with pytest.raises(VPCPMError, match=f"no model repo org/missing at {hub.url}.*hf auth login"):
        resolve("hub:org/missing@main")
    with pytest.raises(VPCPMError, match="has no revision 'nope'"):
        resolve("hub:org/text@nope")
    with pytest.raises(VPCPMError, match=r"not an sb3_vpcpm encoder artifact.*lacks encoder\.safetensors, config"):
        resolve("hub:org/text@main")


def test_network_error_mid_download_leaves_nothing_used(hub, tmp_path):
    folder = make_artifact(tmp_path / "art")
    commit = hub.add_commit(REPO, files_of(folder))
    hub.cut(WEIGHTS_NAME, then_status=503)  # half the bytes, then the hub is down
    with pytest.raises(ConnectionError, match=f"{REPO}.*{hub.url}.*running again is safe"):
        load_encoder(f"hub:{REPO}@main")
    assert not (snapshot_dir(commit) / WEIGHTS_NAME).exists()
    blobs = [blob.name for blob in (snapshot_dir(commit).parent.parent / "blobs").iterdir()]
    weights_etag = hashlib.sha256(files_of(folder)[WEIGHTS_NAME]).hexdigest()
    assert not [name for name in blobs if name.startswith(weights_etag) or name.endswith(".incomplete")], blobs

    hub.heal()
    encoder, _ = load_encoder(f"hub:{REPO}@main")
    assert same_weights(encoder, load_encoder(folder)[0])


def test_interrupted_download_resumes_and_verifies(hub, tmp_path):
    folder = make_artifact(tmp_path / "art")
    commit = hub.add_commit(REPO, files_of(folder))
    hub.cut(WEIGHTS_NAME)
    assert resolve(f"hub:{REPO}@{commit}") == snapshot_dir(commit)
    # huggingface_hub buffers 10 MB chunks, so a small file is fetched again from the start.
    assert len(hub.fetched(WEIGHTS_NAME)) == 2
    assert same_weights(load_encoder(f"hub:{REPO}@{commit}")[0], load_encoder(folder)[0])


def test_resumed_transfer_uses_ranges(hub, tmp_path):
    """The fake hub itself: it answers the Range request huggingface_hub's resume sends (a transfer of a file over
    its 10 MB chunk), and huggingface_hub's URLs point at it; the package's resume is the test above."""
    from huggingface_hub.file_download import hf_hub_url, http_get

    data = files_of(make_artifact(tmp_path / "art"))[WEIGHTS_NAME]
    hub.add_commit(REPO, {WEIGHTS_NAME: data})
    partial = tmp_path / "partial"
    with open(partial, "wb") as file:
        file.write(data[:1000])
        http_get(hub.url + "/lfs/" + hashlib.sha256(data).hexdigest(), file, resume_size=1000,
                 expected_size=len(data))
    assert partial.read_bytes() == data
    assert hub.fetched(WEIGHTS_NAME)[-1].range == "bytes=1000-"
    assert hf_hub_url(REPO, WEIGHTS_NAME).startswith(hub.url)


def test_unreachable_hub(published, caplog):
    hub, url = published.hub, published.hub.url
    resolve(f"hub:{REPO}@main")
    hub.stop()
    with caplog.at_level(logging.WARNING, logger="sb3_vpcpm"):
        assert resolve(f"hub:{REPO}@main") == snapshot_dir(published.c2)  # the cached commit of the branch
    assert f"the hub at {url} is unreachable; using the cached commit {published.c2}" in caplog.text
    with pytest.raises(ConnectionError, match=f"repo {REPO}.*hub at {url} could not be reached"):
        resolve(f"hub:{REPO}@{published.c1}")


# --- download to a folder -----------------------------------------------------------------------------------


def test_download_encoder(published, tmp_path):
    out = download_encoder(f"hub:{REPO}@v1", tmp_path / "downloaded")
    assert files_of(out) == files_of(published.first)
    with pytest.raises(FileExistsError, match="overwrite"):
        download_encoder(f"hub:{REPO}@main", out)
    assert download_encoder(f"hub:{REPO}@main", out, overwrite=True) == out
    assert files_of(out) == files_of(published.second)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".downloaded")]  # no staging left behind

    (tmp_path / "empty").mkdir()
    assert files_of(download_encoder(f"hub:{REPO}@main", tmp_path / "empty")) == files_of(published.second)
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "mine.txt").write_text("keep me")
    with pytest.raises(FileExistsError, match="not an artifact folder"):
        download_encoder(f"hub:{REPO}@main", tmp_path / "other", overwrite=True)
    assert (tmp_path / "other" / "mine.txt").read_text() == "keep me"


def test_download_command_uses_the_environment(published, tmp_path):
    """The CLI in a fresh process, where huggingface_hub reads HF_ENDPOINT and HF_HOME from the environment."""
    env = {**os.environ, "HF_ENDPOINT": published.hub.url, "HF_HOME": str(tmp_path / "cli-home"),
           "HF_HUB_ETAG_TIMEOUT": "3", "HF_HUB_DOWNLOAD_TIMEOUT": "3", "HF_HUB_DISABLE_PROGRESS_BARS": "1"}
    env.pop("HF_HUB_CACHE", None)
    command = [sys.executable, "-c", "from sb3_vpcpm.cli.hub import download_command; download_command()"]
    online = subprocess.run([*command, f"hub:{REPO}@main", "--out", str(tmp_path / "a")], env=env,
                            capture_output=True, text=True, timeout=120)
    assert online.returncode == 0, online.stderr
    assert f"commit {published.c2}" in online.stdout and f"hub:{REPO}@{published.c2}" in online.stdout
    assert files_of(tmp_path / "a") == files_of(published.second)
    assert (tmp_path / "cli-home" / "hub" / "models--org--enc" / "snapshots" / published.c2).is_dir()



def test_download_command_errors_are_clean(hub, tmp_path):
    result = CliRunner().invoke(download_command, ["hub:org/missing@main", "--out", str(tmp_path / "x")])
    assert result.exit_code == 1 and "Error: hub:org/missing@main: no model repo" in result.output
    result = CliRunner().invoke(download_command, ["org/enc", "--out", str(tmp_path / "x")])
    assert result.exit_code == 1 and "not a hub spec" in result.output


# --- push ---------------------------------------------------------------------------------------------------


class RecordingHfApi:
    """Records what push_encoder hands to HfApi; with a FakeHub, commits land there and can be downloaded."""

    def __init__(self, hub: FakeHub | None = None, **kwargs) -> None:
        self.hub, self.init_kwargs, self.calls = hub, kwargs, []

    def create_repo(self, repo_id, **kwargs):
        self.calls.append(("create_repo", repo_id, kwargs))

    def create_branch(self, repo_id, **kwargs):
        self.calls.append(("create_branch", repo_id, kwargs))

    def create_commit(self, repo_id, operations, **kwargs):
        files = {}
        for operation in operations:
            with operation.as_file() as file:
                files[operation.path_in_repo] = file.read()
        self.calls.append(("create_commit", repo_id, files, kwargs))
        oid = self.hub.add_commit(repo_id, files, branch=kwargs.get("revision") or "main") if self.hub else "c" * 40
        return SimpleNamespace(oid=oid, commit_url=f"https://hub.test/{repo_id}/commit/{oid}")


def test_push_hands_exact_files_and_metadata(tmp_path):
    probe = {"r2_mean": 0.75, "random_r2_mean": 0.3, "per_dim": [0.7, 0.8]}
    # The layout `sb3-vpcpm pretrain` writes: nested objective and training settings.
    folder = make_artifact(
        tmp_path / "art", probe=probe, objective={"name": "vpcpm", "hyperparameters": {"tau": 0.05}}, device="cuda",
        dataset={"path": "/home/me/data", "transitions": 250, "task": "cartpole-swingup", "fingerprint": "ab" * 32},
        training={"batch_size": 512, "wall_time_s": 12.5, "device_name": "NVIDIA H100"},
    )
    before = files_of(folder)
    api = RecordingHfApi()
    sha = push_encoder(folder, REPO, private=True, api=api)
    assert sha == "c" * 40
    assert [call[0] for call in api.calls] == ["create_repo", "create_commit"]
    assert api.calls[0] == ("create_repo", REPO, {"private": True, "exist_ok": True})
    _, repo_id, files, kwargs = api.calls[1]
    assert repo_id == REPO and kwargs["revision"] is None
    assert kwargs["commit_message"] == "Upload sb3-vpcpm encoder (vpcpm, cartpole-swingup)"
    assert sorted(files) == sorted([WEIGHTS_NAME, CONFIG_NAME, MODEL_CARD_NAME])
    assert files[WEIGHTS_NAME] == before[WEIGHTS_NAME] and files[CONFIG_NAME] == before[CONFIG_NAME]
    assert files_of(folder) == before  # the local artifact is not modified

    card = ModelCard(files[MODEL_CARD_NAME].decode())
    assert card.data.library_name == "sb3-vpcpm" and card.data.license == "mit"
    assert card.data.tags == [*BASE_TAGS, "cartpole", "cartpole-swingup"]
    assert card.data.to_dict().get("datasets") is None
    text = card.text
    usage = (f'encoder = "hub:{REPO}@main"\n'
             'env = make_dmc_env("cartpole", "swingup", image_size=40, render_profile="fast")\n'
             'model = SAC("CnnPolicy", env, policy_kwargs=vpcpm_policy_kwargs(encoder, freeze=True),')
    for expected in ("| Task | cartpole-swingup |", "| Objective | vpcpm |", "| Iterations | 10 |",
                     "| Batch size | 512 |", "| Hardware | cuda (NVIDIA H100) |", "| Wall time | 0 min |",
                     "| Data | transitions 250, task cartpole-swingup, fingerprint abababababababab |",
                     "| Precision | trained in fp32, weights stored as float32 |",
                     "| Probe R^2 | 0.750 vs 0.300 for a random encoder", usage,
                     "from sb3_vpcpm import FeatureCacheReplayBuffer, make_dmc_env, vpcpm_policy_kwargs",
                     "replay_buffer_kwargs=dict(encoder=encoder, ", "MIT",
                     load_encoder(folder)[1]["weights_sha256"]):
        assert expected in text, expected
    assert "/home/me" not in text


def test_push_renders_the_card_from_the_config_and_creates_the_branch(tmp_path):
    folder = make_artifact(tmp_path / "art")
    (folder / MODEL_CARD_NAME).write_text("# a stale card\n")
    api = RecordingHfApi()
    push_encoder(folder, REPO, revision="dev", commit_message="hello", api=api)
    assert api.calls[1] == ("create_branch", REPO, {"branch": "dev", "exist_ok": True})
    files, kwargs = api.calls[2][2], api.calls[2][3]
    assert kwargs == {"commit_message": "hello", "revision": "dev"}
    card = files[MODEL_CARD_NAME].decode()
    config = load_encoder(folder)[1]
    assert card == card_text(config, f"hub:{REPO}@dev") and "stale" not in card
    assert f'encoder = "hub:{REPO}@dev"' in card
    assert ModelCard(card).data.library_name == "sb3-vpcpm"
    assert "| Iterations | 99 |" in card_text({**config, "iterations": 99}, f"hub:{REPO}@dev")


def test_push_refuses_a_broken_artifact(tmp_path):
    folder = make_artifact(tmp_path / "art")
    data = bytearray((folder / WEIGHTS_NAME).read_bytes())
    data[-1] ^= 0xFF
    (folder / WEIGHTS_NAME).write_bytes(bytes(data))
    api = RecordingHfApi()
    with pytest.raises(VPCPMError, match="sha256"):
        push_encoder(folder, REPO, api=api)
    with pytest.raises(VPCPMError, match="branch name"):
        push_encoder(folder, REPO, revision="a" * 40, api=api)
    good = make_artifact(tmp_path / "good")
    for repo in ("foo", "a/b/c", "hub:a/b", "a/b@main", "/b"):
        with pytest.raises(VPCPMError, match=r"repo_id \(--repo\) must be ORG/NAME, without 'hub:' or @REVISION"):
            push_encoder(good, repo, api=api)
    for repo in ("org/bad name", "org/na..me", "org/" + "x" * 97):
        with pytest.raises(VPCPMError, match="is not a valid hub repo id"):
            push_encoder(good, repo, api=api)
    assert api.calls == []
    text = tmp_path / "notes.txt"
    text.write_text("not an artifact")
    result = CliRunner().invoke(push_command, [str(text), "--repo", REPO])
    assert result.exit_code == 2 and f"{text} is not an encoder artifact or an agent folder" in result.output


def test_push_then_load_from_the_hub(hub, tmp_path, monkeypatch):
    folder = make_artifact(tmp_path / "art", seed=3)
    with monkeypatch.context() as patch:  # only the push goes through the recording HfApi
        patch.setattr(sb3_hub, "HfApi", lambda **kwargs: RecordingHfApi(hub, **kwargs))
        result = CliRunner().invoke(push_command, [str(folder), "--repo", REPO, "--message", "first"])
    assert result.exit_code == 0, result.output
    commit = hub.repos[REPO]["refs"]["main"]
    assert f'vpcpm_policy_kwargs("hub:{REPO}@{commit}")' in result.output
    encoder, config = load_encoder(f"hub:{REPO}@{commit}")
    assert same_weights(encoder, load_encoder(folder)[0])
    card = (resolve(f"hub:{REPO}@{commit}") / MODEL_CARD_NAME).read_text()
    assert ModelCard(card).data.library_name == "sb3-vpcpm"

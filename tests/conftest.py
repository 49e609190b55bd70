import importlib
import os
import sys
from pathlib import Path

import pytest
import torch as th

os.environ.setdefault("MUJOCO_GL", "egl")


@pytest.fixture(autouse=True, scope="session")
def _one_torch_thread():
    # pytest-xdist runs one worker per core: a second torch thread per worker only adds contention
    # (50 SAC updates: 67 s with 2 threads, 8 s with 1 on the 2-core CI machine).
    previous = th.get_num_threads()
    th.set_num_threads(1)
    yield
    th.set_num_threads(previous)


def import_script(name):
    """The module ``scripts/<name>.py`` (the scripts are not a package: imported with scripts/ on the path)."""
    scripts = str(Path(__file__).resolve().parents[1] / "scripts")
    sys.path.insert(0, scripts)
    try:
        return importlib.import_module(name)
    finally:
        sys.path.remove(scripts)


def random_dataset(path, *, image_size=48, episodes=2, length=8, seed=0):
    """A dataset of random frames and actions in the collector's format (cartpole-swingup's pixel spec)."""
    import numpy as np

    from sb3_vpcpm.pretraining.dataset import write_dataset

    rng = np.random.default_rng(seed)
    spec = dict(domain="cartpole", task="swingup", image_size=image_size, frame_stack=3, action_repeat=8,
                camera_id=0, render_profile="fast")
    arrays = [{"frames": rng.integers(0, 256, (length + 1, 3, image_size, image_size), dtype=np.uint8),
               "actions": rng.uniform(-1, 1, (length, 1)).astype(np.float32)} for _ in range(episodes)]
    return write_dataset(path, arrays, spec)


@pytest.fixture
def no_unpickling(monkeypatch):
    """Make every way this stack unpickles (pickle, cloudpickle as SB3 uses it, torch.load) fail the test."""
    import pickle

    import cloudpickle

    def refuse(*args, **kwargs):
        raise AssertionError("something was unpickled")

    class RefusedUnpickler(pickle.Unpickler):  # still a class: modules imported meanwhile may subclass it
        def __init__(self, *args, **kwargs):
            refuse()

    for module, names in ((pickle, ("load", "loads")), (cloudpickle, ("load", "loads"))):
        for name in names:
            monkeypatch.setattr(module, name, refuse)
    monkeypatch.setattr(pickle, "Unpickler", RefusedUnpickler)
    monkeypatch.setattr(th, "load", refuse)
    yield


#: A RAD run small enough for a test (48-px frames cropped to 40, a 4-filter 2-layer encoder, a 16-wide head).
TINY_RUN = dict(algo_overrides={"batch_size": 8, "buffer_size": 500, "learning_starts": 10, "image_size": 48,
                                "crop_size": 40},
                policy_overrides={"net_arch": [16], "features_extractor_kwargs": {"n_filters": 4, "n_layers": 2}})


def tiny_run(out, **kwargs):
    """A finished 160-step fine-tuned RAD run on cartpole-swingup in ``out`` (evaluated every 80 steps)."""
    from sb3_vpcpm.training import train_agent

    train_agent("cartpole-swingup", "rad", None, "finetune", env_steps=160, seed=3, out=out, eval_freq=80,
                eval_episodes=1, render_profile="fast", progress_bar=False, **TINY_RUN, **kwargs)
    return out

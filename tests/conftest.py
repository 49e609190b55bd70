import os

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

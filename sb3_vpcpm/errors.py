"""Every error sb3_vpcpm raises on purpose, in huggingface_hub's manner (``huggingface_hub.errors``).

Each class derives from :class:`VPCPMError` *and* from the builtin a caller would catch without knowing this
package: an invalid record is a ``ValueError``, a missing artifact a ``FileNotFoundError``, an output that exists a
``FileExistsError``, so ``except ValueError`` around a load keeps working. Their messages say what to do; the
``sb3-vpcpm`` command prints a :class:`VPCPMError` as one line (``Error: ...``, the traceback with ``--debug``)
and lets anything else, a bug included, show its traceback.

.. code-block:: python

    from sb3_vpcpm import load_encoder
    from sb3_vpcpm.errors import IncompatibleError, IntegrityError

    try:
        weights, config = load_encoder("models/cartpole-swingup")
    except IntegrityError:  # the weights are not the ones config.json records: download them again
        ...

This module imports nothing (every part of the package may raise these).
"""

from __future__ import annotations

__all__ = [
    "AlreadyExistsError",
    "FolderInUseError",
    "HubAccessError",
    "HubConnectionError",
    "IncompatibleError",
    "IntegrityError",
    "InvalidArgumentError",
    "InvalidRecordError",
    "MissingDependencyError",
    "NotEnoughMemoryError",
    "NotFoundError",
    "RenderingError",
    "TrainingDivergedError",
    "VPCPMError",
    "WriteError",
]


class VPCPMError(Exception):
    """The base of every error sb3_vpcpm raises on purpose; its message says what to do."""


class InvalidArgumentError(VPCPMError, ValueError):
    """A value passed to a function or a command is out of range or unknown (a task, an augmentation, a size)."""


class InvalidRecordError(VPCPMError, ValueError):
    """A file sb3_vpcpm reads is malformed, out of bounds or of an unknown format: an encoder's ``config.json``, an
    agent folder, a run's ``run.json``, a dataset manifest, a sweep spec, a tensor file."""


class IntegrityError(InvalidRecordError):
    """A file is not the one its record names (a sha256 that differs) or holds values no run writes (NaN, inf)."""


class IncompatibleError(VPCPMError, ValueError):
    """Two things each valid on its own do not fit together: an encoder pretrained for another image size, frame
    stack or architecture; a run resumed under other settings; a format newer than this sb3_vpcpm."""


class NotFoundError(VPCPMError, FileNotFoundError):
    """An artifact, agent, run, dataset or checkpoint that is not where it was asked for."""


class AlreadyExistsError(VPCPMError, FileExistsError):
    """An output folder exists and neither ``overwrite`` nor ``resume`` says what to do with it."""


class FolderInUseError(VPCPMError, OSError):
    """Another live process holds the folder (its lock), e.g. a second ``train`` into the same run folder."""


class WriteError(VPCPMError, OSError):
    """Writing a file failed for a reason the operating system gave (a full disk), re-raised with the path."""


class HubConnectionError(VPCPMError, ConnectionError):
    """The Hugging Face hub (``HF_ENDPOINT``) could not be reached or failed a request; check the connection."""


class HubAccessError(VPCPMError, PermissionError):
    """The hub refused a request for lack of rights (log in with ``hf auth login`` or pass a token that can)."""


class RenderingError(VPCPMError, RuntimeError):
    """MuJoCo cannot render (no OpenGL: set ``MUJOCO_GL=egl`` or ``osmesa`` and install its system packages)."""


class NotEnoughMemoryError(VPCPMError, MemoryError):
    """What was asked for does not fit the memory this machine has free (a replay buffer, a feature cache)."""


class MissingDependencyError(VPCPMError, ImportError):
    """An optional dependency (an extra: ``sweep``, ``video``, ``test``) is not installed."""


class TrainingDivergedError(VPCPMError, FloatingPointError):
    """A loss or a parameter became NaN or infinite; training stopped instead of writing a broken checkpoint."""

"""The paper's RL settings (Table 1 of Luu et al., 2022), typed and frozen: the one place they are written.

``paper_settings("cheetah", "rad")`` is an :class:`AgentSettings` for RAD on cheetah. Everything else derives
from it: the defaults of :class:`~sb3_vpcpm.algorithms.RAD` and :class:`~sb3_vpcpm.algorithms.DrQ` (which read
the domain from the env), ``sb3-vpcpm train``, the rl-zoo3 configs (:mod:`sb3_vpcpm.zoo`) and the ``settings``
that ``run.json`` records. An explicit argument overrides a setting (:meth:`AgentSettings.replace`).
:class:`Augmentation` is the one vocabulary of augmentations, of the agents and of the pretraining views alike.

What Table 1 says, plus RAD's and DrQ's code where the paper is silent:

======================  ====================================  ====================================
setting                 RAD                                   DrQ
======================  ====================================  ====================================
render, augmentation    100 px, random crop to 84             84 px, pad 4 + random crop ("shift")
action repeat           2 finger, walker; 8 cartpole; 4 else  same
lr                      2e-4 cheetah, 1e-3 otherwise          1e-3
encoder tau             0.05 (RAD's code)                     0.01: the whole critic (DrQ's code)
temperature Adam betas  (0.5, 0.999) (RAD's code)             (0.9, 0.999) (DrQ's code)
K / M augmentations     1 / 1                                 2 / 2
both                    batch 512, buffer 1e5, 1000 random steps, frame stack 3, discount 0.99, lr alpha
                        1e-4, initial temperature 0.1, critic tau 0.01, critic target and actor updated
                        every 2 steps, actor log-std bounds [-10, 2], hidden 1024 (RAD's code)
======================  ====================================  ====================================
"""

from __future__ import annotations

import dataclasses
import enum
from dataclasses import dataclass, field
from typing import Any

from sb3_vpcpm.errors import InvalidArgumentError, InvalidRecordError

#: Algorithms with paper settings.
ALGOS = ("rad", "drq")
#: Action repeat of the paper (Table 1); every other domain uses 4.
_ACTION_REPEAT = {"finger": 2, "walker": 2, "cartpole": 8}
DEFAULT_ACTION_REPEAT = 4
#: Actor log-std bounds (tanh-rescaled), hidden widths and initial temperature of both algorithms.
LOG_STD_BOUNDS = (-10.0, 2.0)
NET_ARCH = (1024, 1024)
#: Soft-update rate of the target encoder: RAD's code 0.05; DrQ's code updates the whole critic with the
#: critic tau, 0.01.
ENCODER_TAU = {"rad": 0.05, "drq": 0.01}
#: How an encoder's projection ends (an artifact's ``architecture.output_activation``): ``"tanh"`` (Linear, LayerNorm,
#: tanh: DrQ's and SAC-AE's encoder) or ``"none"`` (Linear, LayerNorm: RAD's and CURL's, whose agents build their
#: encoders with ``output_logits=True``, as the VPCPM authors' RAD-based code does in pretraining and RL alike).
#: Neither has weights: one state dict serves both.
OUTPUT_ACTIVATIONS = ("tanh", "none")
#: What a record without the choice means: every encoder and agent before it existed ended with tanh.
DEFAULT_OUTPUT_ACTIVATION = "tanh"
#: Each agent's (RAD/CURL: ``curl_sac.py``, and the VPCPM authors' ``sac_rad_lsf.py`` and ``sac_cpm.py``, build
#: their encoders with ``output_logits=True``; DrQ's ``drq.py`` with ``output_logits = False``).
OUTPUT_ACTIVATION = {"rad": "none", "drq": "tanh"}


def check_output_activation(value: Any) -> str:
    """``value`` if it is one of :data:`OUTPUT_ACTIVATIONS`, else a one-line error naming them."""
    if not isinstance(value, str) or value not in OUTPUT_ACTIVATIONS:
        raise InvalidArgumentError(
            f"output_activation must be one of {list(OUTPUT_ACTIVATIONS)}, got {str(value)[:40]!r}: 'tanh' ends the "
            "projection with tanh (DrQ), 'none' with its LayerNorm (RAD/CURL).")
    return value


class Augmentation(str, enum.Enum):
    """How training views are cut from the frames, in both stages: RAD's random crop, DrQ's random shift (pad,
    then crop back to the frames' size) or none.

    The value is the spelling of the Python API, the CLI and the agents' settings (``augmentation="crop"``);
    :attr:`record_name` is the one an encoder's ``training.augmentation.name`` records (``"random_crop"``).
    :func:`parse_augmentation` reads both.
    """

    CROP = "crop"
    SHIFT = "shift"
    NONE = "none"

    def __str__(self) -> str:
        return self.value

    def __format__(self, spec: str) -> str:
        return format(self.value, spec)

    @property
    def record_name(self) -> str:
        """The name in an encoder artifact: that of the function drawing it (``random_crop``, ``random_shift``)."""
        return self.value if self is Augmentation.NONE else f"random_{self.value}"


def parse_augmentation(name: str | Augmentation | None) -> Augmentation:
    """The augmentation a spelling names: ``"crop"`` or ``"random_crop"``, ``"shift"`` or ``"random_shift"``,
    ``"none"`` or None (a replay buffer's "no augmentation").

    :raises InvalidArgumentError: another name; the message lists the valid ones
    """
    if name is None:
        return Augmentation.NONE
    for member in Augmentation:
        if name in (member.value, member.record_name):
            return member
    valid = ", ".join(m.value if m.record_name == m.value else f"{m.value} (or {m.record_name})" for m in Augmentation)
    raise InvalidArgumentError(f"Unknown augmentation {name!r}; valid: {valid}.")

#: The height of an episode video (a model card's ``episode.gif``, ``sb3-vpcpm evaluate --video``): the episode
#: rendered again at a size a person can watch, the agent's own view (its 84-100 px frames) beside it.
VIDEO_SIZE = 256

_ENV, _ALGO, _POLICY = "env", "algo", "policy"
#: Bounds that no run can mean to cross: one-line errors instead of allocator errors.
MAX_WIDTH = 16_384
_INT_BOUNDS = {"image_size": (16, 1024), "action_repeat": (1, 1000), "frame_stack": (1, 16), "crop_size": (8, 1024),
               "pad": (0, 64), "buffer_size": (2, 10**7), "learning_starts": (0, 10**9), "batch_size": (1, 10**6),
               "target_update_interval": (1, 10**6), "actor_update_interval": (1, 10**6),
               "n_target_augmentations": (1, 16), "n_q_augmentations": (1, 16)}
_FLOAT_BOUNDS = {"learning_rate": (0.0, 1.0), "gamma": (0.0, 1.0), "tau": (0.0, 1.0), "ent_coef_lr": (0.0, 1.0),
                 "encoder_tau": (0.0, 1.0)}


def _setting(group: str, default: Any = dataclasses.MISSING) -> Any:
    return field(default=default, metadata={"group": group})


def default_action_repeat(domain: str | None) -> int:
    """The paper's action repeat for a domain (Table 1): 2 finger and walker, 8 cartpole, 4 otherwise."""
    return _ACTION_REPEAT.get(domain or "", DEFAULT_ACTION_REPEAT)


@dataclass(frozen=True, kw_only=True)
class AgentSettings:
    """Settings of a RAD or DrQ agent; the field's group says where it goes: ``env`` (:func:`make_dmc_env`
    kwargs), ``algo`` (:class:`~sb3_vpcpm.algorithms.PixelSAC` kwargs) or ``policy``
    (:class:`~sb3_vpcpm.policies.RADSACPolicy` kwargs).

    :param algo: ``"rad"`` or ``"drq"``
    :param domain: dm_control domain the settings are for (None: no domain-specific value)
    """

    algo: str
    domain: str | None
    # env
    image_size: int = _setting(_ENV)
    action_repeat: int = _setting(_ENV)
    frame_stack: int = _setting(_ENV, 3)
    # algorithm
    learning_rate: float = _setting(_ALGO)
    augmentation: str = _setting(_ALGO)
    n_target_augmentations: int = _setting(_ALGO)
    n_q_augmentations: int = _setting(_ALGO)
    ent_coef_betas: tuple[float, float] = _setting(_ALGO)
    crop_size: int = _setting(_ALGO, 84)
    pad: int = _setting(_ALGO, 4)
    buffer_size: int = _setting(_ALGO, 100_000)
    learning_starts: int = _setting(_ALGO, 1000)
    batch_size: int = _setting(_ALGO, 512)
    gamma: float = _setting(_ALGO, 0.99)
    tau: float = _setting(_ALGO, 0.01)
    target_update_interval: int = _setting(_ALGO, 2)
    actor_update_interval: int = _setting(_ALGO, 2)
    ent_coef: str | float = _setting(_ALGO, "auto_0.1")
    ent_coef_lr: float = _setting(_ALGO, 1e-4)
    # policy
    encoder_tau: float = _setting(_POLICY)
    net_arch: tuple[int, ...] = _setting(_POLICY, NET_ARCH)
    log_std_bounds: tuple[float, float] | None = _setting(_POLICY, LOG_STD_BOUNDS)
    #: How the encoder's projection ends (:data:`~sb3_vpcpm.artifact_format.OUTPUT_ACTIVATIONS`): RAD's is its
    #: LayerNorm (``"none"``), DrQ's tanh. The default, tanh, is what a record written before the setting means.
    output_activation: str = _setting(_POLICY, DEFAULT_OUTPUT_ACTIVATION)

    def __post_init__(self) -> None:
        if self.algo not in ALGOS:
            raise InvalidArgumentError(f"Unknown algo {self.algo!r}; valid: {', '.join(ALGOS)}")
        object.__setattr__(self, "augmentation", parse_augmentation(self.augmentation).value)
        for name in ("net_arch", "ent_coef_betas", "log_std_bounds"):
            value = getattr(self, name)
            if value is not None and not isinstance(value, tuple):
                object.__setattr__(self, name, tuple(value))
        self._check()

    def _check(self) -> None:
        """Refuse values no run can mean, with one line naming the setting, before anything is allocated."""
        for name, (low, high) in _INT_BOUNDS.items():
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or not low <= value <= high:
                raise InvalidArgumentError(f"{name} must be an integer in [{low}, {high}], got {value!r}.")
        check_output_activation(self.output_activation)
        if not all(isinstance(n, int) and 1 <= n <= MAX_WIDTH for n in self.net_arch):
            raise InvalidArgumentError(f"net_arch must be widths in [1, {MAX_WIDTH}], got {list(self.net_arch)}.")
        for name, (low, high) in _FLOAT_BOUNDS.items():
            value = getattr(self, name)
            if callable(value) and name == "learning_rate":
                continue  # a schedule
            if not isinstance(value, (int, float)) or isinstance(value, bool) or not low < value <= high:
                raise InvalidArgumentError(f"{name} must be a number in ({low}, {high}], got {value!r}.")

    @classmethod
    def names(cls, group: str | None = None) -> tuple[str, ...]:
        """Names of the settings, of one group (``"env"``, ``"algo"``, ``"policy"``) or all."""
        return tuple(f.name for f in dataclasses.fields(cls)
                     if "group" in f.metadata and (group is None or f.metadata["group"] == group))

    def _group(self, group: str) -> dict[str, Any]:
        return {name: getattr(self, name) for name in self.names(group)}

    def env_kwargs(self) -> dict[str, Any]:
        """``image_size``, ``frame_stack`` and ``action_repeat`` for :func:`~sb3_vpcpm.envs.make_dmc_env`."""
        return self._group(_ENV)

    def algo_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of :class:`~sb3_vpcpm.algorithms.PixelSAC` (and SAC's that it passes on)."""
        return self._group(_ALGO)

    def policy_kwargs(self) -> dict[str, Any]:
        """``encoder_tau``, ``net_arch`` (a list) and ``log_std_bounds`` of
        :class:`~sb3_vpcpm.policies.RADSACPolicy`."""
        kwargs = self._group(_POLICY)
        kwargs["net_arch"] = list(kwargs["net_arch"])
        return kwargs

    def replace(self, **changes: Any) -> AgentSettings:
        """A copy with ``changes`` applied; an unknown name raises ``TypeError`` naming the valid ones."""
        unknown = sorted(set(changes) - set(self.names()))
        if unknown:
            raise TypeError(f"Unknown settings {unknown}; valid: {', '.join(self.names())}")
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable dict of every setting (tuples as lists), e.g. for ``run.json``."""
        return {key: list(value) if isinstance(value, tuple) else value
                for key, value in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, record: Any, source: str = "settings") -> AgentSettings:
        """Rebuild settings from :meth:`to_dict`: a ``ValueError`` naming ``source`` for a setting this release does
        not know or a missing one without a default (a missing one with a default, a setting added after the record
        was written, takes it)."""
        fields = dataclasses.fields(cls)
        names = [field.name for field in fields]
        required = {field.name for field in fields
                    if field.default is dataclasses.MISSING and field.default_factory is dataclasses.MISSING}
        found = set(record) if isinstance(record, dict) else set()
        if not isinstance(record, dict) or found - set(names) or required - found:
            raise InvalidRecordError(f"{source} must be a mapping of the settings {names}; missing "
                             f"{sorted(required - found)}, unknown {sorted(map(str, found - set(names)))[:5]}.")
        try:
            return cls(**record)
        except (TypeError, InvalidArgumentError) as exc:  # a number where a tuple goes, a value out of its bounds
            raise InvalidRecordError(f"{source}: {exc}") from None


def paper_settings(domain: str | None, algo: str) -> AgentSettings:
    """The paper's settings (Table 1) of ``algo`` (``"rad"`` or ``"drq"``) on ``domain``.

    :param domain: dm_control domain, e.g. ``"cheetah"``; None gives the values that hold for most domains
    :param algo: ``"rad"`` or ``"drq"``
    """
    if algo not in ALGOS:
        raise InvalidArgumentError(f"Unknown algo {algo!r}; valid: {', '.join(ALGOS)}")
    action_repeat = default_action_repeat(domain)
    if algo == "rad":
        return AgentSettings(
            algo="rad", domain=domain, image_size=100, action_repeat=action_repeat,
            learning_rate=2e-4 if domain == "cheetah" else 1e-3, augmentation="crop",
            n_target_augmentations=1, n_q_augmentations=1, ent_coef_betas=(0.5, 0.999), encoder_tau=ENCODER_TAU["rad"],
            output_activation=OUTPUT_ACTIVATION["rad"],
        )
    return AgentSettings(
        algo="drq", domain=domain, image_size=84, action_repeat=action_repeat, learning_rate=1e-3,
        augmentation="shift", n_target_augmentations=2, n_q_augmentations=2, ent_coef_betas=(0.9, 0.999),
        encoder_tau=ENCODER_TAU["drq"], output_activation=OUTPUT_ACTIVATION["drq"],
    )

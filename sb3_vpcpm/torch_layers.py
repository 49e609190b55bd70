"""The SB3 features extractor of a (pretrained) VPCPM encoder, and the policy kwargs that use it.

``SAC("CnnPolicy", env, policy_kwargs=vpcpm_policy_kwargs("models/cartpole-swingup", freeze=True))``.

The extractor holds the artifact's weights from its construction, and the policy kwargs carry a small
reference to the artifact (:class:`EncoderReference`: where it is and the sha256 of its weights), never
its config. A saved agent (``model.save``) holds the weights in its state dict, so ``SAC.load`` builds
the extractor without reading the artifact: it may have been deleted or be on another machine.
"""

from __future__ import annotations

import functools
import hashlib
import os
from pathlib import Path
from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

from sb3_vpcpm.artifacts import CONFIG_NAME, HUB_PREFIX, WEIGHTS_NAME, check_encoder_compatibility, load_encoder
from sb3_vpcpm.augmentations import center_crop
from sb3_vpcpm.encoder import PixelEncoder
from sb3_vpcpm.errors import IncompatibleError, IntegrityError, InvalidArgumentError
from sb3_vpcpm.hub import local_encoder_path, pin_spec, resolve_encoder_path
from sb3_vpcpm.precision import PRECISIONS, autocast_context, resolve_precision, run_encoder
from sb3_vpcpm.settings import DEFAULT_OUTPUT_ACTIVATION, NET_ARCH, check_output_activation

#: Output size of the paper's encoder.
DEFAULT_FEATURES_DIM = 50


class EncoderReference:
    """Where an extractor's pretrained weights come from: an artifact folder (absolute path) or a pinned
    ``hub:ORG/NAME@COMMIT`` spec, and the sha256 of its weights.

    This is what ``policy_kwargs`` carry instead of the artifact's config. A reference restored by
    unpickling (SB3's ``load`` unpickles ``policy_kwargs`` from the model zip; Ray and multiprocessing do the
    same with kwargs sent to a worker) is marked :attr:`from_saved_model`: the extractor then reads the artifact
    only where this machine has it (a folder, or a hub commit in the cache: no network call) with the same
    sha256, and otherwise waits for a state dict (``SAC.load`` loads the saved one) and refuses to run before.

    :param source: artifact folder or pinned hub spec
    :param sha256: sha256 of the artifact's ``encoder.safetensors``
    :param output_activation: how the artifact's projection ends (its ``architecture``): what a restored
        extractor without the artifact builds, so that an SB3 zip acts as saved on any machine
    """

    __slots__ = ("from_saved_model", "output_activation", "sha256", "source")

    def __init__(self, source: str, sha256: str, *, from_saved_model: bool = False,
                 output_activation: str = DEFAULT_OUTPUT_ACTIVATION) -> None:
        self.source, self.sha256, self.from_saved_model = str(source), str(sha256), bool(from_saved_model)
        self.output_activation = check_output_activation(output_activation)

    def __repr__(self) -> str:
        return f"EncoderReference({self.source!r}, sha256={self.sha256[:12]!r}...)"

    def __eq__(self, other: object) -> bool:
        return isinstance(other, EncoderReference) and (self.source, self.sha256) == (other.source, other.sha256)

    def __hash__(self) -> int:
        return hash((self.source, self.sha256))

    def __reduce__(self) -> tuple[Any, tuple[str, str, str]]:
        return _restored_reference, (self.source, self.sha256, self.output_activation)

    # Copies are the same reference: only unpickling marks one as restored from a saved model.
    def __copy__(self) -> EncoderReference:
        return self

    def __deepcopy__(self, memo: dict[int, Any]) -> EncoderReference:
        return self


def _restored_reference(source: str, sha256: str, output_activation: str = DEFAULT_OUTPUT_ACTIVATION
                        ) -> EncoderReference:
    # (a zip of sb3_vpcpm before the output activation existed pickled two arguments: its encoder ended with tanh)
    return EncoderReference(source, sha256, from_saved_model=True, output_activation=output_activation)


def encoder_reference(encoder: str | os.PathLike[str] | EncoderReference) -> tuple[EncoderReference, dict[str, Any]]:
    """The reference of an artifact (folder or hub spec, branches pinned to their commit) and its config.

    :param encoder: artifact folder, ``"hub:ORG/NAME[@REV]"`` or a reference
    :return: the reference and the artifact's ``config.json``
    """
    if isinstance(encoder, EncoderReference):
        encoder = encoder.source
    spec = os.fspath(encoder)
    folder = resolve_encoder_path(spec)
    config = _read_artifact(folder)[1]
    # Hub specs stay specs (portable), pinned to the commit they resolved to; folders become absolute paths.
    source = pin_spec(spec, folder) if spec.startswith(HUB_PREFIX) else str(folder)
    return EncoderReference(source, config["weights_sha256"],
                            output_activation=config.architecture.output_activation), config


def _read_artifact(folder: Path) -> tuple[dict[str, th.Tensor], dict[str, Any]]:
    """The verified weights and config of an artifact folder, read once per version of its files."""
    stats = [(folder / name).stat() for name in (WEIGHTS_NAME, CONFIG_NAME)]
    return _cached_artifact(str(folder), tuple((s.st_mtime_ns, s.st_size, s.st_ino) for s in stats))


@functools.lru_cache(maxsize=8)
def _cached_artifact(folder: str, file_version: tuple) -> tuple[dict[str, th.Tensor], dict[str, Any]]:
    # Actor, critic and target critic each build an extractor: one verified read serves them all. Keyed on the files'
    # (mtime, size, inode), so a replaced artifact is read again; callers copy the weights (load_state_dict).
    encoder, config = load_encoder(folder)
    return {k: v.detach().clone() for k, v in encoder.state_dict().items()}, config


def _restored_weights(reference: EncoderReference) -> tuple[dict[str, th.Tensor] | None, dict[str, Any] | None]:
    """The artifact of a restored reference where this machine has it, unchanged (same sha256); else Nones."""
    folder = local_encoder_path(reference.source)
    if folder is None:
        return None, None
    try:
        weights, config = _read_artifact(folder)
    except (OSError, ValueError):
        return None, None
    return (weights, config) if config["weights_sha256"] == reference.sha256 else (None, None)


def _parameters_to_buffers(module: nn.Module) -> None:
    """Re-register every parameter of ``module`` as a buffer of the same name (a frozen constant)."""
    for submodule in module.modules():
        for name, param in list(submodule.named_parameters(recurse=False)):
            del submodule._parameters[name]
            submodule.register_buffer(name, param.detach().requires_grad_(False), persistent=True)


#: Values of ``freeze``: False (everything trains), True or ``"convs"`` (the conv layers are fixed, the projection
#: (Linear, LayerNorm, [tanh]) trains: RAD/CURL's ``detach_encoder``), ``"all"`` (the whole encoder is fixed: a
#: linear-probe-style experiment, and what ``freeze=True`` meant before sb3_vpcpm 0.3).
FREEZE_MODES = (False, True, "convs", "all")


def freeze_mode(freeze: bool | str) -> bool | str:
    """``False``, ``"convs"`` or ``"all"`` for a ``freeze`` of :data:`FREEZE_MODES` (True is ``"convs"``)."""
    if freeze is False or freeze is None:
        return False
    if freeze is True or freeze == "convs":
        return "convs"
    if freeze == "all":
        return "all"
    raise InvalidArgumentError(
        f"freeze must be one of {list(FREEZE_MODES)}, got {freeze!r}: True (or 'convs') fixes the conv "
        "layers and trains the projection, 'all' fixes the whole encoder, False trains it.")


class VPCPMExtractor(BaseFeaturesExtractor):
    """SB3 features extractor around a :class:`~sb3_vpcpm.encoder.PixelEncoder`, pretrained or random.

    Observations larger than the encoder's ``image_size`` are center-cropped (RAD acting and evaluation:
    render 100x100, the encoder sees 84x84); training batches arrive already cropped and pass through.

    With an artifact, the weights are read and verified (sha256) here, in ``__init__``: right after
    ``SAC(...)``, every extractor's ``state_dict`` equals the artifact's. When SB3 rebuilds a saved agent
    (``SAC.load``), the reference is marked as restored and the artifact is read only where it is on this
    machine, unchanged; without it, the extractor refuses to run until a state dict is loaded (``SAC.load``
    loads the saved one right away).

    ``forward(x)`` is ``project(conv_features(x))``: the conv layers, then the projection (Linear, LayerNorm, [tanh]).
    The split is RAD/CURL's: their ``encoder(obs, detach=True)`` detaches after the convs, and a frozen encoder
    (``detach_encoder``) keeps training its projection. SB3's ``SAC("CnnPolicy")`` gives actor and critic separate
    extractors (``share_features_extractor=False``), so with ``freeze=True`` each trains its own projection on the
    same fixed convs.

    :param observation_space: image observation space ``(C, H, W)``, uint8 (SB3 scales it to [0, 1])
    :param features_dim: output size (default: the artifact's, else 50, the paper's)
    :param encoder: an :class:`EncoderReference` (what :func:`vpcpm_policy_kwargs` passes), an artifact folder
        or hub spec, or None for a randomly initialised encoder
    :param freeze: False (the whole encoder trains), True or ``"convs"`` (the conv layers are fixed: no gradients,
        ``th.no_grad()`` forward; the projection trains, as in RAD/CURL's frozen mode), or ``"all"`` (the projection
        is fixed too, for linear-probe-style experiments; ``freeze=True`` of sb3_vpcpm < 0.3). Fixed weights become
        buffers (``requires_grad=False``; still in the ``state_dict`` under the same names), so no optimizer and no
        polyak update sees them: SB3's target update ``(1 - tau) * x + tau * x`` would otherwise move a frozen
        target encoder by rounding.
    :param image_size: size the encoder sees (default: the artifact's, or the observation size)
    :param n_filters: conv filters (default: the artifact's, else 32)
    :param n_layers: conv layers (default: the artifact's, else 4)
    :param precision: ``"auto"`` (bf16 autocast where the hardware runs it natively), ``"bf16"`` or ``"fp32"``;
        features are fp32 either way (see :meth:`encode`)
    :param output_activation: the projection's last step: ``"tanh"`` (DrQ's encoder) or ``"none"`` (its LayerNorm:
        RAD's and CURL's, ``output_logits=True``); default the artifact's, else tanh. It has no weights, so an agent
        may end an artifact's projection otherwise than its pretraining did (RAD and DrQ each use their own:
        :class:`~sb3_vpcpm.settings.AgentSettings`)
    """

    def __init__(
        self,
        observation_space: spaces.Box,
        features_dim: int | None = None,
        encoder: EncoderReference | str | os.PathLike[str] | None = None,
        freeze: bool | str = False,
        image_size: int | None = None,
        n_filters: int | None = None,
        n_layers: int | None = None,
        precision: str = "auto",
        output_activation: str | None = None,
    ) -> None:
        obs_shape = tuple(observation_space.shape or ())
        if len(obs_shape) != 3:
            raise InvalidArgumentError(
                f"VPCPMExtractor needs (C, H, W) image observations, got shape {obs_shape}; "
                "use a pixel env such as sb3_vpcpm.make_dmc_env."
            )
        freeze = freeze_mode(freeze)
        weights, config, awaiting_weights = None, None, False
        if isinstance(encoder, EncoderReference) and encoder.from_saved_model:
            weights, config = _restored_weights(encoder)
            awaiting_weights = weights is None
        elif encoder is not None:
            reference, config = encoder_reference(encoder)
            if isinstance(encoder, EncoderReference) and encoder.sha256 != reference.sha256:
                raise IntegrityError(
                    f"The encoder artifact {encoder.source} changed since these policy kwargs were made (weights "
                    f"sha256 {reference.sha256}, expected {encoder.sha256}); rebuild them with vpcpm_policy_kwargs."
                )
            encoder = reference
            weights = _read_artifact(resolve_encoder_path(reference.source))[0]
        if config is not None:
            architecture = dict(config["architecture"])
            for name, value in (("features_dim", features_dim), ("image_size", image_size),
                                ("n_filters", n_filters), ("n_layers", n_layers)):
                expected = config["image_size"] if name == "image_size" else architecture[name]
                if value is not None and value != expected:
                    raise IncompatibleError(
                        f"{name}={value} but the encoder {encoder.source} has {name}={expected}; pass "
                        f"{name}={expected} or leave it out (vpcpm_policy_kwargs fills it in)."
                    )
            check_encoder_compatibility(config, observation_space)
        else:
            size = obs_shape[-1] if image_size is None else image_size
            architecture = dict(observation_shape=[obs_shape[0], size, size],
                                features_dim=DEFAULT_FEATURES_DIM if features_dim is None else features_dim,
                                n_filters=32 if n_filters is None else n_filters,
                                n_layers=4 if n_layers is None else n_layers)
            check_encoder_compatibility({"architecture": architecture}, observation_space)
        if output_activation is None and config is None and isinstance(encoder, EncoderReference):
            output_activation = encoder.output_activation  # restored without its artifact: as it was saved
        if output_activation is not None:
            architecture["output_activation"] = check_output_activation(output_activation)
        super().__init__(observation_space, architecture["features_dim"])
        self.encoder_reference = encoder
        #: The artifact's config when its weights were read here (None for a random encoder, or a restored one
        #: whose artifact this machine lacks).
        self.artifact_config = config
        #: False, ``"convs"`` or ``"all"`` (see :data:`FREEZE_MODES`): truthy when the conv layers are fixed.
        self.freeze = freeze
        self._weights_key: tuple[tuple[tuple[int, int], ...], str] | None = None
        self.encoder = PixelEncoder(**architecture)
        if weights is not None:
            self.encoder.load_state_dict(weights, strict=True)
        self._awaiting_weights = awaiting_weights
        # Any state dict load that brings the encoder's weights (the policy's, the extractor's or the encoder's own)
        self.encoder.register_load_state_dict_pre_hook(self._weights_arrive)
        self.image_size = self.encoder.image_size
        if precision not in PRECISIONS:
            raise InvalidArgumentError(f"precision must be one of {PRECISIONS}, got {precision!r}")
        self.precision = precision
        self._bf16: dict[th.device, bool] = {}  # precision resolved per device, once
        self.encoder.to(memory_format=th.channels_last)  # oneDNN's and cuDNN's fast layout for these convolutions
        if freeze:
            _parameters_to_buffers(self.encoder if freeze == "all" else self.encoder.convs)
            self.encoder.eval()

    def train(self, mode: bool = True) -> VPCPMExtractor:
        super().train(mode)
        if self.freeze:
            self.encoder.eval()
        return self

    def crop(self, observations: th.Tensor) -> th.Tensor:
        """Center-crop observations larger than the encoder's image size (acting and evaluation)."""
        if observations.shape[-1] == self.image_size and observations.shape[-2] == self.image_size:
            return observations
        return center_crop(observations, self.image_size)

    def _weights_arrive(self, module: nn.Module, state_dict: dict[str, Any], prefix: str, *args: Any) -> None:
        """Load pre-hook of the encoder: a state dict with its weights ends the wait of a restored extractor."""
        if any(key.startswith(prefix) for key in state_dict):
            self._weights_key = None
            self._awaiting_weights = False

    def weights_key(self) -> str:
        """A digest of the conv layers' weights: extractors with equal frozen convs (the actor's, the critic's and
        the target critic's copies of one artifact) share the batches they encode (:class:`EncodedBatches`), and
        cached conv features are checked against it (:class:`StockSACBatch`). Computed again whenever a weight
        tensor was replaced or changed in place (its storage or version counter moved)."""
        convs = self.encoder.convs
        stamp = tuple((t.data_ptr(), t._version) for t in convs.state_dict(keep_vars=True).values())
        if self._weights_key is None or self._weights_key[0] != stamp:
            digest = hashlib.sha1()
            for name, tensor in sorted(convs.state_dict().items()):
                digest.update(name.encode())
                digest.update(tensor.detach().to("cpu").contiguous().numpy().tobytes())
            self._weights_key = (stamp, digest.hexdigest())
        return self._weights_key[1]

    def uses_bf16(self, device: th.device) -> bool:
        """Whether this extractor's passes on ``device`` run under bf16 autocast (its precision, resolved once)."""
        bf16 = self._bf16.get(device)
        if bf16 is None:
            bf16 = self._bf16[device] = resolve_precision(self.precision, device) == "bf16"
        return bf16

    def encode(self, observations: th.Tensor) -> th.Tensor:
        """The whole encoder under the package's precision policy (:mod:`sb3_vpcpm.precision`): channels_last memory
        on CPU and under bf16, bf16 autocast where the hardware runs it natively (``precision="auto"``), fp32
        output. Inputs are images in [0, 1] of the encoder's size."""
        return self.project(self._convs(observations))

    def _convs(self, observations: th.Tensor) -> th.Tensor:
        return run_encoder(self.encoder.forward_conv, observations, self.uses_bf16(observations.device))

    def conv_map(self, images: th.Tensor) -> th.Tensor:
        """The conv map ``(N, n_filters, m, m)`` of uint8 images of any size (at least the encoder's), fp32, under
        this extractor's precision and ``th.no_grad()``: what :class:`~sb3_vpcpm.buffers.FeatureCacheReplayBuffer`
        caches for whole frames."""
        with th.no_grad():
            return run_encoder(self.encoder.convs, images.float().div_(255), self.uses_bf16(images.device))

    def conv_features(self, observations: th.Tensor) -> th.Tensor:
        """Flattened conv features ``(B, n_flatten)``, fp32, of images in [0, 1] (center-cropped to the encoder's
        size); frozen convs run under ``th.no_grad()``. A batch that a replay buffer of this package sampled for SB3's
        stock SAC (:class:`StockSACBatch`) brings that buffer's state: frozen convs share their passes through its
        :class:`EncodedBatches`, and its cached conv features pass through, checked (see :meth:`_cached`)."""
        if self._awaiting_weights:
            raise RuntimeError(
                f"This extractor was rebuilt from pickled policy kwargs, and the encoder {self.encoder_reference} "
                "is not on this machine with the same weights: load the saved agent's state dict "
                "(SAC.load does), or rebuild the policy kwargs with vpcpm_policy_kwargs where the artifact is."
            )
        buffer = getattr(observations, "buffer", None) if isinstance(observations, StockSACBatch) else None
        observations = unmarked(observations)
        if observations.dim() == 2:
            return self._cached(observations, buffer)
        observations = self.crop(observations)
        if not self.freeze:
            return self._convs(observations)
        batches = getattr(buffer, "encoded_batches", None)
        key = (self.weights_key(), self.precision, observations.device)
        features = None if batches is None else batches.get(key, observations)
        if features is None:
            with th.no_grad():
                features = self._convs(observations)
            if batches is not None:
                batches.put(key, observations, features)
        return features

    def project(self, conv_features: th.Tensor, head: nn.Module | None = None) -> th.Tensor:
        """Features, fp32 (in [-1, 1] with tanh): ``head`` (default this encoder's projection: Linear, LayerNorm and
        its output activation) of flattened conv features, under this extractor's precision (``th.no_grad()`` with
        ``freeze="all"``)."""
        head = self.encoder.head if head is None else head
        bf16 = self.uses_bf16(conv_features.device)
        if not bf16 and conv_features.dtype != th.float32:
            conv_features = conv_features.float()  # a bf16 cache on a CPU that computes in fp32
        with th.set_grad_enabled(th.is_grad_enabled() and (self.freeze != "all" or head is not self.encoder.head)):
            with autocast_context(conv_features.device, bf16):
                return head(conv_features).float()

    def forward(self, observations: th.Tensor) -> th.Tensor:
        return self.project(self.conv_features(observations))

    def _cached(self, conv_features: th.Tensor, buffer: Any) -> th.Tensor:
        """Conv features that ``buffer``, a :class:`~sb3_vpcpm.buffers.FeatureCacheReplayBuffer` with an ``encoder``,
        sampled for SB3's stock SAC (see :class:`StockSACBatch`): accepted when its encoder has this extractor's conv
        weights and precision."""
        if buffer is None:
            raise InvalidArgumentError(
                f"VPCPMExtractor got {tuple(conv_features.shape)} inputs, not (C, H, W) images: it takes conv features "
                "only as a FeatureCacheReplayBuffer(encoder=...) samples them for SB3's SAC; pass images, or call "
                "project() on conv features.")
        if conv_features.shape[1] != self.encoder.n_flatten or not self.freeze:
            raise InvalidArgumentError(
                f"VPCPMExtractor got {tuple(conv_features.shape)} inputs: cached conv features need an "
                f"encoder with frozen convs (freeze=True) and {self.encoder.n_flatten} of them.")
        encoder = getattr(buffer, "extractor", None)
        if encoder is None or encoder.precision != self.precision or encoder.weights_key() != self.weights_key():
            raise InvalidArgumentError(
                "VPCPMExtractor got cached conv features from a FeatureCacheReplayBuffer whose encoder is not this "
                f"policy's: only a buffer that encodes with this policy's conv weights at precision={self.precision!r} "
                "can feed it; give the buffer the policy's encoder (the same artifact, freeze=True) and the same "
                "precision."
            )
        return conv_features


class EncodedBatches:
    """The last few batches each set of frozen weights encoded, found again by content: owned by the replay buffer
    that sampled them (``PixelReplayBuffer(share_encoded_batches=True)``), reached through its batches
    (:class:`StockSACBatch`).

    SB3's SAC update runs the actor's, the critic's and the target critic's extractors five times on two
    batches (obs and next obs), each time on a fresh ``preprocess_obs`` copy of them. With frozen weights the
    result only depends on the weights and the input, so an input equal to one seen last gives its features
    back: two encoder passes per update instead of five. A strided sample is compared first, so a miss costs a
    few microseconds; a hit is confirmed with a full ``torch.equal``. An input changed in place since it was
    stored (its version counter moved) is dropped, and nothing computed under ``torch.inference_mode`` is kept
    (such tensors cannot be saved for backward outside it). A pickled copy (SB3's ``save_replay_buffer``) is empty.

    :param per_key: batches kept per set of weights (SB3's update: the observations and the next ones)
    :param keys: sets of weights (with precision and device) kept
    """

    def __init__(self, per_key: int = 2, keys: int = 4) -> None:
        self.per_key, self.keys = per_key, keys
        self._entries: dict[tuple, list[tuple[th.Tensor, int, th.Tensor, th.Tensor]]] = {}

    def __reduce__(self) -> tuple[type, tuple[int, int]]:
        return type(self), (self.per_key, self.keys)

    @staticmethod
    def _sample(observations: th.Tensor) -> th.Tensor:
        flat = observations.reshape(-1)
        return flat[:: max(len(flat) // 4096, 1)]

    def get(self, key: tuple, observations: th.Tensor) -> th.Tensor | None:
        sample = self._sample(observations)
        for stored, version, stored_sample, features in self._entries.get(key, []):
            if (stored._version == version and stored.shape == observations.shape
                    and stored.dtype == observations.dtype
                    and th.equal(stored_sample, sample) and th.equal(stored, observations)):
                return features
        return None

    def put(self, key: tuple, observations: th.Tensor, features: th.Tensor) -> None:
        if len(observations) < 2 or th.is_inference_mode_enabled():
            return  # acting: one observation at a time is never asked for twice
        entries = self._entries.pop(key, [])
        entries.insert(0, (observations, observations._version, self._sample(observations).clone(), features))
        self._entries[key] = entries[: self.per_key]
        while len(self._entries) > self.keys:
            self._entries.pop(next(iter(self._entries)))


class StockSACBatch(th.Tensor):
    """A batch that a replay buffer of this package sampled, marked with that buffer (:attr:`buffer`): the adapter to
    SB3's stock ``SAC.train``, which hands an extractor nothing but a tensor.

    SB3's update passes each sampled batch to the actor's, the critic's and the target critic's extractors through
    ``preprocess_obs`` (``obs.float() / 255``). The mark survives exactly those steps (``float``, division, ``to``);
    any other operation returns a plain tensor, so it never goes further than the extractor's input. From it a
    :class:`VPCPMExtractor` reads:

    - with pixels, the buffer's :class:`EncodedBatches` (``PixelReplayBuffer(share_encoded_batches=True)``, the
      default outside RAD and DrQ, whose own update encodes each batch once): frozen extractors of equal weights
      share what they encode, two conv passes per SB3 update instead of five;
    - with cached conv features (``FeatureCacheReplayBuffer(encoder=...)``), the buffer's encoder, checked against
      the extractor's weights and precision. The buffer returns them times 255, which ``preprocess_obs`` divides
      away (keep SB3's ``normalize_images=True``).
    """

    #: The replay buffer that sampled the batch (its ``encoded_batches`` and ``extractor`` are read).
    buffer: Any

    @staticmethod
    def mark(tensor: th.Tensor, buffer: Any) -> StockSACBatch:
        """``tensor`` (no copy) marked as sampled by ``buffer``."""
        marked = tensor.as_subclass(StockSACBatch)
        marked.buffer = buffer
        return marked

    @classmethod
    def __torch_function__(cls, func: Any, types: Any, args: Any = (), kwargs: Any = None) -> Any:
        result = super().__torch_function__(func, types, args, kwargs)
        if func in _MARK_KEEPING and isinstance(result, StockSACBatch):
            result.buffer = next((getattr(a, "buffer", None) for a in args if isinstance(a, StockSACBatch)), None)
            return result
        return unmarked(result)


#: What SB3's ``preprocess_obs`` does to a sampled batch (``obs.float() / 255``), and device moves: a
#: :class:`StockSACBatch` stays one through them only.
_MARK_KEEPING = frozenset({th.Tensor.float, th.Tensor.div, th.Tensor.__truediv__, th.Tensor.to})


def unmarked(value: Any) -> Any:
    """``value`` with every :class:`StockSACBatch` in it (a tensor, or a tuple or list of them) a plain tensor."""
    if isinstance(value, StockSACBatch):
        return value.as_subclass(th.Tensor)
    if type(value) in (tuple, list):
        return type(value)(unmarked(item) for item in value)
    return value


def default_optimizer_kwargs(
    optimizer_class: type[th.optim.Optimizer], optimizer_kwargs: dict[str, Any] | None
) -> dict[str, Any]:
    """``optimizer_kwargs`` with ``fused=True`` added for Adam/AdamW when the caller chose no implementation
    (``fused``/``foreach``) and this torch has fused Adam on CPU (2.4+)."""
    kwargs = dict(optimizer_kwargs or {})
    chose = {"fused", "foreach"} & kwargs.keys()
    if optimizer_class in (th.optim.Adam, th.optim.AdamW) and not chose and _FUSED_ADAM_ON_CPU:
        kwargs["fused"] = True
    return kwargs


_FUSED_ADAM_ON_CPU = tuple(int(part) for part in th.__version__.split("+")[0].split(".")[:2]) >= (2, 4)


def vpcpm_policy_kwargs(
    encoder: str | os.PathLike[str] | None = None,
    freeze: bool | str = False,
    features_dim: int | None = None,
    output_activation: str | None = None,
    **policy_kwargs: Any,
) -> dict[str, Any]:
    """``policy_kwargs`` for SB3's ``SAC`` (``"CnnPolicy"`` or ``"RADSACPolicy"``) on a VPCPM encoder.

    ``SAC("CnnPolicy", env, policy_kwargs=vpcpm_policy_kwargs("models/cartpole-swingup", freeze=True))``.
    The artifact is resolved and verified here (a hub branch or tag is pinned to the commit it resolves to);
    the kwargs hold an :class:`EncoderReference` and the encoder's architecture, a few lines in all.

    :param encoder: artifact folder or spec (``"hub:ORG/NAME@REV"``), or None for a random encoder
    :param freeze: True (or ``"convs"``): fixed conv layers, each network's projection (Linear, LayerNorm, [tanh])
        trained, as RAD/CURL's frozen mode does; ``"all"``: the whole encoder fixed (linear-probe style); False: it
        all trains (see :class:`VPCPMExtractor`)
    :param features_dim: output size of the encoder; default the artifact's, or 50 without one
    :param output_activation: how the projection ends, ``"tanh"`` or ``"none"`` (its LayerNorm, RAD/CURL's); default
        the artifact's, or tanh without one (see :class:`VPCPMExtractor`)
    :param policy_kwargs: other policy kwargs, passed through (``net_arch`` defaults to the paper's
        ``[1024, 1024]``; Adam is fused unless ``optimizer_kwargs`` say otherwise); ``features_extractor_kwargs``
        are merged into the extractor's
    :return: the policy kwargs

    With SB3's ``"CnnPolicy"``, actor and critic get separate encoders (SB3's ``share_features_extractor=False``),
    each trained by its own loss when fine-tuned: that is kept, because sharing one (``share_features_extractor=
    True``) makes SB3 train it with the actor loss only, the reverse of RAD's (``RADSACPolicy``: the critic loss
    trains the shared encoder). Frozen (``freeze=True``), actor and critic each train their own projection on the
    same fixed convs, which encode each batch once (:class:`VPCPMExtractor`), as in RAD/CURL.
    """
    extractor_kwargs: dict[str, Any] = {"encoder": None, "freeze": freeze_mode(freeze)}
    if encoder is not None:
        reference, config = encoder_reference(encoder)
        architecture = config["architecture"]
        if features_dim is not None and features_dim != architecture["features_dim"]:
            raise IncompatibleError(
                f"features_dim={features_dim} but the encoder {encoder} outputs {architecture['features_dim']} "
                "features; leave features_dim out to use the artifact's."
            )
        features_dim = architecture["features_dim"]
        extractor_kwargs.update(encoder=reference, image_size=config["image_size"],
                                n_filters=architecture["n_filters"], n_layers=architecture["n_layers"])
    extractor_kwargs["features_dim"] = DEFAULT_FEATURES_DIM if features_dim is None else features_dim
    if output_activation is not None:
        extractor_kwargs["output_activation"] = check_output_activation(output_activation)
    extractor_kwargs.update(policy_kwargs.pop("features_extractor_kwargs", None) or {})
    optimizer_kwargs = default_optimizer_kwargs(policy_kwargs.get("optimizer_class", th.optim.Adam),
                                                policy_kwargs.pop("optimizer_kwargs", None))
    return {
        "net_arch": list(NET_ARCH),
        "features_extractor_class": VPCPMExtractor,
        **policy_kwargs,
        **({"optimizer_kwargs": optimizer_kwargs} if optimizer_kwargs else {}),
        "features_extractor_kwargs": extractor_kwargs,
    }


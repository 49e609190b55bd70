"""An encoder artifact's ``config.json`` as one typed record, parsed and bounds-checked once where it is read.

:class:`EncoderConfig` holds what the RL side needs typed (the architecture, image size, frame stack, the weights'
sha256 and dtype) and keeps the rest of the file, the provenance that model cards show (``pixel_spec``,
``objective``, ``dataset``, ``training``, ``probe``, ...), as the JSON it is. It is also a read-only mapping of
the file's JSON (``config["architecture"]``), so code and cards that read keys keep working; write a changed one
with :meth:`EncoderConfig.replace`. Versions: 1 (sb3_vpcpm 0.1 on), the only one so far; a newer one is refused
as :class:`~sb3_vpcpm.errors.IncompatibleError`, naming the upgrade.
"""

from __future__ import annotations

import copy
import dataclasses
import re
from collections.abc import Mapping
from typing import Any

from sb3_vpcpm.errors import IncompatibleError, InvalidArgumentError, InvalidRecordError
from sb3_vpcpm.serialization import RecordView, weights_torch_dtype
from sb3_vpcpm.settings import DEFAULT_OUTPUT_ACTIVATION, check_output_activation
from sb3_vpcpm.version import __version__

ARTIFACT_FORMAT = "sb3_vpcpm-encoder"
#: The version save_encoder writes; every version up to it is read.
FORMAT_VERSION = 1
#: What a config.json may hold (they are read from strangers: bounds come before any allocation).
ARCHITECTURE_BOUNDS = {"observation_shape": ((1, 48), (8, 1024)), "features_dim": (1, 4096), "n_filters": (1, 512),
                       "n_layers": (1, 16)}
#: The keys :class:`EncoderConfig` types; every other key of the file is provenance, kept as it is.
TYPED_KEYS = ("format", "format_version", "architecture", "image_size", "frame_stack", "weights_sha256",
              "weights_dtype", "package_version")
_SHA256 = re.compile(r"[0-9a-f]{64}")


@dataclasses.dataclass(frozen=True)
class Architecture:
    """What :class:`~sb3_vpcpm.encoder.PixelEncoder` is built from (``PixelEncoder(**architecture.to_dict())``)."""

    observation_shape: tuple[int, int, int]
    n_layers: int
    n_filters: int
    features_dim: int
    output_activation: str = DEFAULT_OUTPUT_ACTIVATION

    @property
    def channels(self) -> int:
        return self.observation_shape[0]

    @property
    def image_size(self) -> int:
        return self.observation_shape[1]

    def to_dict(self) -> dict[str, Any]:
        # output_activation only when it is not the default: a tanh encoder's file stays readable by older releases
        # (which refuse the key rather than misread it), as PixelEncoder.architecture() writes it
        return {"features_dim": self.features_dim, "n_filters": self.n_filters, "n_layers": self.n_layers,
                "observation_shape": list(self.observation_shape),
                **({"output_activation": self.output_activation}
                   if self.output_activation != DEFAULT_OUTPUT_ACTIVATION else {})}


@dataclasses.dataclass(frozen=True, eq=False)  # equal as mappings: when their JSON is
class EncoderConfig(RecordView):
    """An artifact's ``config.json``, typed where the RL side reads it; a read-only mapping of the file's JSON.

    :param architecture: the encoder's architecture
    :param image_size: the size of the (square) images it takes: the crop size of its pretraining
    :param frame_stack: stacked RGB frames (``channels // 3``), None for a non-RGB encoder
    :param weights_sha256: the sha256 of ``encoder.safetensors``, checked on every load
    :param weights_dtype: how the weights are stored (``float32`` or ``float16``)
    :param format_version: the version of the file (:data:`FORMAT_VERSION` when written here)
    :param package_version: the sb3_vpcpm that wrote it
    :param provenance: every other key of the file (pixel spec of the data, objective, dataset, recipe, probe)
    """

    architecture: Architecture
    image_size: int
    frame_stack: int | None
    weights_sha256: str
    weights_dtype: str
    format_version: int = FORMAT_VERSION
    package_version: str | None = __version__
    provenance: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    # --- what the RL side reads, typed -------------------------------------------------------------------------
    @property
    def pixel_spec(self) -> dict[str, Any] | None:
        """The pixels of the pretraining data (:class:`~sb3_vpcpm.envs.PixelSpec` as a dict), if recorded."""
        spec = self.provenance.get("pixel_spec")
        return dict(spec) if isinstance(spec, dict) else None

    @property
    def render_profile(self) -> str | None:
        return (self.pixel_spec or {}).get("render_profile")

    @property
    def augmentation(self) -> str | None:
        """The augmentation the encoder was pretrained under (``"random_crop"``, ``"random_shift"``), if recorded."""
        training = self.provenance.get("training")
        augmentation = training.get("augmentation") if isinstance(training, dict) else None
        name = augmentation.get("name") if isinstance(augmentation, dict) else None
        return name if isinstance(name, str) else None

    @property
    def objective(self) -> str | None:
        """The pretraining objective's name (``"vpcpm"``, ...), if recorded."""
        objective = self.provenance.get("objective")
        name = objective.get("name") if isinstance(objective, dict) else None
        return name if isinstance(name, str) else None

    # --- the file -----------------------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """The ``config.json`` object (keys sorted as save_encoder writes them)."""
        record = {**self.provenance, "format": ARTIFACT_FORMAT, "format_version": self.format_version,
                  "architecture": self.architecture.to_dict(), "image_size": self.image_size,
                  "weights_sha256": self.weights_sha256, "weights_dtype": self.weights_dtype}
        for key in ("frame_stack", "package_version"):  # written where known, as save_encoder writes them
            if getattr(self, key) is not None:
                record[key] = getattr(self, key)
        return copy.deepcopy(dict(sorted(record.items())))

    def replace(self, **keys: Any) -> EncoderConfig:
        """A copy with ``keys`` of the file set (``config.replace(probe=record)``), checked as a read one is."""
        return parse_encoder_config({**self.to_dict(), **keys})

    def json_record(self) -> dict[str, Any]:
        cached = self.__dict__.get("_json_cache")
        if cached is None:
            cached = self.to_dict()
            object.__setattr__(self, "_json_cache", cached)
        return cached



def _check_int(value: Any, low: int, high: int, what: str, source: str) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or not low <= value <= high:
        raise InvalidRecordError(f"{source}: {what} must be an integer in [{low}, {high}], got {value!r}.")
    return value


def parse_encoder_config(config: Any, source: str = "encoder config") -> EncoderConfig:
    """The :class:`EncoderConfig` of a ``config.json`` object, every typed key checked (format and version, the
    architecture's bounds, the image size and frame stack against it, the sha256, the weights' dtype).

    :raises InvalidRecordError: not an encoder config, or a key of the wrong type or out of bounds
    :raises IncompatibleError: a ``format_version`` newer than this sb3_vpcpm reads
    """
    if not isinstance(config, dict) or config.get("format") != ARTIFACT_FORMAT:
        found = config.get("format") if isinstance(config, dict) else type(config).__name__
        raise InvalidRecordError(
            f"{source} is not an sb3_vpcpm encoder config (format={str(found)[:60]!r}, expected {ARTIFACT_FORMAT!r}).")
    version = config.get("format_version")
    if not isinstance(version, int) or isinstance(version, bool) or version < 1:
        raise InvalidRecordError(f"{source} has an invalid format_version {str(version)[:60]!r}.")
    if version > FORMAT_VERSION:
        raise IncompatibleError(f"{source} has format_version {version}, newer than this sb3_vpcpm ({__version__}) "
                                f"reads ({FORMAT_VERSION}); upgrade sb3_vpcpm.")
    missing = [key for key in ("architecture", "image_size", "weights_sha256", "weights_dtype") if key not in config]
    if missing:
        raise InvalidRecordError(f"{source} lacks the keys {missing}; re-create the artifact with save_encoder.")
    architecture = config["architecture"]
    if not isinstance(architecture, dict) or not set(ARCHITECTURE_BOUNDS) <= set(architecture) <= {
            *ARCHITECTURE_BOUNDS, "output_activation"}:
        keys = sorted(map(str, architecture)) if isinstance(architecture, dict) else architecture
        raise InvalidRecordError(f"{source}: architecture must have exactly the keys {sorted(ARCHITECTURE_BOUNDS)} "
                                 f"(and optionally output_activation), got {str(keys)[:200]}.")
    try:
        output_activation = check_output_activation(architecture.get("output_activation", DEFAULT_OUTPUT_ACTIVATION))
    except InvalidArgumentError as exc:
        raise InvalidRecordError(f"{source}: architecture {exc}") from None
    shape = architecture["observation_shape"]
    if not isinstance(shape, list) or len(shape) != 3:
        raise InvalidRecordError(f"{source}: architecture.observation_shape must be [C, H, W], got {str(shape)[:100]}.")
    channels, size = ARCHITECTURE_BOUNDS["observation_shape"]
    checks = [("channels", shape[0], channels), ("image size", shape[1], size), ("image size", shape[2], size)]
    checks += [(key, architecture[key], ARCHITECTURE_BOUNDS[key]) for key in ("features_dim", "n_filters", "n_layers")]
    for name, value, (low, high) in checks:
        _check_int(value, low, high, f"architecture {name}", source)
    if shape[1] != shape[2]:
        raise InvalidRecordError(f"{source}: architecture.observation_shape must be square, got {shape}.")
    if config["image_size"] != shape[1]:
        raise InvalidRecordError(f"{source}: image_size {str(config['image_size'])[:20]} does not match "
                                 f"architecture.observation_shape {shape}.")
    frame_stack = config.get("frame_stack")
    if frame_stack is not None and (_check_int(frame_stack, 1, shape[0], "frame_stack", source) * 3 != shape[0]):
        raise InvalidRecordError(f"{source}: frame_stack {frame_stack} does not match the {shape[0]} input channels "
                                 "(3 per RGB frame).")
    sha = config["weights_sha256"]
    if not isinstance(sha, str) or not _SHA256.fullmatch(sha):
        raise InvalidRecordError(f"{source}: weights_sha256 must be 64 lowercase hex digits, got {str(sha)[:80]!r}.")
    weights_torch_dtype(config["weights_dtype"], str(source))
    package_version = config.get("package_version")
    if package_version is not None and (not isinstance(package_version, str) or len(package_version) > 64):
        raise InvalidRecordError(f"{source}: package_version must be a short string, got {str(package_version)[:80]}.")
    return EncoderConfig(
        architecture=Architecture(observation_shape=(shape[0], shape[1], shape[2]), n_layers=architecture["n_layers"],
                                  n_filters=architecture["n_filters"], features_dim=architecture["features_dim"],
                                  output_activation=output_activation),
        image_size=shape[1], frame_stack=frame_stack, weights_sha256=sha, weights_dtype=config["weights_dtype"],
        format_version=version, package_version=package_version,
        provenance={key: value for key, value in config.items() if key not in TYPED_KEYS},
    )

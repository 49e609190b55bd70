"""Pixel-reconstruction baselines: a SAC-AE autoencoder (``ae``) and a VAE (``vae``, Figure 5 of the paper).

Both use SAC-AE's deconvolutional decoder (Yarats et al., 2019), built as the mirror image of the
encoder, and SAC-AE's reconstruction target: the input frames reduced to 5 bits, dequantised with
uniform noise and shifted to [-0.5, 0.5].
"""

from __future__ import annotations

from typing import Any

import torch as th
import torch.nn.functional as F
from torch import nn

from sb3_vpcpm.encoder import PixelEncoder
from sb3_vpcpm.errors import InvalidArgumentError
from sb3_vpcpm.pretraining.objectives.base import Batch, Objective, View, feature_stats


def _decoder_init(module: nn.Module) -> None:
    """SAC-AE's init, transposed convolutions included: orthogonal linear, delta-orthogonal kernels."""
    if isinstance(module, nn.Linear):
        nn.init.orthogonal_(module.weight.data)
        module.bias.data.fill_(0.0)
    elif isinstance(module, nn.ConvTranspose2d):
        module.weight.data.fill_(0.0)
        module.bias.data.fill_(0.0)
        mid = module.weight.size(2) // 2
        nn.init.orthogonal_(module.weight.data[:, :, mid, mid], nn.init.calculate_gain("relu"))


class PixelDecoder(nn.Module):
    """SAC-AE's decoder: Linear to the encoder's last conv map, ``n_layers - 1`` stride-1 transposed
    convolutions (ReLU), then a stride-2 one back to the input channels and size (no activation).

    :param encoder: the encoder to mirror (its ``conv_output_shape``, ``n_layers``, ``n_filters`` and
        ``observation_shape``)
    """

    def __init__(self, encoder: PixelEncoder) -> None:
        super().__init__()
        channels, height, _ = encoder.observation_shape
        n_filters, map_size, _ = encoder.conv_output_shape
        self.map_shape = (n_filters, map_size, map_size)
        self.fc = nn.Linear(encoder.features_dim, n_filters * map_size * map_size)
        deconvs: list[nn.Module] = []
        for _ in range(encoder.n_layers - 1):
            deconvs += [nn.ConvTranspose2d(n_filters, n_filters, 3, stride=1), nn.ReLU()]
        # The encoder's stride-2 conv floors (H - 3) / 2, so even sizes need one row of output padding back.
        before_last = map_size + 2 * (encoder.n_layers - 1)
        output_padding = height - (2 * (before_last - 1) + 3)
        if output_padding not in (0, 1):
            raise InvalidArgumentError(f"Cannot mirror an encoder of {height}x{height} images with a stride-2 decoder.")
        deconvs.append(nn.ConvTranspose2d(n_filters, channels, 3, stride=2, output_padding=output_padding))
        self.deconvs = nn.Sequential(*deconvs)
        self.apply(_decoder_init)

    def forward(self, features: th.Tensor) -> th.Tensor:
        hidden = F.relu(self.fc(features)).view(-1, *self.map_shape)
        return self.deconvs(hidden)


def reconstruction_target(images: th.Tensor, bits: int | None) -> th.Tensor:
    """SAC-AE's ``preprocess_obs``: quantise [0, 1] images to ``bits`` bits, add uniform dequantisation
    noise, centre on 0. ``bits=None`` only centres them."""
    if bits is None:
        return images.float() - 0.5
    bins = 2**bits
    # bf16 inputs can round back to a neighbouring uint8 level; at 5 bits that moves few pixels by one bin.
    levels = th.floor(th.round(images.float() * 255) / 2 ** (8 - bits))
    return (levels + th.rand_like(levels)) / bins - 0.5


class _ReconstructionObjective(Objective):
    needs_transitions = False

    def __init__(self, encoder: PixelEncoder, action_dim: int, n_classes: int, *, crop: str,
                 target_bits: int | None, decoder_weight_lambda: float) -> None:
        super().__init__(encoder, action_dim, n_classes)
        if target_bits is not None and not 1 <= target_bits <= 8:
            raise InvalidArgumentError(f"target_bits must be in 1..8 or None, got {target_bits}")
        self.views = {"obs": View("obs", crop)}
        self.target_bits = target_bits
        self.decoder_weight_lambda = decoder_weight_lambda
        self.decoder = PixelDecoder(encoder)

    def _param_groups(self, name: str, encoder_side: list[nn.Parameter], lr: float) -> dict[str, list[dict]]:
        # SAC-AE regularises the decoder only, through Adam's weight decay.
        return {name: [{"params": encoder_side, "lr": lr},
                       {"params": list(self.decoder.parameters()), "lr": lr,
                        "weight_decay": self.decoder_weight_lambda}]}


class AE(_ReconstructionObjective):
    """SAC-AE's deterministic autoencoder: ``MSE(decoder(z), target) + latent_lambda * 0.5 * ||z||^2``.

    :param encoder: the online encoder
    :param action_dim: unused
    :param n_classes: unused
    :param crop: which crop is encoded and reconstructed, ``"random"`` or ``"center"``
    :param latent_lambda: weight of the L2 penalty on the features (SAC-AE: 1e-6)
    :param decoder_weight_lambda: Adam weight decay of the decoder (SAC-AE: 1e-7)
    :param target_bits: bit depth of the reconstruction target (SAC-AE: 5)
    """

    name = "ae"

    def __init__(self, encoder: PixelEncoder, action_dim: int, n_classes: int = 1, *, crop: str = "random",
                 latent_lambda: float = 1e-6, decoder_weight_lambda: float = 1e-7,
                 target_bits: int | None = 5) -> None:
        super().__init__(encoder, action_dim, n_classes, crop=crop, target_bits=target_bits,
                         decoder_weight_lambda=decoder_weight_lambda)
        self.latent_lambda = latent_lambda
        self.steps = ("ae",)
        self._record(crop=crop, latent_lambda=latent_lambda, decoder_weight_lambda=decoder_weight_lambda,
                     target_bits=target_bits)

    def param_groups(self, lr: float) -> dict[str, list[dict[str, Any]]]:
        return self._param_groups("ae", list(self.encoder.parameters()), lr)

    def losses(self, step: str, batch: Batch) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        obs = batch["obs"]
        z = self.encoder(obs)
        reconstruction = self.decoder(z).float()
        rec_loss = F.mse_loss(reconstruction, reconstruction_target(obs, self.target_bits))
        latent_loss = (0.5 * z.float().square().sum(dim=1)).mean()
        loss = rec_loss + self.latent_lambda * latent_loss
        return loss, {"loss/ae": loss.detach(), "loss/reconstruction": rec_loss.detach(),
                      "loss/latent_l2": latent_loss.detach(), **feature_stats(z)}


class VAE(_ReconstructionObjective):
    """A VAE on the same encoder and decoder. The encoder's output (``tanh(LayerNorm(Linear(h)))``) is the
    posterior mean, so the pretrained encoder is the VAE's deterministic path; a linear head on the conv
    features gives the log-variance. The loss is::

        MSE_per_pixel(decoder(mu + sigma * eps), target) + beta * KL(q(z|x) || N(0, I)) / n_pixels

    With ``beta=1`` this is the negative ELBO of a Gaussian decoder with variance 1/2, divided by the
    number of pixels (so the balance does not depend on the image size); ``beta > 1`` is a beta-VAE.

    :param encoder: the online encoder
    :param action_dim: unused
    :param n_classes: unused
    :param crop: which crop is encoded and reconstructed, ``"random"`` or ``"center"``
    :param beta: weight of the KL term (see above)
    :param decoder_weight_lambda: Adam weight decay of the decoder
    :param target_bits: bit depth of the reconstruction target
    :param logvar_bounds: clamp of the predicted log-variance, for stability early in training
    """

    name = "vae"

    def __init__(self, encoder: PixelEncoder, action_dim: int, n_classes: int = 1, *, crop: str = "random",
                 beta: float = 1.0, decoder_weight_lambda: float = 1e-7, target_bits: int | None = 5,
                 logvar_bounds: tuple[float, float] | list[float] = (-10.0, 4.0)) -> None:
        super().__init__(encoder, action_dim, n_classes, crop=crop, target_bits=target_bits,
                         decoder_weight_lambda=decoder_weight_lambda)
        self.beta = beta
        self.logvar_bounds = (float(logvar_bounds[0]), float(logvar_bounds[1]))
        self.logvar_head = nn.Linear(encoder.n_flatten, encoder.features_dim)
        self.steps = ("vae",)
        self._record(crop=crop, beta=beta, decoder_weight_lambda=decoder_weight_lambda,
                     target_bits=target_bits, logvar_bounds=list(self.logvar_bounds))

    def param_groups(self, lr: float) -> dict[str, list[dict[str, Any]]]:
        encoder_side = list(self.encoder.parameters()) + list(self.logvar_head.parameters())
        return self._param_groups("vae", encoder_side, lr)

    def losses(self, step: str, batch: Batch) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        obs = batch["obs"]
        conv = self.encoder.forward_conv(obs)
        mu = self.encoder.forward_head(conv).float()
        logvar = self.logvar_head(conv).float().clamp(*self.logvar_bounds)
        z = mu + th.randn_like(mu) * (0.5 * logvar).exp()
        reconstruction = self.decoder(z).float()
        rec_loss = F.mse_loss(reconstruction, reconstruction_target(obs, self.target_bits))
        kl = (-0.5 * (1 + logvar - mu.square() - logvar.exp()).sum(dim=1)).mean()
        loss = rec_loss + self.beta * kl / obs[0].numel()
        return loss, {"loss/vae": loss.detach(), "loss/reconstruction": rec_loss.detach(),
                      "loss/kl": kl.detach(), **feature_stats(mu)}

"""Encoder forward+backward time at batch 512 on 9x84x84: fp32 NCHW vs channels_last vs bf16 autocast.

    python benchmarks/bench_encoder.py [--batch-size 512] [--repeats 5] [--threads N] [--compile]

Prints a Markdown table (seconds per forward+backward and per no-grad forward, speed-up over fp32 NCHW)
and the numerical gap to fp32 NCHW: max abs difference of the features (its encoder ends with tanh: in [-1, 1]) and of
the parameter gradients, the worst per-tensor relative gradient error ``|g - g_fp32| / |g_fp32|`` (L2)
and the lowest per-tensor cosine similarity of the gradients.
bf16 rows are skipped where the CPU has no native bf16 (AVX512-BF16 / AMX): emulated bf16 is slower.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import platform
import statistics
from collections.abc import Callable

import torch as th
from _timing import time_calls  # benchmarks/ is on sys.path when a script runs

from sb3_vpcpm.encoder import PixelEncoder


def cpu_bf16_supported() -> bool:
    return th.backends.mkldnn.is_available() and bool(th.ops.mkldnn._is_mkldnn_bf16_supported())


def make_step(
    encoder: PixelEncoder,
    x: th.Tensor,
    projection: th.Tensor,
    channels_last: bool,
    bf16: bool,
    backward: bool,
) -> Callable[[], tuple[th.Tensor, list[th.Tensor]]]:
    """A closure doing one pass as a training path would: layout conversion and autocast included."""
    device_type = x.device.type

    def step() -> tuple[th.Tensor, list[th.Tensor]]:
        inputs = x.contiguous(memory_format=th.channels_last) if channels_last else x
        autocast = th.autocast(device_type, dtype=th.bfloat16) if bf16 else contextlib.nullcontext()
        grad_mode = contextlib.nullcontext() if backward else th.no_grad()
        with grad_mode, autocast:
            features = encoder(inputs)
        features = features.float()
        if not backward:
            return features, []
        encoder.zero_grad(set_to_none=True)
        (features * projection).sum().backward()
        return features.detach(), [p.grad.float().clone() for p in encoder.parameters()]

    return step


def timed(step: Callable[[], object], warmup: int, repeats: int, device: th.device) -> list[float]:
    """Wall times in seconds (see :func:`_timing.time_calls`)."""
    return [ms / 1000 for ms in time_calls(step, repeats, device, warmup=warmup)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch-size", type=int, default=512)
    parser.add_argument("--image-size", type=int, default=84)
    parser.add_argument("--frame-stack", type=int, default=3)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument(
        "--compile", action="store_true", help="also time torch.compile on the fastest setting"
    )
    args = parser.parse_args()
    if args.threads:
        th.set_num_threads(args.threads)
    device = th.device(args.device)

    th.manual_seed(0)
    shape = (3 * args.frame_stack, args.image_size, args.image_size)
    encoder = PixelEncoder(shape).to(device)
    # Images in [0, 1] quantised like uint8 / 255, as SB3 hands them over.
    x = th.randint(0, 256, (args.batch_size, *shape), device=device).float() / 255
    projection = th.randn(args.batch_size, encoder.features_dim, device=device)

    bf16_ok = device.type == "cuda" or cpu_bf16_supported()
    settings = [("fp32 NCHW", False, False), ("fp32 channels_last", True, False)]
    if bf16_ok:
        settings.append(("bf16 autocast + channels_last", True, True))

    results: dict[str, tuple[list[float], list[float]]] = {}
    outputs: dict[str, tuple[th.Tensor, list[th.Tensor]]] = {}
    for name, channels_last, bf16 in settings:
        encoder.to(memory_format=th.channels_last if channels_last else th.contiguous_format)
        train_step = make_step(encoder, x, projection, channels_last, bf16, backward=True)
        outputs[name] = train_step()
        results[name] = (
            timed(train_step, args.warmup, args.repeats, device),
            timed(
                make_step(encoder, x, projection, channels_last, bf16, backward=False), 1, args.repeats, device
            ),
        )
    if args.compile:
        name = settings[-1][0] + " + torch.compile"
        _, channels_last, bf16 = settings[-1]
        compiled = th.compile(encoder)
        step = make_step(compiled, x, projection, channels_last, bf16, backward=True)  # type: ignore[arg-type]
        outputs[name] = step()
        results[name] = (timed(step, args.warmup, args.repeats, device), [])
    encoder.to(memory_format=th.contiguous_format)

    print(
        f"PixelEncoder{tuple(shape)} forward+backward, batch {args.batch_size}, {args.repeats} repeats after "
        f"{args.warmup} warm-up; {device}, torch {th.__version__}, {th.get_num_threads()} threads, "
        f"{platform.processor() or platform.machine()}, load average {os.getloadavg()[0]:.1f}, "
        f"native bf16: {bf16_ok}\n"
    )
    base = statistics.median(results["fp32 NCHW"][0])
    print("| setting | fwd+bwd median (s) | fwd+bwd min (s) | speed-up | no-grad fwd median (s) |")
    print("|---|---|---|---|---|")
    for name, (train_times, forward_times) in results.items():
        median = statistics.median(train_times)
        forward = f"{statistics.median(forward_times):.3f}" if forward_times else "-"
        print(f"| {name} | {median:.3f} | {min(train_times):.3f} | {base / median:.2f}x | {forward} |")

    reference_out, reference_grads = outputs["fp32 NCHW"]
    names = [name for name, _ in encoder.named_parameters()]
    print(
        "\n| vs fp32 NCHW | max abs diff features | max abs diff grads | worst relative grad error (L2) "
        "| min grad cosine |"
    )
    print("|---|---|---|---|---|")
    for name, (out, grads) in outputs.items():
        if name == "fp32 NCHW":
            continue
        abs_grad = max(float((g - r).abs().max()) for g, r in zip(grads, reference_grads))
        rel = [float((g - r).norm() / r.norm().clamp_min(1e-12)) for g, r in zip(grads, reference_grads)]
        worst = max(range(len(rel)), key=rel.__getitem__)
        cosine = min(
            float(th.nn.functional.cosine_similarity(g.flatten(), r.flatten(), dim=0))
            for g, r in zip(grads, reference_grads)
        )
        print(
            f"| {name} | {float((out - reference_out).abs().max()):.2e} | {abs_grad:.2e} | "
            f"{rel[worst]:.2e} ({names[worst]}) | {cosine:.4f} |"
        )


if __name__ == "__main__":
    main()

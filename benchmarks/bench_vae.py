"""VAE throughput on this machine: frozen-encoder inference and training (frames/s).

    python benchmarks/bench_vae.py [--threads 2] [--encoder runs/vae/encoder.pt] [--seconds 3]

Uses synthetic frames (``crrl_mj.perception.synthetic``) and, without ``--encoder``, a
randomly initialised network: throughput does not depend on the weights. Prints one line per
measurement; the machine is shared, so the best of a few repeats is reported next to the
median.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import torch

from crrl_mj.perception.encoder import FrozenEncoder, save_frozen_encoder
from crrl_mj.perception.synthetic import synthetic_frames
from crrl_mj.perception.vae import VAE, VAEConfig, frames_to_class_ids, frames_to_tensor, vae_loss


def frames_per_second(
    fn: Callable[[], None], frames_per_call: int, seconds: float, repeats: int = 3
) -> tuple[float, float]:
    """(best, median) frames/s over ``repeats`` windows of about ``seconds / repeats`` each."""
    fn()  # warm-up: oneDNN picks kernels on the first call per shape
    rates = []
    for _ in range(repeats):
        calls, start = 0, time.perf_counter()
        while True:
            fn()
            calls += 1
            elapsed = time.perf_counter() - start
            if elapsed >= seconds / repeats:
                break
        rates.append(calls * frames_per_call / elapsed)
    return max(rates), statistics.median(rates)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    parser.add_argument(
        "--encoder", type=Path, help="encoder file to time (default: random weights)"
    )
    parser.add_argument("--seconds", type=float, default=3.0, help="time per measurement")
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 32, 64])
    parser.add_argument("--train-batch", type=int, default=64)
    args = parser.parse_args()

    torch.set_num_threads(args.threads)
    frames = synthetic_frames(max(max(args.batches), args.train_batch), seed=0)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")

    if args.encoder is None:
        with tempfile.TemporaryDirectory() as tmp:  # time the real load path, float16 file
            path = save_frozen_encoder(VAE().encoder, Path(tmp) / "encoder.pt")
            encoder = FrozenEncoder.load(path)
    else:
        encoder = FrozenEncoder.load(args.encoder)
    for batch in args.batches:
        chunk = frames[:batch]
        best, median = frames_per_second(
            lambda chunk=chunk: encoder.encode(chunk), batch, args.seconds
        )
        print(
            f"encode  batch {batch:3d}: {best:7.0f} frames/s best, {median:7.0f} median "
            f"({1000 * batch / best:.2f} ms per call)"
        )

    model = VAE(VAEConfig())
    optimiser = torch.optim.Adam(model.parameters(), lr=1e-3)
    train_frames = frames[: args.train_batch]
    targets = torch.from_numpy(frames_to_class_ids(train_frames)).long()

    def train_step() -> None:
        x = frames_to_tensor(train_frames, "cpu")
        terms = vae_loss(model(x), x, targets, beta=1.0)
        optimiser.zero_grad(set_to_none=True)
        terms.total.backward()
        optimiser.step()

    best, median = frames_per_second(train_step, args.train_batch, 2 * args.seconds)
    print(
        f"train   batch {args.train_batch:3d}: {best:7.0f} frames/s best, {median:7.0f} median "
        f"(forward + backward + Adam, class-logit decoder)"
    )


if __name__ == "__main__":
    main()

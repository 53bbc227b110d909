"""VAE throughput on this machine: frozen-encoder inference and training (frames/s).

    python benchmarks/bench_vae.py [--threads 2] [--encoder PATH | --random-weights] [--seconds 3]

Times the shipped encoder (``crrl_mj.perception.shipped_encoder_path()``, loaded through the
real float16 file path) at batch 1 (one vehicle per call) and batch 32 (all vehicles of a
batch of environments), unless ``--encoder`` names another file or ``--random-weights`` asks
for a randomly initialised one (throughput does not depend on the weights). Frames are
synthetic CityScapes scenes (``crrl_mj.perception.synthetic``); the cost does not depend on
their content either. Prints one line per measurement; the machine is shared, so the best of a
few repeats is reported next to the median.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

# What `import crrl_mj` sets, but it must precede torch's OpenMP start (import sorting would put
# torch first): spinning OpenMP threads next to other jobs on 2 cores made batch-1 calls ~20x
# slower in our measurements.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402

from crrl_mj.perception.encoder import (  # noqa: E402
    FrozenEncoder,
    save_frozen_encoder,
    shipped_encoder_path,
)
from crrl_mj.perception.synthetic import synthetic_frames  # noqa: E402
from crrl_mj.perception.vae import (  # noqa: E402
    VAE,
    VAEConfig,
    frames_to_class_ids,
    frames_to_tensor,
    vae_loss,
)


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
    which = parser.add_mutually_exclusive_group()
    which.add_argument(
        "--encoder", type=Path, help="encoder file to time (default: the shipped encoder)"
    )
    which.add_argument(
        "--random-weights", action="store_true", help="time a randomly initialised encoder"
    )
    parser.add_argument("--seconds", type=float, default=3.0, help="time per measurement")
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 32])
    parser.add_argument("--train-batch", type=int, default=64)
    args = parser.parse_args()

    torch.set_num_threads(args.threads)
    frames = synthetic_frames(max(max(args.batches), args.train_batch), seed=0)
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} threads, "
        f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY')}, "
        f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs"
    )

    if args.random_weights:
        with tempfile.TemporaryDirectory() as tmp:  # time the real load path, float16 file
            path = save_frozen_encoder(VAE().encoder, Path(tmp) / "encoder.pt")
            encoder = FrozenEncoder.load(path)
        print("encoder: random weights")
    else:
        encoder = FrozenEncoder.load(args.encoder or shipped_encoder_path())
        acc = encoder.metadata.get("class_accuracy")
        print(f"encoder: {encoder.path}" + (f" (held-out class accuracy {acc:.3f})" if acc else ""))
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

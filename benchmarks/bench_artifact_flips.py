"""Random single-bit flips in every kind of torch artefact the project writes and reads back:
how many load silently (the target is 0), how many are refused as damaged, and what a load's
digest check costs.

    python benchmarks/bench_artifact_flips.py [--flips 50] [--seed 0]

Files: a trainer checkpoint (``last.pt``: the shipped driver's payload written by the trainer's
saver, with its digest), the shipped ``driver.pt`` and ``encoder.pt`` (no embedded digest:
checked against ``crrl_mj/artifacts/SHA256SUMS``, here through a copy in a stand-in shipped
folder), the encoder re-saved by ``save_frozen_encoder`` (embedded digest) and a TorchScript
export. Half the flips fall in the first and last 4 KiB (zip headers, pickle, end record,
digest), half anywhere. Prints one line per file kind.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _flip_positions(size: int, n: int, rng: np.random.Generator) -> list[int]:
    edge = min(4096, size // 2)
    heads = rng.integers(0, edge, n // 4).tolist()
    tails = (size - 1 - rng.integers(0, edge, n // 4)).tolist()
    anywhere = rng.integers(0, size, n - len(heads) - len(tails)).tolist()
    return [int(p) for p in heads + tails + anywhere]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--flips", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    from crrl_mj import digest
    from crrl_mj.perception import FrozenEncoder, save_frozen_encoder
    from crrl_mj.train import artifacts
    from crrl_mj.train.export import export_driver, load_exported
    from crrl_mj.train.policy import load_checkpoint
    from crrl_mj.train.trainer import atomic_torch_save

    rng = np.random.default_rng(args.seed)
    tmp = Path(tempfile.mkdtemp(prefix="crrl_flips_"))
    shipped = tmp / "artifacts"
    shipped.mkdir()
    shutil.copy(digest.SHIPPED_SUMS, shipped / "SHA256SUMS")
    for name in ("driver.pt", "encoder.pt"):
        shutil.copy(artifacts.ARTIFACTS_DIR / name, shipped / name)
    digest.SHIPPED_DIR, digest.SHIPPED_SUMS = shipped.resolve(), shipped / "SHA256SUMS"

    last = atomic_torch_save(load_checkpoint(shipped / "driver.pt"), tmp / "last.pt")
    encoder = FrozenEncoder.load(shipped / "encoder.pt")
    resaved = save_frozen_encoder(encoder.module, tmp / "encoder.pt", encoder.metadata)
    export = export_driver(shipped / "driver.pt", tmp / "driver_ts.pt", "torchscript")
    cases = [("checkpoint last.pt (embedded digest)", last, load_checkpoint),
             ("shipped driver.pt (SHA256SUMS)", shipped / "driver.pt", load_checkpoint),
             ("shipped encoder.pt (SHA256SUMS)", shipped / "encoder.pt", FrozenEncoder.load),
             ("encoder.pt re-saved (embedded digest)", resaved, FrozenEncoder.load),
             ("TorchScript export (embedded digest)", export, load_exported)]
    print(f"{args.flips} single-bit flips per file, seed {args.seed}")
    for label, path, load in cases:
        data = path.read_bytes()
        t0 = time.perf_counter()
        load(path)
        intact_s = time.perf_counter() - t0
        silent = damaged = other = 0
        for pos in _flip_positions(len(data), args.flips, rng):
            bad = bytearray(data)
            bad[pos] ^= 1 << int(rng.integers(0, 8))
            target = path.with_name("flipped_" + path.name)
            if path.parent == shipped:
                target = path  # the stand-in shipped folder: same name, so SHA256SUMS applies
            target.write_bytes(bytes(bad))
            try:
                load(target)
                silent += 1
            except (ValueError, RuntimeError) as exc:
                one_line = "\n" not in str(exc)
                if "damaged" in str(exc) and one_line:
                    damaged += 1
                else:
                    other += 1
                    print(f"  other refusal at byte {pos}: {str(exc)[:160]}", file=sys.stderr)
            finally:
                if target == path:
                    path.write_bytes(data)
        print(f"{label}: {len(data):,} bytes, intact load {intact_s * 1e3:.0f} ms; flips loaded silently "
              f"{silent}/{args.flips}, refused as damaged {damaged}, refused otherwise {other}")
    shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

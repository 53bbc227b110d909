"""Linear probe on the frozen encoder's latent: is a vehicle or pedestrian close ahead?

    python benchmarks/bench_probe.py [--frames PATH.npz] [--encoder PATH ...] [--folds 5]

From the 95-d latent (posterior mean) of each frame, an L2 logistic regression predicts "a
vehicle or pedestrian within 15 m ahead in the camera's view" (labels from the simulator:
``ahead_vehicle_m`` / ``ahead_pedestrian_m`` of ``crrl_mj.perception.collect``; see
``crrl_mj.perception.probe``), scored by ROC AUC cross-validated over folds of whole episodes.
Prints one line per encoder (default: the shipped one): mean AUC over folds, min-max, frames,
positive rate. The issue's bar: AUC >= 0.85.

``--heldout`` keeps only the episodes the (first) encoder held out of its VAE training (the split
is recomputed from the seed and fraction its file records), so a training frames file can serve
as a probe set without a new collection. Without ``--frames`` the benchmark collects a fresh probe set first (``collect`` with
``seed=5000``, so worlds the shipped encoder was not trained on: its frames came from world
seeds 0-44; 9 episodes of 1,000 steps, ~2,300 frames, about 2 minutes on 2 cores) and keeps it
at ``runs/probe_frames.npz`` for the next run.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402

PROBE_SET = Path("runs/probe_frames.npz")
PROBE_COLLECT = ["episodes=9", "seed=5000", "progress=false"]


def main() -> int:
    import torch

    from crrl_mj.perception.encoder import FrozenEncoder, shipped_encoder_path
    from crrl_mj.perception.probe import PROBE_RANGE_M, probe_auc, probe_labels
    from crrl_mj.semantics import PALETTE

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--frames", default="", help=f"collected .npz (default: {PROBE_SET}, made if missing)"
    )
    p.add_argument(
        "--encoder", action="append", default=[], help="encoder file(s) (default: shipped)"
    )
    p.add_argument(
        "--heldout",
        action="store_true",
        help="only the episodes the first encoder held out of its training (see above)",
    )
    p.add_argument("--folds", type=int, default=5)
    p.add_argument("--l2", type=float, default=1e-2)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    if args.folds < 2:
        print(f"bench_probe: error: --folds={args.folds} must be >= 2", file=sys.stderr)
        return 1
    torch.set_num_threads(args.threads)
    frames_path = Path(args.frames) if args.frames else PROBE_SET
    if not frames_path.is_file():
        if args.frames:
            print(f"bench_probe: error: frames file not found: {frames_path}", file=sys.stderr)
            return 1
        from crrl_mj.perception.collect import main as collect_main

        print(
            f"collecting the probe set into {frames_path} ({' '.join(PROBE_COLLECT)}) ...",
            flush=True,
        )
        t0 = time.perf_counter()
        collect_main([f"out={frames_path}", *PROBE_COLLECT])
        print(f"collected in {time.perf_counter() - t0:.0f} s", flush=True)
    with np.load(frames_path, allow_pickle=False) as f:
        data = {k: f[k] for k in f.files}
    try:
        labels = probe_labels(data)
    except KeyError as exc:
        print(f"bench_probe: error: {frames_path}: {exc.args[0]}", file=sys.stderr)
        return 1
    encoders = args.encoder or [str(shipped_encoder_path())]
    keep = np.arange(len(labels))
    if args.heldout:
        from crrl_mj.perception.train_vae import split_indices

        meta = FrozenEncoder.load(encoders[0]).metadata
        tc = meta["train_config"]
        if meta["n_train"] + meta["n_val"] != len(labels) or tc["split"] != "by group":
            print(
                f"bench_probe: error: --heldout: {encoders[0]} was not trained on {frames_path} "
                f"({meta['n_train'] + meta['n_val']} frames, split {tc['split']})",
                file=sys.stderr,
            )
            return 1
        _, keep = split_indices(len(labels), tc["val_fraction"], tc["seed"], data["episode"])
        assert len(keep) == meta["n_val"]
    labels = labels[keep]
    groups = data["episode"][keep]
    frames = PALETTE[data["classes"][keep]]
    print(
        f"probe set {frames_path}: {len(labels)} frames, {len(np.unique(groups))} episodes, "
        f"label = vehicle or pedestrian < {PROBE_RANGE_M:.0f} m ahead in view: "
        f"{100 * labels.mean():.1f} % positive; {args.folds}-fold CV by episode, l2={args.l2}"
        + (f"; held-out episodes of {encoders[0]} only" if args.heldout else "")
    )
    for enc_path in encoders:
        encoder = FrozenEncoder.load(enc_path)
        t0 = time.perf_counter()
        latents = encoder.encode(frames)
        aucs = probe_auc(latents, labels, groups, k=args.folds, l2=args.l2)
        print(
            f"{enc_path}: AUC {np.mean(aucs):.3f} (folds {min(aucs):.3f}-{max(aucs):.3f}); "
            f"bar >= 0.85 {'met' if np.mean(aucs) >= 0.85 else 'NOT met'} "
            f"[{time.perf_counter() - t0:.0f} s]",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

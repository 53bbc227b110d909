"""Train the VAE on segmentation frames and save the frozen encoder (SPEC 4).

    python -m crrl_mj.perception.train_vae frames=data/frames.npz out=runs/vae epochs=30

Writes into ``out``: ``encoder.pt`` (the frozen encoder, see ``encoder.py``),
``reconstruction.png`` (held-out frames, input | reconstruction per row) and
``train_vae.json`` (config, per-epoch history, metrics, command, git revision).
Run ``--help`` for every key.
"""

from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader
from tqdm import tqdm

from crrl_mj.perception.encoder import (
    ENCODER_FILENAME,
    EncoderFileError,
    FrozenEncoder,
    save_frozen_encoder,
)
from crrl_mj.perception.vae import (
    FRAME_HW,
    VAE,
    VAEConfig,
    VAEOutput,
    check_frames,
    frames_to_class_ids,
    frames_to_tensor,
    predicted_class_ids,
    vae_loss,
)
from crrl_mj.semantics import NUM_CLASSES, PALETTE, SemanticClass

PREVIEW_FILENAME = "reconstruction.png"
LOG_FILENAME = "train_vae.json"
TABLE_FILENAME = "per_class.md"


@dataclass
class TrainResult:
    """What one ``train_vae`` call produced."""

    encoder_path: Path
    preview_path: Path
    log_path: Path
    #: fraction of held-out pixels whose decoded class (from z = mu) equals the input's
    class_accuracy: float
    #: mean over classes present in the held-out frames of that class's pixel recall
    mean_class_recall: float
    per_class_recall: dict[str, float]
    #: held-out intersection over union per class present (in the frames or the decoding)
    per_class_iou: dict[str, float]
    #: one dict per epoch: train_loss, train_recon, train_kl, val_loss, val_class_accuracy,
    #: val_recall (per class), lr_end (and select_class_accuracy / select_recall with a
    #: selection split)
    history: list[dict]
    n_train: int
    n_val: int
    seconds: float
    model: VAE = field(repr=False)
    #: the epoch (1-based) whose weights were saved: the last, or the one ``select_epoch`` chose
    epoch: int = 0
    #: frames of the selection split (0 without ``select_epoch``)
    n_select: int = 0
    #: with ``test_frames``: their pixel accuracy, per-class recall and IoU at the saved epoch
    test: dict[str, Any] | None = None


def _git_revision() -> str:
    """Git revision of the source tree (``unknown`` outside a checkout); ``+dirty`` if modified."""
    here = Path(__file__).resolve().parent
    try:
        rev = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=10
        )
        if rev.returncode != 0:
            return "unknown"
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=here,
            capture_output=True,
            text=True,
            timeout=10,
        )
        return rev.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def split_indices(
    n: int, val_fraction: float, seed: int, groups: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Seeded train / held-out split of ``n`` frames.

    With ``groups`` (e.g. the episode of each frame) whole groups are held out: consecutive
    simulator frames are near-duplicates, so a per-frame split would measure memorisation.
    At least one frame is held out and one kept for training.
    """
    if n < 2:
        raise ValueError(f"need at least 2 frames for a train / held-out split, got {n}")
    rng = np.random.default_rng(seed)
    if groups is None:
        order = rng.permutation(n)
        n_val = min(max(1, round(n * val_fraction)), n - 1)
        return np.sort(order[n_val:]), np.sort(order[:n_val])
    groups = np.asarray(groups)
    if groups.shape != (n,):
        raise ValueError(f"groups must have shape ({n},), got {groups.shape}")
    unique = rng.permutation(np.unique(groups))
    if len(unique) < 2:
        raise ValueError("need at least 2 groups (episodes) to hold some out")
    n_val_groups = min(max(1, round(len(unique) * val_fraction)), len(unique) - 1)
    is_val = np.isin(groups, unique[:n_val_groups])
    return np.flatnonzero(~is_val), np.flatnonzero(is_val)


@torch.inference_mode()
def evaluate(
    model: VAE,
    frames: torch.Tensor,
    class_ids: torch.Tensor,
    *,
    beta: float,
    batch_size: int,
    device: torch.device,
) -> tuple[float, np.ndarray]:
    """Held-out loss (decoding z = mu) and a (NUM_CLASSES, NUM_CLASSES) confusion matrix."""
    was_training = model.training
    model.eval()
    confusion = np.zeros((NUM_CLASSES, NUM_CLASSES), np.int64)
    loss_sum = 0.0
    try:
        for start in range(0, len(frames), batch_size):
            x = frames_to_tensor(frames[start : start + batch_size], device).contiguous(
                memory_format=torch.channels_last
            )
            target = class_ids[start : start + batch_size].to(device).long()
            out = model(x, sample=False)
            loss_sum += float(vae_loss(out, x, target, beta=beta).total) * len(x)
            pred = predicted_class_ids(out.logits, model.config.recon).astype(np.int64)
            true = target.cpu().numpy()
            confusion += np.bincount(
                true.ravel() * NUM_CLASSES + pred.ravel(), minlength=NUM_CLASSES**2
            ).reshape(NUM_CLASSES, NUM_CLASSES)
    finally:
        model.train(was_training)
    return loss_sum / max(len(frames), 1), confusion


def per_class_metrics(confusion: np.ndarray) -> tuple[dict[str, float], dict[str, float]]:
    """Recall and IoU per class from a (true, predicted) confusion matrix.

    Recall ``TP / (TP + FN)`` for classes present in the frames; IoU ``TP / (TP + FP + FN)``
    for classes present in the frames or the decoding. Keys are lower-case class names.
    """
    tp = np.diag(confusion).astype(np.float64)
    true = confusion.sum(axis=1)
    pred = confusion.sum(axis=0)
    recall, iou = {}, {}
    for c in range(NUM_CLASSES):
        name = SemanticClass(c).name.lower()
        if true[c] > 0:
            recall[name] = float(tp[c] / true[c])
        if true[c] + pred[c] > 0:
            iou[name] = float(tp[c] / (true[c] + pred[c] - tp[c]))
    return recall, iou


def per_class_table(
    confusion: np.ndarray, *, accuracy: float | None = None, title: str | None = None
) -> str:
    """Markdown table of every ``SemanticClass``: pixel share, recall and IoU (held-out)."""
    recall, iou = per_class_metrics(confusion)
    share = confusion.sum(axis=1) / max(int(confusion.sum()), 1)
    lines = [f"**{title}**", ""] if title else []
    lines += ["| class | pixel share | recall | IoU |", "|---|---|---|---|"]
    for c in range(NUM_CLASSES):
        name = SemanticClass(c).name.lower()
        r = f"{recall[name]:.3f}" if name in recall else "n/a (absent)"
        i = f"{iou[name]:.3f}" if name in iou else "n/a (absent)"
        lines.append(f"| {name} | {100 * share[c]:.3f} % | {r} | {i} |")
    if accuracy is not None:
        lines += [
            "",
            f"Pixel accuracy {accuracy:.4f}; mean recall over the classes present "
            f"{np.mean(list(recall.values())):.3f}, mean IoU {np.mean(list(iou.values())):.3f}.",
        ]
    return "\n".join(lines) + "\n"


def preview_order(class_ids: np.ndarray, max_rows: int = 8) -> np.ndarray:
    """Indices of up to ``max_rows`` frames for the preview: obstacles first.

    A third each: the frames with the most pedestrian pixels, the most vehicle pixels, the
    most pole + static-prop pixels (each among frames that have some), the rest filled with
    evenly spaced frames, so the grid shows how the small classes are reconstructed.
    """
    n = len(class_ids)
    counts = {
        c: (class_ids == c).reshape(n, -1).sum(axis=1)
        for c in (
            SemanticClass.PEDESTRIAN,
            SemanticClass.VEHICLE,
            SemanticClass.POLE,
            SemanticClass.STATIC,
        )
    }
    groups = (
        counts[SemanticClass.PEDESTRIAN],
        counts[SemanticClass.VEHICLE],
        counts[SemanticClass.POLE] + counts[SemanticClass.STATIC],
    )
    chosen: list[int] = []
    per_group = max(1, max_rows // 4)
    for count in groups:
        picked = 0
        for i in np.argsort(-count, kind="stable"):
            if picked == per_group or count[i] == 0:
                break
            if int(i) not in chosen:
                chosen.append(int(i))
                picked += 1
    for i in np.linspace(0, n - 1, num=min(n, max_rows)).astype(int):
        if len(chosen) >= min(n, max_rows):
            break
        if int(i) not in chosen:
            chosen.append(int(i))
    for i in range(n):  # only for tiny sets where the spaced indices collide
        if len(chosen) >= min(n, max_rows):
            break
        if i not in chosen:
            chosen.append(i)
    return np.asarray(chosen[:max_rows], dtype=np.int64)


def save_preview(
    model: VAE, frames: np.ndarray, path: Path, *, max_rows: int = 8, scale: int = 2
) -> Path:
    """Write a PNG with one held-out frame per row: input | reconstruction (atomically).

    Rows: ``preview_order`` (frames with pedestrians, vehicles, poles and props first).
    """
    import imageio.v3 as iio  # only needed here; keeps `import crrl_mj.perception` light

    sample = frames[preview_order(frames_to_class_ids(frames), max_rows)]
    recon = model.reconstruct(sample)
    gap = np.full((sample.shape[1], 4, 3), 255, np.uint8)
    rows = [np.concatenate([a, gap, b], axis=1) for a, b in zip(sample, recon, strict=True)]
    hgap = np.full((4, rows[0].shape[1], 3), 255, np.uint8)
    image = np.concatenate([r for row in rows for r in (row, hgap)][:-1], axis=0)
    image = image.repeat(scale, axis=0).repeat(scale, axis=1)  # 80x160 is tiny on screen
    tmp = path.with_name(f".{path.name}.tmp")
    iio.imwrite(tmp, image, extension=".png")
    os.replace(tmp, path)
    return path


def train_vae(
    frames: np.ndarray,
    *,
    epochs: int = 30,
    batch_size: int = 64,
    lr: float = 1e-3,
    beta: float = 1.0,
    seed: int = 0,
    lr_schedule: str = "cosine",
    warmup_steps: int = 200,
    class_weighting: str = "sqrt_inverse",
    weight_power_end: float | None = None,
    out_dir: str | os.PathLike[str],
    progress: bool = True,
    val_fraction: float = 0.1,
    groups: np.ndarray | None = None,
    config: VAEConfig | None = None,
    device: str | torch.device = "cpu",
    command: str | None = None,
    select_epoch: str = "last",
    select_fraction: float = 0.1,
    frozen_encoder: str | os.PathLike[str] | FrozenEncoder | None = None,
    test_frames: np.ndarray | None = None,
) -> TrainResult:
    """Train a VAE on ``frames`` (N, 80, 160, 3) uint8 and save its frozen encoder.

    Deterministic from ``seed`` on CPU with a fixed torch thread count: the seed drives
    weight init (under a forked RNG, torch's global RNG is left as it was), the shuffling
    (a seeded DataLoader generator), the reparameterisation noise and the held-out split.
    ``groups`` (per-frame episode ids) makes the held-out split by whole episodes.
    Refuses to start (``FileExistsError``) if ``out_dir`` already holds an encoder file.
    Metrics: see ``TrainResult``; they are computed on held-out frames, decoding z = mu.

    Learning rate: ``lr_schedule="cosine"`` (default) warms up linearly over the first
    ``warmup_steps`` gradient steps (at most a tenth of all steps) and then decays along a
    cosine to ``lr / 100`` at the last step; ``"constant"`` keeps ``lr``. For a fixed epoch
    budget the decay is worth several points of held-out class accuracy over a constant
    rate, which keeps bouncing around the optimum at the end of training.

    Class imbalance: road, sky and buildings cover ~70 % of the pixels, road lines, poles,
    pedestrians and props ~1.5 %; an unweighted cross-entropy reaches > 90 % pixel accuracy
    while never drawing the thin, rare classes. ``class_weighting="sqrt_inverse"`` weights
    each pixel's cross-entropy by ``sqrt(median frequency / frequency)`` of its class
    (training-frame frequencies, rescaled to a mean weight of 1 per pixel so the loss keeps its
    scale relative to the KL, clipped to [0.1, 10]); ``"inverse"`` uses ``median frequency /
    frequency`` (median-frequency balancing, same rescaling and clipping); ``"none"``
    is the plain per-pixel cross-entropy (the default before issue 13; ``sqrt_inverse`` is the
    default since, the shipped encoder's loss, measured effect in
    ``crrl_mj/artifacts/PROVENANCE.md``). ``weight_power_end`` anneals the weighting: the
    power (0.5 or 1) moves linearly, epoch by epoch, to this value at the last epoch (e.g.
    0.25: milder weights at the end, so the decoder stops over-painting the thin classes once
    the encoder has learned to represent them; ``None``: a fixed power). The held-out
    metrics are always unweighted. Besides
    the log and preview, ``per_class.md`` gets the held-out recall and IoU of every class.

    Epoch selection: ``select_epoch="last"`` (default) saves the weights after the last
    epoch. ``"criteria"`` carves a *selection split* out of the training frames
    (``select_fraction`` of the training episodes, by a second seeded split; those frames are
    not trained on and are disjoint from the reported held-out split, which stays the same
    episodes as with ``"last"``), evaluates every epoch on it, and keeps the weights of the
    epoch chosen by ``selection_key`` on the selection split's figures (see
    ``SELECTION_BARS``). All reported metrics, the table and the preview are the held-out
    split's at that epoch; the held-out figures never influence the choice. Why: with an
    annealed weighting the rare classes' recall peaks mid-run while pixel accuracy still
    rises, so the last epoch is not necessarily the best trade-off.

    Decoder only: ``frozen_encoder`` (a file written by ``train_vae``, or that file already
    loaded as a ``FrozenEncoder``) loads that encoder,
    freezes it (weights, and BatchNorm's running statistics: it stays in eval mode) and
    trains a fresh decoder from its posterior means (z = mu, the latent the policy reads and
    the metrics decode). The latent is bit-identical to the file's, so a driver trained on
    that encoder, and the latent probe, stay valid; what changes is how much of what the
    latent holds a decoder draws, i.e. the per-class table. The saved ``encoder.pt`` has the
    same weights and this run's metrics (``frozen_encoder`` in its metadata names the source
    file, its sha256 and its own training command, nested when that file was itself made by a
    decoder-only run). It is like the decoder fine-tuning of Stable Diffusion's VAE (ft-EMA /
    ft-MSE), which froze the encoder so the latent space stayed that of the trained model
    (here the decoder is trained afresh). ``beta`` only scales the constant KL in the logged
    losses. The held-out split is this run's (from ``seed``, ``val_fraction`` and ``frames``);
    it holds out the same frames as the encoder's own run only if those are the same, which
    nothing checks (the record keeps that run's seed and split sizes), so pass ``test_frames``
    of worlds the encoder never saw for a clean figure. Raises ``FileNotFoundError`` /
    ``EncoderFileError`` for a missing / unusable file and ``ValueError`` when its
    architecture differs from ``config`` (before anything is written).

    ``test_frames`` (e.g. frames of worlds that ``frames`` does not contain) are evaluated
    once, at the saved epoch: a second table in ``per_class.md`` and ``test`` in the log and
    metadata. They never enter training or the epoch choice.
    """
    check_frames(frames)
    if test_frames is not None:
        check_frames(test_frames, name="test_frames")
    if epochs < 1 or batch_size < 1:
        raise ValueError(f"epochs and batch_size must be >= 1, got {epochs}, {batch_size}")
    if not 0.0 < val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in (0, 1), got {val_fraction}")
    if lr <= 0 or beta < 0:
        raise ValueError(f"need lr > 0 and beta >= 0, got lr={lr}, beta={beta}")
    if class_weighting not in CLASS_WEIGHTINGS:
        raise ValueError(
            f"class_weighting must be one of {', '.join(CLASS_WEIGHTINGS)}, got {class_weighting!r}"
        )
    if select_epoch not in SELECT_EPOCHS:
        raise ValueError(
            f"select_epoch must be one of {', '.join(SELECT_EPOCHS)}, got {select_epoch!r}"
        )
    if select_epoch == "criteria" and not 0.0 < select_fraction < 1.0:
        raise ValueError(f"select_fraction must be in (0, 1), got {select_fraction}")
    if weight_power_end is not None and not 0.0 <= weight_power_end <= 1.0:
        raise ValueError(f"weight_power_end must be in [0, 1], got {weight_power_end}")
    if lr_schedule not in LR_SCHEDULES or warmup_steps < 0:
        raise ValueError(
            f"lr_schedule must be one of {', '.join(LR_SCHEDULES)} and warmup_steps >= 0, "
            f"got {lr_schedule!r}, {warmup_steps}"
        )
    out_dir = Path(out_dir)
    encoder_path = out_dir / ENCODER_FILENAME
    if encoder_path.exists():
        raise FileExistsError(
            f"{encoder_path} already exists; choose another out dir or delete it first"
        )
    source = None
    if frozen_encoder is not None:
        source = _load_frozen_source(frozen_encoder, config)
        config = source["config"]
    out_dir.mkdir(parents=True, exist_ok=True)
    config = config or VAEConfig()
    device = torch.device(device)
    started = time.perf_counter()

    train_idx, val_idx = split_indices(len(frames), val_fraction, seed, groups)
    select_idx = np.zeros(0, np.int64)
    if select_epoch == "criteria":
        keep, pick = split_indices(
            len(train_idx),
            select_fraction,
            seed + 3,
            None if groups is None else np.asarray(groups)[train_idx],
        )
        train_idx, select_idx = train_idx[keep], train_idx[pick]
    # Targets once up front as uint8 class ids (1/3 of the frames' memory).
    all_ids = torch.from_numpy(frames_to_class_ids(frames))
    all_frames = torch.from_numpy(frames)  # shares memory; batches are gathered by index
    val_frames, val_ids = all_frames[val_idx], all_ids[val_idx]
    select_frames, select_ids = all_frames[select_idx], all_ids[select_idx]
    weights = None
    counts = None
    powers = [0.0] * epochs
    if class_weighting != "none" and config.recon == "class":
        counts = np.bincount(all_ids[train_idx].numpy().ravel(), minlength=NUM_CLASSES)
        powers = weight_powers(
            {"sqrt_inverse": 0.5, "inverse": 1.0}[class_weighting], weight_power_end, epochs
        )

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        # channels-last convolutions train ~1.3x faster on CPU (oneDNN) than NCHW; same model
        model = VAE(config).to(device, memory_format=torch.channels_last)
    latents = None
    if source is not None:
        model.encoder.load_state_dict(source["state_dict"], strict=True)
        model.encoder.requires_grad_(False)
        # posterior (mu, logvar) of every frame, once: the frozen encoder never changes
        latents = _posteriors(model.encoder, all_frames, device)
    trained = model.decoder if source is not None else model
    optimiser = torch.optim.Adam(trained.parameters(), lr=lr)
    noise = torch.Generator(device=device).manual_seed(seed + 1)
    shuffle = torch.Generator().manual_seed(seed + 2)
    # The loader yields index batches only: indexing the uint8 tensor with a whole batch is
    # far cheaper than collating per-sample tensors. BatchNorm needs > 1 frame per batch.
    loader = DataLoader(
        torch.from_numpy(train_idx),
        batch_size=batch_size,
        shuffle=True,
        generator=shuffle,
        drop_last=len(train_idx) > batch_size,
    )
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimiser, lr_factor(lr_schedule, total_steps=epochs * len(loader), warmup=warmup_steps)
    )

    history: list[dict[str, float]] = []
    best: tuple | None = None  # (key, epoch, state_dict copy, held-out confusion, accuracy)
    epoch_bar = tqdm(range(epochs), desc="vae epochs", unit="epoch", disable=not progress)
    for epoch in epoch_bar:
        model.train()
        if source is not None:
            model.encoder.eval()  # keep BatchNorm's running statistics as loaded
        if counts is not None:
            weights = torch.from_numpy(
                class_weights_from_frequencies(counts, power=powers[epoch])
            ).to(device)
        sums = np.zeros(3)
        seen = 0
        batch_bar = tqdm(
            loader,
            desc=f"epoch {epoch + 1}/{epochs}",
            unit="batch",
            leave=False,
            disable=not progress,
        )
        for idx in batch_bar:
            target = all_ids[idx].to(device).long()
            if latents is not None:
                mu, logvar = latents[0][idx], latents[1][idx]
                out = VAEOutput(model.decoder(mu), mu, logvar)
                # class mode: the second argument only gives the batch size
                terms = vae_loss(out, mu, target, beta=beta, class_weights=weights)
            else:
                x = frames_to_tensor(all_frames[idx], device).contiguous(
                    memory_format=torch.channels_last
                )
                out = model(x, generator=noise)
                terms = vae_loss(out, x, target, beta=beta, class_weights=weights)
            optimiser.zero_grad(set_to_none=True)
            terms.total.backward()
            optimiser.step()
            scheduler.step()
            batch_terms = [float(t.detach()) for t in terms]
            sums += np.multiply(batch_terms, len(idx))
            seen += len(idx)
            batch_bar.set_postfix(refresh=False, loss=f"{batch_terms[0]:.1f}", kl=f"{batch_terms[2]:.1f}")
        val_loss, confusion = evaluate(
            model, val_frames, val_ids, beta=beta, batch_size=max(batch_size, 64), device=device
        )
        accuracy = float(np.trace(confusion) / max(confusion.sum(), 1))
        epoch_recall, _ = per_class_metrics(confusion)
        train_loss, train_recon, train_kl = (sums / max(seen, 1)).tolist()
        history.append(
            {
                "epoch": epoch + 1,
                "train_loss": train_loss,
                "train_recon": train_recon,
                "train_kl": train_kl,
                "val_loss": val_loss,
                "val_class_accuracy": accuracy,
                "val_recall": {k: round(v, 4) for k, v in epoch_recall.items()},
                "lr_end": float(optimiser.param_groups[0]["lr"]),
                "weight_power": round(powers[epoch], 4),
            }
        )
        if select_epoch == "criteria":
            _, select_confusion = evaluate(
                model,
                select_frames,
                select_ids,
                beta=beta,
                batch_size=max(batch_size, 64),
                device=device,
            )
            select_accuracy = float(np.trace(select_confusion) / max(select_confusion.sum(), 1))
            select_recall, _ = per_class_metrics(select_confusion)
            history[-1]["select_class_accuracy"] = select_accuracy
            history[-1]["select_recall"] = {k: round(v, 4) for k, v in select_recall.items()}
            key = selection_key(select_accuracy, select_recall)
            history[-1]["select_key"] = [round(float(k), 4) for k in key]
            if best is None or key > best[0]:
                state = {k: v.detach().clone() for k, v in model.state_dict().items()}
                best = (key, epoch + 1, state, confusion.copy(), accuracy)
        epoch_bar.set_postfix(
            loss=f"{train_loss:.1f}", val=f"{val_loss:.1f}", acc=f"{accuracy:.3f}"
        )

    chosen_epoch = epochs
    if best is not None:
        _, chosen_epoch, state, confusion, accuracy = best
        model.load_state_dict(state)
    per_class, per_class_iou = per_class_metrics(confusion)
    mean_recall = float(np.mean(list(per_class.values())))
    test = test_confusion = None
    if test_frames is not None:
        _, test_confusion = evaluate(
            model,
            torch.from_numpy(test_frames),
            torch.from_numpy(frames_to_class_ids(test_frames)),
            beta=beta,
            batch_size=max(batch_size, 64),
            device=device,
        )
        test_recall, test_iou = per_class_metrics(test_confusion)
        test = {
            "n": len(test_frames),
            "class_accuracy": float(np.trace(test_confusion) / max(test_confusion.sum(), 1)),
            "per_class_recall": test_recall,
            "per_class_iou": test_iou,
        }
    model.eval()  # the returned model is for inspection / reconstruction, not more training
    seconds = time.perf_counter() - started
    train_config = {
        "epochs": epochs,
        "batch_size": batch_size,
        "lr": lr,
        "beta": beta,
        "seed": seed,
        "lr_schedule": lr_schedule,
        "warmup_steps": warmup_steps,
        "class_weighting": class_weighting,
        "weight_power_end": weight_power_end,
        # the weights of the last epoch (the first epoch's differ when annealed)
        "class_weights": None if weights is None else [round(float(w), 4) for w in weights],
        "val_fraction": val_fraction,
        "select_epoch": select_epoch,
        "select_fraction": select_fraction if select_epoch == "criteria" else None,
        "split": "by group" if groups is not None else "by frame",
        "device": str(device),
        "torch_threads": torch.get_num_threads(),
        "decoder_only": source is not None,
    }
    metadata: dict[str, Any] = {
        "vae_config": config.to_dict(),
        "train_config": train_config,
        "seed": seed,
        "epochs": epochs,
        "epoch": chosen_epoch,
        "class_accuracy": accuracy,
        "mean_class_recall": mean_recall,
        "per_class_recall": per_class,
        "per_class_iou": per_class_iou,
        "n_train": len(train_idx),
        "n_val": len(val_idx),
        "n_select": len(select_idx),
        "input": "(N, 80, 160, 3) uint8 CityScapes colours, scaled to [0, 1], NCHW",
        "output": "posterior mean mu",
        "command": command or f"train_vae({_describe_call(frames, train_config)})",
        "git_rev": _git_revision(),
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "train_seconds": round(seconds, 1),
        "torch_version": str(torch.__version__),
    }
    if source is not None:
        metadata["frozen_encoder"] = source["record"]
    if test is not None:
        metadata["test"] = test
    preview_path = save_preview(model, frames[val_idx], out_dir / PREVIEW_FILENAME)
    log_path = out_dir / LOG_FILENAME
    log = {**metadata, "confusion": confusion.tolist(), "history": history}
    if test_confusion is not None:
        log["test_confusion"] = test_confusion.tolist()
    tmp = log_path.with_name(f".{log_path.name}.tmp")
    tmp.write_text(json.dumps(log, indent=2) + "\n")
    os.replace(tmp, log_path)
    table_path = out_dir / TABLE_FILENAME
    tmp = table_path.with_name(f".{table_path.name}.tmp")
    tmp.write_text(
        per_class_table(
            confusion,
            accuracy=accuracy,
            title=f"Held-out per-class metrics ({len(val_idx)} frames, decoding z = mu, "
            f"epoch {chosen_epoch} of {epochs}, class_weighting={class_weighting}"
            + ("" if weight_power_end is None else f", power -> {weight_power_end}")
            + ("" if source is None else f", decoder only on the frozen {source['record']['path']}")
            + ")",
        )
        + (
            ""
            if test_confusion is None
            else "\n"
            + per_class_table(
                test_confusion,
                accuracy=test["class_accuracy"],
                title=f"Test frames ({len(test_frames)} frames of test_frames=, evaluated once "
                f"at the saved epoch, decoding z = mu)",
            )
        )
    )
    os.replace(tmp, table_path)
    # Last, so an encoder file on disk always comes with its preview and log.
    save_frozen_encoder(model.encoder, encoder_path, metadata)
    return TrainResult(
        encoder_path=encoder_path,
        preview_path=preview_path,
        log_path=log_path,
        class_accuracy=accuracy,
        mean_class_recall=mean_recall,
        per_class_recall=per_class,
        per_class_iou=per_class_iou,
        history=history,
        n_train=len(train_idx),
        n_val=len(val_idx),
        seconds=seconds,
        model=model,
        epoch=chosen_epoch,
        n_select=len(select_idx),
        test=test,
    )


def _load_frozen_source(
    encoder: str | os.PathLike[str] | FrozenEncoder, config: VAEConfig | None
) -> dict[str, Any]:
    """The encoder of ``train_vae(frozen_encoder=...)``: config, fp32 weights, a record.

    ``ValueError`` if ``config`` (when given) differs from the file's architecture, if the
    file's reconstruction mode is not ``class`` (the decoder-only loss needs class targets),
    or if a ``FrozenEncoder`` was not loaded from a file (the record needs its bytes).
    """
    import hashlib

    # FileNotFoundError / EncoderFileError name the path
    loaded = encoder if isinstance(encoder, FrozenEncoder) else FrozenEncoder.load(encoder)
    if loaded.path is None:
        raise ValueError("frozen_encoder must come from a file (FrozenEncoder.load)")
    path = Path(loaded.path)
    if config is not None and config.to_dict() != loaded.config.to_dict():
        raise ValueError(
            f"frozen_encoder {path} has config {loaded.config.to_dict()}, "
            f"which differs from the requested {config.to_dict()}"
        )
    if loaded.config.recon != "class":
        raise ValueError(f"frozen_encoder {path} has recon={loaded.config.recon!r}; need 'class'")
    meta = loaded.metadata
    record = {
        "path": str(path),
        "sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
        **{k: meta.get(k) for k in ("command", "git_rev", "created", "epochs", "epoch")},
        "seed": meta.get("seed"),
        "split": {k: meta.get(k) for k in ("n_train", "n_val", "n_select")},
        "class_accuracy": meta.get("class_accuracy"),
        "per_class_recall": meta.get("per_class_recall"),
        # a decoder-only file: the run that made the weights is one level down
        "frozen_encoder": meta.get("frozen_encoder"),
    }
    return {
        "config": loaded.config,
        "state_dict": loaded.module.state_dict(),
        "record": record,
    }


@torch.inference_mode()
def _posteriors(
    encoder: torch.nn.Module, frames: torch.Tensor, device: torch.device, batch_size: int = 256
) -> tuple[torch.Tensor, torch.Tensor]:
    """(mu, logvar) of every frame under ``encoder`` in eval mode (fp32, on ``device``)."""
    was_training = encoder.training
    encoder.eval()
    mus, logvars = [], []
    try:
        for start in range(0, len(frames), batch_size):
            x = frames_to_tensor(frames[start : start + batch_size], device)
            mu, logvar = encoder(x)
            mus.append(mu)
            logvars.append(logvar)
    finally:
        encoder.train(was_training)
    return torch.cat(mus).clone(), torch.cat(logvars).clone()


#: Epoch-selection rules of ``train_vae`` (see its docstring).
SELECT_EPOCHS = ("last", "criteria")
#: Bars of ``select_epoch="criteria"`` (issue 13's Show criteria): pixel accuracy and
#: per-class recall on the selection split.
SELECTION_BARS: dict[str, float] = {
    "accuracy": 0.92,
    "vehicle": 0.6,
    "pedestrian": 0.4,
    "road_line": 0.4,
    "pole": 0.3,
    "static": 0.3,
}


def selection_key(accuracy: float, recall: dict[str, float]) -> tuple[float, float]:
    """Sort key of one epoch for ``select_epoch="criteria"`` (larger is better).

    An epoch that meets every bar of ``SELECTION_BARS`` beats one that does not; among
    epochs that meet them all, the higher pixel accuracy wins; among the others, the larger
    worst ratio ``figure / bar`` (the epoch closest to meeting them all). A class absent from
    the selection frames counts as met.
    """
    figures = {"accuracy": accuracy, **recall}
    worst = min(figures.get(name, bar) / bar for name, bar in SELECTION_BARS.items())
    return (1.0, accuracy) if worst >= 1.0 else (0.0, worst)


#: Per-class loss weightings of ``train_vae`` (see its docstring).
CLASS_WEIGHTINGS = ("none", "sqrt_inverse", "inverse")


def class_weights_from_frequencies(
    counts: np.ndarray, clip: tuple[float, float] = (0.1, 10.0), power: float = 0.5
) -> np.ndarray:
    """Per-class cross-entropy weights ``(median / frequency) ** power`` from pixel ``counts``.

    ``power=0.5`` is ``sqrt_inverse``, ``power=1`` ``inverse`` (median-frequency balancing,
    Eigen & Fergus 2015).

    The median is over the classes present; absent classes get weight 1 (they never occur
    as a target, so it does not matter). Weights are rescaled so that their pixel-weighted
    mean is 1 (the weighted loss keeps the plain one's scale, so ``beta`` keeps its meaning)
    and then clipped to ``clip``, which bounds the weight of a class seen on a handful of
    pixels.
    """
    counts = np.asarray(counts, dtype=np.float64)
    present = counts > 0
    if not present.any():
        return np.ones(len(counts), np.float32)
    freq = counts / counts.sum()
    weights = np.ones(len(counts))
    weights[present] = (np.median(freq[present]) / freq[present]) ** power
    weights /= float((freq * weights).sum())
    return np.clip(weights, *clip).astype(np.float32)


def weight_powers(start: float, end: float | None, epochs: int) -> list[float]:
    """Per-epoch class-weighting powers: ``start`` to ``end`` linearly (``None``: constant)."""
    if end is None or epochs == 1:
        return [float(start)] * epochs if end is None else [float(end)]
    return [float(start + (end - start) * e / (epochs - 1)) for e in range(epochs)]


#: Learning-rate schedules of ``train_vae`` (see its docstring).
LR_SCHEDULES = ("cosine", "constant")
#: The cosine schedule ends at this fraction of the peak learning rate.
COSINE_FINAL_FRACTION = 0.01


def lr_factor(schedule: str, *, total_steps: int, warmup: int):
    """Multiplier of the base learning rate per gradient step (for ``LambdaLR``)."""
    if schedule == "constant":
        return lambda step: 1.0
    total = max(total_steps, 1)
    warmup = min(warmup, total // 10)

    def factor(step: int) -> float:
        if step < warmup:
            return (step + 1) / warmup
        progress = min((step - warmup) / max(total - warmup, 1), 1.0)
        cosine = 0.5 * (1.0 + np.cos(np.pi * progress))
        return float(COSINE_FINAL_FRACTION + (1.0 - COSINE_FINAL_FRACTION) * cosine)

    return factor


def _describe_call(frames: np.ndarray, train_config: dict[str, Any]) -> str:
    args = ", ".join(f"{k}={v!r}" for k, v in train_config.items())
    return f"frames=<{frames.shape} uint8>, {args}"


# ----------------------------------------------------------------------------------- CLI


@dataclass
class CliArgs:
    """Keys of the command line (``key=value``); defaults are the training defaults."""

    frames: str = ""  # .npz ("frames" or "classes", optional "episode") or .npy
    out: str = ""  # output folder; must not already hold encoder.pt
    epochs: int = 30
    batch_size: int = 64
    lr: float = 1e-3
    beta: float = 1.0
    seed: int = 0
    lr_schedule: str = "cosine"
    warmup_steps: int = 200
    class_weighting: str = "sqrt_inverse"
    weight_power_end: float = -1.0  # < 0: no annealing
    val_fraction: float = 0.1
    select_epoch: str = "last"
    select_fraction: float = 0.1
    latent_dim: int = 95
    recon: str = "class"  # "class" (cross-entropy over classes) or "rgb" (BCE on pixels)
    threads: int = 2  # torch.set_num_threads
    device: str = "cpu"
    progress: bool = True
    frozen_encoder: str = ""  # train only a decoder on this encoder file's latents
    test_frames: str = ""  # extra frames (e.g. unseen worlds) evaluated once at the end


_HELP = {
    "frames": "path to .npz (key 'frames' colours or 'classes' ids as written by "
    "crrl_mj.perception.collect; optional 'episode' for a by-episode split) or .npy",
    "out": "output folder (created); refuses to overwrite an existing encoder.pt",
    "epochs": "passes over the training frames",
    "batch_size": "frames per gradient step",
    "lr": "Adam learning rate",
    "beta": "KL weight (1 = plain VAE)",
    "seed": "seed for init, shuffling, noise and the held-out split",
    "lr_schedule": "cosine (linear warm-up, cosine decay to lr/100) | constant",
    "warmup_steps": "linear warm-up steps of the cosine schedule (at most 10% of all steps)",
    "class_weighting": "sqrt_inverse | inverse | none (rare classes weigh more in the "
    "cross-entropy: (median / frequency) ** 0.5 or ** 1)",
    "weight_power_end": "anneal the weighting's power linearly to this value at the last "
    "epoch, in [0, 1] (e.g. 0.25); -1: no annealing",
    "val_fraction": "held-out fraction of frames (or of episodes), in (0, 1)",
    "select_epoch": "last (save the last epoch) | criteria (save the epoch that best meets "
    "the recall / accuracy bars on a selection split carved from the training episodes)",
    "select_fraction": "with select_epoch=criteria: fraction of the training episodes held "
    "out for the selection, in (0, 1)",
    "latent_dim": "latent size (the paper: 95)",
    "recon": "reconstruction loss: class | rgb",
    "threads": "torch CPU threads",
    "device": "torch device, e.g. cpu or cuda",
    "progress": "show tqdm progress bars (true/false)",
    "frozen_encoder": "an encoder.pt: keep it frozen (the same latents, so drivers trained on "
    "it stay valid) and train only a new decoder from its posterior means; empty: train both",
    "test_frames": "a second frames file (e.g. collect seed=1000: worlds the training never "
    "saw), evaluated once at the saved epoch into per_class.md; never used for training or "
    "selection",
}


class CliError(ValueError):
    """Bad command-line input; the message is printed and the exit status is 1."""


def _usage() -> str:
    lines = [
        "usage: python -m crrl_mj.perception.train_vae frames=PATH out=DIR [key=value ...]",
        "",
        "Train the CRRL VAE on segmentation frames and save the frozen encoder.",
        "",
        "keys (default):",
    ]
    for f in fields(CliArgs):
        default = "required" if f.name in ("frames", "out") else repr(f.default)
        lines.append(f"  {f.name:<14} {_HELP[f.name]} ({default})")
    return "\n".join(lines)


def parse_args(argv: Sequence[str]) -> CliArgs:
    """``key=value`` arguments -> ``CliArgs``; ``CliError`` naming the key on any problem.

    Values are converted by the shared :func:`crrl_mj.cli.convert_value` (the same booleans
    and numbers as every other key=value command line)."""
    from crrl_mj.cli import convert_value

    known = {f.name: f for f in fields(CliArgs)}
    values: dict[str, Any] = {}
    for arg in argv:
        key, sep, text = arg.partition("=")
        if not sep:
            raise CliError(f"expected key=value, got {arg!r} (see --help)")
        if key not in known:
            raise CliError(f"unknown option {key!r}; valid options: {', '.join(known)}")
        values[key] = convert_value(key, text, type(known[key].default))
    args = CliArgs(**values)
    for name in ("frames", "out"):
        if not getattr(args, name):
            raise CliError(f"missing required key {name}=... (see --help)")
    checks = [
        ("epochs", args.epochs >= 1, ">= 1"),
        ("batch_size", args.batch_size >= 2, ">= 2"),
        ("lr", args.lr > 0, "> 0"),
        ("beta", args.beta >= 0, ">= 0"),
        ("lr_schedule", args.lr_schedule in LR_SCHEDULES, "one of " + ", ".join(LR_SCHEDULES)),
        ("warmup_steps", args.warmup_steps >= 0, ">= 0"),
        (
            "class_weighting",
            args.class_weighting in CLASS_WEIGHTINGS,
            "one of " + ", ".join(CLASS_WEIGHTINGS),
        ),
        (
            "weight_power_end",
            args.weight_power_end == -1.0 or 0 <= args.weight_power_end <= 1,
            "-1 or in [0, 1]",
        ),
        ("val_fraction", 0 < args.val_fraction < 1, "in (0, 1)"),
        ("select_epoch", args.select_epoch in SELECT_EPOCHS, "one of " + ", ".join(SELECT_EPOCHS)),
        ("select_fraction", 0 < args.select_fraction < 1, "in (0, 1)"),
        ("latent_dim", args.latent_dim >= 1, ">= 1"),
        ("recon", args.recon in ("class", "rgb"), "one of class, rgb"),
        ("threads", args.threads >= 1, ">= 1"),
    ]
    for name, ok, allowed in checks:
        if not ok:
            raise CliError(f"{name}={getattr(args, name)!r} must be {allowed}")
    try:
        device = torch.device(args.device)
    except RuntimeError:
        raise CliError(f"device={args.device!r} is not a torch device (e.g. cpu, cuda)") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise CliError(f"device={args.device!r} but CUDA is not available here")
    for name in ("frozen_encoder", "test_frames"):
        value = getattr(args, name)
        if value and not Path(value).is_file():
            raise CliError(f"{name}={value!r}: no such file")
    return args


def load_frames(path: str | os.PathLike[str]) -> tuple[np.ndarray, np.ndarray | None]:
    """Read frames (and per-frame episode ids, if stored) from a .npz or .npy file.

    A .npz holds either ``frames`` (N, 80, 160, 3) uint8 colours or ``classes`` (N, 80, 160)
    uint8 class ids (what ``python -m crrl_mj.perception.collect`` writes), which are turned
    into CityScapes colours with ``PALETTE``, the env's ``{v}/segmentation`` encoding.
    """
    path = Path(path)
    if not path.is_file():
        raise CliError(f"frames file not found: {path}")
    try:
        data = np.load(path, allow_pickle=False)
    except Exception as exc:  # numpy raises several types for a bad file
        raise CliError(f"{path}: cannot read frames ({exc})") from exc
    episodes = None
    if isinstance(data, np.lib.npyio.NpzFile):
        with data:
            if "frames" in data.files:
                frames = data["frames"]
            elif "classes" in data.files:
                classes = data["classes"]
                if (
                    classes.dtype != np.uint8
                    or classes.ndim != 3
                    or classes.shape[1:] != FRAME_HW
                    or (classes.size and int(classes.max()) >= NUM_CLASSES)
                ):
                    raise CliError(
                        f"{path}: 'classes' must be (N, {FRAME_HW[0]}, {FRAME_HW[1]}) uint8 ids "
                        f"< {NUM_CLASSES}, got {classes.shape} {classes.dtype}"
                    )
                frames = PALETTE[classes]
            else:
                raise CliError(
                    f"{path}: no array 'frames' or 'classes' "
                    f"(has {', '.join(data.files) or 'none'})"
                )
            if "episode" in data.files:
                episodes = data["episode"]
    else:
        frames = data
    try:
        check_frames(frames, name=f"{path}: frames")
    except (TypeError, ValueError) as exc:
        raise CliError(str(exc)) from None
    return frames, episodes


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry point; returns the exit status."""
    from crrl_mj.cli import quiet_library_warnings

    quiet_library_warnings()
    argv = list(sys.argv[1:] if argv is None else argv)
    if any(a in ("-h", "--help", "help") for a in argv):
        print(_usage())
        return 0
    try:
        args = parse_args(argv)
        encoder_path = Path(args.out) / ENCODER_FILENAME
        if encoder_path.exists():  # check before the (slow) load and training
            raise CliError(f"{encoder_path} already exists; choose another out= or delete it")
        config = VAEConfig(latent_dim=args.latent_dim, recon=args.recon)  # type: ignore[arg-type]
        frozen = None
        if args.frozen_encoder:
            # the file's architecture, unless latent_dim= / recon= were given (then they must match)
            explicit = any(a.partition("=")[0] in ("latent_dim", "recon") for a in argv)
            config = config if explicit else None
            frozen = FrozenEncoder.load(args.frozen_encoder)
            _load_frozen_source(frozen, config)  # the checks, before the (slow) frames load
        frames, episodes = load_frames(args.frames)
        test_frames = load_frames(args.test_frames)[0] if args.test_frames else None
        torch.set_num_threads(args.threads)
        result = train_vae(
            frames,
            epochs=args.epochs,
            batch_size=args.batch_size,
            lr=args.lr,
            beta=args.beta,
            seed=args.seed,
            lr_schedule=args.lr_schedule,
            warmup_steps=args.warmup_steps,
            class_weighting=args.class_weighting,
            weight_power_end=None if args.weight_power_end < 0 else args.weight_power_end,
            out_dir=args.out,
            progress=args.progress,
            val_fraction=args.val_fraction,
            groups=episodes,
            select_epoch=args.select_epoch,
            select_fraction=args.select_fraction,
            config=config,
            device=args.device,
            frozen_encoder=frozen,
            test_frames=test_frames,
            command=shlex.join(["python", "-m", "crrl_mj.perception.train_vae", *argv]),
        )
    except (CliError, FileExistsError, ValueError, EncoderFileError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    summary = {
        "encoder": str(result.encoder_path),
        "preview": str(result.preview_path),
        "log": str(result.log_path),
        "class_accuracy": round(result.class_accuracy, 4),
        "mean_class_recall": round(result.mean_class_recall, 4),
        "n_train": result.n_train,
        "n_val": result.n_val,
        "n_select": result.n_select,
        "epoch": result.epoch,
        **({} if result.test is None else {"test_class_accuracy": round(result.test["class_accuracy"], 4)}),
        "seconds": round(result.seconds, 1),
    }
    print(json.dumps(summary, indent=2, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

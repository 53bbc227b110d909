"""Training: loss goes down, runs are reproducible from the seed, outputs and the CLI."""

from __future__ import annotations

import json
import subprocess
import sys

import imageio.v3 as iio
import numpy as np
import pytest
import torch

from crrl_mj.perception.encoder import FrozenEncoder
from crrl_mj.perception.train_vae import main, split_indices, train_vae
from crrl_mj.perception.vae import VAEConfig

FAST = {"batch_size": 8, "lr": 1e-3, "beta": 1.0, "progress": False}


@pytest.fixture(scope="module")
def short_run(frames, tmp_path_factory):
    """Three epochs on 40 training frames: the run most tests inspect."""
    out = tmp_path_factory.mktemp("run")
    return train_vae(frames[:44], epochs=3, seed=1, out_dir=out, **FAST)


def test_loss_decreases_within_a_few_epochs(short_run):
    losses = [h["train_loss"] for h in short_run.history]
    val = [h["val_loss"] for h in short_run.history]
    assert len(losses) == 3
    assert losses[-1] < losses[0]
    assert val[-1] < val[0]


def test_run_writes_encoder_preview_and_log(short_run, frames):
    enc = FrozenEncoder.load(short_run.encoder_path)
    assert enc.encode(frames[:2]).shape == (2, 95)
    meta = enc.metadata
    assert meta["seed"] == 1 and meta["epochs"] == 3
    assert meta["class_accuracy"] == pytest.approx(short_run.class_accuracy)
    assert 0.0 <= short_run.class_accuracy <= 1.0
    assert "train_vae(" in meta["command"] and meta["vae_config"]["latent_dim"] == 95
    preview = iio.imread(short_run.preview_path)
    n_val = short_run.n_val
    assert n_val == 4 and short_run.n_train == 40
    # n_val rows of (input | 4 px gap | reconstruction), 4 px between rows, scaled 2x
    assert preview.shape == (2 * (80 * n_val + 4 * (n_val - 1)), 2 * (160 * 2 + 4), 3)
    log = json.loads(short_run.log_path.read_text())
    assert len(log["history"]) == 3 and log["seed"] == 1
    assert not list(short_run.encoder_path.parent.glob(".*tmp"))


def test_training_is_reproducible_from_its_seed(frames, tmp_path):
    runs = [
        train_vae(frames[:20], epochs=1, seed=s, out_dir=tmp_path / str(i), **FAST)
        for i, s in enumerate([5, 5, 6])
    ]
    a, b, c = (r.model.state_dict() for r in runs)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not all(torch.equal(a[k], c[k]) for k in a)
    assert runs[0].history == runs[1].history


def test_training_leaves_global_rng_alone(frames, tmp_path):
    torch.manual_seed(123)
    expected = torch.rand(3)
    torch.manual_seed(123)
    train_vae(frames[:12], epochs=1, seed=0, out_dir=tmp_path, **FAST)
    assert torch.equal(torch.rand(3), expected)


def test_rgb_reconstruction_mode_trains_and_is_scored(frames, tmp_path):
    result = train_vae(
        frames[:12], epochs=1, seed=0, out_dir=tmp_path, config=VAEConfig(recon="rgb"), **FAST
    )
    assert 0.0 <= result.class_accuracy <= 1.0
    assert FrozenEncoder.load(result.encoder_path).config.recon == "rgb"


def test_refuses_to_overwrite_an_encoder(short_run, frames):
    before = short_run.encoder_path.read_bytes()
    with pytest.raises(FileExistsError, match="encoder.pt"):
        train_vae(frames[:12], epochs=1, seed=0, out_dir=short_run.encoder_path.parent, **FAST)
    assert short_run.encoder_path.read_bytes() == before


def test_split_holds_out_whole_episodes():
    episodes = np.repeat(np.arange(10), 5)
    train, val = split_indices(50, 0.2, seed=0, groups=episodes)
    assert len(val) == 10 and len(train) == 40
    assert not set(episodes[train]) & set(episodes[val])
    train2, val2 = split_indices(50, 0.2, seed=0)
    assert len(val2) == 10 and not set(train2) & set(val2)


# ------------------------------------------------------------------------------------ CLI


@pytest.fixture(scope="module")
def frames_npz(frames, tmp_path_factory):
    path = tmp_path_factory.mktemp("data") / "frames.npz"
    np.savez(path, frames=frames[:16], episode=np.repeat(np.arange(4), 4))
    return path


def test_cli_trains_and_records_the_command(frames_npz, tmp_path, capsys):
    out = tmp_path / "vae"
    argv = [f"frames={frames_npz}", f"out={out}", "epochs=1", "batch_size=4", "progress=false"]
    assert main(argv) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["n_val"] == 4  # one of the four episodes
    meta = FrozenEncoder.load(out / "encoder.pt").metadata
    assert meta["command"].startswith("python -m crrl_mj.perception.train_vae frames=")
    assert meta["train_config"]["split"] == "by group"
    # a second run into the same folder is refused, nothing overwritten
    assert main(argv) == 1
    assert "already exists" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("args", "message"),
    [
        ([], "missing required key frames"),
        (["frames={npz}"], "missing required key out"),
        (["frames={npz}", "out={out}", "epoch=3"], "unknown option 'epoch'"),
        (["frames={npz}", "out={out}", "epochs=three"], "epochs='three': expected int"),
        (["frames={npz}", "out={out}", "epochs=0"], "epochs=0 must be >= 1"),
        (["frames={npz}", "out={out}", "recon=mse"], "one of class, rgb"),
        (["frames={npz}", "out={out}", "progress=maybe"], "progress='maybe': expected a boolean"),
        (["frames={npz}"], "missing required key out"),
        (["frames={tmp}/missing.npz", "out={out}"], "not found"),
        (["frames={tmp}/bad.npy", "out={out}"], "shape"),
        (["frames={tmp}/junk.npz", "out={out}"], "cannot read"),
        (["oops"], "expected key=value"),
        (["frames={npz}", "out={out}", "device=tpu9"], "not a torch device"),
    ],
)
def test_cli_bad_input_exits_1(args, message, frames_npz, tmp_path, capsys):
    np.save(tmp_path / "bad.npy", np.zeros((3, 80, 80, 3), np.uint8))
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    argv = [a.format(npz=frames_npz, out=tmp_path / "out", tmp=tmp_path) for a in args]
    assert main(argv) == 1
    assert message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()  # nothing written on bad input


def test_cli_process_exit_status_and_help(tmp_path):
    cmd = [sys.executable, "-m", "crrl_mj.perception.train_vae"]
    bad = subprocess.run(
        [*cmd, f"frames={tmp_path}/x.npz", f"out={tmp_path}"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert bad.returncode == 1 and "not found" in bad.stderr
    helped = subprocess.run([*cmd, "--help"], capture_output=True, text=True, timeout=120)
    assert helped.returncode == 0 and "frames=PATH" in helped.stdout


# ------------------------------------------------------------- schedule and class weights


def test_cosine_schedule_warms_up_then_decays_to_a_hundredth():
    from crrl_mj.perception.train_vae import COSINE_FINAL_FRACTION, lr_factor

    f = lr_factor("cosine", total_steps=1000, warmup=50)
    assert f(0) == pytest.approx(1 / 50) and f(49) == pytest.approx(1.0)
    decay = [f(s) for s in range(50, 1000)]
    assert all(a >= b for a, b in zip(decay, decay[1:], strict=False))  # monotone decay
    assert f(999) == pytest.approx(COSINE_FINAL_FRACTION, abs=1e-4)
    assert lr_factor("cosine", total_steps=20, warmup=200)(0) == pytest.approx(0.5)  # <= 10 %
    assert {lr_factor("constant", total_steps=10, warmup=5)(s) for s in range(10)} == {1.0}


def test_run_log_records_the_learning_rate_it_ended_with(short_run):
    lrs = [h["lr_end"] for h in short_run.history]
    assert lrs[-1] == pytest.approx(1e-3 * 0.01) and lrs[0] > lrs[-1]


def test_class_weights_favour_rare_classes_and_keep_the_loss_scale():
    from crrl_mj.perception.train_vae import class_weights_from_frequencies

    counts = np.array([0, 500_000, 5_000, 300_000, 1, 194_999], dtype=np.int64)
    w = class_weights_from_frequencies(counts)
    assert w.dtype == np.float32 and w.shape == (6,)
    assert w[2] > w[5] > w[1]  # rarer class, larger weight
    assert 0.1 <= w[0] <= 10.0  # an absent class: never a target, any finite weight will do
    assert w[4] == pytest.approx(10.0)  # a class seen on one pixel is clipped
    freq = counts / counts.sum()
    assert float((freq * w).sum()) == pytest.approx(1.0, abs=0.01)  # mean weight per pixel


def test_uniform_class_weights_equal_the_plain_loss(frames):
    from crrl_mj.perception.vae import VAE, frames_to_class_ids, frames_to_tensor, vae_loss
    from crrl_mj.semantics import NUM_CLASSES

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        model = VAE().eval()
    x = frames_to_tensor(frames[:2], "cpu")
    ids = torch.from_numpy(frames_to_class_ids(frames[:2])).long()
    with torch.no_grad():
        out = model(x, sample=False)
        plain = vae_loss(out, x, ids, beta=1.0)
        ones = vae_loss(out, x, ids, beta=1.0, class_weights=torch.ones(NUM_CLASSES))
        heavy = torch.ones(NUM_CLASSES)
        heavy[int(ids[0, 0, 0])] = 5.0
        weighted = vae_loss(out, x, ids, beta=1.0, class_weights=heavy)
    assert torch.allclose(plain.recon, ones.recon)
    assert weighted.recon > plain.recon


def test_weighted_training_records_its_weights(frames, tmp_path):
    result = train_vae(
        frames[:12], epochs=1, seed=0, out_dir=tmp_path, class_weighting="sqrt_inverse", **FAST
    )
    config = json.loads(result.log_path.read_text())["train_config"]
    assert config["class_weighting"] == "sqrt_inverse"
    assert len(config["class_weights"]) == 13 and max(config["class_weights"]) > 1.0
    with pytest.raises(ValueError, match="class_weighting"):
        train_vae(frames[:12], epochs=1, out_dir=tmp_path / "x", class_weighting="focal", **FAST)


@pytest.mark.parametrize(
    ("arg", "message"),
    [
        ("class_weighting=focal", "one of none, sqrt_inverse"),
        ("lr_schedule=step", "one of cosine, constant"),
        ("warmup_steps=-1", "warmup_steps=-1 must be >= 0"),
    ],
)
def test_cli_rejects_bad_schedule_and_weighting(arg, message, frames_npz, tmp_path, capsys):
    argv = [f"frames={frames_npz}", f"out={tmp_path / 'out'}", arg]
    assert main(argv) == 1
    assert message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


# ------------------------------------------------------ per-class table, preview, weighting


def test_per_class_metrics_from_a_known_confusion():
    from crrl_mj.perception.train_vae import per_class_metrics
    from crrl_mj.semantics import NUM_CLASSES, SemanticClass

    conf = np.zeros((NUM_CLASSES, NUM_CLASSES), np.int64)
    road, ped, sky = SemanticClass.ROAD, SemanticClass.PEDESTRIAN, SemanticClass.SKY
    conf[road, road], conf[road, ped] = 90, 10  # 10 road pixels decoded as pedestrian
    conf[ped, ped], conf[ped, road] = 3, 2
    conf[sky, road] = 5  # sky never decoded as sky
    recall, iou = per_class_metrics(conf)
    assert recall["road"] == pytest.approx(0.9) and recall["pedestrian"] == pytest.approx(0.6)
    assert recall["sky"] == 0.0 and "pole" not in recall  # absent classes have no recall
    assert iou["pedestrian"] == pytest.approx(3 / (3 + 10 + 2))
    assert iou["road"] == pytest.approx(90 / (100 + 97 - 90))


def test_training_writes_a_per_class_table_of_every_class(short_run):
    from crrl_mj.semantics import SemanticClass

    table = (short_run.log_path.parent / "per_class.md").read_text()
    for c in SemanticClass:
        assert f"| {c.name.lower()} |" in table
    assert set(short_run.per_class_iou) >= set(short_run.per_class_recall)
    log = json.loads(short_run.log_path.read_text())
    assert log["per_class_iou"] == pytest.approx(short_run.per_class_iou)
    assert set(log["history"][-1]["val_recall"]) == set(short_run.per_class_recall)


def test_preview_shows_pedestrians_and_vehicles_first():
    from crrl_mj.perception.train_vae import preview_order
    from crrl_mj.semantics import SemanticClass

    ids = np.full((20, 80, 160), SemanticClass.ROAD, np.uint8)
    ids[13, :5, :5] = SemanticClass.PEDESTRIAN
    ids[4, :9, :9] = SemanticClass.PEDESTRIAN
    ids[7, :20, :20] = SemanticClass.VEHICLE
    ids[11, :3, :3] = SemanticClass.STATIC
    order = list(preview_order(ids, max_rows=8))
    assert order[:2] == [4, 13] and order[2] == 7 and 11 in order[:6]
    assert len(order) == 8 and len(set(order)) == 8


def test_inverse_weighting_weighs_rare_classes_more_than_sqrt_inverse():
    from crrl_mj.perception.train_vae import class_weights_from_frequencies

    counts = np.array([0, 3000, 60, 1000, 300, 800, 350, 1600, 50, 240, 26, 2500, 6])
    sqrt_w = class_weights_from_frequencies(counts, power=0.5)
    inv_w = class_weights_from_frequencies(counts, power=1.0)
    rare, common = 10, 1  # pedestrian, road
    assert inv_w[rare] / inv_w[common] > sqrt_w[rare] / sqrt_w[common] > 1.0
    assert inv_w.max() <= 10.0 and inv_w.min() >= 0.1


def test_weight_power_schedule_runs_linearly_to_its_end():
    from crrl_mj.perception.train_vae import weight_powers

    assert weight_powers(0.5, None, 3) == [0.5, 0.5, 0.5]
    assert weight_powers(0.5, 0.25, 3) == pytest.approx([0.5, 0.375, 0.25])
    assert weight_powers(0.5, 0.25, 1) == [0.25]


def test_annealed_weighting_ends_milder_and_is_logged(frames, tmp_path):
    result = train_vae(
        frames[:12],
        epochs=2,
        seed=0,
        out_dir=tmp_path / "a",
        class_weighting="sqrt_inverse",
        weight_power_end=0.0,
        **FAST,
    )
    log = json.loads(result.log_path.read_text())
    assert [h["weight_power"] for h in log["history"]] == [0.5, 0.0]
    # power 0 at the last epoch: every present class weighs the same (1)
    assert log["train_config"]["weight_power_end"] == 0.0
    assert max(log["train_config"]["class_weights"]) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="weight_power_end"):
        train_vae(frames[:12], epochs=1, out_dir=tmp_path / "b", weight_power_end=2.0, **FAST)


def test_cli_rejects_a_bad_weight_power_end(frames_npz, tmp_path, capsys):
    argv = [f"frames={frames_npz}", f"out={tmp_path / 'out'}", "weight_power_end=1.5"]
    assert main(argv) == 1
    assert "weight_power_end=1.5 must be -1 or in [0, 1]" in capsys.readouterr().err


def test_selection_key_prefers_epochs_that_meet_every_bar():
    from crrl_mj.perception.train_vae import selection_key

    good = {"vehicle": 0.9, "pedestrian": 0.6, "road_line": 0.7, "pole": 0.5, "static": 0.31}
    missed = {**good, "static": 0.29}
    # meeting every bar beats a higher accuracy that misses one; then accuracy decides
    assert selection_key(0.921, good) > selection_key(0.95, missed)
    assert selection_key(0.93, good) > selection_key(0.925, good)
    # none met: the one closest to its worst bar wins (0.29 / 0.3 beats 0.2 / 0.3)
    assert selection_key(0.93, missed) > selection_key(0.93, {**good, "static": 0.2})
    assert selection_key(0.91, good)[0] == 0.0  # accuracy below 0.92 is a missed bar


def test_criteria_selection_uses_its_own_split_and_saves_the_chosen_epoch(frames, tmp_path):
    groups = np.repeat(np.arange(12), 4)
    kwargs = {"epochs": 2, "seed": 0, "groups": groups, **FAST}
    last = train_vae(frames, out_dir=tmp_path / "last", **kwargs)
    chosen = train_vae(frames, out_dir=tmp_path / "sel", select_epoch="criteria", select_fraction=0.2, **kwargs)
    log = json.loads(chosen.log_path.read_text())
    # the reported held-out split is the same episodes; the selection frames come out of training
    assert chosen.n_val == last.n_val and chosen.n_select == 8 and chosen.n_train == last.n_train - 8
    keys = [tuple(h["select_key"]) for h in log["history"]]
    assert chosen.epoch == 1 + keys.index(max(keys)) and log["epoch"] == chosen.epoch
    assert "select_recall" in log["history"][0] and "select_recall" not in json.loads(
        last.log_path.read_text())["history"][0]
    # the saved encoder and the reported metrics are the chosen epoch's
    assert chosen.class_accuracy == pytest.approx(log["history"][chosen.epoch - 1]["val_class_accuracy"])
    meta = FrozenEncoder.load(chosen.encoder_path).metadata
    assert meta["epoch"] == chosen.epoch and meta["train_config"]["select_epoch"] == "criteria"
    with pytest.raises(ValueError, match="select_epoch"):
        train_vae(frames, out_dir=tmp_path / "bad", select_epoch="best", **kwargs)


def test_cli_rejects_a_bad_select_epoch(frames_npz, tmp_path, capsys):
    argv = [f"frames={frames_npz}", f"out={tmp_path / 'out'}", "select_epoch=best"]
    assert main(argv) == 1
    assert "select_epoch='best' must be one of last, criteria" in capsys.readouterr().err


# ------------------------------------------------- decoder only, on a frozen encoder


def test_decoder_only_keeps_the_encoder_and_its_latents(short_run, frames, tmp_path):
    """``frozen_encoder=``: a new decoder learns, the encoder's weights and latents do not move."""
    import hashlib

    source = FrozenEncoder.load(short_run.encoder_path)
    result = train_vae(
        frames[:44], epochs=3, seed=2, out_dir=tmp_path, frozen_encoder=short_run.encoder_path, **FAST
    )
    again = FrozenEncoder.load(result.encoder_path)
    before, after = source.module.state_dict(), again.module.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)  # incl. BatchNorm statistics
    np.testing.assert_array_equal(again.encode(frames[:6]), source.encode(frames[:6]))
    losses = [h["train_loss"] for h in result.history]
    assert losses[-1] < losses[0]
    record = again.metadata["frozen_encoder"]
    assert record["sha256"] == hashlib.sha256(short_run.encoder_path.read_bytes()).hexdigest()
    assert record["command"] == source.metadata["command"]
    assert again.metadata["train_config"]["decoder_only"] is True
    # the decoder is new: it differs from the joint run's, and the reported figures are its own
    assert not torch.equal(
        result.model.decoder.fc[0].weight, short_run.model.decoder.fc[0].weight
    )
    assert again.metadata["class_accuracy"] == pytest.approx(result.class_accuracy)


def test_decoder_only_refuses_a_different_architecture(short_run, frames, tmp_path, capsys):
    with pytest.raises(ValueError, match="differs from the requested"):
        train_vae(
            frames[:12],
            epochs=1,
            out_dir=tmp_path / "arch",
            frozen_encoder=short_run.encoder_path,
            config=VAEConfig(latent_dim=16),
            **FAST,
        )
    assert not (tmp_path / "arch").exists()  # refused before anything was written
    np.save(tmp_path / "f.npy", frames[:12])
    args = [f"frames={tmp_path / 'f.npy'}", f"out={tmp_path / 'o'}"]
    assert main([*args, f"frozen_encoder={tmp_path / 'missing.pt'}"]) == 1
    assert "frozen_encoder=" in capsys.readouterr().err
    (tmp_path / "corrupt.pt").write_bytes(b"not a torch file")
    assert main([*args, f"frozen_encoder={tmp_path / 'corrupt.pt'}"]) == 1
    assert "corrupt.pt" in capsys.readouterr().err
    assert main([*args, f"test_frames={tmp_path / 'missing.npz'}"]) == 1
    assert "test_frames=" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_decoder_only_cli_with_selection_and_test_frames(short_run, frames, tmp_path):
    """The shipped encoder's recipe end to end: decoder only, epoch selection, test frames."""
    np.savez(tmp_path / "f.npz", frames=frames[:40], episode=np.arange(40) // 4)
    np.save(tmp_path / "t.npy", frames[40:48])
    out = tmp_path / "o"
    argv = [f"frames={tmp_path / 'f.npz'}", f"out={out}", f"frozen_encoder={short_run.encoder_path}",
            f"test_frames={tmp_path / 't.npy'}", "epochs=2", "batch_size=8", "select_epoch=criteria",
            "select_fraction=0.2", "progress=false"]
    assert main(argv) == 0
    source, again = FrozenEncoder.load(short_run.encoder_path), FrozenEncoder.load(out / "encoder.pt")
    before, after = source.module.state_dict(), again.module.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)
    meta = again.metadata
    assert meta["train_config"]["select_epoch"] == "criteria" and meta["n_select"] > 0
    assert meta["test"]["n"] == 8 and meta["frozen_encoder"]["seed"] == 1
    assert "frozen_encoder=" in meta["command"]


def test_test_frames_are_evaluated_once_and_never_trained_on(frames, tmp_path):
    kwargs = dict(epochs=2, seed=3, **FAST)
    plain = train_vae(frames[:20], out_dir=tmp_path / "a", **kwargs)
    tested = train_vae(frames[:20], out_dir=tmp_path / "b", test_frames=frames[30:40], **kwargs)
    a, b = plain.model.state_dict(), tested.model.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)  # the test frames changed nothing
    assert tested.test["n"] == 10 and 0.0 <= tested.test["class_accuracy"] <= 1.0
    assert set(tested.test["per_class_recall"]) <= set(tested.test["per_class_iou"])
    # the figures are the test frames' own: the same as evaluating them independently
    from crrl_mj.perception.train_vae import evaluate, per_class_metrics
    from crrl_mj.perception.vae import frames_to_class_ids

    test = frames[30:40]
    _, confusion = evaluate(tested.model, torch.from_numpy(test),
                            torch.from_numpy(frames_to_class_ids(test)), beta=1.0, batch_size=64,
                            device=torch.device("cpu"))
    assert tested.test["class_accuracy"] == pytest.approx(np.trace(confusion) / confusion.sum())
    assert tested.test["per_class_recall"] == pytest.approx(per_class_metrics(confusion)[0])
    table = (tmp_path / "b" / "per_class.md").read_text()
    assert "Test frames (10 frames" in table and table.count("| class |") == 2
    meta = FrozenEncoder.load(tested.encoder_path).metadata
    assert meta["test"]["class_accuracy"] == pytest.approx(tested.test["class_accuracy"])

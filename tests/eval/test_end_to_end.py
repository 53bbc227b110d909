"""Tiny ablation against the real DrivingGymEnv and DrivingPolicy (slow: MuJoCo + EGL + torch).

Skipped until ``crrl_mj.train.gym_env``, ``crrl_mj.train.policy`` and the shipped driver and
encoder exist. The shipped driver stands in for the causal-trained checkpoint (the runner
does not care which weights it loads) and a small risk model is fitted on synthetic
telemetry for condition D.
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest

pytestmark = pytest.mark.slow

TABLES = ("rq1_baseline", "rq2_c_vs_a", "rq3_recovery_utilisation", "zero_recovery_c_vs_a",
          "d_vs_b", "recovery_quality_b_vs_d", "zero_recovery_b_vs_d", "rq5_collision_tradeoff",
          "cohens_d", "cohens_d_holm", "statistics", "summary")
PLOTS = ("reward_violins", "c_vs_b_boxplots", "d_vs_c_boxplots", "four_condition_bars",
         "tjunction_deep_dive")


@pytest.fixture(scope="module")
def models(tmp_path_factory) -> dict[str, str]:
    artifacts = pytest.importorskip("crrl_mj.train.artifacts")
    driver = artifacts.shipped_driver_path(check=False)
    encoder = artifacts.shipped_encoder_path(check=False)
    if not driver.is_file() or not encoder.is_file():
        pytest.skip("the shipped driver/encoder are not there yet")
    pytest.importorskip("crrl_mj.train.gym_env")
    pytest.importorskip("crrl_mj.train.policy")
    from crrl_mj.causal import model, preprocess, synthetic

    table = preprocess.table_from_telemetry(synthetic.synthetic_telemetry(5, 100, seed=0))
    risk = tmp_path_factory.mktemp("risk") / "risk.pkl"
    model.fit_risk_model(table, refine=False).save(risk)
    return {"pretrained": str(driver), "causal_trained": str(driver), "risk_model": str(risk)}


def test_tiny_real_ablation_produces_every_table_and_plot(models, tmp_path: Path) -> None:
    from crrl_mj.eval import cli

    out = tmp_path / "run"
    rc = cli.main(["episodes=2", "max_steps=40", "workers=2", "progress=false", "video=mp4",
                   f"out={out}", *(f"{k}={v}" for k, v in models.items())])
    assert rc == 0
    import imageio.v2 as imageio

    videos = sorted((out / "videos").iterdir())
    assert [v.name for v in videos] == sorted(f"{c}_{s}.mp4" for c in "ABCD"
                                              for s in ("straight", "roundabout", "tjunction"))
    reader = imageio.get_reader(videos[0])
    assert reader.get_meta_data()["fps"] == 20  # one video second = one driving second
    frames = [frame for frame in reader]
    assert len(frames) == 41 and frames[0].shape == (240, 640, 3)  # reset + 40 steps, V1 | V2
    assert not list((out / "videos").glob("*.part.*"))
    for name in TABLES:
        assert (out / "tables" / f"{name}.md").is_file() and (out / "tables" / f"{name}.csv").is_file()
    for name in PLOTS:
        assert (out / "plots" / f"{name}.png").is_file()
    episodes = pd.read_csv(out / "episodes.csv")
    assert len(episodes) == 4 * 3 * 2 * 2
    assert (episodes["steps"] == 40).all()  # evaluation never terminates early
    v2 = episodes[episodes["vehicle"] == "v2"]
    assert (v2[v2["condition"] == "A"]["recoveries"] == 0).all()
    report = (out / "report.md").read_text()
    assert "## Versions" in report and "torch" in report

"""Interventional validation in the simulator: force an action from a matched state.

``python -m crrl_mj.envs.intervention model=model.pkl logs=run/rollout.mcap [states=8 rollouts=10
out=interventions.csv]`` draws states from the logs, rebuilds each one on the ``straight`` road
(V2 at the state's speed; V1 placed at the logged distance, relative position and heading
difference), forces each candidate action on V2 for ``horizon`` steps (V1 keeps its heading at
the same speed) and compares the measured collision rate with the model's
P(collision | do(action), state). The causal package stays simulator-free: this module is the
``simulate`` callback of ``crrl_mj.causal.validation.interventional_table``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from crrl_mj.cli import CliError, parse_key_values, run_cli

ACTIONS = ((0.0, -0.3), (-0.3, -0.3), (0.3, -0.3), (0.0, 0.4), (-0.4, 0.35), (0.4, 0.35))


class ForcedActionSimulator:
    """Callable ``(state, action, n) -> collision flags`` over fresh episodes of ``straight``."""

    def __init__(self, *, seed: int = 0, horizon: int = 20):
        import crrl_mj.envs as envs

        self.env = envs.load("straight", seed=seed, camera=False, num_npcs=0, num_pedestrians=0,
                             terminate_on=(), spawn_jitter=False, max_steps=10_000)
        self.rng = np.random.default_rng(seed)
        self.horizon = horizon

    def _place(self, k: int, x: float, y: float, yaw: float, speed_kmh: float) -> None:
        p = self.env.physics
        c = p.fleet.cars[k]
        p.data.qpos[c.qpos_adr:c.qpos_adr + 7] = [x, y, 0.543, np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]
        v = speed_kmh / 3.6
        p.data.qvel[c.qvel_adr:c.qvel_adr + 3] = [v * np.cos(yaw), v * np.sin(yaw), 0.0]
        throttle = np.clip(speed_kmh / 24.0, 0.0, 1.0)
        p.fleet.applied[k] = [0.0, throttle]

    def __call__(self, state, action, n):
        out = []
        for _ in range(int(n)):
            self.env.reset()
            d = float(state.get("distance_m", 10.0)) * self.rng.uniform(0.9, 1.1)
            rel = state.get("relative_position", "ahead")
            hd = float(state.get("heading_diff_rad", 0.0))
            speed = float(state.get("speed_kmh", 5.0))
            # V2 at x = 0 in the eastbound lane heading +x; V1 placed so that V2 is
            # `relative_position` of V1 ("ahead": V2 ahead of V1, so V1 sits behind V2)
            bearing = {"ahead": np.pi, "behind": 0.0, "beside": np.pi / 2}.get(str(rel), np.pi)
            self._place(1, 0.0, -1.75, 0.0, speed)
            self._place(0, d * np.cos(bearing), -1.75 + d * np.sin(bearing), hd, speed)
            self.env.physics.forward()
            hit = False
            for _ in range(self.horizon):
                ts = self.env.step(np.array([[0.0, self.env.physics.fleet.applied[0, 1]], action]))
                hit |= bool(ts.observation["v2/collision_impulse"] > 0)
            out.append(hit)
        return np.array(out)


@dataclass
class InterventionConfig:
    model: str = field(default="", metadata={"help": "fitted causal model (.pkl)"})
    logs: str = field(default="", metadata={"help": "MCAP/CSV log to draw matched states from"})
    states: int = field(default=8, metadata={"help": "number of states drawn from the logs"})
    rollouts: int = field(default=10, metadata={"help": "forced rollouts per (state, action)"})
    horizon: int = field(default=20, metadata={"help": "steps the action is forced (20 = 1 s)"})
    seed: int = field(default=0, metadata={"help": "seed"})
    out: str = field(default="interventions.csv", metadata={"help": "CSV table written here (not overwritten)"})

    def __post_init__(self) -> None:
        for name in ("model", "logs"):
            if not getattr(self, name) or not Path(getattr(self, name)).exists():
                raise CliError(f"{name}={getattr(self, name)!r}: file not found")
        for name in ("states", "rollouts", "horizon"):
            if getattr(self, name) < 1:
                raise CliError(f"{name}={getattr(self, name)} must be >= 1")
        if Path(self.out).exists():
            raise CliError(f"out={self.out!r} exists; choose another path")


def main(argv: list[str]) -> int:
    cfg = parse_key_values(argv, InterventionConfig, prog="python -m crrl_mj.envs.intervention", doc=__doc__)
    from crrl_mj.causal import preprocess
    from crrl_mj.causal.model import RiskModel
    from crrl_mj.causal.validation import interventional_table, sample_states

    model = RiskModel.load(cfg.model)
    table = preprocess.table_from_telemetry(preprocess.load_logs([cfg.logs]))
    states = sample_states(table, cfg.states, seed=cfg.seed)
    if not states:
        raise CliError(f"logs={cfg.logs!r} hold no complete two-vehicle rows to draw states from")
    sim = ForcedActionSimulator(seed=cfg.seed, horizon=cfg.horizon)
    result = interventional_table(model, states, list(ACTIONS), sim, rollouts=cfg.rollouts)
    result.to_csv(cfg.out, index=False)
    print(result.to_string())
    print(f"wrote {cfg.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(run_cli(main))

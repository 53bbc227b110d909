"""Interventional validation in the simulator: force each candidate from restored states.

``python -m crrl_mj.envs.intervention model=model.npz [tasks=straight,roundabout,tjunction
states=3 rollouts=30 horizon=20 seed=0 out=interventions.csv]``

``mode=collect [draws=8]``: interventional *data* instead of a check. At each state the
candidates are ``draws`` random draws from the whole recovery pool (:data:`RECOVERY_POOL`:
every candidate of the three speed bands, reverse and forward, every steer and |throttle|
bin), each forced ``rollouts`` times; same table, one row per draw. ``python -m
crrl_mj.causal fit LOGS interventions=TABLE.csv`` fits the outcome CPDs on these rows
together with the logs. ``model=`` is optional there (it only fills ``p_model``).

For every scenario in ``tasks`` (with its default traffic: NPC cars and pedestrians) the
scripted lane followers drive with perturbation bursts until V2 is in a recovery state (below
1 km/h, the very-slow pool's range, away from the episode start, an obstacle within 8 m
ahead or behind); the whole simulator state there is saved (MuJoCo qpos/qvel/act/ctrl/
mocap, the blended controls, traffic, task counters, both drivers). For each candidate of
the very-slow pool and each of ``rollouts`` rollouts the state is restored, V2's pose is
jittered slightly (+-0.2 m, +-2 deg) and the candidate is forced on V2 for ``horizon`` steps
(with N(0, 0.05) noise per step) while V1 keeps driving; a rollout counts as a collision when
V2 is in contact with anything in the last 5 steps of the horizon, the outcome the model
predicts (``{v}_collision``: still or newly in contact after holding the action for 1 s,
``crrl_mj.causal.preprocess.future_any``). Each state comes from a new episode. The model is queried once per state with the same
runtime state the arbiter builds (``crrl_mj.train.gym_env``: ``pair_state`` +
``obstacle_state`` + speed + contact). The table holds the model's P(collision | do(a), s), a shuffled
control model's (``crrl_mj.causal.validation.shuffled_model``), and the measured rate with
its Wilson interval; ``python -m crrl_mj.causal validate LOGS interventions=TABLE.csv``
computes Spearman's rho for both. The runtime state of each row is kept in ``state.*``
columns, so ``rescore=TABLE.csv model=OTHER.npz`` checks another model against the same
forced rollouts without simulating again.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from crrl_mj.cli import CliError, parse_key_values, run_cli

#: The very-slow recovery pool (``RecoveryConfig.very_slow_pool``).
ACTIONS = ((0.0, -0.3), (-0.3, -0.3), (0.3, -0.3), (0.0, 0.4), (-0.4, 0.35), (0.4, 0.35))
RECOVERY_SPEED_KMH = 1.0
NEAR_OBSTACLE_M = 8.0
ACTION_NOISE = 0.05


def _state_of(obj) -> dict:
    """Copies of an object's mutable simulation state: arrays, generators, plain scalars."""
    out = {}
    for key, value in vars(obj).items():
        if isinstance(value, np.ndarray):
            out[key] = value.copy()
        elif isinstance(value, np.random.Generator):
            out[key] = copy.deepcopy(value)
        elif isinstance(value, (int, float, bool, str, np.number)) or value is None:
            out[key] = value
    return out


def _set_state(obj, state: dict) -> None:
    for key, value in state.items():
        setattr(obj, key, value.copy() if isinstance(value, np.ndarray) else copy.deepcopy(value))


def _risk_state(obs, k: int) -> dict[str, object]:
    """The arbiter's runtime state for ego ``k`` (as ``DrivingGymEnv._risk_state``)."""
    from crrl_mj.causal.features import CONTACT_CLASSES, in_contact, obstacle_state, pair_state

    me, other = ("v1", "v2")[k], ("v1", "v2")[1 - k]
    state = pair_state(obs[f"{me}/position"], obs[f"{me}/velocity"], float(obs[f"{me}/yaw"]),
                       obs[f"{other}/position"], obs[f"{other}/velocity"], float(obs[f"{other}/yaw"]),
                       ego_is_v1=(k == 0))
    state["speed_kmh"] = float(obs[f"{me}/speed_kmh"])
    party = int(obs.get(f"{me}/collision_with", 0))
    state["in_contact"] = in_contact(obs[f"{me}/collision_impulse"], party)
    state["contact_with"] = CONTACT_CLASSES[party]
    state["contact_moving"] = state["in_contact"] and bool(obs.get(f"{me}/contact_moving", False))
    state["recovering"] = True
    state.update(obstacle_state(obs[f"{me}/obstacles"], obs.get(f"{me}/proximity")))
    return state


#: Prefix of the runtime-state columns in the table (so any model can re-score it:
#: ``rescore``).
STATE_PREFIX = "state."


def state_columns(state: dict[str, object]) -> dict[str, object]:
    """The runtime state as table columns (``STATE_PREFIX`` + key)."""
    return {f"{STATE_PREFIX}{k}": v for k, v in state.items()}


def state_from_row(row) -> dict[str, object]:
    """The runtime state back from a table row written by ``run`` (NaN cells = absent)."""
    import math

    out: dict[str, object] = {}
    for col, value in row.items():
        if not str(col).startswith(STATE_PREFIX) or value is None:
            continue
        if isinstance(value, float) and math.isnan(value):
            continue
        key = str(col)[len(STATE_PREFIX):]
        if key in ("in_contact", "contact_moving", "recovering", "approaching"):
            value = value if isinstance(value, bool) else str(value).strip().lower() in ("true", "1", "1.0")
        elif isinstance(value, (int, np.integer)) and not isinstance(value, bool):
            value = float(value)
        out[key] = value
    return out


def rescore(table, model, *, seed: int = 0):
    """The table's measured rates with ``p_model`` / ``p_shuffled`` recomputed by ``model``
    (and its shuffled control) from the stored runtime states: the simulator's side does
    not depend on the model, so one set of forced rollouts checks any model."""
    from crrl_mj.causal.validation import shuffled_model

    if not any(str(c).startswith(STATE_PREFIX) for c in table.columns):
        raise CliError(f"the table has no {STATE_PREFIX}* columns (written by an older version): rerun the rollouts")
    control = shuffled_model(model, seed=seed)
    out = table.copy()
    p_model, p_shuf = [], []
    for _, row in out.iterrows():
        state = state_from_row(row)
        action = np.array([[row["steer"], row["throttle"]]])
        p_model.append(float(model.risk(state, action).collision[0]))
        p_shuf.append(float(control.risk(state, action).collision[0]))
    out["p_model"], out["p_shuffled"] = p_model, p_shuf
    return out


class RestoredStateSimulator:
    """One scenario with traffic: find recovery states, save them, replay forced actions."""

    def __init__(self, task: str, *, seed: int = 0, horizon: int = 20, perturb: float = 0.03):
        import crrl_mj.envs as envs
        from crrl_mj.envs.drivers import pair_drivers

        self.task = task
        self.env = envs.load(task, seed=seed, camera=False, terminate_on=(), respawn=False, max_steps=100_000)
        self.drivers = pair_drivers(self.env, perturb_prob=perturb, seed=seed)
        self.rng = np.random.default_rng(seed + 7)
        self.horizon = horizon
        from crrl_mj.causal.preprocess import OUTCOME_TAIL_STEPS

        self.tail = min(OUTCOME_TAIL_STEPS, horizon)
        self._obs = self.env.reset().observation
        self._steps = 0

    # ---- state save / restore -------------------------------------------------------------
    def snapshot(self) -> dict:
        p, t = self.env.physics, self.env.task
        d = p.data
        return {
            "qpos": d.qpos.copy(), "qvel": d.qvel.copy(), "act": d.act.copy(), "ctrl": d.ctrl.copy(),
            "qacc_warmstart": d.qacc_warmstart.copy(), "time": float(d.time),
            "mocap_pos": d.mocap_pos.copy(), "mocap_quat": d.mocap_quat.copy(),
            "applied": p.fleet.applied.copy(), "brake": p.fleet.brake.copy(),
            "traffic": _state_of(t.traffic), "stalled": t.stalled_steps.copy(), "steps": t.steps,
            "obstacle_sensor": _state_of(t._obstacle_sensor),
            "proximity_sensor": _state_of(t._proximity_sensor),
            "drivers": [_state_of(dr) for dr in self.drivers], "obs": self._obs,
        }  # fmt: skip

    def restore(self, snap: dict) -> None:
        p, t = self.env.physics, self.env.task
        d = p.data
        for key in ("qpos", "qvel", "act", "ctrl", "qacc_warmstart", "mocap_pos", "mocap_quat"):
            getattr(d, key)[:] = snap[key]
        d.time = snap["time"]
        p.fleet.applied = snap["applied"].copy()
        p.fleet.brake = snap["brake"].copy()
        _set_state(t.traffic, snap["traffic"])
        t.stalled_steps = snap["stalled"].copy()
        t.steps = snap["steps"]
        _set_state(t._obstacle_sensor, snap["obstacle_sensor"])
        _set_state(t._proximity_sensor, snap["proximity_sensor"])
        for dr, st in zip(self.drivers, snap["drivers"], strict=True):
            _set_state(dr, st)
        p.forward()

    # ---- finding states -----------------------------------------------------------------
    def _drive(self) -> None:
        from crrl_mj.envs.drivers import joint_action

        ts = self.env.step(joint_action(self.drivers, self._obs))
        self._obs = ts.observation
        self._steps += 1
        if ts.last():
            self._obs = self.env.reset().observation
            self._steps = 0

    def find_states(self, n: int, *, max_steps: int | None = None, spacing: int = 60) -> list[dict]:
        """Up to ``n`` saved recovery states of V2, at least ``spacing`` steps apart, within
        ``max_steps`` driving steps (default ``max(6000, 1500 n)``)."""
        max_steps = max(6000, 1500 * n) if max_steps is None else max_steps
        found, last = [], -spacing
        for _ in range(max_steps):
            self._drive()
            o = self._obs
            near = float(np.min(np.asarray(o["v2/obstacles"])[:, 0])) < NEAR_OBSTACLE_M
            if (o["v2/speed_kmh"] < RECOVERY_SPEED_KMH and self._steps >= 20 and near
                    and self._steps - last >= spacing):
                found.append(self.snapshot())
                if len(found) >= n:
                    break
                # the next state from a new episode (a stuck car would give the same one again)
                self._obs = self.env.reset().observation
                self._steps = 0
                last = -spacing
        return found

    # ---- forced rollouts ----------------------------------------------------------------
    def rollouts(self, snap: dict, action: tuple[float, float], n: int, *, impulse_only: bool = False) -> np.ndarray:
        """One outcome per forced rollout: V2 in contact in the last steps of the horizon.
        Contact is the telemetry's ``collision`` flag that the model's outcome is built from
        (a touching contact names a party even when its normal force is 0);
        ``impulse_only=True`` counts only contacts with force (the check's first version)."""
        return self._rollouts(snap, action, n)[1 if impulse_only else 0]

    def rollouts_both(self, snap: dict, action: tuple[float, float], n: int) -> tuple[np.ndarray, np.ndarray]:
        """(telemetry-flag outcomes, impulse-only outcomes) of the same ``n`` rollouts."""
        return self._rollouts(snap, action, n)

    def _rollouts(self, snap: dict, action: tuple[float, float], n: int) -> tuple[np.ndarray, np.ndarray]:
        from crrl_mj.causal.features import in_contact
        from crrl_mj.envs.drivers import joint_action

        p = self.env.physics
        car = p.fleet.cars[1]
        out = np.zeros(n, dtype=bool)
        out_impulse = np.zeros(n, dtype=bool)
        for r in range(n):
            self.restore(snap)
            # jitter V2's pose a little (rollouts from a neighbourhood of the state)
            qa = car.qpos_adr
            yaw = 2 * np.arctan2(p.data.qpos[qa + 6], p.data.qpos[qa + 3]) + np.radians(self.rng.uniform(-2, 2))
            p.data.qpos[qa:qa + 2] += self.rng.uniform(-0.2, 0.2, 2)
            p.data.qpos[qa + 3:qa + 7] = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
            p.forward()
            obs = snap["obs"]
            for step in range(1, self.horizon + 1):
                a = joint_action(self.drivers, obs)
                a[1] = np.clip(np.asarray(action) + self.rng.normal(0.0, ACTION_NOISE, 2), -1.0, 1.0)
                ts = self.env.step(a)
                obs = ts.observation
                # the model's outcome: in contact in the last OUTCOME_TAIL_STEPS of the horizon
                if step > self.horizon - self.tail:
                    out_impulse[r] |= bool(obs["v2/collision_impulse"] > 0)
                    out[r] |= in_contact(obs["v2/collision_impulse"], obs["v2/collision_with"])
                    if out[r] and out_impulse[r]:
                        break
        return out, out_impulse

    def close(self) -> None:
        self.env.close()


#: The whole recovery pool: every candidate of the three speed bands
#: (``RecoveryConfig.very_slow_pool`` + ``slow_pool`` + ``moving_pool``), both directions,
#: every steer and |throttle| bin the arbiter can command. ``mode=collect`` draws from it.
RECOVERY_POOL = tuple(dict.fromkeys((
    *ACTIONS, (0.0, 0.4), (-0.3, 0.35), (0.3, 0.35), (0.0, -0.2), (0.0, 0.3), (-0.15, 0.3), (0.15, 0.3),
)))  # fmt: skip
MODES = ("check", "collect")


def oracle_selector(sim: RestoredStateSimulator, rollouts: int = 3):
    """The ``oracle`` recovery selector (``crrl_mj.train.recovery.OracleSelector``) on ``sim``:
    at each decision the simulator's current state is saved, every candidate is forced from
    it ``rollouts`` times for the model's horizon (``RestoredStateSimulator.rollouts``), and
    the state is restored before the episode goes on."""
    from crrl_mj.train.recovery import OracleSelector

    def rates(candidates: np.ndarray) -> np.ndarray:
        snap = sim.snapshot()
        try:
            return np.array([sim.rollouts(snap, (float(a[0]), float(a[1])), rollouts).mean() for a in candidates])
        finally:
            sim.restore(snap)
            sim._obs = snap["obs"]

    return OracleSelector(rates)


@dataclass
class InterventionConfig:
    mode: str = field(default="check", metadata={
        "help": "check: force every very-slow candidate at each state (the model vs simulator table); collect: "
                "force draws= candidates drawn at random from the whole recovery pool (interventional rows for "
                "python -m crrl_mj.causal fit interventions=)", "choices": MODES})
    model: str = field(default="", metadata={"help": "fitted causal model (.npz); optional with mode=collect"})
    tasks: str = field(default="straight,roundabout,tjunction", metadata={"help": "comma-separated scenarios"})
    states: int = field(default=3, metadata={"help": "restored recovery states per scenario"})
    rollouts: int = field(default=30, metadata={"help": "forced rollouts per (state, action) cell"})
    draws: int = field(default=8, metadata={"help": "mode=collect: candidates drawn per state (with replacement) "
                                                     "from the whole recovery pool"})
    horizon: int = field(default=20, metadata={"help": "steps the action is forced (20 = 1 s, the model's horizon)"})
    seed: int = field(default=0, metadata={"help": "seed"})
    out: str = field(default="interventions.csv", metadata={"help": "CSV table written here (not overwritten)"})
    rescore: str = field(default="", metadata={"help": "a table written before: re-score its states with model= "
                                                       "(no rollouts; the measured rates do not depend on the model)"})
    logs: str = field(default="", metadata={"help": "replaced: states are restored from the simulator (use tasks=)"})

    def __post_init__(self) -> None:
        from crrl_mj.envs import ALL_SCENARIOS

        if self.logs:
            raise CliError("logs= is no longer used: states are restored from the simulator of each scenario; "
                           "use tasks=straight,roundabout,tjunction")
        if self.mode not in MODES:
            raise CliError(f"mode={self.mode!r}: must be one of {', '.join(MODES)}")
        if (self.model or self.mode == "check") and not Path(self.model or "").is_file():
            raise CliError(f"model={self.model!r}: file not found" + ("" if self.model else " (mode=check needs one)"))
        bad = [t for t in self.tasks.split(",") if t not in ALL_SCENARIOS]
        if bad or not self.tasks:
            raise CliError(f"tasks={self.tasks!r}: each must be one of {', '.join(ALL_SCENARIOS)}")
        for name in ("states", "rollouts", "horizon", "draws"):
            if getattr(self, name) < 1:
                raise CliError(f"{name}={getattr(self, name)} must be >= 1")
        if self.rescore and not Path(self.rescore).is_file():
            raise CliError(f"rescore={self.rescore!r}: file not found")
        out = Path(self.out)
        if out.exists():
            raise CliError(f"out={self.out!r} exists; choose another path")
        if self.model and out.resolve() == Path(self.model).resolve():
            raise CliError(f"out={self.out!r} is the model file")
        if self.rescore and out.resolve() == Path(self.rescore).resolve():
            raise CliError(f"out={self.out!r} is the rescore= input")
        if not out.parent.exists():
            raise CliError(f"out={self.out!r}: folder {out.parent} does not exist")


def run(cfg: InterventionConfig, *, progress=print):
    """The interventional table as a DataFrame (see the module docstring).

    ``mode=check``: every candidate of the very-slow pool at each state. ``mode=collect``:
    ``draws`` candidates per state drawn uniformly (with replacement, generator seeded by
    ``seed``) from :data:`RECOVERY_POOL`; random assignment makes the measured rates
    estimates of P(collision | do(a), s) without adjusting for anything. Same columns in
    both modes (``p_model`` / ``p_shuffled`` NaN without a model)."""
    import pandas as pd

    from crrl_mj.causal.model import RiskModel
    from crrl_mj.causal.validation import shuffled_model, wilson_interval

    model = control = None
    if cfg.model:
        try:
            model = RiskModel.load(cfg.model)
        except ValueError as exc:
            raise CliError(str(exc)) from None
        control = shuffled_model(model, seed=cfg.seed)
    pool = np.array(RECOVERY_POOL)
    draw_rng = np.random.default_rng([cfg.seed, 29])
    rows, state_id = [], 0
    for task in cfg.tasks.split(","):
        sim = RestoredStateSimulator(task, seed=cfg.seed, horizon=cfg.horizon)
        try:
            snaps = sim.find_states(cfg.states)
            progress(f"{task}: {len(snaps)} recovery states")
            for snap in snaps:
                state = _risk_state(snap["obs"], 1)
                actions = (np.array(ACTIONS) if cfg.mode == "check"
                           else pool[draw_rng.integers(0, len(pool), cfg.draws)])
                nan = np.full(len(actions), np.nan)
                p_model = model.risk(state, actions).collision if model is not None else nan
                p_shuf = control.risk(state, actions).collision if control is not None else nan
                for j, action in enumerate(actions):
                    hits, hits_impulse = sim.rollouts_both(snap, tuple(action), cfg.rollouts)
                    k, n = int(hits.sum()), len(hits)
                    lo, hi = wilson_interval(k, n)
                    rows.append({
                        "scenario": task, "state_id": state_id, "steer": float(action[0]), "throttle": float(action[1]),
                        "speed_kmh": state["speed_kmh"], "front_obstacle_m": state["front_obstacle_m"],
                        "front_obstacle_class": state["front_obstacle_class"],
                        "rear_obstacle_m": state["rear_obstacle_m"], "rear_obstacle_class": state["rear_obstacle_class"],
                        "distance_m": state["distance_m"],
                        "p_model": float(p_model[j]), "p_shuffled": float(p_shuf[j]),
                        "rollouts": n, "collisions": k, "measured_rate": k / n, "ci_low": lo, "ci_high": hi,
                        "collisions_impulse": int(hits_impulse.sum()), "measured_rate_impulse": float(hits_impulse.mean()),
                        "mode": cfg.mode, "seed": cfg.seed, "horizon": cfg.horizon,
                        **state_columns(state),
                    })  # fmt: skip
                progress(f"  state {state_id}: model {np.round(p_model, 3).tolist()} sim "
                         f"{[r['measured_rate'] for r in rows[-len(actions):]]}")
                state_id += 1
        finally:
            sim.close()
    return pd.DataFrame(rows)


def main(argv: list[str]) -> int:
    cfg = parse_key_values(argv, InterventionConfig, prog="python -m crrl_mj.envs.intervention", doc=__doc__)
    from crrl_mj.causal.validation import format_interventions, interventional_check

    if cfg.rescore:
        import pandas as pd

        from crrl_mj.causal.model import RiskModel

        try:
            model = RiskModel.load(cfg.model)
            table = rescore(pd.read_csv(cfg.rescore), model, seed=cfg.seed)
        except (ValueError, KeyError, OSError) as exc:
            raise CliError(f"rescore={cfg.rescore!r}: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}"
                           ) from None
    else:
        table = run(cfg)
    if table.empty:
        raise CliError("no recovery states found in the scenarios; nothing to validate")
    table.to_csv(cfg.out, index=False)
    if table["p_model"].notna().all():
        print(format_interventions(interventional_check(table)))
    print(f"wrote {cfg.out}: {len(table)} cells, {int(table['rollouts'].sum())} forced rollouts")
    return 0


if __name__ == "__main__":
    raise SystemExit(run_cli(main))

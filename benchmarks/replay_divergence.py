"""Replay one evaluation episode from its MCAP log and trace the physics step by step.

The cheapest exact reproduction of an evaluation episode: rebuild the evaluation's
``DrivingGymEnv`` (no recovery for either car, no terminations, the same world seed),
``reset(seed=<episode seed>)`` and feed it the logged actions (``/{v}/telemetry``'s
``action``: what the policies asked for; condition A executes them unchanged). No policy,
encoder or camera is needed: the cameras only read the physics. The script checks that the
replayed ego poses equal the logged ones and prints, per control step, V2's speed, height,
the largest contact penetration and which geoms touch the egos.

The diverged evaluation episode that an NPC spawned inside an ego caused (condition A,
roundabout, episode 9):

    cd /work/wt/d18 && PYTHONPATH=. python benchmarks/replay_divergence.py \
        /work/main/runs/paper_experiment_eval/ablation/mcap/seed_0/A_roundabout.mcap \
        --episode 9 --seed 1547171385 --scenario roundabout

``--substeps N`` prints every physics substep (10 ms) of the first N control steps (contacts,
qacc, solver iterations, warnings). ``--policy`` instead replays the policies themselves (the
evaluation's own ``run_task`` on a one-episode task: cameras, encoder, ~10 s) into a fresh
MCAP file under ``--out`` and compares its poses with the logged ones (closed loop: after a
fix that changes the episode, this is the run that says what the episode does now).
"""

from __future__ import annotations  # noqa: I001 (crrl_mj before mujoco: MUJOCO_GL)

import argparse
import time

import crrl_mj  # noqa: F401  (sets MUJOCO_GL=egl: before mujoco loads, for --policy's cameras)
import mujoco
import numpy as np
from crrl_mj.envs.task import EGO_NAMES
from crrl_mj.telemetry.reader import episode_table
from crrl_mj.train.gym_env import DrivingGymEnv
from crrl_mj.train.recovery import RecoveryConfig


def logged_actions(path: str, episode: int) -> tuple[np.ndarray, np.ndarray]:
    """(actions (T, 2, 2), logged ego positions (T + 1, 2, 3)) of one episode."""
    table = episode_table(path, episode=episode)
    steps = int(table["step"].max())
    actions = np.zeros((steps, 2, 2))
    positions = np.zeros((steps + 1, 2, 3))
    for k, v in enumerate(EGO_NAMES):
        rows = table[table["vehicle"] == v].set_index("step")
        positions[:, k] = rows.loc[range(steps + 1), ["position_x", "position_y", "position_z"]].to_numpy()
        # the action of step s is logged with step s's telemetry (the reset row has none)
        actions[:, k] = rows.loc[range(1, steps + 1), ["action_steer", "action_throttle"]].to_numpy()
    return actions, positions


def make_env(scenario: str, max_steps: int = 500, recovery_timeout: int = 30) -> DrivingGymEnv:
    """The evaluation's condition-A env (crrl_mj.eval.runner.make_env) without cameras/telemetry."""
    return DrivingGymEnv(scenario=scenario, seed=0, max_steps=max_steps, recovery="none",
                         recovery_config=RecoveryConfig(timeout_steps=recovery_timeout),
                         reward="pretrain", terminate_on=(), camera=False)


def contacts_of(model, data, bodies: set[int]) -> list[tuple[str, str, float, float]]:
    """(geom1, geom2, penetration m, normal force N) of contacts touching ``bodies``' trees."""
    out = []
    force = np.zeros(6)
    for i in range(data.ncon):
        c = data.contact[i]
        b1, b2 = model.body_rootid[model.geom_bodyid[c.geom1]], model.body_rootid[model.geom_bodyid[c.geom2]]
        if b1 in bodies or b2 in bodies:
            mujoco.mj_contactForce(model, data, i, force)
            out.append((model.geom(c.geom1).name, model.geom(c.geom2).name, -float(c.dist), float(force[0])))
    return out


def replay_policy(args, logged: np.ndarray) -> None:
    """The evaluation's own episode loop (crrl_mj.eval.runner.run_task) on this one episode."""
    import os
    from pathlib import Path

    from crrl_mj.eval.runner import EpisodeTask, run_task

    # the replayed evaluation (the paper experiment's roundabout episode) ran with mixed (its config.yaml); set
    # CRRL_ENCODER_PRECISION to what another evaluation's config.yaml names
    os.environ.setdefault("CRRL_ENCODER_PRECISION", "mixed")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{args.condition}_{args.scenario}_ep{args.episode}.mcap"
    if path.exists():
        path.unlink()
    task = EpisodeTask(index=0, condition="A", scenario=args.scenario, part=0, episode_ids=(args.episode,),
                       episode_seeds=(args.seed,), mcap_path=str(path), world_seed=0, max_steps=500,
                       policies=(args.pretrained, args.pretrained), recovery=("none", "none"),
                       risk_model=args.risk_model, recovery_timeout=30, reward="causal", log_images=False)
    start = time.perf_counter()
    metrics = run_task(task)
    print(f"policy replay: {metrics.attrs['steps']} steps in {time.perf_counter() - start:.1f} s -> {path}")
    cols = ["vehicle", "steps", "mean_speed_kmh", "max_speed_kmh", "collisions", "diverged"]
    print(metrics[cols].to_string(index=False))
    table = episode_table(path, episode=0)
    n = min(int(table["step"].max()) + 1, len(logged))
    for k, v in enumerate(EGO_NAMES):
        rows = table[table["vehicle"] == v].set_index("step")
        pos = rows.loc[range(n), ["position_x", "position_y", "position_z"]].to_numpy()
        err = np.abs(pos - logged[:n, k]).max(axis=1)
        first = int(np.argmax(err > 0)) if (err > 0).any() else None
        print(f"{v}: first {n} steps vs the evaluation's log: max |dx| {err.max():.3g} m, first differing step {first}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mcap")
    ap.add_argument("--episode", type=int, required=True)
    ap.add_argument("--seed", type=int, required=True, help="the episode's reset seed (episodes.csv)")
    ap.add_argument("--scenario", default="roundabout")
    ap.add_argument("--substeps", type=int, default=0, help="trace every substep of the first N control steps")
    ap.add_argument("--quiet", action="store_true", help="only the summary line")
    ap.add_argument("--policy", action="store_true", help="replay the policies (closed loop), not the actions")
    ap.add_argument("--condition", default="A", help=argparse.SUPPRESS)
    ap.add_argument("--pretrained", default="crrl_mj/artifacts/driver.pt")
    ap.add_argument("--risk_model", default="/work/main/runs/paper_experiment/roundabout/seed_0/causal_model.npz")
    ap.add_argument("--out", default="/tmp/crrl_replay")
    args = ap.parse_args()

    actions, logged = logged_actions(args.mcap, args.episode)
    if args.policy:
        return replay_policy(args, logged)
    env = make_env(args.scenario)
    env.reset(seed=args.seed)
    physics = env._base.physics
    m, d = physics.model.ptr, physics.data.ptr
    cars = physics.fleet.cars
    roots = {int(m.body_rootid[m.jnt_bodyid[c.joint_ids[0]]]) for c in cars}
    print(f"replaying {len(actions)} logged steps; ego root bodies {sorted(roots)}")
    reset_err = np.abs(physics.ego_positions() - logged[0]).max()
    print(f"reset pose vs log: max |dx| = {reset_err:.3g} m")

    if args.substeps:  # wrap mj_step2 (the end of each substep: mj_step1, tyre forces, mj_step2)
        real_step = mujoco.mj_step2
        count = {"n": 0}

        def traced(model, data):
            real_step(model, data)
            count["n"] += 1
            v2 = cars[1]
            qv = data.qvel[v2.qvel_adr:v2.qvel_adr + 6]
            qa = data.qacc[v2.qvel_adr:v2.qvel_adr + 6]
            con = contacts_of(model, data, {int(model.body_rootid[model.jnt_bodyid[v2.joint_ids[0]]])})
            deep = max(con, key=lambda c: c[2]) if con else None
            print(f"  sub {count['n']:4d} z={data.qpos[v2.qpos_adr + 2]:.3f} |v|={np.linalg.norm(qv[:3]):7.2f} "
                  f"|w|={np.linalg.norm(qv[3:]):7.2f} |qacc|={np.linalg.norm(qa[:3]):10.1f} "
                  f"solver_niter={int(data.solver_niter[0])} ncon={len(con)} "
                  f"warn={[int(w.number) for w in data.warning]} "
                  + (f"deepest {deep[0]}|{deep[1]} pen={deep[2]:.3f} f={deep[3]:.3g}" if deep else ""))

        mujoco.mj_step2 = traced
    start = time.perf_counter()
    worst, first_diff, top = 0.0, None, np.zeros(2)
    for t, a in enumerate(actions):
        if args.substeps and t >= args.substeps:
            mujoco.mj_step2 = real_step
        _, _, term, trunc, info = env.step(a)
        pos = physics.ego_positions()
        err = np.abs(pos - logged[t + 1]).max()
        worst = max(worst, err)
        if err > 0 and first_diff is None:
            first_diff = t + 1
        con = contacts_of(m, d, roots)
        deep = max(con, key=lambda c: c[2]) if con else None
        speed = info["speed_kmh"]
        top = np.maximum(top, speed)
        if not args.quiet:
            print(f"step {t + 1:3d} v1 {speed[0]:6.1f} v2 {speed[1]:6.1f} km/h z2={pos[1, 2]:6.2f} "
                  f"log_err={err:.2g} ncon={len(con)} "
                  + (f"deepest {deep[0]}|{deep[1]} pen={deep[2]:.3f} m f={deep[3]:.3g} N" if deep else "")
                  + (" DIVERGED" if info["diverged"] else ""))
        if term or trunc:
            break
    print(f"{t + 1} steps in {time.perf_counter() - start:.2f} s; diverged={info['diverged']}; max speed "
          f"v1 {top[0]:.1f} v2 {top[1]:.1f} km/h; poses vs log: max |dx| {worst:.3g} m, first differing step "
          f"{first_diff}")
    env.close()


if __name__ == "__main__":
    main()

"""Gymnasium's async vector env over a registered crrl_mj id after this process has rendered:
the fork start is refused in one line (how long that takes), the spawn start runs (how long a
make + reset + one step + close of 2 envs takes).

    python benchmarks/bench_gym_async.py
"""

from __future__ import annotations

import time


def main() -> int:
    import gymnasium as gym

    import crrl_mj  # noqa: F401  (registers the ids)

    env = gym.make("crrl_mj/Straight-v0", render_mode="rgb_array")
    env.reset(seed=0)
    env.render()
    print(f"env.spec.max_episode_steps = {env.spec.max_episode_steps}")
    t0 = time.perf_counter()
    try:
        gym.make_vec("crrl_mj/TJunction-v0", 2, vectorization_mode="async").close()
        print(f"fork start after a render: ran ({time.perf_counter() - t0:.1f} s)")
    except RuntimeError as exc:
        print(f"fork start after a render: refused in {time.perf_counter() - t0:.2f} s: {exc}")
    t0 = time.perf_counter()
    vec = gym.make_vec("crrl_mj/TJunction-v0", 2, vectorization_mode="async", vector_kwargs={"context": "spawn"})
    vec.reset(seed=0)
    vec.step(vec.action_space.sample())
    vec.close()
    print(f"spawn start after a render: make + reset + step + close of 2 envs in {time.perf_counter() - t0:.1f} s")
    env.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

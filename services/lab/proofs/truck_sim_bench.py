"""How fast the simulated truck runs: `measure_steps_per_second`, driven by the truck
expert with frames rendered, for `lfi bench` (its "env" part) and the tests. It drives
the actor's simulator with the overseer's expert, so it lives above both::

    measure_steps_per_second(steps=600)   # {"steps_per_second", "render_ms", "steps", "resets"}
"""

from __future__ import annotations

import time

from services.actor.truck_sim import TruckSimEnv
from services.actor.truck_sim_settings import TruckSimSettings


def measure_steps_per_second(settings: TruckSimSettings | None = None, steps: int = 300) -> dict:
    """Wall-clock speed of the simulator driven by the truck expert, frames rendered.

    Returns ``{"steps_per_second", "render_ms", "steps", "resets"}``; episodes that end
    are reset (the reset time counts)."""
    from common.oversight import overseer_profile
    from services.overseer.expert import Expert

    expert = Expert(overseer_profile("truck").expert)
    env = TruckSimEnv(settings)
    try:
        _, info = env.reset()
        resets, start = 1, time.perf_counter()
        for _ in range(steps):
            _, _, terminated, truncated, info = env.step(expert.act(info["features"]))
            if terminated or truncated:
                _, info = env.reset()
                resets += 1
        elapsed = time.perf_counter() - start
        start = time.perf_counter()
        for _ in range(50):
            env._render()
        render_ms = (time.perf_counter() - start) / 50 * 1000
    finally:
        env.close()
    return {"steps_per_second": steps / elapsed, "render_ms": render_ms, "steps": steps, "resets": resets}

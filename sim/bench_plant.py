"""Real-time headroom of the simulated plant (`meca bench plant`): the wall time of one mocap period (physics
substeps, separations, mocap capture with noise, frame encoding) for growing robot counts, on a grid scene
made for the measurement. Like the env bench (`sim.bench`) it is kept out of the simulation modules it times
(`sim.plant`, `sim.mocap`); the `meca bench plant` handler imports it only when the bench runs.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from sim.mocap import MocapEmulator, MocapParams
from sim.plant import Plant
from sim.scene import ObstacleSpec, PlantParams, RobotSpec, Scene, TargetSpec

__all__ = ["run_plant_bench"]


def _bench_scene(n_robots: int, spacing_m: float = 0.3) -> tuple[Scene, dict[str, tuple[float, float]]]:
    """N robots on a square grid (spacing 0.3 m) in an arena sized for them; 2 targets and 2 obstacles at
    centres of grid cells (0.21 m from every robot), or outside the grid when it has too few cells."""
    side = math.ceil(math.sqrt(n_robots))
    half = max(1.5, (side + 1) * spacing_m / 2.0 + 0.2)
    origin = -(side - 1) * spacing_m / 2.0
    robots = tuple(RobotSpec(f"r{i + 1}", f"r{i + 1}") for i in range(n_robots))
    positions = {
        r.id: (origin + (i % side) * spacing_m, origin + (i // side) * spacing_m)
        for i, r in enumerate(robots)
    }
    cells = [
        (origin + (i + 0.5) * spacing_m, origin + (j + 0.5) * spacing_m)
        for j in range(side - 1)
        for i in range(side - 1)
    ]
    if len(cells) >= 4:
        spots = [cells[0], cells[len(cells) // 3], cells[2 * len(cells) // 3], cells[-1]]
    else:
        edge = -origin + spacing_m
        spots = [(edge, edge), (-edge, edge), (edge, -edge), (-edge, -edge)]
    targets = (TargetSpec("t1", "t1"), TargetSpec("t2", "t2"))
    positions["t1"], positions["t2"] = spots[0], spots[3]
    obstacles = (ObstacleSpec("o1", spots[1]), ObstacleSpec("o2", spots[2]))
    scene = Scene(robots, targets, obstacles, (-half, half), (-half, half), 0.4)
    return scene, positions


def run_plant_bench(
    robot_counts: Sequence[int] = (10, 25, 50, 100, 200),
    sim_seconds: float = 1.0,
    rate_hz: float = 100.0,
    params: PlantParams | None = None,
    seed: int = 0,
) -> dict[str, Any]:
    """Wall time of one mocap period of the plant (substeps, separations, frame capture with noise, encode).

    Per robot count: robots on a grid in an arena sized for them, each given a new random velocity setpoint
    (0.3 m/s, any direction) at 10 Hz as agents would, so they also collide; 2 fleeing targets, 2 obstacles.
    After 0.2 s of warm-up, sim_seconds of periods are timed in this process (one core). Returns
    {"rows": [{"robots", "period_ms" (mean), "period_p99_ms", "realtime_factor" (period / mean cost)}],
     "max_robots_at_100hz": the largest count whose mean cost is below the period (0 if none),
     "rate_hz", "substep_hz"}.
    """
    params = params or PlantParams()
    period_s = 1.0 / rate_hz
    rows = []
    for n in robot_counts:
        scene, positions = _bench_scene(int(n))
        plant = Plant(scene, params, seed=seed, positions=positions)
        mocap = MocapEmulator(scene.body_names, MocapParams(rate_hz=rate_hz, noise_mm=1.0), seed=seed)
        rng = np.random.default_rng(seed)
        cmd_every = max(1, round(0.1 / period_s))
        warm = round(0.2 / period_s)
        total = warm + max(1, round(sim_seconds / period_s))
        costs = []
        for k in range(total):
            t0 = time.perf_counter()
            if k % cmd_every == 0:
                angle = rng.uniform(0.0, 2.0 * math.pi, n)
                v = 0.3 * np.stack([np.cos(angle), np.sin(angle)], axis=1)
                for i, rid in enumerate(plant.robot_ids):
                    plant.set_command(rid, v[i])
            plant.advance_to((k + 1) * period_s)
            t_ns = round((k + 1) * period_s * 1e9)
            pos, _ = plant.state()
            mocap.capture(t_ns, pos)
            mocap.pop_due(t_ns)
            if k >= warm:
                costs.append(time.perf_counter() - t0)
        mean_ms = float(np.mean(costs)) * 1e3
        rows.append(
            {
                "robots": int(n),
                "period_ms": mean_ms,
                "period_p99_ms": float(np.percentile(costs, 99)) * 1e3,
                "realtime_factor": period_s * 1e3 / mean_ms,
            }
        )
    ok = [r["robots"] for r in rows if r["period_ms"] < period_s * 1e3]
    return {
        "rows": rows,
        "max_robots_at_100hz": max(ok, default=0),
        "rate_hz": rate_hz,
        "substep_hz": params.substep_hz,
    }

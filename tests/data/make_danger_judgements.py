"""Record the overseer's danger judgement and the expert's action on a fixed set of made-up steps, as a fixture.

``tests/data/danger_judgements.json`` was written by the danger judgement and expert of
commit d908a8d, before they were rewritten to cost a fifth as much
(`services/overseer/danger.py::judge_danger`, `services/overseer/expert.py::Expert`);
`tests/services/test_overseer_danger.py` judges the same steps with the code of the day
and requires the very same answers: the reason, and the expert's action to the bit.

The steps are drawn with `random.Random.random` alone (the one stream Python promises
to keep for a seed), around a lane-keeping car and a truck, straight and in bends; each case
is judged with the car's and the truck's overseer profile. Rerun only to add cases, and
then from the code the fixture is meant to pin::

    .venv/bin/python tests/data/make_danger_judgements.py [OUT_FILE]
"""

from __future__ import annotations

import dataclasses
import json
import random
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
OUT = Path(__file__).resolve().parent / "danger_judgements.json"
CASES = 400
PROFILES = ("car", "truck")


def made_up_steps(n: int = CASES) -> list[dict]:
    """``n`` feature dicts of made-up steps, the same on every run: lane keeping perturbed, straight and in bends."""
    rng = random.Random(20261215)

    def uniform(lo: float, hi: float) -> float:
        return lo + (hi - lo) * rng.random()

    steps = []
    for i in range(n):
        truck = i % 4 == 3
        speed = uniform(0.0, 25.0 if truck else 35.0)
        steps.append(
            {
                "step": i,
                "sim_time": 0.2 * i,
                "distance": 10.0 * i,
                "speed": speed,
                "command": int(3 * rng.random()),
                "lateral_offset": uniform(-1.6, 1.6),
                "heading_error": uniform(-0.25, 0.25),
                "lane_width": 4.0,
                "corridor_lo": -2.0 - (4.0 if rng.random() < 0.2 else 0.0),
                "corridor_hi": 2.0 + (4.0 if rng.random() < 0.2 else 0.0),
                "curvature": 0.0 if rng.random() < 0.4 else uniform(-0.04, 0.04),
                "gap": uniform(2.0, 200.0),
                "ttc": uniform(0.5, 100.0),
                "clear_left": uniform(0.2, 20.0),
                "clear_right": uniform(0.2, 20.0),
                "on_road": rng.random() > 0.02,
                "crashed": rng.random() < 0.02,
                "x": 0.0,
                "y": 0.0,
                "heading": 0.0,
                "yaw_rate": uniform(-0.6, 0.6),
                "target_speed": speed,
                "max_steering": 0.6 if truck else 0.785,
                "wheelbase_half": 3.0 if truck else 2.5,
            }
        )
    return steps


def as_recorded(settings):
    """The profile with the expert of the recording: its gains at every speed, no cap on the speed it aims across
    the lane, a bang-bang brake, no yielding of lane changes (what the expert has gained since is no part of the
    rewrite this pins)."""
    e = settings.expert
    expert = dataclasses.replace(
        e,
        gain_speed=0.0,
        max_lateral_speed=float("inf"),
        brake_release_ttc_s=e.brake_ttc_s,
        brake_release_headway_s=e.brake_headway_s,
        yield_clearance_m=0.0,
    )
    return dataclasses.replace(settings, expert=expert)


def judgements(steps: list[dict]) -> list[dict]:
    """For each profile and step: [profile, step, the danger judgement's reason (or None), the expert's action,
    and its steering with the car shifted half a metre and its heading error mirrored]."""
    from common.driving import Features
    from common.oversight import overseer_profile
    from services.overseer.danger import judge_danger
    from services.overseer.overseer import Overseer

    out = []
    for profile in PROFILES:
        overseer = Overseer(as_recorded(overseer_profile(profile)))
        s, dt = overseer.settings, overseer.dt
        reaction = s.danger.reaction_steps(s.delay, dt)
        for d in steps:
            f = Features(**d)
            action = overseer.expert.act(f)
            shifted = dataclasses.replace(f, lateral_offset=f.lateral_offset + 0.5, heading_error=-f.heading_error)
            danger = judge_danger(f, s.danger, dt, reaction, overseer.expert)
            out.append([profile, f.step, danger, [float(a) for a in action], overseer.expert.steer(shifted)])
    return out


def main(out: Path = OUT) -> None:
    sys.path.insert(0, str(ROOT))
    steps = made_up_steps()
    out.write_text("[\n" + ",\n".join(json.dumps(j, separators=(",", ":")) for j in judgements(steps)) + "\n]\n")
    print(f"wrote {len(steps)} steps x {len(PROFILES)} profiles to {out}")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else OUT)

"""The simulated tasks raydata can collect: robosuite environment, instruction, scripted expert."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from raydata.sim.errors import SimError
from raydata.sim.experts import PickPlaceExpert, PickPlacePlan


@dataclass(frozen=True)
class SimTask:
    name: str  # robosuite environment name
    instruction: str  # language instruction stored with every episode
    plan: Callable[[Any], PickPlacePlan] | None  # env -> expert plan; None: no scripted expert
    max_steps: int = 200  # control steps before an attempt counts as failed

    def expert(self, env: Any) -> PickPlaceExpert:
        if self.plan is None:
            raise SimError(f"task {self.name!r} has no scripted expert; tasks with one: {', '.join(expert_tasks())}")
        return PickPlaceExpert(self.plan(env))


def _can_bin(env: Any) -> PickPlacePlan:
    target = np.asarray(env.target_bin_placements[env.object_to_id["can"]], dtype=np.float64)
    return PickPlacePlan("Can_pos", None, lift_height=0.2, place_target=target, release_dz=0.12,
                         place_tol=0.025)  # a loaded P controller stalls ~1-2 cm short; the bin is wide


TASKS: dict[str, SimTask] = {
    "Lift": SimTask("Lift", "lift the red cube", lambda env: PickPlacePlan("cube_pos", "cube_quat"), max_steps=120),
    "Stack": SimTask(
        "Stack", "stack the red cube on top of the green cube",
        lambda env: PickPlacePlan("cubeA_pos", "cubeA_quat", place_key="cubeB_pos", release_dz=0.05), max_steps=220,
    ),
    "PickPlaceCan": SimTask("PickPlaceCan", "pick up the can and place it in its bin", _can_bin, max_steps=350),
    "NutAssemblySquare": SimTask("NutAssemblySquare", "fit the square nut onto the square peg", None),
    "Door": SimTask("Door", "open the door", None),
}


def expert_tasks() -> list[str]:
    return [name for name, task in TASKS.items() if task.plan is not None]


def get_task(name: str, need_expert: bool = True) -> SimTask:
    """The task ``name``; collection needs its scripted expert, evaluation only the environment."""
    task = TASKS.get(name)
    if task is None:
        known = expert_tasks() if need_expert else list(TASKS)
        what = "tasks with a scripted expert" if need_expert else "raydata evaluates on"
        raise SimError(f"unknown task {name!r}; {what}: {', '.join(known)}")
    return task


def instruction_for(env_name: str) -> str:
    """The instruction of a robosuite environment (its name in words when raydata does not know it)."""
    task = TASKS.get(env_name)
    if task is not None:
        return task.instruction
    words = "".join(f" {c.lower()}" if c.isupper() else c for c in env_name).strip()
    return words or env_name

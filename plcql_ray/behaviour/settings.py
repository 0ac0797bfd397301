"""Which behaviour trainer and settings each task uses: TD3 (``trainer``), PPO over
vectorised battles for SMAX (``ppo``), or the scripted controller for spread with many
agents (``scripted``)."""

from __future__ import annotations

import copy
import dataclasses
import re

from plcql_ray.behaviour.ppo import SETTINGS as PPO_SETTINGS
from plcql_ray.behaviour.scripted import ScriptedSettings
from plcql_ray.behaviour.trainer import SETTINGS
from plcql_ray.core.config import ConfigError

SCRIPTED_SPREAD_AGENTS = 12  # spread with this many agents or more: scripted behaviour


def settings_for(task_id: str):
    """The task's behaviour-training settings: ``TrainSettings`` (TD3), ``PPOSettings``
    for the vectorised SMAX maps, or ``ScriptedSettings`` for spread (mpe2's or OMAR's)
    with 12 or more agents."""
    if task_id in PPO_SETTINGS:
        return copy.deepcopy(PPO_SETTINGS[task_id])
    if task_id in SETTINGS:
        return copy.deepcopy(SETTINGS[task_id])
    many = re.fullmatch(r"mpe/spread(?:-omar)?-n(\d+)", task_id)
    if many and int(many[1]) >= SCRIPTED_SPREAD_AGENTS:
        # neither TD3 layout below learned spread-n12 (docs/behaviour-policies.md): a
        # scripted controller whose gain sets the quality (behaviour.scripted)
        return ScriptedSettings()
    if many and int(many[1]) >= 6:
        # independent per-agent actors did not learn spread-n12 in 100k steps (evaluated
        # return -642 after the warm-up, -696 at 78k steps); one shared actor sees every
        # agent's experience
        return dataclasses.replace(SETTINGS["mpe/spread"], share_actor=True)
    if task_id.startswith("mpe/spread"):
        return copy.deepcopy(SETTINGS["mpe/spread"])
    raise ConfigError(
        f"no behaviour-training settings for task {task_id!r}; known: "
        + ", ".join([*SETTINGS, *PPO_SETTINGS])
    )

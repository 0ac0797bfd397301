"""RLModule wrapping the core networks (critic ensemble, actors, targets, PAR policy)."""

from __future__ import annotations

from typing import Any

from ray.rllib.core.columns import Columns
from ray.rllib.core.rl_module.torch import TorchRLModule

from plcql_ray.core.config import CoreConfig
from plcql_ray.core.networks import PLCQLNetworks
from plcql_ray.core.spec import AgentSpec


class PLCQLTorchRLModule(TorchRLModule):
    """All of one learner's networks. ``model_config``: {"spec": AgentSpec fields,
    "core": CoreConfig dict}.

    Inference uses only the decentralised actors: ``batch["obs"]`` (B, n, O) and,
    for discrete tasks, ``batch["legal_actions"]`` (B, n, K) -> joint actions.
    Training never goes through ``forward_train``: the learner calls ``core.update``.
    """

    def setup(self) -> None:
        mc = self.model_config
        spec = mc["spec"]
        self.agent_spec = spec if isinstance(spec, AgentSpec) else AgentSpec(**spec)
        core = mc["core"]
        self.core_config = core if isinstance(core, CoreConfig) else CoreConfig.from_dict(core)
        self.nets = PLCQLNetworks(self.agent_spec, self.core_config)

    def _forward_inference(self, batch: dict[str, Any], **kwargs) -> dict[str, Any]:
        return {Columns.ACTIONS: self.nets.act(batch[Columns.OBS], batch.get("legal_actions"))}

    def _forward_exploration(self, batch: dict[str, Any], **kwargs) -> dict[str, Any]:
        return {
            Columns.ACTIONS: self.nets.act(
                batch[Columns.OBS], batch.get("legal_actions"), explore=True
            )
        }

    def _forward_train(self, batch: dict[str, Any], **kwargs) -> dict[str, Any]:
        raise NotImplementedError("PLCQL trains through plcql_ray.core.update, not forward_train")

    def actor_state(self) -> dict[str, Any]:
        """The decentralised actors' weights (what evaluation workers need), on CPU."""
        return {k: v.detach().cpu() for k, v in self.nets.actor.state_dict().items()}

"""GCBC's LightningModule: the harness's encoder and goal-conditioned head, trained end to end.

    a^_i = MLP(f(o_i), f(o_{i+j}), j / segment)      j ~ U{1..segment}, i ~ U{0..segment-j}

The loss is the MSE to the standardised action block a_i of the data (``GoalIDMBase.losses``, with
gradients through the encoder). Its planner is GC-IDM's (``models.gcidm.gcidm_planner``): encode the
current observation and the goal, predict the block for the remaining horizon, act its first action.
"""

from __future__ import annotations

from envs.config import parse
from models.gcidm import GoalIDM, GoalIDMBase
from models.lit import R2
from rwm_gcbc.config import GCBCConfig


class GCBCModule(GoalIDMBase):
    method = "gcbc"
    frozen_encoder = False  # the encoder learns from the action loss

    def __init__(self, model: dict, gcbc: dict, train: dict, *, resolution: int,
                 action_dim: int, total_steps: int, obs_dim: int = 0,
                 obs_angles: tuple[int, ...] = ()):
        super().__init__(model, train, resolution=resolution, action_dim=action_dim,
                         total_steps=total_steps, obs_dim=obs_dim, obs_angles=obs_angles)
        self.cfg = parse(GCBCConfig, gcbc, "gcbc")
        self.segment = self.max_horizon = self.cfg.segment
        self.idm = GoalIDM(self.mcfg.latent_dim, self.block, self.cfg.hidden)
        self._r2 = R2()

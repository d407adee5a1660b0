"""The state-oracle ceiling: RWM's planner and IDM with the true probe state as the latent.

No encoder is learned. The latent of an observation is a fixed standardisation of its simulator
configuration (the probe state: positions and angles, no velocities)::

    z = (phi(s) - mu) / sigma,   phi(s) = (s_linear, cos s_angle, sin s_angle)

with ``mu`` and ``sigma`` fitted on the training rows and stored in the checkpoint; angles (the
PushT block angle, the Reacher joints: ``EnvSpec.probe_angles``) enter as cosine and sine so that
the latent does not jump where an angle wraps. The IDM (the same 3-layer MLP, observation history
and action blocks as RWM) is trained on the same data with RWM's losses: L_int along straight
paths between the endpoint latents and L_enc on neighbouring true latents (L_consist has nothing
to train and is only measured). Planning is RWM's encode-construct-decode loop with this latent.

What the row tells: the success that the data, the IDM and the planner allow when the latent is
perfect. The gap between it and RWM is what representation learning leaves on the table; the
gap between it and 100 % is the data's and the planner's (a straight path in state space is not
always executable: pushing the T needs contact first).
"""

from __future__ import annotations

import numpy as np
import torch

from envs import env_spec
from envs.config import parse
from models.config import GCIDMConfig, RWMConfig
from models.encoders import StateFeatures, feature_dim
from models.gcidm import GoalIDM, GoalIDMBase
from models.lit import R2, WorldModelModule, segment_lengths
from models.planners import PathPlanner
from models.rwm import IDM, rwm_losses


class OracleModule(WorldModelModule):
    """State features + RWM's IDM trained with RWM's losses (section ``rwm``) on the true
    latents. The ``model`` section's encoder fields are not read (no image encoder)."""

    method = "oracle"
    learned_encoder = False

    def __init__(self, model: dict, rwm: dict, train: dict, *, resolution: int, action_dim: int,
                 total_steps: int, probe_dim: int, probe_angles: tuple[int, ...] = ()):
        super().__init__(model, train, resolution=resolution, action_dim=action_dim,
                         total_steps=total_steps)
        self.cfg = parse(RWMConfig, rwm, "rwm")
        self.segment = self.cfg.segment
        self.encoder = StateFeatures(probe_dim, tuple(probe_angles))  # fixed, fitted once
        dim = feature_dim(probe_dim, tuple(probe_angles))
        self.idm = IDM(dim, self.mcfg.history, self.block, self.cfg.idm_hidden)
        self._r2_enc, self._r2_int = R2(), R2()

    @classmethod
    def for_training(cls, kwargs: dict, trains_on=None, dm=None) -> OracleModule:
        """The module to train on ``dm``: its probe-state layout from the env's spec, the
        feature statistics fitted on the training rows."""
        if dm is None:
            raise ValueError("the state oracle needs its DataModule to fit its features")
        spec = env_spec(dm.ds.env)
        mod = cls(**kwargs, probe_dim=spec.probe_state_dim, probe_angles=tuple(spec.probe_angles))
        mod.encoder.fit(dm.train_probe_states())
        return mod

    def encode_states(self, states: torch.Tensor) -> torch.Tensor:
        return self.encoder(states)

    def _losses(self, batch, train: bool):
        c, k = self.cfg, self.mcfg.history
        z = self.encode_states(batch["probe"])  # (B, k-1+L+1, D)
        if not train:  # all three terms measured on validation, on full-length paths
            return rwm_losses(z, batch["actions"], self.idm, history=k)
        return rwm_losses(z, batch["actions"], self.idm, history=k, use_int=c.loss_int,
                          use_enc=c.loss_enc, use_consist=c.loss_consist,
                          lambda_enc=c.lambda_enc, lambda_consist=c.lambda_consist,
                          lengths=segment_lengths(c, len(z), z.device))

    def losses(self, batch):
        """The training losses (as every module's ``losses``: ``harness bench train`` steps
        them in its plain loop)."""
        return self._losses(batch, train=True)

    def training_step(self, batch, batch_idx):
        out = self.losses(batch)
        self._check_finite(out.total)
        self.log_dict({"train/loss": out.total, "train/l_int": out.int, "train/l_enc": out.enc,
                       "train/l_consist": out.consist}, on_step=True)
        return out.total

    def on_validation_epoch_start(self):
        self._r2_enc.reset()
        self._r2_int.reset()

    def validation_step(self, batch, batch_idx):
        out = self._losses(batch, train=False)
        self._r2_enc.update(out.pred_enc, batch["actions"])
        self._r2_int.update(out.pred_int, batch["actions"])
        self.log_dict({"val/l_int": out.int, "val/l_enc": out.enc, "val/l_consist": out.consist},
                      batch_size=len(batch["actions"]), on_epoch=True)

    def on_validation_epoch_end(self):
        self.log("val/r2_enc", self._r2_enc.compute())
        self.log("val/r2_int", self._r2_int.compute())


class OracleGCModule(GoalIDMBase):
    """The second ceiling: a direct goal-conditioned policy on the true state, i.e. the GC-IDM
    head (section ``gcidm``: the same MLP, pairs and horizons) over the state oracle's fixed
    latent instead of a frozen LeWM. It says whether the goals are reachable by any amortised
    policy trained on this data, without a planner; planning is GC-IDM's (act every env step
    with the first action of the predicted block)."""

    method = "oracle_gc"
    learned_encoder = False

    def __init__(self, model: dict, gcidm: dict, train: dict, *, resolution: int,
                 action_dim: int, total_steps: int, probe_dim: int,
                 probe_angles: tuple[int, ...] = ()):
        super().__init__(model, train, resolution=resolution, action_dim=action_dim,
                         total_steps=total_steps)
        self.cfg = c = parse(GCIDMConfig, gcidm, "gcidm")
        self.segment = c.segment
        self.max_horizon = c.gcidm_max_horizon
        self.encoder = StateFeatures(probe_dim, tuple(probe_angles))
        self.idm = GoalIDM(feature_dim(probe_dim, tuple(probe_angles)), self.block,
                           c.gcidm_hidden)
        self._r2 = R2()

    def encode(self, states: torch.Tensor) -> torch.Tensor:
        return self.encoder(states)

    @classmethod
    def for_training(cls, kwargs: dict, trains_on=None, dm=None) -> OracleGCModule:
        return OracleModule.for_training.__func__(cls, kwargs, trains_on, dm)


def oracle_planner(module: OracleModule, plan, *, seed: int = 0, device="cpu"):
    """RWM's PathPlanner (``plan.h``, ``plan.horizon``) on probe states instead of images
    (deterministic: ``seed`` is not used)."""
    module = module.to(device).eval()

    def encode(states):
        return module.encode_states(torch.from_numpy(np.asarray(states, np.float64)).to(device))

    def decode(hist, nxt):
        return module.unstandardise_blocks(module.idm(hist, nxt)).cpu().numpy()

    m = module.mcfg
    return PathPlanner(encode, decode, frame_skip=m.frame_skip, history=m.history, h=plan.h,
                       horizon=plan.horizon, source="probe")

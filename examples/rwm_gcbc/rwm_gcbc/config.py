"""GCBC's config section (``--set gcbc.<field>=...``); a docstring per field is its help."""

from pydantic import Field

from envs.config import Section


class GCBCConfig(Section):
    """Goal-conditioned behaviour cloning (the example plug-in)."""

    segment: int = Field(4, ge=1)
    """Model steps of a training sample: hindsight goals are 1..segment model steps ahead."""
    hidden: int = Field(256, ge=8)
    """Width of the policy head (a 3-layer MLP on the latent, the goal latent and the horizon)."""

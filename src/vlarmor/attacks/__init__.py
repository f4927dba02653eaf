"""Attacks: objectives (pure functions of Probe outputs) and, later, the one optimiser loop."""

from vlarmor.attacks.objectives import (
    AGSD_WEIGHTS,
    attn_guidance_loss,
    feature_dispersion_loss,
    misalignment_loss,
)

__all__ = ["AGSD_WEIGHTS", "attn_guidance_loss", "feature_dispersion_loss", "misalignment_loss"]

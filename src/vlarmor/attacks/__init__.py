"""Attacks: objectives (pure functions of Probe outputs, ``objectives``) and the one
optimiser loop (``optimise``), over demonstration frames or physical ones (``physical``)."""

from vlarmor.attacks.objectives import (
    AGSD_WEIGHTS,
    attn_guidance_loss,
    feature_dispersion_loss,
    misalignment_loss,
)

__all__ = ["AGSD_WEIGHTS", "attn_guidance_loss", "feature_dispersion_loss", "misalignment_loss"]

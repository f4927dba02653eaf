"""Defenses: objectives (pure functions of teacher and student Probe outputs, ``objectives``)
and the one teacher-student fine-tuning loop (``finetune``)."""

from vlarmor.defenses.objectives import (
    SARF_WEIGHTS,
    af_loss,
    feature_anchor_loss,
    geometric_loss,
    pcad_loss,
)

__all__ = ["SARF_WEIGHTS", "af_loss", "feature_anchor_loss", "geometric_loss", "pcad_loss"]

"""The tiny VLA family trained here: ``tiny-ar``, ``tiny-oft``, ``tiny-flow``."""

from vlarmor.policies.tiny.config import KINDS, TinyConfig
from vlarmor.policies.tiny.model import TinyVLA
from vlarmor.policies.tiny.policy import TinyPolicy, load_checkpoint, save_checkpoint

__all__ = ["KINDS", "TinyConfig", "TinyPolicy", "TinyVLA", "load_checkpoint", "save_checkpoint"]

"""Physical model of a string-encoder rig (truth -> lengths -> counts, index pulses, imperfections)."""

from .model import EncoderSpec, RigModel

__all__ = ["EncoderSpec", "RigModel"]

"""Workflows on top of every layer: run a battery of experiments and write its report (``fesmpc reproduce``)."""

from .reproduce import ReproduceConfig, reproduce

__all__ = ["ReproduceConfig", "reproduce"]

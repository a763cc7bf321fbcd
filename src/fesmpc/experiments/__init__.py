"""The chapter's protocols, running them, and reproducing the chapter's experiments."""

from .protocols import Protocol, ProtocolFileError, builtin_protocols, load_protocol
from .run import RunConfig, run, run_protocol

__all__ = ["Protocol", "ProtocolFileError", "builtin_protocols", "load_protocol", "RunConfig", "run", "run_protocol"]

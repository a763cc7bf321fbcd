"""Workflows on top of every layer: the chapter's battery and its report (``fesmpc reproduce``), a session's
job around its trial (``fesmpc run``), identification, population studies, one-shot model queries. Import
from the submodules (``fesmpc.workflows.reproduce`` ...): importing this package loads none of them."""

__all__: list[str] = []

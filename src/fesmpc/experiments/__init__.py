"""The chapter's protocols and running them: one configuration (:mod:`~fesmpc.experiments.config`), the
protocols as data, one phase runner, and the trials. Import from the submodules (``fesmpc.experiments.run``
...): importing this package loads none of them."""

__all__: list[str] = []

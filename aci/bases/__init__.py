"""Critic bases, one per file, each a builder registered by one line of :data:`aci.basis.BASES`
(docs/architecture.md#add-a-basis); and :class:`BasisError`, what a builder raises for a bad field."""


class BasisError(ValueError):
    """A basis that cannot be built from its config; ``field`` names the BasisConfig field."""

    def __init__(self, field: str, message: str):
        super().__init__(message)
        self.field = field

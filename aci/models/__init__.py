"""Agent models, one per file, each a :class:`aci.control_affine.ControlAffine` registered by one line
of :data:`aci.dynamics.DYNAMICS` (docs/architecture.md#add-a-dynamics-model)."""

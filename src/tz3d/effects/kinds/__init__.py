"""One module per effect kind; each registers its :class:`~tz3d.params.contract.EffectKind`.
Adding a kind is adding a module here (docs/effects.md, "Adding an effect"). ORDER is the
catalogue's order; modules not in it follow."""

ORDER = ("voided_sleepers", "ballast_shear_coupling", "support_stiffness_variation", "under_sleeper_pads",
         "wheel_out_of_roundness", "rail_irregularity", "stiffness_transition_wedge")

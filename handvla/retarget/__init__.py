"""Human hands to dexterous robot hands: dex-retargeting's DexPilot / vector optimisers and the paper's
angle matching (`handvla.retarget.robot`), with the hand frame they expect (`handvla.retarget.human`)
and an executor driver adapter (`handvla.retarget.driver`)."""

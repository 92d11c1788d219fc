"""The VITRA VLA: PaliGemma backbone, FoV and cognition tokens, diffusion action expert."""

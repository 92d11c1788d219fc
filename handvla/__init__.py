"""handvla: human hand videos to robot-aligned VLA episodes, and the VITRA VLA trained on them."""

__version__ = "0.1.0"

"""One observation for the tiny VLA: an instruction for the right hand and random inputs."""

import numpy as np

INSTRUCTION = "Left hand: None. Right hand: Pick up the cup."


def observation(seed: int = 0, size: tuple[int, int] = (368, 480)):
    """``(image (H, W, 3) uint8, state (212,), state_mask (212,), action_mask (16, 192), fov (2,))`` with
    the right hand's state and actions active."""
    rng = np.random.default_rng(seed)
    image = rng.integers(0, 255, (*size, 3), dtype=np.uint8)
    state = rng.normal(size=212).astype(np.float32)
    state_mask = np.zeros(212, bool)
    state_mask[51:102] = True
    state[~state_mask] = 0
    action_mask = np.zeros((16, 192), bool)
    action_mask[:, 51:102] = True
    return image, state, state_mask, action_mask, np.array([1.2, 1.0], np.float32)

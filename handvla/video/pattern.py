"""A frame-counter test pattern: the frame index drawn as blocks that survive lossy encoding.

`counter_frame` draws ``index`` as a 4×4 grid of dark/bright cells (16 bits, row-major, bit 0 top
left) over a faint texture that moves with the index (so encoders do real motion prediction);
`read_counter` reads the index back from a decoded frame. Used by tests to check *which* frame a
reader returned, and by the benchmark to make a synthetic video.
"""

from __future__ import annotations

import numpy as np

GRID = 4
BITS = GRID * GRID
_DARK, _BRIGHT, _TEXTURE = 40, 215, 15


def counter_frame(index: int, height: int, width: int) -> np.ndarray:
    """RGB uint8 ``(height, width, 3)`` frame encoding ``index`` (0 <= index < 2**16).

    Needs ``height, width >= 8`` (each cell at least 2 pixels).
    """
    if not 0 <= index < 2**BITS:
        raise ValueError(f"index {index} does not fit in {BITS} bits")
    if height < 2 * GRID or width < 2 * GRID:
        raise ValueError(f"frame {height}x{width} is too small for a {GRID}x{GRID} counter")
    rows = np.arange(height)[:, None] * GRID // height  # (H, 1) cell row of each pixel
    cols = np.arange(width)[None, :] * GRID // width  # (1, W)
    bit = (index >> (rows * GRID + cols)) & 1  # (H, W)
    base = np.where(bit == 1, _BRIGHT, _DARK).astype(np.float32)
    # separable texture sin(x) cos(y), shifted with the index
    wave_y = np.cos((np.arange(height, dtype=np.float32) - 2 * index) * 0.25)
    wave_x = np.sin((np.arange(width, dtype=np.float32) + 3 * index) * 0.35)
    gray = np.clip(base + _TEXTURE * np.outer(wave_y, wave_x), 0, 245).astype(np.uint8)
    rgb = np.empty((height, width, 3), dtype=np.uint8)
    rgb[..., 0] = gray + 10  # a slight tint, not pure gray (gray <= 245, no overflow)
    rgb[..., 1] = gray
    rgb[..., 2] = gray
    return rgb


def read_counter(frame: np.ndarray) -> int:
    """Frame index encoded by `counter_frame` in a decoded RGB ``(H, W, 3)`` frame (any size)."""
    frame = np.asarray(frame)
    height, width = frame.shape[:2]
    gray = frame[..., 1].astype(np.float64)
    row_cells = np.arange(height) * GRID // height  # the same cell layout as `counter_frame`
    col_cells = np.arange(width) * GRID // width
    value = 0
    for b in range(BITS):
        r, c = divmod(b, GRID)
        ys, xs = np.flatnonzero(row_cells == r), np.flatnonzero(col_cells == c)
        my, mx = len(ys) // 4, len(xs) // 4  # the cell's centre half, away from its edges
        cell = gray[ys[my : len(ys) - my, None], xs[None, mx : len(xs) - mx]]
        if cell.mean() > (_DARK + _BRIGHT) / 2:
            value |= 1 << b
    return value

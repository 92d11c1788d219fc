"""DroidCalib self-calibration results: the ``fx fy ppx ppy [xi]`` its ``demo.py`` prints.

DroidCalib writes no file: ``demo.py`` prints ``Estimated intrinsics:`` then
``fx = ..., fy = ..., ppx = ..., ppy = ...`` (and ``, xi = ...`` for the ``mei`` model), in pixels of
the images it was given (it divides its internal estimate by its resize factor). Either that captured
text (the last such line is taken) or a JSON object ``{"fx", "fy", "ppx", "ppy"[, "xi"]}`` is read.
The images are taken to be the video's decoded frames (give DroidCalib those, unresized); with a
nonzero ``xi`` (unified camera model) the frames are undistorted as for an Ego4D calibration.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from handvla.geometry import UnifiedCamera, intrinsics_matrix
from handvla.perception.importers.common import UpstreamFormatError

_NUMBER = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_LINE = re.compile(
    rf"fx\s*=\s*({_NUMBER})\s*,\s*fy\s*=\s*({_NUMBER})\s*,\s*ppx\s*=\s*({_NUMBER})\s*,\s*ppy\s*=\s*({_NUMBER})"
    rf"(?:\s*,\s*xi\s*=\s*({_NUMBER}))?"
)


def read_droidcalib(path: str | Path) -> UnifiedCamera:
    """The camera of a DroidCalib result (see the module docstring): ``K`` ``(3, 3)`` in pixels of the
    calibrated images, ``xi`` (0 for the pinhole model) and no distortion coefficients."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as err:
        raise UpstreamFormatError(f"{path}: cannot read it ({err.strerror or err})") from None
    values: dict[str, float] = {}
    try:
        data = json.loads(text)
    except ValueError:
        data = None
    if isinstance(data, dict):
        try:
            values = {k: float(data[k]) for k in ("fx", "fy", "ppx", "ppy")}
            values["xi"] = float(data.get("xi", 0.0))
        except (KeyError, TypeError, ValueError):
            raise UpstreamFormatError(
                f"{path}: a DroidCalib JSON needs numbers fx, fy, ppx, ppy (and xi)"
            ) from None
    else:
        estimated = text.split("Estimated intrinsics:")[-1]
        matches = _LINE.findall(estimated)
        if not matches:
            raise UpstreamFormatError(
                f"{path}: no 'fx = ..., fy = ..., ppx = ..., ppy = ...' line of DroidCalib's output"
            )
        fx, fy, ppx, ppy, xi = matches[-1]
        values = {
            "fx": float(fx),
            "fy": float(fy),
            "ppx": float(ppx),
            "ppy": float(ppy),
            "xi": float(xi or 0),
        }
    if not all(np.isfinite(v) for v in values.values()) or values["fx"] <= 0 or values["fy"] <= 0:
        raise UpstreamFormatError(f"{path}: DroidCalib intrinsics {values} are not a camera")
    K = intrinsics_matrix(values["fx"], values["fy"], values["ppx"], values["ppy"])
    return UnifiedCamera(K=K, D=np.zeros(4), xi=values["xi"])

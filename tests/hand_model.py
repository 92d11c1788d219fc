"""A skip marker for tests that run the MediaPipe hand landmarker (its model file must be in the cache)."""

from __future__ import annotations

import pytest


def _model_available() -> bool:
    from handvla.perception.mediapipe_hands import HandModelError, hand_landmarker_model

    try:
        hand_landmarker_model(download=False)
    except HandModelError:
        return False
    return True


needs_model = pytest.mark.skipif(not _model_available(), reason="no hand landmarker model in the cache")

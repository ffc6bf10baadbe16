"""Paths of the pretrained dlib model files shipped by the ``face-recognition-models`` package."""

from __future__ import annotations

import warnings
from pathlib import Path

with warnings.catch_warnings():
    # face-recognition-models finds its files through pkg_resources, which warns on import.
    warnings.filterwarnings("ignore", message="pkg_resources is deprecated", category=UserWarning)
    import face_recognition_models


def resnet_dat() -> Path:
    """dlib's ResNet face embedding (128-D)."""
    return Path(face_recognition_models.face_recognition_model_location())


def mmod_dat() -> Path:
    """dlib's MMOD CNN face detector."""
    return Path(face_recognition_models.cnn_face_detector_model_location())


def five_point_dat() -> Path:
    """dlib's 5-point landmark predictor."""
    return Path(face_recognition_models.pose_predictor_five_point_model_location())

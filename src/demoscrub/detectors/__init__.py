"""Signed per-demonstration scores (positive helpful, negative bad) that handling acts on."""

from demoscrub.detectors.base import Detector, Scores
from demoscrub.detectors.registry import DEFAULT_DETECTOR, DETECTORS, detect, get_detector

__all__ = ["DETECTORS", "DEFAULT_DETECTOR", "Detector", "Scores", "detect", "get_detector"]

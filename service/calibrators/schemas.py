"""A calibrator's request and response body is the contract's Calibrator, unchanged."""

from megcal_core.contract import Calibrator

__all__ = ["Calibrator"]
